set -x
export TORCHINDUCTOR_CACHE_DIR=/tmp/resume_diag/inductor3
. /tmp/resume_diag/common.sh
export PYTHONPATH=/tmp/resume_diag/code
cd /tmp/resume_diag
rm -rf $TORCHINDUCTOR_CACHE_DIR fixH fixI fixH_at8
A="$ARGS --envs 28 --steps 409600"
./runstop.sh fixH 7 fixH $A --out fixH          # fresh, cold cache, SIGTERM during it 8
cp -r fixH fixH_at8
./runstop.sh fixI 2 fixI $A --out fixI          # fresh, warm cache
./runstop.sh fixresH 3 fixH --resume fixH --no-progress   # resume at it 9 (Cb=4096)
