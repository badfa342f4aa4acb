PY=/work/main/.venv/bin/python
export TORCHINDUCTOR_CACHE_DIR=${TORCHINDUCTOR_CACHE_DIR:-/tmp/resume_diag/inductor}
ARGS="--set run.compile=on --steps 40960 --t0 2048 --set coopt.resample_every=64 --set coopt.design_batch=32 --no-progress --seed 0"
