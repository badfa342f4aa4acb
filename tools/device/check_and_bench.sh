#!/usr/bin/env bash
# On the GPU machine, in one call after the payload's first half is in place: set up, the engine
# of this tree on Gaps with Newton (with BASE_ENGINE=1 the commit in .base/ too), the CUDA test
# lane, then the learner bench as nlimb-train runs it, the learner of the commit in .base/ (the
# before of issue 19), and this tree's learner with the update's tokens padded
# (run.pack_tokens=off), each with a profile; with EDGES=1 the engine of both trees on the edge
# terrains. Most needed first, each bounded so the call returns its logs. Every step's files
# (JSON, profile tables) go into $OUT/results.tgz as it ends; the log is $OUT/device.log.
# Usage: check_and_bench.sh [SECONDS]
source tools/device/begin.sh "${1:-540}"
engine_part=gaps-new
[ "${BASE_ENGINE:-0}" = 1 ] && engine_part=gaps
timeout $(limit 20) bash tools/device/engine_old_new.sh 16384 $engine_part 2>&1 | tee -a "$log"
echo "== engine done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
mkdir -p /tmp/c1 && rm -f /tmp/c1/cuda_ok
timeout $(limit 20) python3 -m pytest -q -m cuda tests/engine/test_cuda.py -p no:cacheprovider 2>&1 | tee -a "$log"
[ "${PIPESTATUS[0]}" = 0 ] && touch /tmp/c1/cuda_ok
echo "== cuda tests done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
timeout $(limit 20) python3 tools/bench_learner.py --device cuda \
    --out "$OUT/learner.json" --profile "$OUT/learner_profile.txt" 2>&1 | tee -a "$log"
echo "== learner done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
bash tools/device/base_src.sh 2>&1 | tee -a "$log"
PYTHONPATH=/opt/nlimb-site:/opt/nlimb-src-base timeout $(limit 20) python3 .base/tools/bench_learner.py --device cuda \
    --out "$OUT/learner_base.json" --profile "$OUT/learner_profile_base.txt" 2>&1 | tee -a "$log"
echo "== learner of the base done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
timeout $(limit 15) python3 tools/bench_learner.py --device cuda --pack-tokens off \
    --out "$OUT/learner_unpacked.json" --profile "$OUT/learner_profile_unpacked.txt" 2>&1 | tee -a "$log"
echo "== learner unpacked done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
[ "${EDGES:-0}" = 1 ] || exit 0
timeout $(limit 15) bash tools/device/engine_old_new.sh 16384 edges 2>&1 | tee -a "$log"
echo "== engine on the edge terrains done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
