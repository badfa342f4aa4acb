#!/usr/bin/env bash
# The engine on the CPU, 5dc225b (in .base/, run from /tmp/nlimb-src-base as
# tools/device/engine_old_new.sh sets it up) and this checkout, interleaved, on the generated
# Gaps and on the two edge heightfields of tools/edge_terrains.py; Newton once, at the end, on
# the steps terrain. As run, from the repo root, 2026-12-17.
set -euo pipefail
out=docs/bench/edges_cpu_2026-12-17
py=.venv/bin/python
$py tools/edge_terrains.py --out /tmp/edge
common="--device cpu --envs 256 --designs 64 --steps 10 --repeats 5 --warmup 10 --skip-newton"
for round in 1 2 3; do
  for t in gaps /tmp/edge/gaps_at_spawn.npy /tmp/edge/steps_at_spawn.npy; do
    name=$(basename "$t" .npy)
    PYTHONPATH=/tmp/nlimb-src-base $py .base/tools/bench.py $common --terrain "$t" --out "$out/${name}_base_$round.json" > /dev/null 2>&1
    $py tools/bench.py $common --terrain "$t" --out "$out/${name}_head_$round.json" > /dev/null 2>&1
  done
done
$py tools/bench.py --device cpu --envs 256 --designs 64 --steps 10 --repeats 5 --warmup 10 \
    --terrain /tmp/edge/steps_at_spawn.npy --newton-steps 2 --newton-repeats 1 --newton-warmup 1 \
    --out "$out/steps_at_spawn_head_newton.json" > /dev/null 2>&1
