#!/usr/bin/env bash
# On the GPU machine: copies the files of each carried folder into /opt/nlimb-stash, where
# setup.sh and half b's install.sh look (a folder of wheels, such as .whl/mc, as a subfolder of
# its own name). Usage: stash.sh DIR... (one call's carry; a missing DIR is named and skipped).
set -e
stash=${NLIMB_STASH:-/opt/nlimb-stash}
mkdir -p "$stash"
for dir in "$@"; do
  if [ ! -d "$dir" ]; then
    echo "stash: $dir was not carried; skipped"
    continue
  fi
  if ls "$dir"/*.whl >/dev/null 2>&1; then
    rm -rf "${stash:?}/$(basename "$dir")" && cp -r "$dir" "$stash/$(basename "$dir")"
  else
    cp "$dir"/* "$stash"/
  fi
  echo "stash: $dir ($(du -sh "$dir" | cut -f1))"
done
ls "$stash"
