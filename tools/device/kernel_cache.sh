#!/usr/bin/env bash
# Warp's kernel cache (~/.cache/warp) carried between GPU machines: the same Warp and kernel
# sources then load their compiled modules instead of compiling them again; stale modules only
# take room.
#   kernel_cache.sh restore ARCHIVE...  on a new machine (setup.sh): the first ARCHIVE that
#                                       exists, once; a bad archive only warns
#   kernel_cache.sh save OUT            after a run (experiments_chunk.sh): OUT/warp-cache.tgz, once
#                                       per machine that compiled modules of its own (none restored,
#                                       or some newer than the restored ones), and only if OUT still
#                                       has room for a file among the 8 of 16 MiB that a call returns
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
    [ "$(find "$out" -maxdepth 1 -type f | wc -l)" -le 7 ] || exit 0
    tar czf /tmp/warp-cache.tgz -C "$cache" --exclude=./.returned --exclude=./.restored . || exit 0
    [ "$(stat -c %s /tmp/warp-cache.tgz)" -le $((16 * 1024 * 1024)) ] || exit 0
    mv /tmp/warp-cache.tgz "$out/warp-cache.tgz" && touch "$cache/.returned"
    echo "warp kernel cache returned as warp-cache.tgz ($(du -h "$out/warp-cache.tgz" | cut -f1))" ;;
  *)
    echo "usage: kernel_cache.sh restore ARCHIVE... | save OUT" >&2
    exit 2 ;;
esac
