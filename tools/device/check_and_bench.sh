#!/usr/bin/env bash
# On the GPU machine, in one call after the payload's first half is in place: set up, the CUDA
# test lane, the engine at this commit against .base/ with Newton, and the learner bench with
# and without the graph-captured act. Every step writes its log under $OUT as it goes.
source tools/device/setup.sh > "$OUT/cuda_tests.log" 2>&1
timeout 200 python3 -m pytest -q -m cuda tests/test_cuda.py -p no:cacheprovider 2>&1 | tee -a "$OUT/cuda_tests.log"
timeout 300 bash tools/device/engine_old_new.sh 16384
python3 tools/bench_learner.py --device cuda --out "$OUT/learner.json" 2>&1 | tee "$OUT/learner.log"
python3 tools/bench_learner.py --device cuda --act-graph on --out "$OUT/learner_actgraph.json" 2>&1 | tee -a "$OUT/learner.log"
