#!/usr/bin/env bash
# Here, not on the GPU machine (it has no network): the wheels that setup.sh installs there from
# .whl/mc, for the gait's HTML animation. meshcat imports IPython.display at import time, so
# IPython and its own needs come too; typing_extensions stays out, as the image's torch has its
# own and /opt/nlimb-site comes first on PYTHONPATH. usd-core (for the USD files of a run's
# outputs) goes to .whl/usd: it is too large to travel beside either payload half, so
# install_usd.sh installs it in a call of its own. Usage: download_wheels.sh [PYTHON_VERSION]
set -e
py=${1:-3.12}
rm -rf .whl/mc && mkdir -p .whl/mc
pip download -q --no-deps --only-binary=:all: --python-version "$py" -d .whl/mc \
    --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_28_x86_64 --platform any \
    meshcat u-msgpack-python pyzmq tornado \
    ipython ipython-pygments-lexers jedi parso prompt-toolkit wcwidth pygments traitlets \
    stack-data asttokens executing pure-eval matplotlib-inline pexpect ptyprocess decorator
rm -rf .whl/usd && mkdir -p .whl/usd
# The version this checkout installs (pyproject's range, capped by newton[importers]).
pip download -q --no-deps --only-binary=:all: --python-version "$py" --implementation cp -d .whl/usd \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    "usd-core>=25.5,<26.9"
du -sh .whl/mc .whl/usd
