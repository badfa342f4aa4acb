# usage: runstop.sh NAME N_ITER_LINES args...   -- runs wrap.py, SIGTERMs once metrics.jsonl of --out/--resume dir has >= N lines
. /tmp/resume_diag/common.sh
NAME=$1; N=$2; DIR=$3; shift 3
rm -f $NAME.diag.jsonl
DIAG_OUT=$NAME.diag.jsonl TORCH_LOGS="${LOGS-recompiles}" $PY /tmp/resume_diag/wrap.py "$@" > $NAME.log 2>&1 &
P=$!
START=$(cat $DIR/metrics.jsonl 2>/dev/null | wc -l)
while kill -0 $P 2>/dev/null; do
  L=$(cat $DIR/metrics.jsonl 2>/dev/null | wc -l)
  if [ $((L-START)) -ge $N ]; then kill -TERM $P; break; fi
  sleep 0.5
done
wait $P; echo "rc=$?" >> $NAME.log
