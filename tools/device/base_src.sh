#!/usr/bin/env bash
# On the GPU machine: an import tree of the commit carried in .base/ (`git archive BASE nlimb
# grammar engine kernels learn assets tools | tar -x -C .base`) at /opt/nlimb-src-base, for
# `PYTHONPATH=/opt/nlimb-site:/opt/nlimb-src-base python3 .base/tools/...`.
set -e
src=/opt/nlimb-src-base
rm -rf $src && mkdir -p $src/nlimb && cp .base/nlimb/*.py $src/nlimb/
# Links beside nlimb/ too, so a base whose tools record nlimb.provenance's code digest finds the code.
for d in grammar engine kernels learn assets; do ln -s "$PWD/.base/$d" $src/nlimb/$d; ln -s "$PWD/.base/$d" $src/$d; done
