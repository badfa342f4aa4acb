#!/usr/bin/env bash
# Warp's kernel cache (~/.cache/warp) carried between GPU machines: the same Warp and kernel
# sources then load their compiled modules instead of compiling them again; stale modules only
# take room.
#   kernel_cache.sh restore ARCHIVE...  on a new machine (setup.sh): the first ARCHIVE that
#                                       exists, once; a bad archive only warns
#   kernel_cache.sh save OUT            after a run (experiments_chunk.sh): OUT/warp-cache.tgz, once
#                                       per machine that compiled modules of its own (none restored,
#                                       or some newer than the restored ones), and only if OUT still
#                                       has room for it (a call returns 8 files, 16 MiB each, 64 MiB in all)
# Here, the returned archive goes to .devpayload/warp-cache/, which stash.sh's second call carries.
cache=~/.cache/warp
case "$1" in
  restore)
    shift
    [ -e "$cache/.restored" ] && exit 0
    for archive in "$@"; do
      [ -f "$archive" ] || continue
      if mkdir -p "$cache" && tar xzf "$archive" -C "$cache" && touch "$cache/.restored"; then
        echo "warp kernel cache restored from $archive"
      else
        echo "warning: could not restore the warp kernel cache from $archive"
      fi
      exit 0
    done ;;
  save)
    out=$2
    [ -d "$cache" ] && [ ! -e "$cache/.returned" ] || exit 0
    if [ -e "$cache/.restored" ] && [ -z "$(find "$cache" -newer "$cache/.restored" -type f | head -1)" ]; then
      exit 0
    fi
    [ "$(find "$out" -maxdepth 1 -type f | wc -l)" -le 7 ] || { echo "warp kernel cache not returned: the call's 8 files are taken"; exit 0; }
    archive=$(mktemp)
    trap 'rm -f "$archive"' EXIT
    tar czf "$archive" -C "$cache" --exclude=./.returned --exclude=./.restored . || exit 0
    size=$(stat -c %s "$archive")
    taken=$(du -sb "$out" | cut -f1)
    if [ "$size" -gt $((16 * 1024 * 1024)) ] || [ $((taken + size)) -gt $((64 * 1024 * 1024)) ]; then
      echo "warp kernel cache not returned: $((size / 1024 / 1024)) MiB is over what the call returns"
      exit 0
    fi
    mv "$archive" "$out/warp-cache.tgz" && touch "$cache/.returned"
    echo "warp kernel cache returned as warp-cache.tgz ($(du -h "$out/warp-cache.tgz" | cut -f1))" ;;
  *)
    echo "usage: kernel_cache.sh restore ARCHIVE... | save OUT" >&2
    exit 2 ;;
esac
