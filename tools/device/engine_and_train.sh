#!/usr/bin/env bash
# On the GPU machine, when there is time for one call only: set up, the engine at this commit
# against .base/ with Newton, then the gpu preset's training run for what is left of the call
# (stopped by SIGTERM with interim outputs if it runs long). The engine step may take 330 s on a
# fresh machine: Newton's kernels compile for minutes, and bench_new.json is written after them.
# Usage: engine_and_train.sh [SECONDS]
source tools/device/begin.sh "${1:-560}"
timeout 330 bash tools/device/engine_old_new.sh 16384 gaps 2>&1 | tee -a "$log"
echo "== engine done at $(( $(date +%s) - start )) s" | tee -a "$log"
bash tools/device/train_gpu_preset.sh $(limit 30)
