#!/usr/bin/env bash
# On the GPU machine: prints the experiment folder the chunks run in. A packed export
# (`tools/experiments.py export --to ROOT/packed --packed`) is laid out beside its parts once per
# carry (carrying ROOT again replaces the whole folder there); a plain one (`--to ROOT/experiments`)
# is used as it is. Both carried, neither, or an unpack that fails: one line on stderr, exit 2.
# Usage: experiment_folder.sh [ROOT] (default .exp); $PYTHON runs the driver (default python3).
root=${1:-.exp}
packed=$root/packed
if [ -f "$packed/experiments.tgz.part00" ]; then
  if [ -f "$root/experiments/state.json" ]; then
    echo "both $root/experiments and $packed were carried: carry one export (rm -rf $root here, then export again)" >&2
    exit 2
  fi
  if [ ! -f "$packed/experiments/state.json" ]; then
    "${PYTHON:-python3}" "$(dirname "$0")/../experiments.py" unpack --dir "$packed/experiments" \
      --archive "$packed/experiments.tgz" >&2 || { echo "could not lay out $packed (the line above says why)" >&2; exit 2; }
  fi
  echo "$packed/experiments"
elif [ -f "$root/experiments/state.json" ]; then
  echo "$root/experiments"
else
  echo "no experiment in $root: export it here first (tools/experiments.py export --to $root/packed --packed)" >&2
  exit 2
fi
