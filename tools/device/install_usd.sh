#!/usr/bin/env bash
# On the GPU machine, in a call of its own with carry [".whl/usd"] (from download_wheels.sh):
# installs usd-core to /opt/nlimb-usd, which setup.sh puts on PYTHONPATH, so that runs there
# write their USD files too.
set -e
if [ ! -e /opt/nlimb-usd/pxr ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --target /opt/nlimb-usd .whl/usd/*.whl
fi
PYTHONPATH=/opt/nlimb-usd python3 -c "from pxr import Usd; print('usd-core', Usd.GetVersion())"
