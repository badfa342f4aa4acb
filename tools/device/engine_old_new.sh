#!/usr/bin/env bash
# On the GPU machine (after setup.sh): the engine at 16,384 envs, the commit in .base/
# (carried: `git archive BASE nlimb grammar engine kernels learn assets tools | tar -x -C .base`)
# and this tree, on Gaps with Newton, then on the two edge heightfields of tools/edge_terrains.py
# (no Newton), one run. Writes $OUT/bench_{base,new}.json (Gaps) and
# $OUT/bench_{base,new}_{gaps,steps}_at_spawn.json; the log goes to stdout. Part gaps-new times
# this tree alone on Gaps (with Newton), for figures that need one commit only.
# Usage: engine_old_new.sh [ENVS] [all|gaps|gaps-new|edges] [newton|no-newton]
set -uo pipefail
envs=${1:-16384}
part=${2:-all}
# What each part times: the base on Gaps, this tree on Gaps (with Newton), both on the edge terrains.
case "$part" in
  all) base_gaps=1 new_gaps=1 edges=1 ;;
  gaps) base_gaps=1 new_gaps=1 edges=0 ;;
  gaps-new) base_gaps=0 new_gaps=1 edges=0 ;;
  edges) base_gaps=0 new_gaps=0 edges=1 ;;
  *) echo "engine_old_new.sh: unknown part '$part' (all, gaps, gaps-new, edges)" >&2; exit 2 ;;
esac
newton=(--newton-max-envs $envs --newton-steps 2 --newton-repeats 1 --newton-warmup 1)
[ "${3:-newton}" = no-newton ] && newton=(--skip-newton)
src=/opt/nlimb-src-base
if [ $base_gaps = 1 ] || [ $edges = 1 ]; then bash tools/device/base_src.sh; fi
common="--device cuda --envs $envs --designs 256 --steps 10 --repeats 3 --warmup 10"
if [ $base_gaps = 1 ]; then
PYTHONPATH=/opt/nlimb-site:$src python3 .base/tools/bench.py $common --terrain gaps --skip-newton \
    --out "$OUT/bench_base.json" 2>&1
fi
if [ $new_gaps = 1 ]; then
python3 tools/bench.py $common --terrain gaps "${newton[@]}" --out "$OUT/bench_new.json" 2>&1
fi
[ $edges = 1 ] || exit 0
python3 tools/edge_terrains.py --out /tmp/edge
for name in gaps_at_spawn steps_at_spawn; do
  PYTHONPATH=/opt/nlimb-site:$src python3 .base/tools/bench.py $common --terrain /tmp/edge/$name.npy --skip-newton \
      --out "$OUT/bench_base_$name.json" 2>&1
  python3 tools/bench.py $common --terrain /tmp/edge/$name.npy --skip-newton --out "$OUT/bench_new_$name.json" 2>&1
done
