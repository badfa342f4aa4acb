#!/usr/bin/env bash
# On the GPU machine, in one call after the payload's first half is in place: set up, the engine
# at this commit against .base/ on Gaps with Newton, the CUDA test lane, the learner bench (with
# a profile), the learner with the attention's env packing, the engine of both trees on the
# edge terrains, and the learner with the graph-captured act, most needed first, each bounded
# so the call returns its logs. Every step writes under $OUT as it goes (JSON files, profile
# tables and device.log). Usage: check_and_bench.sh [SECONDS]
source tools/device/begin.sh "${1:-540}"
timeout $(limit 20) bash tools/device/engine_old_new.sh 16384 gaps 2>&1 | tee -a "$log"
echo "== engine done at $(( $(date +%s) - start )) s" | tee -a "$log"
mkdir -p /tmp/c1 && rm -f /tmp/c1/cuda_ok
timeout $(limit 20) python3 -m pytest -q -m cuda tests/engine/test_cuda.py -p no:cacheprovider 2>&1 | tee -a "$log"
[ "${PIPESTATUS[0]}" = 0 ] && touch /tmp/c1/cuda_ok
echo "== cuda tests done at $(( $(date +%s) - start )) s" | tee -a "$log"
timeout $(limit 20) python3 tools/bench_learner.py --device cuda --profile "$OUT/learner_profile.txt" \
    --out "$OUT/learner.json" 2>&1 | tee -a "$log"
echo "== learner done at $(( $(date +%s) - start )) s" | tee -a "$log"
# The same with several envs to one attention sequence, against the run above as its baseline.
timeout $(limit 15) python3 tools/bench_learner.py --device cuda --pack-attention on --repeats 2 \
    --out "$OUT/learner_packed.json" --profile "$OUT/learner_profile_packed.txt" 2>&1 | tee -a "$log"
echo "== learner packed done at $(( $(date +%s) - start )) s" | tee -a "$log"
timeout $(limit 15) bash tools/device/engine_old_new.sh 16384 edges 2>&1 | tee -a "$log"
echo "== engine on the edge terrains done at $(( $(date +%s) - start )) s" | tee -a "$log"
timeout $(limit 10) python3 tools/bench_learner.py --device cuda --act-graph on --repeats 2 \
    --out "$OUT/learner_actgraph.json" 2>&1 | tee -a "$log"
echo "== learner act-graph done at $(( $(date +%s) - start )) s" | tee -a "$log"
# Kept on the machine for the next call ($OUT is emptied before each command).
cp "$OUT"/*.json /tmp/c1/ 2>/dev/null
