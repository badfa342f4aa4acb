#!/usr/bin/env bash
# On the GPU machine (after setup.sh): `nlimb-train --preset gpu` (50M steps on Flat), stopped
# by SIGTERM before the call's limit if it runs long (it then writes interim outputs), and its
# run folder without checkpoints as $OUT/run_gpu_preset.tgz. `plain` as the second argument
# turns the GPU-only switches off (the graphed act, the packed attention) for a baseline run; so
# does a CUDA test lane that failed in an earlier call on this machine (/tmp/c1). `packed` packs
# the update's tokens (run.pack_tokens=on).
# Usage: train_gpu_preset.sh [SECONDS] [plain|packed]
set -uo pipefail
limit=${1:-540}
rm -rf /tmp/runs && mkdir -p /tmp/runs
start=$(date +%s)
extra=()
if [ "${2:-}" = plain ] || { [ -d /tmp/c1 ] && [ ! -e /tmp/c1/cuda_ok ]; }; then
  extra=(--set run.act_graph=off --set run.pack_attention=off)
elif [ "${2:-}" = packed ]; then
  extra=(--set run.pack_tokens=on)
fi
echo "extra settings: ${extra[*]:-none}" | tee "$OUT/train_gpu_preset.log"
# The loop's clock and the return curve live in metrics.jsonl: copied out as the run goes, so
# they come back even if the call ends while the interim outputs are written.
( while sleep 15; do cp /tmp/runs/flat/metrics.jsonl "$OUT/metrics_gpu_preset.jsonl" 2>/dev/null; done ) &
copier=$!
timeout -s TERM -k 30 "$limit" python3 -m nlimb.learn.train --preset gpu --out /tmp/runs/flat --no-progress "${extra[@]}" \
    2>&1 | tee -a "$OUT/train_gpu_preset.log"
echo "exit ${PIPESTATUS[0]} after $(( $(date +%s) - start )) s" | tee -a "$OUT/train_gpu_preset.log"
kill $copier 2>/dev/null
cp /tmp/runs/flat/metrics.jsonl "$OUT/metrics_gpu_preset.jsonl" 2>/dev/null
tar czf "$OUT/run_gpu_preset.tgz" -C /tmp/runs --exclude=checkpoints flat
ls -la /tmp/runs/flat | tee -a "$OUT/train_gpu_preset.log"
