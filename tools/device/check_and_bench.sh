#!/usr/bin/env bash
# On the GPU machine, in one call after the payload's first half is in place: set up, the engine
# at this commit against .base/ with Newton, the CUDA test lane, and the learner bench with and
# without the graph-captured act, most needed first, each bounded so the call returns its logs.
# Every step writes under $OUT as it goes. Usage: check_and_bench.sh [SECONDS]
budget=${1:-540}
start=$(date +%s)
left() { echo $(( budget - ($(date +%s) - start) )); }
source tools/device/setup.sh > "$OUT/cuda_tests.log" 2>&1
timeout $(( $(left) - 20 )) bash tools/device/engine_old_new.sh 16384
timeout $(( $(left) - 20 )) python3 -m pytest -q -m cuda tests/engine/test_cuda.py -p no:cacheprovider 2>&1 | tee -a "$OUT/cuda_tests.log"
timeout $(( $(left) - 20 )) python3 tools/bench_learner.py --device cuda --out "$OUT/learner.json" 2>&1 | tee "$OUT/learner.log"
timeout $(( $(left) - 10 )) python3 tools/bench_learner.py --device cuda --act-graph on --out "$OUT/learner_actgraph.json" 2>&1 | tee -a "$OUT/learner.log"
