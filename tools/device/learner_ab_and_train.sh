#!/usr/bin/env bash
# On the GPU machine, in one call after the payload's first half is in place: set up, the CUDA
# test lane, the learner bench with a run.* switch off and then at its default (each with a
# profile), and the gpu preset's training run at the defaults for what is left of the call.
# Every step's files go into $OUT/results.tgz as it ends; the run's are $OUT/run_default.tgz,
# train_default.log and metrics_default.jsonl; the log is $OUT/device.log.
# Usage: learner_ab_and_train.sh [SECONDS] [FLAG] [TAG]   (FLAG: bench_learner's flag of a run.*
# switch, default --bf16-norms; TAG names the files, default the flag's switch: bf16_norms)
source tools/device/begin.sh "${1:-560}"
flag=${2:---bf16-norms}
switch=${3:-$(echo "${flag#--}" | tr - _)}
mkdir -p /tmp/c1 && rm -f /tmp/c1/cuda_ok
timeout $(limit 20) python3 -m pytest -q -m cuda tests/engine/test_cuda.py -p no:cacheprovider 2>&1 | tee -a "$log"
[ "${PIPESTATUS[0]}" = 0 ] && touch /tmp/c1/cuda_ok
echo "== cuda tests done at $(( $(date +%s) - start )) s" | tee -a "$log"
bundle
for setting in off auto; do
  timeout $(limit 20) python3 tools/bench_learner.py --device cuda "$flag" "$setting" \
      --profile "$OUT/learner_profile_${switch}_$setting.txt" --out "$OUT/learner_${switch}_$setting.json" 2>&1 | tee -a "$log"
  echo "== learner $flag $setting done at $(( $(date +%s) - start )) s" | tee -a "$log"
  bundle
done
bash tools/device/train_gpu_preset.sh $(limit 15) default
