#!/usr/bin/env bash
# On the GPU machine (after setup.sh): `nlimb-train --preset gpu` (50M steps on Flat), stopped
# by SIGTERM before the call's limit if it runs long (it then writes interim outputs), and its
# run folder without checkpoints as $OUT/run_VARIANT.tgz, its log train_VARIANT.log and metrics
# metrics_VARIANT.jsonl. Variants: `default`; `plain` turns the GPU speed-ups off (the graphed
# act, the packed attention, the packed tokens) for a baseline run, as does a CUDA test lane that
# failed in an earlier call on this machine (/tmp/c1); `packed` packs the update's tokens
# (run.pack_tokens=on, the default's since 81f3414) and `unpacked` keeps them padded (off); `envs16k` runs 16,384 envs with
# the same minibatch size (twice the minibatches an epoch, so the same gradient steps per
# sample); `envs16k_steps16` runs 16,384 envs for 16 steps an iteration with designs resampled
# every 512 control steps, so iterations, their samples and the resamples per env step are the
# default's, and each design is scored on half as many control steps.
# Usage: train_gpu_preset.sh [SECONDS] [default|plain|packed|unpacked|envs16k|envs16k_steps16]
set -uo pipefail
limit=${1:-540}
variant=${2:-default}
dir=/tmp/runs/$variant
rm -rf "$dir" && mkdir -p /tmp/runs
start=$(date +%s)
extra=()
if [ "$variant" = plain ] || { [ -d /tmp/c1 ] && [ ! -e /tmp/c1/cuda_ok ]; }; then
  extra=(--set run.act_graph=off --set run.pack_attention=off --set run.pack_tokens=off)
fi
case "$variant" in
  default|plain) ;;
  packed) extra+=(--set run.pack_tokens=on) ;;
  unpacked) extra+=(--set run.pack_tokens=off) ;;
  envs16k) extra+=(--set env.num_envs=16384) ;;
  envs16k_steps16) extra+=(--set env.num_envs=16384 --set ppo.num_steps=16 --set coopt.resample_every=512) ;;
  *) echo "train_gpu_preset.sh: unknown variant '$variant' (default, plain, packed, unpacked, envs16k, envs16k_steps16)" >&2; exit 2 ;;
esac
log="$OUT/train_$variant.log"
echo "variant $variant, extra settings: ${extra[*]:-none}" | tee "$log"
# The loop's clock and the return curve live in metrics.jsonl: copied out as the run goes, so
# they come back even if the call ends while the interim outputs are written.
( while sleep 15; do cp "$dir/metrics.jsonl" "$OUT/metrics_$variant.jsonl" 2>/dev/null; done ) &
copier=$!
timeout -s TERM -k 30 "$limit" python3 -m nlimb.learn.train --preset gpu --out "$dir" --no-progress "${extra[@]}" \
    2>&1 | tee -a "$log"
echo "exit ${PIPESTATUS[0]} after $(( $(date +%s) - start )) s" | tee -a "$log"
kill $copier 2>/dev/null
cp "$dir/metrics.jsonl" "$OUT/metrics_$variant.jsonl" 2>/dev/null
tar czf "$OUT/run_$variant.tgz" -C /tmp/runs --exclude=checkpoints "$variant"
ls -la "$dir" | tee -a "$log"
