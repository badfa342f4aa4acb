#!/usr/bin/env bash
# Here, after ../shared/device/make-warp-payload.sh: re-splits its two halves (about 40 and 48 MB)
# into three (.devpayload/a, a2 and b, each under 35 MB) so that each travels with a larger
# working tree: a call carries 64 MiB, the tree included, and the tree grows with the results.
# The parts keep their names' order, so half b's install.sh joins them as before; b/parts.txt
# lists them for setup.sh's check that every part reached the machine.
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
d=.devpayload
if [ -f "$d/b/parts.txt" ]; then
  echo "already re-split: $(tr '\n' ' ' < "$d/b/parts.txt")"
  exit 0
fi
[ -f "$d/a/warp-slim.part00" ] && [ -f "$d/b/install.sh" ] || { echo "no payload in $d: run ../shared/device/make-warp-payload.sh first" >&2; exit 2; }
work=$(mktemp -d)
cat "$d"/a/warp-slim.part* "$d"/b/warp-slim.part* | split -b 27000000 -d - "$work/warp-slim.part"
rm -f "$d"/a/warp-slim.part* "$d"/b/warp-slim.part*
mkdir -p "$d/a2"
rm -f "$d"/a2/*
parts=("$work"/warp-slim.part*)
[ "${#parts[@]}" -eq 3 ] || { echo "expected 3 parts, got ${#parts[@]}" >&2; exit 1; }
mv "${parts[0]}" "$d/a/"
mv "${parts[1]}" "$d/a2/"
mv "${parts[2]}" "$d/b/"
rmdir "$work"
printf '%s\n' warp-slim.part00 warp-slim.part01 warp-slim.part02 > "$d/b/parts.txt"
du -sh "$d/a" "$d/a2" "$d/b"
