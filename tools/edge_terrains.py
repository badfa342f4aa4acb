"""Bench heightfields whose spawn point sits among edges, so that a random-action bench exercises
the contact kernels' exact capsule-triangle search, which the generated terrains' flat start
region never reaches.

Writes two ``.npy`` heightfields (heights [m] as [i (x), j (y)], the default 0.1 m cell, 12 m by
8 m) that ``tools/bench.py --terrain FILE`` and ``tools/contact_census.py --terrain FILE`` read,
as does an older tree's bench, so one workload can time two commits:

- ``gaps_at_spawn.npy``: trenches across the width, 0.2 to 0.4 m wide and 0.3 m deep, 0.3 to
  0.6 m apart, from the first sample on; a 0.4 m strip of ground at the spawn point (2 m in,
  where a loaded heightfield puts it) keeps the start on solid ground;
- ``steps_at_spawn.npy``: 0.3 m square tiles of random height, 0 to 6 cm in 2 cm steps, so
  every foot meets step edges and corners.

Usage: ``python tools/edge_terrains.py --out DIR [--seed N]``
"""

import argparse
import sys
from pathlib import Path

import numpy as np

CELL = 0.1  # [m], the loader's default cell
NX, NY = 121, 81  # 12 m along x, 8 m across
SPAWN_I = 20  # the loader's default origin puts the spawn point 2 m in from the x = 0 edge


def gaps_at_spawn(rng: np.random.Generator) -> np.ndarray:
    profile = np.zeros(NX, np.float32)
    x = 0.0
    while x < NX * CELL:
        x += rng.uniform(0.3, 0.6)
        width = rng.uniform(0.2, 0.4)
        profile[int(np.ceil(x / CELL)) : int(np.ceil((x + width) / CELL))] = -0.3
        x += width
    profile[SPAWN_I - 2 : SPAWN_I + 3] = 0.0
    return np.repeat(profile[:, None], NY, axis=1)


def steps_at_spawn(rng: np.random.Generator) -> np.ndarray:
    tile = 3  # cells
    levels = rng.integers(0, 4, size=(-(-NX // tile), -(-NY // tile))) * 0.02
    return np.repeat(np.repeat(levels, tile, axis=0), tile, axis=1)[:NX, :NY].astype(np.float32)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="folder to write the .npy files into")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"edge_terrains: cannot create {out}: {e.strerror}", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    for name, make in (("gaps_at_spawn", gaps_at_spawn), ("steps_at_spawn", steps_at_spawn)):
        path = out / f"{name}.npy"
        tmp = path.with_suffix(".npy.tmp")
        with open(tmp, "wb") as f:
            np.save(f, make(rng))
        tmp.replace(path)
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
