#!/usr/bin/env bash
# Sourced first by the one-call device scripts: the call's time budget (seconds, $1), a clock
# (`left` prints the seconds still to spend) and the set-up, whose output goes to $OUT/device.log.
budget=${1:-540}
start=$(date +%s)
left() { echo $(( budget - ($(date +%s) - start) )); }
log="$OUT/device.log"
source tools/device/setup.sh > "$log" 2>&1
echo "== setup done at $(( $(date +%s) - start )) s" | tee -a "$log"
