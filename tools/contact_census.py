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
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))

from nlimb.kernels.contact import PATH_CLEAR, PATH_LEVEL, PATH_SEARCH, piece_query  # noqa: E402
from nlimb.kernels.heightfield import segment_heightfield_contact, segment_level_contact  # noqa: E402

PENETRATING = 3  # the counter of touching pieces whose contact depth is positive

wp.set_module_options({"enable_backward": False})


@wp.kernel
def contact_path(
    # Model:
    sphere_link: wp.array2d(dtype=wp.int32),
    sphere_from: wp.array2d(dtype=wp.vec3),
    sphere_to: wp.array2d(dtype=wp.vec3),
    sphere_radius: wp.array2d(dtype=float),
    env_num_spheres: wp.array(dtype=wp.int32),
    terrain_heights: wp.array3d(dtype=float),
    terrain_cell: float,
    terrain_origin: wp.vec2,
    env_terrain: wp.array(dtype=wp.int32),
    # State in:
    link_pos_in: wp.array2d(dtype=wp.vec3),
    link_rot_in: wp.array2d(dtype=wp.quat),
    # State out:
    counts_out: wp.array(dtype=wp.int32),
):
    """The contact kernel's path for sphere (s, e) (its own query function), counted into
    counts_out[PATH_CLEAR / PATH_LEVEL / PATH_SEARCH], and into counts_out[PENETRATING] where
    that path's contact depth, at the same pose, is positive."""
    s, e = wp.tid()
    if s >= env_num_spheres[e]:
        return
    l = int(sphere_link[s, e])
    k = env_terrain[e]
    r = sphere_radius[s, e]
    seg_from, seg_to, path, top = piece_query(
        terrain_heights, k, terrain_cell, terrain_origin[0], terrain_origin[1],
        link_pos_in[l, e], link_rot_in[l, e], sphere_from[s, e], sphere_to[s, e], r)
    wp.atomic_add(counts_out, path, 1)
    depth = float(0.0)
    if path == PATH_LEVEL:
        depth, normal, point, center = segment_level_contact(seg_from, seg_to, r, top)
    elif path == PATH_SEARCH:
        depth, normal, point, center = segment_heightfield_contact(
            terrain_heights, k, terrain_cell, terrain_origin[0], terrain_origin[1], seg_from, seg_to, r)
    if depth > 0.0:
        wp.atomic_add(counts_out, PENETRATING, 1)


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
    m, d, grid = env.sim.model, env.sim.state, env.sim.grid
    counts = wp.zeros(4, dtype=wp.int32, device=args.device)
    c = np.zeros(4, np.int64)  # summed per step on the host: a long run would overflow int32
    gen = torch.Generator(device=env.torch_device).manual_seed(args.seed)
    actions = torch.empty((args.envs, env.sizes.dofs), device=env.torch_device)
    env.reset()
    for _ in range(args.steps):
        actions.uniform_(-1.0, 1.0, generator=gen)
        env.step(actions)
        # the poses after the control step's last substep: a sample of what the kernel sees
        counts.zero_()
        wp.launch(contact_path, dim=d.contact_force.shape, device=args.device,
                  inputs=[m.sphere_link, m.sphere_from, m.sphere_to, m.sphere_radius, m.env_num_spheres,
                          grid.heights, float(grid.cell), grid.origin, d.env_terrain, d.link_pos, d.link_rot],
                  outputs=[counts])
        c += counts.numpy()
    spheres = c[:PENETRATING].sum()
    touching = c[PATH_LEVEL] + c[PATH_SEARCH]
    print(f"{args.terrain}, {args.envs} envs, {args.steps} control steps: {spheres:,} sphere-steps; "
          f"clear {c[PATH_CLEAR] / spheres:.1%}, touching {touching / spheres:.1%}, of which level ground "
          f"(closed form) {c[PATH_LEVEL] / max(touching, 1):.1%} and the triangle search {c[PATH_SEARCH] / max(touching, 1):.1%}; "
          f"penetrating (contact depth > 0) {c[PENETRATING] / spheres:.1%}")
    return {"clear": int(c[PATH_CLEAR]), "level": int(c[PATH_LEVEL]), "search": int(c[PATH_SEARCH]),
            "penetrating": int(c[PENETRATING])}


if __name__ == "__main__":
    main()
    sys.exit(0)
