#!/usr/bin/env bash
# On the GPU machine, when a call has only a few minutes: set up, the engine at this commit
# against .base/ on Gaps without Newton (whose kernels take minutes to compile), the CUDA test
# lane, and the learner plain and as nlimb-train runs it (graphed act, packed attention).
# Usage: check_short.sh [SECONDS]
source tools/device/begin.sh "${1:-300}"
timeout $(limit 15) bash tools/device/engine_old_new.sh 16384 gaps no-newton 2>&1 | tee -a "$log"
echo "== engine done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
timeout $(limit 15) python3 -m pytest -q -m cuda tests/engine/test_cuda.py -p no:cacheprovider 2>&1 | tee -a "$log"
echo "== cuda tests done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
for switches in "--act-graph off --pack-attention off" ""; do
  tag=$([ -n "$switches" ] && echo plain || echo default)
  timeout $(limit 10) python3 tools/bench_learner.py --device cuda $switches --repeats 2 \
      --out "$OUT/learner_$tag.json" 2>&1 | tee -a "$log"
  echo "== learner $tag done at $(( $(date +%s) - start )) s" | tee -a "$log"
  bundle
done
