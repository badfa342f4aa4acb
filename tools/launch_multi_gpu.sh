#!/usr/bin/env bash
# Scaling runs of nlimb-train on 1, 2, 4 GPUs of one machine, with the same envs per GPU.
#
#   tools/launch_multi_gpu.sh [-g "1 2 4"] [-e ENVS_PER_GPU] [-s STEPS_PER_GPU] [-o LOG_DIR] [-c] [-n] [-- nlimb-train args]
#
#   -g  the GPU counts to run, one after another (default "1 2 4")
#   -e  env.num_envs of every rank (default 4096): N GPUs roll out N x this many envs
#   -s  env steps *per GPU* (default 5e7): run.steps = N x this, so every run takes about as
#       long as the 1-GPU one if scaling is perfect (give -s 0 to keep the config's run.steps)
#   -o  log folder (default runs/scaling-<date>): <N>gpu/ is each run's folder, <N>gpu.log its
#       output, <N>gpu.time its wall time, summary.tsv one line per run (GPUs, envs, steps,
#       seconds, last fps/total), nvidia-smi.txt the cards
#   -c  CPU processes instead of GPUs (gloo): the dry run of this script without a GPU
#   -n  print the commands only
#   everything after -- goes to nlimb-train (e.g. --preset paper-flat --set ppo.num_steps=64)
#
# Each run is `torchrun --standalone --nproc-per-node N -m nlimb.learn.train ...`; only rank 0
# writes the run folder. Across machines use torchrun's rendezvous instead of --standalone
# (see the README). Dry run with 2 CPU processes (gloo), tiny network, about a minute on 2 cores:
#
#   tools/launch_multi_gpu.sh -c -g "1 2" -e 2 -s 64 -o /tmp/scaling -- --no-progress --t0 16 \
#       --set model.embed_dim=8 --set model.ff_dim=32 --set model.terrain_hidden=16 \
#       --set model.head_hidden=16 --set ppo.num_steps=8 --set env.max_episode_steps=6 \
#       --set env.terrain_count=1 --set run.eval_episodes=1 --set coopt.resample_every=8 \
#       --set coopt.design_batch=4
#
# It runs 1 then 2 ranks of 2 envs each (16 and 32 env steps an iteration, 64 and 128 steps in
# all) and leaves /tmp/scaling/{1gpu,2gpu}/ run folders, *.log, *.time and summary.tsv.
set -euo pipefail

gpus="1 2 4"
envs=4096
steps_per_gpu=50000000
out="runs/scaling-$(date +%Y%m%d-%H%M%S)"
cpu=0
dry=0
while getopts "g:e:s:o:cnh" opt; do
    case "$opt" in
        g) gpus="$OPTARG" ;;
        e) envs="$OPTARG" ;;
        s) steps_per_gpu="$OPTARG" ;;
        o) out="$OPTARG" ;;
        c) cpu=1 ;;
        n) dry=1 ;;
        h) sed -n "2,28p" "$0"; exit 0 ;;
        *) sed -n "2,28p" "$0" >&2; exit 2 ;;
    esac
done
shift $((OPTIND - 1))
[[ "${1:-}" == "--" ]] && shift

python=${PYTHON:-python}
device=cuda
if (( cpu )); then
    device=cpu
else
    have=$("$python" -c "import torch; print(torch.cuda.device_count())")
    for n in $gpus; do
        if (( n > have )); then
            echo "launch_multi_gpu: $n GPUs asked for, this machine has $have (use -g, or -c for CPU processes)" >&2
            exit 2
        fi
    done
fi

mkdir -p "$out"
command -v nvidia-smi >/dev/null && nvidia-smi > "$out/nvidia-smi.txt" 2>&1 || true
[[ -f "$out/summary.tsv" ]] || printf "gpus\tenvs_per_gpu\tsteps\tseconds\tfps_total\n" > "$out/summary.tsv"
for n in $gpus; do
    run="$out/${n}gpu"
    args=(--out "$run" --device "$device" --envs "$envs")
    steps=$("$python" -c "print(int($n * float('$steps_per_gpu')))")
    (( steps > 0 )) && args+=(--steps "$steps")
    cmd=("$python" -m torch.distributed.run --standalone --nproc-per-node "$n" -m nlimb.learn.train "${args[@]}" "$@")
    # One process needs no torchrun (WORLD_SIZE 1 is a plain run anyway); keep the launcher for
    # the same startup cost and environment (OMP_NUM_THREADS=1 per rank).
    echo "launch_multi_gpu: ${cmd[*]}"
    (( dry )) && continue
    start=$(date +%s%N)
    set +e
    "${cmd[@]}" > "$out/${n}gpu.log" 2>&1
    rc=$?
    set -e
    end=$(date +%s%N)
    seconds=$(awk "BEGIN { printf \"%.1f\", ($end - $start) / 1e9 }")
    echo "$seconds" > "$out/${n}gpu.time"
    fps=$("$python" -c "import json,sys; m=[json.loads(l) for l in open(sys.argv[1])]; print(round(m[-1]['fps/total']))" \
          "$run/metrics.jsonl" 2>/dev/null || echo nan)
    printf "%s\t%s\t%s\t%s\t%s\n" "$n" "$envs" "$steps" "$seconds" "$fps" >> "$out/summary.tsv"
    if (( rc != 0 )); then
        echo "launch_multi_gpu: the $n-GPU run failed (exit $rc); see $out/${n}gpu.log" >&2
        exit "$rc"
    fi
    echo "launch_multi_gpu: $n rank(s): ${seconds}s, fps/total $fps; log $out/${n}gpu.log"
done
(( dry )) || cat "$out/summary.tsv"
