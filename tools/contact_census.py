"""Which path each contact sphere takes in the contact kernel, counted over a random-action run
set up as ``tools/bench.py`` sets up its own (its design sampler, terrain bank and uniform random
actions, from reset): clear of the ground (the early-out), touching level ground (the closed
form) or the exact triangle search, and how many touching pieces penetrate. The shares are
properties of the workload, not of the machine, so they say on any device how much of the
contact work each path takes. Random actions keep robots near their start, on level ground:
a training run that reaches gap edges and walls has more searches. Usage:

    python tools/contact_census.py --terrain gaps --envs 256 --steps 60
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from nlimb.kernels.contact import PATH_CLEAR, PATH_LEVEL, PATH_SEARCH  # noqa: E402


def main(argv=None):
    import torch
    from bench import distinct_designs  # the bench's own design pool

    from nlimb.engine.env import EnvConfig, VecEnv
    from nlimb.engine.terrain import make_bank
    from nlimb.grammar import load_grammar

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--terrain", default="gaps")
    p.add_argument("--envs", type=int, default=256)
    p.add_argument("--designs", type=int, default=256)
    p.add_argument("--steps", type=int, default=60, help="control steps, counted after each")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    grammar = load_grammar("hexapod")
    pool = distinct_designs(grammar, args.designs, np.random.default_rng(args.seed))
    env = VecEnv(grammar, EnvConfig(num_envs=args.envs, terrain=args.terrain, seed=args.seed), device=args.device,
                 designs=[pool[e % len(pool)] for e in range(args.envs)], terrain=make_bank(args.terrain, 1, seed=0))
    m, d = env.sim.model, env.sim.state
    c = np.zeros(4, np.int64)  # clear, level, search, and those penetrating
    gen = torch.Generator(device=env.torch_device).manual_seed(args.seed)
    actions = torch.empty((args.envs, env.sizes.dofs), device=env.torch_device)
    env.reset()
    real = np.arange(d.contact_path.shape[0])[:, None] < m.env_num_spheres.numpy()[None, :]  # not padding
    for _ in range(args.steps):
        actions.uniform_(-1.0, 1.0, generator=gen)
        env.step(actions)
        # the engine's own record of its last substep's query paths and depths
        path = d.contact_path.numpy()[real]
        c[:3] += np.bincount(path, minlength=3)[:3]
        c[3] += int((d.contact_depth.numpy()[real] > 0.0).sum())
    spheres = c[:3].sum()
    touching = c[PATH_LEVEL] + c[PATH_SEARCH]
    print(f"{args.terrain}, {args.envs} envs, {args.steps} control steps: {spheres:,} sphere-steps; "
          f"clear {c[PATH_CLEAR] / spheres:.1%}, touching {touching / spheres:.1%}, of which level ground "
          f"(closed form) {c[PATH_LEVEL] / max(touching, 1):.1%} and the triangle search {c[PATH_SEARCH] / max(touching, 1):.1%}; "
          f"penetrating (contact depth > 0) {c[3] / spheres:.1%}")
    return {"clear": int(c[PATH_CLEAR]), "level": int(c[PATH_LEVEL]), "search": int(c[PATH_SEARCH]),
            "penetrating": int(c[3])}


if __name__ == "__main__":
    main()
    sys.exit(0)
