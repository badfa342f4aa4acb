#!/usr/bin/env bash
# The compile caches carried between GPU machines, so that a new machine loads what an earlier
# one compiled instead of compiling it again (same versions and sources; stale entries only take
# room):
#   warp   Warp's kernel modules, ~/.cache/warp, as warp-cache.tgz;
#   torch  torch.compile's caches (Inductor's graphs and AOTAutograd's, with their Triton
#          kernels), $TORCHINDUCTOR_CACHE_DIR (setup.sh sets it), as torch-cache.tgz.
#   kernel_cache.sh restore DIR...  on a new machine (setup.sh): each cache from the first DIR that
#                                   holds its archive, or the archive's parts, once; a bad archive
#                                   only warns
#   kernel_cache.sh save OUT        after a run (experiments_chunk.sh): each cache as OUT/ARCHIVE
#                                   where it holds files newer than its restore or its last return
#                                   (a later run compiled graphs of its own), and only if OUT still
#                                   has room for it (a call returns 8 files, 16 MiB each, 64 MiB in
#                                   all). An archive over 16 MiB goes as ARCHIVE.part00, .part01...
#                                   of 15 MiB, up to a cap (NLIMB_CACHE_CAP_MIB, 40 MiB) that leaves
#                                   it room to be carried back beside the working tree.
# Here, the returned archives go to .devpayload/caches/ (warp), which stash.sh's second call
# carries, and .devpayload/torch-cache/ (torch, too big to go with payload part a2), carried by
# a stash call of its own; replace a folder's old archive or parts whole.
caches() {
  echo "warp kernel cache|$HOME/.cache/warp|warp-cache.tgz"
  echo "torch compile cache|${TORCHINDUCTOR_CACHE_DIR:-$HOME/.cache/torchinductor}|torch-cache.tgz"
}

restore() {  # LABEL CACHE ARCHIVE DIR...
  local label=$1 cache=$2 name=$3 dir
  shift 3
  [ -e "$cache/.restored" ] && return 0
  for dir in "$@"; do
    # The archive whole, or its parts, which the glob joins in split's numeric order.
    local files=("$dir/$name")
    [ -f "$dir/$name" ] || files=("$dir/$name".part??)
    [ -f "${files[0]}" ] || continue
    if mkdir -p "$cache" && cat "${files[@]}" | tar xz -C "$cache" && touch "$cache/.restored"; then
      echo "$label restored from $dir/$name$([ ${#files[@]} -gt 1 ] && echo " (${#files[@]} parts)")"
    else
      echo "warning: could not restore the $label from $dir/$name"
    fi
    return 0
  done
}

save() {  # LABEL CACHE ARCHIVE OUT
  local label=$1 cache=$2 name=$3 out=$4
  [ -d "$cache" ] || return 0
  local mark=$cache/.returned  # a return comes after the restore, so it is the newer mark
  [ -e "$mark" ] || mark=$cache/.restored
  if [ -e "$mark" ] && [ -z "$(find "$cache" -newer "$mark" -type f ! -name .returned ! -name .restored | head -1)" ]; then
    return 0
  fi
  [ "$(find "$out" -maxdepth 1 -type f | wc -l)" -le 7 ] || { echo "$label not returned: the call's 8 files are taken"; return 0; }
  local archive
  archive=$(mktemp)
  tar czf "$archive" -C "$cache" --exclude=./.returned --exclude=./.restored . || { rm -f "$archive"; return 0; }
  local size taken
  size=$(stat -c %s "$archive")
  taken=$(du -sb "$out" | cut -f1)
  local mib="$((size * 10 / 1048576 / 10)).$((size * 10 / 1048576 % 10)) MiB" over=""
  local part=$((15 * 1048576)) cap=$((${NLIMB_CACHE_CAP_MIB:-40} * 1048576))
  local parts=$(( size > 16 * 1048576 ? (size + part - 1) / part : 1 ))
  [ "$(find "$out" -maxdepth 1 -type f | wc -l)" -le $((8 - parts)) ] || over="needs $parts of the call's 8 files, and they are taken"
  [ $((taken + size)) -gt $((64 * 1024 * 1024)) ] && over="would take the call's returned files past 64 MiB"
  [ "$size" -gt "$cap" ] && over="is over the ${NLIMB_CACHE_CAP_MIB:-40} MiB cap that leaves room to carry it back"
  if [ -n "$over" ]; then
    echo "$label not returned: its $mib $over"
    rm -f "$archive"
    return 0
  fi
  if [ "$parts" -eq 1 ]; then
    mv "$archive" "$out/$name" && touch "$cache/.returned"
    echo "$label returned as $name ($(du -h "$out/$name" | cut -f1))"
    return 0
  fi
  # Written beside OUT and moved in whole, so a call cut short returns no half of a cache.
  local staging
  staging=$(mktemp -d)
  split -b "$part" -d -a 2 "$archive" "$staging/$name.part" && rm -f "$archive" || { rm -rf "$archive" "$staging"; return 0; }
  mv "$staging"/* "$out"/ && rm -rf "$staging" && touch "$cache/.returned"
  echo "$label returned as $name.part00-$(printf %02d $((parts - 1))) ($mib in $parts parts)"
}

case "$1" in
  restore|save)
    verb=$1
    shift
    [ $# -ge 1 ] || { echo "kernel_cache.sh $verb: name the folder(s) (usage: restore DIR... | save OUT)" >&2; exit 2; }
    while IFS='|' read -r label cache name; do
      "$verb" "$label" "$cache" "$name" "$@"
    done < <(caches) ;;
  *)
    echo "usage: kernel_cache.sh restore DIR... | save OUT" >&2
    exit 2 ;;
esac
