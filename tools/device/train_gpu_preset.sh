#!/usr/bin/env bash
# On the GPU machine (after setup.sh): `nlimb-train --preset gpu` (50M steps on Flat), stopped
# by SIGTERM before the call's limit if it runs long (it then writes interim outputs), and its
# run folder without checkpoints as $OUT/run_gpu_preset.tgz.
set -uo pipefail
limit=${1:-540}
rm -rf /tmp/runs && mkdir -p /tmp/runs
start=$(date +%s)
timeout -s TERM -k 30 "$limit" python3 -m nlimb.learn.train --preset gpu --out /tmp/runs/flat --no-progress \
    2>&1 | tee "$OUT/train_gpu_preset.log"
echo "exit ${PIPESTATUS[0]} after $(( $(date +%s) - start )) s" | tee -a "$OUT/train_gpu_preset.log"
tar czf "$OUT/run_gpu_preset.tgz" -C /tmp/runs --exclude=checkpoints flat
ls -la /tmp/runs/flat | tee -a "$OUT/train_gpu_preset.log"
