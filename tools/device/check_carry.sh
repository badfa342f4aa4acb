#!/usr/bin/env bash
# Here, before a GPU call: whether the working tree that travels and the carried folders fit the
# 64 MiB a call carries (the tree as tools/experiments.py's export counts it). Exit 1 if not, 2
# on bad input. Usage: check_carry.sh DIR...
set -euo pipefail
root=$(git rev-parse --show-toplevel 2>/dev/null) || { echo "check_carry.sh: not inside a git checkout" >&2; exit 2; }
cd "$root"
py=${PYTHON:-.venv/bin/python}
tree=$("$py" -c 'import sys; sys.path.insert(0, "tools"); from experiments import travelling_tree_bytes; print(travelling_tree_bytes())')
total=$tree
for dir in "$@"; do
  [ -e "$dir" ] || { echo "check_carry.sh: $dir does not exist" >&2; exit 2; }
  total=$((total + $(du -sb "$dir" | cut -f1)))
done
mib() { python3 -c "print(f'{$1 / 2**20:.1f}')"; }
echo "tree $(mib "$tree") MiB + $* = $(mib "$total") MiB of 64"
[ "$total" -le $((64 * 1024 * 1024)) ]
