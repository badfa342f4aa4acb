set -x
export TORCHINDUCTOR_CACHE_DIR=/tmp/resume_diag/inductor2
. /tmp/resume_diag/common.sh
rm -rf $TORCHINDUCTOR_CACHE_DIR runH runI runH_at8
A="$ARGS --envs 28 --steps 409600"
./runstop.sh runH 7 runH $A --out runH          # fresh, cold cache, SIGTERM during it 8
cp -r runH runH_at8
./runstop.sh runI 2 runI $A --out runI          # fresh, warm cache
./runstop.sh resH 3 runH --resume runH --no-progress   # resume at it 9 (Cb=4096): variant not in cache
rm -rf runH; cp -r runH_at8 runH
./runstop.sh resH2 3 runH --resume runH --no-progress  # same resume again: cache now has the variant
