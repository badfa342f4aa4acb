#!/usr/bin/env bash
# On the GPU machine, after .devpayload/a was copied to /opt/nlimb-stash by an earlier call:
# installs warp+newton (payload half b), meshcat's wheels if carried (.whl/mc, from download_wheels.sh,
# or copied to /opt/nlimb-stash/mc with half a), usd-core if
# install_usd.sh put it in /opt/nlimb-usd, and symlinks that map nlimb.engine -> engine/ etc.
# as the package does, without pip.
# Source it: `source tools/device/setup.sh`.
set -e
if [ ! -d /opt/nlimb-site/warp ]; then
  # A re-split payload (resplit_payload.sh) names its parts; each earlier call stashed some.
  missing=""
  if [ -f .devpayload/b/parts.txt ]; then
    for part in $(cat .devpayload/b/parts.txt); do
      [ -f "/opt/nlimb-stash/$part" ] || [ -f ".devpayload/b/$part" ] || missing="$missing $part"
    done
  fi
  if [ -n "$missing" ]; then
    echo "payload parts missing on this machine:$missing (a new machine: stash .devpayload/a and a2 again)"
    return 3 2>/dev/null || exit 3
  fi
  bash .devpayload/b/install.sh
fi
# The wheels come carried with this call, or were copied beside payload half a by the first call
# (half b and .whl/mc together are more than one call carries).
# Once a machine (a marker after a whole install): a second install into the same target only
# warns about every folder.
if [ ! -e /opt/nlimb-site/.meshcat-wheels ]; then
  for wheels in .whl/mc /opt/nlimb-stash/mc; do
    [ -d "$wheels" ] || continue
    python3 -m pip install -q --no-index --no-deps --no-compile --target /opt/nlimb-site "$wheels"/*.whl
    touch /opt/nlimb-site/.meshcat-wheels
    break
  done
fi
# torch.compile's caches in a fixed folder, so that kernel_cache.sh finds and carries them.
export TORCHINDUCTOR_CACHE_DIR=${TORCHINDUCTOR_CACHE_DIR:-$HOME/.cache/torchinductor}
bash tools/device/kernel_cache.sh restore /opt/nlimb-stash .devpayload/caches .devpayload/torch-cache
# In the working tree itself: `python3 -m` and `-c` put the cwd first on sys.path, where nlimb/
# would otherwise shadow any import tree elsewhere.
for d in grammar engine kernels learn assets; do ln -sfn "../$d" "nlimb/$d"; done
export PYTHONPATH=/opt/nlimb-site:/opt/nlimb-usd:$PWD
export PYTHONUNBUFFERED=1
python3 -c "import warp, newton, torch, nlimb.engine, nlimb.learn; print('warp', warp.__version__, 'newton', newton.__version__, 'torch', torch.__version__, torch.cuda.get_device_name())"
# Without meshcat (or IPython, which it imports) a run skips its gait's HTML animation.
python3 -c "import meshcat.animation; print('meshcat', meshcat.__file__)" 2>&1 | tail -1
set +e
