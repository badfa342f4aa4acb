#!/usr/bin/env bash
# On the GPU machine, in one call after the payload's first half is in place: set up, the engine
# at this commit against .base/ on Gaps with Newton, the CUDA test lane, the learner bench with the
# update's tokens packed and as nlimb-train runs it (each with a profile), and with EDGES=1 the
# engine of both trees on the edge terrains, most needed first, each bounded so the call returns
# its logs. Every step's files (JSON, profile tables) go into $OUT/results.tgz as it ends; the
# log is $OUT/device.log.
# Usage: check_and_bench.sh [SECONDS]
source tools/device/begin.sh "${1:-540}"
timeout $(limit 20) bash tools/device/engine_old_new.sh 16384 gaps 2>&1 | tee -a "$log"
echo "== engine done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
mkdir -p /tmp/c1 && rm -f /tmp/c1/cuda_ok
timeout $(limit 20) python3 -m pytest -q -m cuda tests/engine/test_cuda.py -p no:cacheprovider 2>&1 | tee -a "$log"
[ "${PIPESTATUS[0]}" = 0 ] && touch /tmp/c1/cuda_ok
echo "== cuda tests done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
# The learner with the update's tokens packed (run.pack_tokens=on), then as nlimb-train runs it,
# each with a profile.
timeout $(limit 20) python3 tools/bench_learner.py --device cuda --pack-tokens on \
    --profile "$OUT/learner_profile_packed.txt" --out "$OUT/learner_packed.json" 2>&1 | tee -a "$log"
echo "== learner packed done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
timeout $(limit 15) python3 tools/bench_learner.py --device cuda --repeats 2 \
    --out "$OUT/learner.json" --profile "$OUT/learner_profile.txt" 2>&1 | tee -a "$log"
echo "== learner done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
[ "${EDGES:-0}" = 1 ] || exit 0
timeout $(limit 15) bash tools/device/engine_old_new.sh 16384 edges 2>&1 | tee -a "$log"
echo "== engine on the edge terrains done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
