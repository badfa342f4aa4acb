#!/usr/bin/env bash
# Here, after ../shared/device/make-warp-payload.sh: re-splits its two halves (about 40 and 48 MB)
# into three (.devpayload/a, a2 and b) so that each travels with a larger working tree: a call
# carries 64 MiB, the tree included, and the tree grows with the results. The parts keep their
# names' order, so half b's install.sh joins them as before; b/parts.txt lists them for
# setup.sh's check that every part reached the machine. Nothing is moved until the split is whole.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
d=.devpayload
if [ -f "$d/b/parts.txt" ]; then
  echo "already re-split: $(tr '\n' ' ' < "$d/b/parts.txt")"
  exit 0
fi
[ -f "$d/a/warp-slim.part00" ] && [ -f "$d/b/install.sh" ] || { echo "no payload in $d: run ../shared/device/make-warp-payload.sh first" >&2; exit 2; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
total=$(cat "$d"/a/warp-slim.part* "$d"/b/warp-slim.part* | wc -c)
cat "$d"/a/warp-slim.part* "$d"/b/warp-slim.part* | split -b $(( (total + 2) / 3 )) -d - "$work/warp-slim.part"
parts=("$work"/warp-slim.part*)
joined=$(cat "${parts[@]}" | wc -c)
[ "${#parts[@]}" -eq 3 ] && [ "$joined" -eq "$total" ] || { echo "the split gave ${#parts[@]} parts of $joined bytes, not 3 of $total; nothing changed" >&2; exit 1; }
rm -f "$d"/a/warp-slim.part* "$d"/b/warp-slim.part*
mkdir -p "$d/a2" && rm -f "$d"/a2/*
mv "${parts[0]}" "$d/a/" && mv "${parts[1]}" "$d/a2/" && mv "${parts[2]}" "$d/b/"
for part in "${parts[@]}"; do basename "$part"; done > "$d/b/parts.txt"
du -sh "$d/a" "$d/a2" "$d/b"
