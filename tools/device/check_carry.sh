#!/usr/bin/env bash
# Here, before a GPU call: whether the working tree that travels (tracked and untracked files
# git does not ignore) and the carried folders fit the 64 MiB a call carries. Exit 1 if not.
# Usage: check_carry.sh DIR...
cd "$(git rev-parse --show-toplevel)"
tree=$(git ls-files -co --exclude-standard -z | xargs -0 du -cb 2>/dev/null | tail -1 | cut -f1)
total=$tree
for dir in "$@"; do
  total=$((total + $(du -sb "$dir" | cut -f1)))
done
mib() { python3 -c "print(f'{$1 / 2**20:.1f}')"; }
echo "tree $(mib "$tree") MiB + $* = $(mib "$total") MiB of 64"
[ "$total" -le $((64 * 1024 * 1024)) ]
