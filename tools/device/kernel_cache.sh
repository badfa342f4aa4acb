#!/usr/bin/env bash
# The compile caches carried between GPU machines, so that a new machine loads what an earlier
# one compiled instead of compiling it again (same versions and sources; stale entries only take
# room):
#   warp   Warp's kernel modules, ~/.cache/warp, as warp-cache.tgz;
#   torch  torch.compile's caches (Inductor's graphs and AOTAutograd's, with their Triton
#          kernels), $TORCHINDUCTOR_CACHE_DIR (setup.sh sets it), as torch-cache.tgz.
# An archive over the 16 MiB a returned file may have travels as 15-MiB parts that name their
# count (torch-cache.tgz.part00of03 ...), so a set short of a part is seen, never half-restored.
#   kernel_cache.sh restore DIR...  on a new machine (setup.sh): each cache from the first DIR that
#                                   holds its archive or a whole set of its parts, once; a bad
#                                   archive only warns
#   kernel_cache.sh save OUT        after a run (experiments_chunk.sh): each cache as OUT/ARCHIVE
#                                   (or its parts) where it holds files newer than its restore or
#                                   its last return (a later run compiled graphs of its own), and
#                                   only if OUT still has room for it (a call returns 8 files, 64
#                                   MiB in all) and it is within NLIMB_CACHE_CAP_MIB (36), which
#                                   leaves it room to be carried back beside the working tree
#   kernel_cache.sh keep FROM       here, in the repository's root, after a call (FROM: its
#                                   returned files): each whole cache
#                                   replaces the one kept for the next machine, in
#                                   .devpayload/caches/ (warp; stash.sh's second call carries it)
#                                   and .devpayload/torch-cache/ (torch: too big to go beside
#                                   payload part a2, so a stash call of its own carries it)
caches() {
  echo "warp kernel cache|$HOME/.cache/warp|warp-cache.tgz|.devpayload/caches"
  echo "torch compile cache|${TORCHINDUCTOR_CACHE_DIR:-$HOME/.cache/torchinductor}|torch-cache.tgz|.devpayload/torch-cache"
}

MIB=1048576
PART=$((15 * MIB))

archive_in() {  # DIR NAME: prints the archive's files in order (the whole one, or a full set of
  # parts), or why there is none usable (exit 1 with a reason, 2 with nothing there).
  local dir=$1 name=$2
  if [ -f "$dir/$name" ]; then
    echo "$dir/$name"
    return 0
  fi
  local first=("$dir/$name".part00of??)
  if [ ! -f "${first[0]}" ]; then
    compgen -G "$dir/$name.part*" > /dev/null && { echo "no part00 among $dir/$name.part*"; return 1; }
    return 2
  fi
  local count=$((10#${first[0]##*of})) i files=()
  for ((i = 0; i < count; i++)); do
    local part
    part=$(printf "%s/%s.part%02dof%02d" "$dir" "$name" "$i" "$count")
    [ -f "$part" ] || { echo "$part is missing"; return 1; }
    files+=("$part")
  done
  printf "%s\n" "${files[@]}"
}

restore() {  # LABEL CACHE ARCHIVE KEPT DIR...
  local label=$1 cache=$2 name=$3 dir
  shift 4
  [ -e "$cache/.restored" ] && return 0
  for dir in "$@"; do
    local found code
    found=$(archive_in "$dir" "$name")
    code=$?
    [ $code -eq 2 ] && continue
    if [ $code -ne 0 ]; then
      echo "warning: could not restore the $label: $found"
      return 0
    fi
    local files
    mapfile -t files <<< "$found"
    if mkdir -p "$cache" && cat "${files[@]}" | tar xz -C "$cache" && touch "$cache/.restored"; then
      echo "$label restored from $dir/$name$([ ${#files[@]} -gt 1 ] && echo " (${#files[@]} parts)")"
    else
      echo "warning: could not restore the $label from $dir/$name"
    fi
    return 0
  done
}

save() {  # LABEL CACHE ARCHIVE KEPT OUT
  local label=$1 cache=$2 name=$3 out=$5
  [ -d "$cache" ] || return 0
  local mark=$cache/.returned  # a return comes after the restore, so it is the newer mark
  [ -e "$mark" ] || mark=$cache/.restored
  if [ -e "$mark" ] && [ -z "$(find "$cache" -newer "$mark" -type f ! -name .returned ! -name .restored | head -1)" ]; then
    return 0
  fi
  [ "$(find "$out" -maxdepth 1 -type f | wc -l)" -le 7 ] || { echo "$label not returned: the call's 8 files are taken"; return 0; }
  # Staged beside OUT (one file system, so each part's move is a rename), moved in only whole.
  local staging
  staging=$(mktemp -d "${out%/}.cache.XXXXXX") || return 0
  if ! tar czf "$staging/$name" -C "$cache" --exclude=./.returned --exclude=./.restored .; then
    rm -rf "$staging"
    return 0
  fi
  local size taken cap=$((${NLIMB_CACHE_CAP_MIB:-36} * MIB))
  size=$(stat -c %s "$staging/$name")
  taken=$(du -sb "$out" | cut -f1)
  local mib="$((size * 10 / MIB / 10)).$((size * 10 / MIB % 10)) MiB" over=""
  local parts=$(( size > 16 * MIB ? (size + PART - 1) / PART : 1 ))
  [ "$(find "$out" -maxdepth 1 -type f | wc -l)" -le $((8 - parts)) ] || over="needs $parts of the call's 8 files, and they are taken"
  [ $((taken + size)) -gt $((64 * MIB)) ] && over="would take the call's returned files past 64 MiB"
  [ "$size" -gt "$cap" ] && over="is over the ${NLIMB_CACHE_CAP_MIB:-36} MiB cap that leaves room to carry it back"
  if [ -z "$over" ] && [ "$parts" -gt 1 ]; then
    split -b "$PART" -d -a 2 --additional-suffix="of$(printf %02d "$parts")" "$staging/$name" "$staging/$name.part" \
      && rm -f "$staging/$name" || over="could not be split"
  fi
  if [ -z "$over" ] && mv "$staging"/* "$out"/; then
    touch "$cache/.returned"
    echo "$label returned as $name$([ "$parts" -gt 1 ] && echo " in $parts parts") ($mib)"
  else
    # A part already moved is no use alone: take it back out.
    [ -n "$over" ] || { rm -f "$out/$name" "$out/$name".part*; over="could not be moved into $out"; }
    echo "$label not returned: its $mib $over"
  fi
  rm -rf "$staging"
}

keep() {  # LABEL CACHE ARCHIVE KEPT FROM
  local label=$1 name=$3 kept=$4 from=$5 found code
  found=$(archive_in "$from" "$name")
  code=$?
  [ $code -eq 2 ] && return 0
  if [ $code -ne 0 ]; then
    echo "$label not kept: $found; $kept/ keeps the last whole one"
    return 0
  fi
  local files
  mapfile -t files <<< "$found"
  # Copied beside the old one first, so a failed copy leaves the old one in place.
  mkdir -p "$kept" && rm -rf "$kept.new" && mkdir "$kept.new" && cp "${files[@]}" "$kept.new"/ \
    || { rm -rf "$kept.new"; echo "$label not kept: the copy failed"; return 0; }
  rm -f "$kept/$name" "$kept/$name".part* && mv "$kept.new"/* "$kept"/ && rmdir "$kept.new"
  echo "$label kept in $kept/ ($(du -sh "$kept" | cut -f1))"
}

case "$1" in
  restore|save|keep)
    verb=$1
    shift
    [ $# -ge 1 ] || { echo "kernel_cache.sh $verb: name the folder(s) (usage: restore DIR... | save OUT | keep FROM)" >&2; exit 2; }
    while IFS='|' read -r label cache name kept; do
      "$verb" "$label" "$cache" "$name" "$kept" "$@"
    done < <(caches) ;;
  *)
    echo "usage: kernel_cache.sh restore DIR... | save OUT | keep FROM" >&2
    exit 2 ;;
esac
