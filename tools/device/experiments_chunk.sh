#!/usr/bin/env bash
# On the GPU machine, after setup (payload half b installed by an earlier call on this machine):
# chunks of issue 20's protocol in the copy that `tools/experiments.py export --to .exp/experiments`
# (or `--to .exp/packed --packed`) made here (carry [".exp"]), until the call's time is nearly
# spent, then what changed packed as $OUT/experiments.tgz.part00... for `tools/experiments.py
# unpack` here. Usage: experiments_chunk.sh [SECONDS [PARALLEL]], PARALLEL the chunks that run at
# once on the card (the driver's --parallel, default 1).
parallel=${2:-1}
source tools/device/begin.sh "${1:-560}"
dir=$(bash tools/device/experiment_folder.sh .exp 2>>"$log") || { tail -1 "$log"; exit 2; }
# The driver stops starting chunks after --max-minutes, and its last chunks are signalled --grace
# (30 s) before that to exit in time; the 75 s left after them are the pack, the compile caches
# and the transfer (docs/PERFORMANCE.md has what each took).
minutes=$(python3 -c "print(max(0.1, ($(left) - 75) / 60))")
timeout -s TERM -k 30 $(limit 40) python3 tools/experiments.py run --dir "$dir" --max-minutes "$minutes" --parallel "$parallel" 2>&1 | tee -a "$log"
python3 tools/experiments.py pack --dir "$dir" --archive "$OUT/experiments.tgz" 2>&1 | tee -a "$log"
python3 tools/experiments.py status --dir "$dir" 2>&1 | tee -a "$log"
# The compile caches, where this machine added to them, for the next machine.
bash tools/device/kernel_cache.sh save "$OUT" 2>&1 | tee -a "$log"
