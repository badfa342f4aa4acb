#!/usr/bin/env bash
# Sourced first by the one-call device scripts: the call's time budget (seconds, $1), a clock
# (`left` prints the seconds still to spend, `limit N` those less N, at least 1) and the set-up,
# whose output goes to $OUT/device.log.
budget=${1:-540}
start=$(date +%s)
left() { echo $(( budget - ($(date +%s) - start) )); }
# A step's limit: what is left less a margin [s], at least 1 (GNU timeout reads 0 as no limit).
limit() { local t=$(( $(left) - $1 )); echo $(( t < 1 ? 1 : t )); }
log="$OUT/device.log"
source tools/device/setup.sh > "$log" 2>&1
echo "== setup done at $(( $(date +%s) - start )) s" | tee -a "$log"
# A call returns at most 8 files. bundle moves the steps' files from $OUT into /tmp/c1/raw and
# rewrites $OUT/results.tgz from it whole, so a call cut short returns every step done before.
rm -rf /tmp/c1/raw
bundle() {
  mkdir -p /tmp/c1/raw
  find "$OUT" -maxdepth 1 -type f ! -name device.log ! -name 'results.tgz*' -exec mv {} /tmp/c1/raw/ \;
  tar czf "$OUT/results.tgz.tmp" -C /tmp/c1 raw && mv "$OUT/results.tgz.tmp" "$OUT/results.tgz"
}
