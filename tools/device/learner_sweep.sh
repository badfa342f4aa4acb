#!/usr/bin/env bash
# On the GPU machine: the learner bench at the gpu preset's shapes (with FLOP counts), a
# minibatch-size sweep and a profile, written under $OUT as it goes.
# Usage: tools/device/learner_sweep.sh TAG [extra bench_learner args...]
set -uo pipefail
tag=$1; shift
export PYTHONUNBUFFERED=1
nvidia-smi -L | tee -a "$OUT/learner_$tag.log"
python tools/bench_learner.py --device cuda --out "$OUT/learner_${tag}.json" \
    --profile "$OUT/learner_profile_${tag}.txt" "$@" 2>&1 | tee -a "$OUT/learner_$tag.log"
for mb in 16384 65536; do
    python tools/bench_learner.py --device cuda --minibatch $mb --out "$OUT/learner_${tag}_mb$mb.json" "$@" \
        2>&1 | tee -a "$OUT/learner_$tag.log"
done
python tools/bench_learner.py --device cuda --act-graph off --pack-attention off --pack-tokens off --out "$OUT/learner_${tag}_plain.json" "$@" \
    2>&1 | tee -a "$OUT/learner_$tag.log"
