"""Contact and integration stability study: the grid behind SimConfig's defaults (docs/STABILITY.md).

For every (substeps, contact stiffness, contact damping, slip velocity) setting of the grid,
VecEnvs of a fixed design set run ``--steps`` control steps of random actions on Flat, Gaps and
Walls with auto-reset, and rest tests settle the same designs on Flat. Measured per run:

- explosions (``info["counters"][3]``: envs whose speeds or state went out of bounds) and falls;
- contact penetration (``sim.state.contact_depth``): the maximum and the 99.9th percentile over
  (env, step) of each env's deepest sphere;
- energy blow-ups: the maximum root speed, and the fraction of env-steps with the whole robot
  launched (airborne more than 0.3 m above the terrain around it);
- at rest (Flat, from the rest pose, settled for 5 s; ``zero``: zero action, the robot sags onto
  its body; ``hold``: a joint-space PD hold, it stands on its feet), over the last second: the
  deepest penetration, the friction chatter (tangential force reversing every substep), the
  speed of touching links (jitter) and the root's drift (creep, from ``hold``);
- throughput: env-steps per second of ``VecEnv.step`` per substep count (best of 3, run alone).

Designs span the grammar: named extremes (smallest and largest, sphere-joint-heavy, 1-link and
2-link legs, light and heavy), then equal parts ``mode="uniform"`` and ``mode="rules"`` samples.
Gaps and Walls banks are rolled so that envs start next to, over or on top of features (the
generated terrains keep a 4 m flat start that random actions would never leave).
Policies: ``uniform`` (U(-1, 1) per dof, a new draw per control step) and ``bang`` (random
+-1 per dof and step, the harshest).

Run ``python tools/stability.py --jobs 2`` for the full grid (writes ``--out``, prints the table
and the recommended setting, see :func:`recommend`) or ``--quick`` for a smoke-sized one.
``--jobs`` runs settings in parallel processes (CPU); ``--device cuda`` runs on a GPU.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

# One thread per process: jobs run side by side on the cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")

from nlimb.kernels.reward import EpisodeCounter  # noqa: E402  (after the thread setting)

TERRAINS = ("flat", "gaps", "walls")
POLICIES = ("uniform", "bang")

# Named extremes of the hexapod grammar: rule preferences per nonterminal (first that applies wins).
EXTREMES = {
    "smallest": ["two_segments", "small_body", "one_link_leg", "small_limb", "body_yaw", "shoulder_yaw"],
    "largest": ["three_segments", "big_body", "two_link_leg", "big_limb", "body_sphere", "shoulder_sphere", "limb_knee"],
    "sphere_light_yaw": ["three_segments", "small_body", "two_link_leg", "small_limb", "body_sphere", "shoulder_sphere", "limb_yaw"],
    "sphere_1link": ["two_segments", "big_body", "one_link_leg", "big_limb", "body_sphere", "shoulder_sphere"],
    "quad_2link_elbow": ["two_segments", "big_body", "two_link_leg", "big_limb", "body_roll", "shoulder_yaw", "limb_elbow"],
    "hexa_1link": ["three_segments", "big_body", "one_link_leg", "small_limb", "body_pitch", "shoulder_yaw"],
    "quad_light_knee": ["two_segments", "small_body", "two_link_leg", "small_limb", "body_pitch", "shoulder_sphere", "limb_knee"],
    "hexa_yaw": ["three_segments", "small_body", "two_link_leg", "big_limb", "body_yaw", "shoulder_yaw", "limb_yaw"],
}


def derive(grammar, preferences, rng):
    """A design whose every expansion takes the first preferred rule that applies (else a random one)."""
    pd = grammar.start_design()
    while not pd.is_complete():
        index, options = pd.expansions()[0]
        names = [grammar.rules[r].name for r in options]
        pick = next((options[names.index(p)] for p in preferences if p in names), None)
        pd.apply(index, pick if pick is not None else options[int(rng.integers(len(options)))])
    return pd.to_design()


def design_set(grammar, n, seed=0):
    """``n`` designs: the named extremes (if the grammar has their rules), then uniform and rules samples."""
    rng = np.random.default_rng(seed)
    designs, labels = [], []
    rule_names = {r.name for r in grammar.rules}
    for name, prefs in EXTREMES.items():
        if len(designs) < n and set(prefs) <= rule_names:
            designs.append(derive(grammar, prefs, rng))
            labels.append(name)
    rest = n - len(designs)
    for i in range(rest):
        mode = "uniform" if i < (rest + 1) // 2 else "rules"
        designs.append(grammar.sample(mode=mode, rng=rng))
        labels.append(mode)
    return designs, labels


def feature_bank(kind, count, seed, reach=1.4):
    """A bank whose terrains are rolled along x so that the spawn point sits next to, over or on features.

    A spawn x is a candidate only where no terrain within ``reach`` [m] behind it (the body
    extends along -x) or 0.1 m ahead is higher than the ground under it, so no robot starts
    inside terrain. Even terrains put a feature 0.2-0.6 m ahead of the spawn point (a wall face,
    a gap's near edge); odd ones put it under the robot (a gap between its legs, or the robot on
    top of a wall). Each picks a random candidate of its kind.
    """
    from nlimb.engine.terrain import TerrainBank, make_bank

    bank = make_bank(kind, count, seed=seed)
    if kind == "flat":
        return bank
    cell, (x0, _) = bank.cell, bank.origin
    heights = bank.heights.copy()
    nx = heights.shape[1]
    xs = x0 + np.arange(nx) * cell
    rng = np.random.default_rng([seed, 99])
    back, ahead = int(round(reach / cell)), int(round(0.6 / cell))
    for m in range(count):
        prof = heights[m, :, heights.shape[2] // 2]
        feature = np.abs(prof) > 1e-6
        # even m: a feature 0.1-0.6 m ahead; odd m: one under the robot (gaps) or the robot on top (walls)
        ok = []
        for i in range(back + 1, nx - ahead - 1):
            if not 5.0 < xs[i] < xs[-1] - 5.0 or (feature[i] and kind == "gaps"):
                continue
            if prof[i - back: i + 2].max() > prof[i] + 1e-6:
                continue
            if (feature[i + 2: i + ahead + 1].any() if m % 2 == 0 else feature[i - back + 2: i + 1].any()):
                ok.append(i)
        if ok:
            i = ok[int(rng.integers(len(ok)))]
            shift = i - int(round((bank.spawn_xy[0] - x0) / cell))
            heights[m] = np.roll(heights[m], -shift, axis=0)
    return TerrainBank(heights, bank.cell, bank.origin, bank.spawn_xy, kind)


def policy_actions(policy, gen, E, D, env=None):
    import torch

    if policy == "uniform":
        return torch.rand(E, D, generator=gen) * 2 - 1
    if policy == "bang":
        return torch.randint(0, 2, (E, D), generator=gen).float() * 2 - 1
    if policy == "zero":
        return torch.zeros(E, D)
    if policy == "hold":  # joint-space PD to the rest pose, in action units (x gear)
        import warp as wp

        q = wp.to_torch(env.sim.state.joint_q)[1: D + 1].T
        qd = wp.to_torch(env.sim.state.joint_qd)[1: D + 1].T
        return torch.clamp(-2.0 * q - 0.05 * qd, -1.0, 1.0)
    raise ValueError(policy)


def make_env(grammar, designs, kind, sim_cfg, device, seed, terrain_count=8):
    from nlimb.engine.env import EnvConfig, VecEnv

    cfg = EnvConfig(num_envs=len(designs), terrain=kind, terrain_count=terrain_count, seed=seed, sim=sim_cfg,
                    cuda_graph=True)
    return VecEnv(grammar, cfg, device=device, designs=designs, terrain=feature_bank(kind, terrain_count, seed))


def run_episodes(env, policy, steps, seed):
    """``steps`` control steps of a random policy with auto-reset; returns the metrics dict.

    ``launched``: fraction of env-steps with the whole robot airborne, its lowest sphere more than
    0.3 m above the highest terrain within 1 m along x (energy from nowhere; falls into gaps and
    off walls do not count).
    """
    import torch
    import warp as wp

    E, D = env.num_envs, env.sizes.dofs
    gen = torch.Generator().manual_seed(seed)
    env.reset()
    counters0 = env.info["counters"].clone().cpu()
    terrain = env.terrain
    kidx = env.sim.state.env_terrain.numpy()
    reach = np.linspace(-1.0, 1.0, 21)
    depth_max = np.zeros((steps, E), np.float32)
    speed = np.zeros((steps, E), np.float32)
    launched = np.zeros((steps, E), bool)
    m = env.sim.model
    radius = m.sphere_radius.numpy()
    real = np.arange(radius.shape[0])[:, None] < m.env_num_spheres.numpy()[None, :]
    t_step = 0.0
    for t in range(steps):
        a = policy_actions(policy, gen, E, D, env).to(env.torch_device)
        t0 = time.perf_counter()
        env.step(a)
        wp.synchronize_device(env.device)
        t_step += time.perf_counter() - t0
        depth_max[t] = env.sim.state.contact_depth.numpy().max(axis=0)
        pos = env.sim.state.root_pos.numpy()
        speed[t] = np.linalg.norm(env.sim.state.root_vel.numpy()[:, 3:], axis=1)
        top = terrain.height_at(kidx[:, None], pos[:, :1] + reach, pos[:, 1:2] + 0 * reach).max(axis=1)
        # contact_point is the middle of the sphere's capsule piece where it does not touch
        low = np.where(real, env.sim.state.contact_point.numpy()[..., 2] - radius, np.inf).min(axis=0)
        launched[t] = (depth_max[t] <= 0) & (low - top > 0.3)
    c = (env.info["counters"].cpu() - counters0).tolist()
    return dict(
        episodes=c[EpisodeCounter.FINISHED], falls=c[EpisodeCounter.FALLS], timeouts=c[EpisodeCounter.TIMEOUTS],
        explosions=c[EpisodeCounter.EXPLOSIONS],
        depth_max=float(depth_max.max()), depth_p999=float(np.quantile(depth_max, 0.999)),
        depth_p99=float(np.quantile(depth_max, 0.99)),
        speed_max=float(speed.max()), speed_p999=float(np.quantile(speed, 0.999)),
        launched=float(launched.mean()), steps_per_s=steps * E / t_step,
    )


def run_rest(env, policy, settle, measure):
    """Start in the rest pose (no reset noise), settle without resets, then measure over ``measure`` control steps.

    Returns the deepest penetration, the fastest touching link (jitter, sampled per control
    step), the root's drift speed (creep), and the friction chatter: the fraction of touching
    (sphere, consecutive substeps) pairs whose tangential force reverses while above half the
    friction cone in both substeps, the signature of the explicit friction's period-2 limit cycle (flat
    ground: tangential = xy).
    """
    E, D = env.num_envs, env.sizes.dofs
    noise = env.config.joint_position_noise, env.config.joint_velocity_noise
    env.config.joint_position_noise = env.config.joint_velocity_noise = 0.0  # start in the rest pose
    env.reset()
    env.config.joint_position_noise, env.config.joint_velocity_noise = noise
    sim, m = env.sim, env.sim.model
    links = m.sphere_link.numpy()
    mu = m.sphere_friction.numpy() * sim.config.terrain_friction
    depth = np.zeros(E, np.float32)
    jitter = np.zeros(E, np.float32)
    flips = touching_pairs = 0
    for t in range(settle + measure):
        sim.state.actions.assign(policy_actions(policy, None, E, D, env).numpy().astype(np.float32).reshape(E, -1))
        if t < settle:
            sim.step()
            continue
        if t == settle:
            xy0 = sim.state.root_pos.numpy()[:, :2].copy()
        prev = None
        for _ in range(sim.config.substeps):
            sim.contacts()
            force = sim.state.contact_force.numpy()
            f = force[..., :2].copy()
            # touching with tangential force above half the friction cone (saturated friction)
            on = (sim.state.contact_depth.numpy() > 0) & (np.linalg.norm(f, axis=-1) > 0.5 * mu * force[..., 2])
            touch = sim.state.contact_depth.numpy() > 0
            if prev is not None:
                both = on & prev[1]
                flips += int(((f * prev[0]).sum(-1)[both] < 0).sum())
                touching_pairs += int((touch & prev[2]).sum())
            prev = (f, on, touch)
            sim.dynamics(sim.config.dt)
        d = sim.state.contact_depth.numpy()
        depth = np.maximum(depth, d.max(axis=0))
        vel = sim.state.link_vel.numpy()  # (L, E, 6): world omega, velocity of the link origin
        for e in range(E):
            ls = links[d[:, e] > 0, e]
            if len(ls):
                jitter[e] = max(jitter[e], float(np.linalg.norm(vel[ls, e, 3:], axis=1).max()))
    status = sim.state.env_status.numpy()
    creep = np.linalg.norm(sim.state.root_pos.numpy()[:, :2] - xy0, axis=1) / (measure * sim.config.control_dt)
    return dict(rest_depth_max=float(depth.max()), rest_depth_mean=float(depth.mean()),
                rest_jitter_max=float(jitter.max()), rest_jitter_mean=float(jitter.mean()),
                rest_creep_max=float(creep.max()), rest_chatter=flips / max(touching_pairs, 1),
                rest_exploded=int((status != 0).sum()))


def _worker_init():
    import torch
    import warp as wp

    torch.set_num_threads(1)
    wp.config.quiet = True
    wp.config.verbose = False
    wp.init()


def run_setting(args_tuple):
    """Worker: one (substeps, stiffness, damping, slip velocity) setting over every terrain and policy."""
    setting, opts = args_tuple
    _worker_init()
    from nlimb.engine.simulator import SimConfig
    from nlimb.grammar import load_grammar

    grammar = load_grammar(opts["grammar"])
    designs, _ = design_set(grammar, opts["envs"], opts["seed"])
    sim_cfg = replace(SimConfig(), **setting)
    out = dict(setting=setting, runs=[])
    t0 = time.time()
    for kind in opts["terrains"]:
        env = make_env(grammar, designs, kind, replace(sim_cfg), opts["device"], opts["seed"])
        for policy in opts["policies"]:
            r = run_episodes(env, policy, opts["steps"], opts["seed"])
            out["runs"].append(dict(terrain=kind, policy=policy, **r))
        if kind == "flat":
            for policy in ("zero", "hold"):
                r = run_rest(env, policy, opts["settle"], opts["measure"])
                out["runs"].append(dict(terrain=kind, policy=f"rest_{policy}", **r))
        del env
    out["wall_s"] = time.time() - t0
    print(f"  done {setting} in {out['wall_s']:.0f} s", file=sys.stderr, flush=True)
    return out


def run_timing(substeps, opts, steps=200):
    """Env-steps per second of VecEnv.step on Flat with uniform random actions, per substep count (best of 3)."""
    import torch
    import warp as wp

    from nlimb.engine.simulator import SimConfig
    from nlimb.grammar import load_grammar

    grammar = load_grammar(opts["grammar"])
    designs, _ = design_set(grammar, opts["envs"], opts["seed"])
    out = {}
    for s in substeps:
        env = make_env(grammar, designs, "flat", replace(SimConfig(), substeps=s), opts["device"], opts["seed"])
        gen = torch.Generator().manual_seed(0)
        actions = [policy_actions("uniform", gen, env.num_envs, env.sizes.dofs).to(env.torch_device) for _ in range(steps)]
        for a in actions[:20]:  # warm up (CUDA graph capture)
            env.step(a)
        best = 0.0
        for _ in range(3):  # best of three: other processes on the machine only slow a run down
            wp.synchronize_device(env.device)
            t0 = time.perf_counter()
            for a in actions:
                env.step(a)
            wp.synchronize_device(env.device)
            best = max(best, steps * env.num_envs / (time.perf_counter() - t0))
        out[s] = best
        del env
    return out


def summarize(res):
    """One row per setting: worst case over terrains and random policies, plus the rest tests."""
    rand = [r for r in res["runs"] if r["policy"] in POLICIES]
    rest = {r["policy"][5:]: r for r in res["runs"] if r["policy"].startswith("rest_")}
    def worst(key, runs, f=max):
        return f([r[key] for r in runs]) if runs else float("nan")
    loco = [r for r in rand if r["terrain"] != "walls"]
    walls = [r for r in rand if r["terrain"] == "walls"]
    flat = [r for r in rand if r["terrain"] == "flat"]
    row = dict(res["setting"])
    row.update(
        explosions=sum(r["explosions"] for r in rand),
        explosions_bang=sum(r["explosions"] for r in rand if r["policy"] == "bang"),
        falls=sum(r["falls"] for r in rand),
        depth_p999=worst("depth_p999", loco), depth_p999_walls=worst("depth_p999", walls),
        depth_max=worst("depth_max", rand),
        speed_max_flat=worst("speed_max", flat), speed_max=worst("speed_max", rand),
        launched=worst("launched", rand),
        rest_depth=max(r["rest_depth_max"] for r in rest.values()) if rest else float("nan"),
        rest_chatter=max(r["rest_chatter"] for r in rest.values()) if rest else float("nan"),
        rest_jitter=max(r["rest_jitter_mean"] for r in rest.values()) if rest else float("nan"),
        rest_creep=rest["hold"]["rest_creep_max"] if "hold" in rest else float("nan"),  # zero-action robots still sag
        rest_exploded=sum(r["rest_exploded"] for r in rest.values()),
    )
    return row


BOUNDS = dict(impact=0.03, walls=0.05, rest=0.005, chatter=0.02)


def failures(row, bounds=BOUNDS):
    """Why a setting fails (empty: it passes)."""
    why = []
    if row["explosions"] or row["rest_exploded"]:
        why.append("explodes")
    if not row["depth_p999"] < bounds["impact"]:
        why.append("depth")
    if "walls" in bounds and row["depth_p999_walls"] == row["depth_p999_walls"] and not row["depth_p999_walls"] < bounds["walls"]:
        why.append("walls")
    if not row["rest_depth"] < bounds["rest"]:
        why.append("rest")
    if not row["rest_chatter"] < bounds["chatter"]:
        why.append("chatter")
    return why


def recommend(rows, bounds=BOUNDS):
    """The defaults: the fewest substeps with a setting that passes every bound and has margin.

    Margin: every grid setting at that substep count whose stiffness lies between the setting's
    and 1.5 times it (any damping, any slip velocity; at least one at 1.5x) has zero explosions.
    Among those, the softest contact, then the most damping, then the lowest slip velocity.
    """
    for s in sorted({r["substeps"] for r in rows}):
        same = [r for r in rows if r["substeps"] == s]

        def robust(r):
            k = r["contact_stiffness"]
            near = [o for o in same if k <= o["contact_stiffness"] <= 1.5 * k * (1 + 1e-9)]
            return (any(math.isclose(o["contact_stiffness"], 1.5 * k) for o in near)
                    and all(o["explosions"] == 0 and o["rest_exploded"] == 0 for o in near))

        ok = [r for r in same if not failures(r, bounds) and robust(r)]
        if ok:
            return min(ok, key=lambda r: (r["contact_stiffness"], -r["contact_damping_ratio"], r["slip_velocity"]))
    return None


def table(rows, timing, ref_substeps, bounds=BOUNDS):
    ref = timing.get(ref_substeps) if timing else None
    head = ("| substeps | k [N/m] | zeta | v_slip [m/s] | explosions (bang) | depth p99.9 flat+gaps / walls [mm] | "
            "depth max [mm] | rest depth [mm] | rest chatter | rest jitter [m/s] | rest creep [mm/s] | max root speed flat [m/s] | "
            "launched | "
            "cost | fails |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        cost = f"{ref / timing[r['substeps']]:.2f}" if ref and r["substeps"] in timing else "-"
        lines.append(
            f"| {r['substeps']} | {r['contact_stiffness']:.0f} | {r['contact_damping_ratio']:.1f} | {r['slip_velocity']:.2f} | "
            f"{r['explosions']} ({r['explosions_bang']}) | {1e3 * r['depth_p999']:.1f} / {1e3 * r['depth_p999_walls']:.1f} | "
            f"{1e3 * r['depth_max']:.0f} | {1e3 * r['rest_depth']:.1f} | {r['rest_chatter']:.3f} | {r['rest_jitter']:.3f} | "
            f"{1e3 * r['rest_creep']:.1f} | "
            f"{r['speed_max_flat']:.1f} | {r['launched']:.4f} | {cost} | {', '.join(failures(r, bounds)) or 'pass'} |"
        )
    return "\n".join(lines)


# The default grid: substeps x (stiffness, damping ratio) pairs at v_slip 0.4, then a slip-velocity sweep.
CONTACT_PAIRS = ["1e4:3", "2e4:3", "3e4:3", "4e4:1", "4e4:3", "6e4:1", "6e4:3"]
MAIN_SLIP = [0.4]
SLIP_SWEEP = dict(substeps=[4, 6, 8], contact=["4e4:3"], slip_velocity=[0.05, 0.1, 0.2, 0.3, 0.6])


def grid(substeps, contact, slip_velocity):
    out = []
    for s in substeps:
        for pair in contact:
            k, c = (float(x) for x in pair.split(":"))
            for v in slip_velocity:
                out.append(dict(substeps=int(s), contact_stiffness=k, contact_damping_ratio=c, slip_velocity=float(v)))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="The full grid (the study in docs/STABILITY.md): python tools/stability.py --jobs 2")
    p.add_argument("--quick", action="store_true", help="smoke test: 12 envs, 200 steps, substeps 3 6, two contact pairs")
    p.add_argument("--device", default="cpu", help="warp device: cpu, cuda, cuda:1")
    p.add_argument("--grammar", default="hexapod")
    p.add_argument("--envs", type=int, default=48, help="designs (envs) per run")
    p.add_argument("--steps", type=int, default=1000, help="control steps per run")
    p.add_argument("--settle", type=int, default=300, help="rest test: control steps to settle")
    p.add_argument("--measure", type=int, default=60, help="rest test: control steps measured after settling")
    p.add_argument("--substeps", type=int, nargs="+", default=None, help="default 2 3 4 6 8")
    p.add_argument("--contact", nargs="+", default=None, metavar="K:C",
                   help=f"contact stiffness [N/m] : damping ratio pairs; default {' '.join(CONTACT_PAIRS)}")
    p.add_argument("--slip-velocity", type=float, nargs="+", default=None, help=f"default {MAIN_SLIP}")
    p.add_argument("--no-slip-sweep", action="store_true",
                   help=f"skip the slip sweep ({SLIP_SWEEP}), which is added to the default grid")
    p.add_argument("--terrains", nargs="+", default=list(TERRAINS))
    p.add_argument("--policies", nargs="+", default=list(POLICIES))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--jobs", type=int, default=1, help="settings run in parallel processes (CPU)")
    p.add_argument("--ref-substeps", type=int, default=4, help="the cost column is relative to this substep count")
    p.add_argument("--out", default="stability_results.json", help="JSON: per-run metrics, summary rows, timing")
    p.add_argument("--table", default=None, help="also write the markdown table here")
    p.add_argument("--from-json", default=None, metavar="FILE", help="only re-render the table of an earlier --out file")
    args = p.parse_args(argv)
    if args.from_json:
        saved = json.loads(Path(args.from_json).read_text())
        rows = [summarize(r) for r in saved["results"]]
        timing = {int(k): v for k, v in saved["timing"].items()}
        text = table(rows, timing, saved["args"]["ref_substeps"]) + f"\nrecommended: {recommend(rows)}"
        if args.table:
            Path(args.table).write_text(text + "\n")
        print(text)
        return
    custom = args.substeps is not None or args.contact is not None or args.slip_velocity is not None
    if args.quick:
        args.envs, args.steps, args.settle, args.measure = min(args.envs, 12), min(args.steps, 200), 120, 20
    substeps = args.substeps or ([3, 6] if args.quick else [2, 3, 4, 6, 8])
    contact = args.contact or (["4e4:3", "6e4:3"] if args.quick else CONTACT_PAIRS)
    settings = grid(substeps, contact, args.slip_velocity or MAIN_SLIP)
    if not (custom or args.quick or args.no_slip_sweep):
        settings += grid(SLIP_SWEEP["substeps"], SLIP_SWEEP["contact"], SLIP_SWEEP["slip_velocity"])
    opts = dict(grammar=args.grammar, envs=args.envs, steps=args.steps, settle=args.settle, measure=args.measure,
                terrains=args.terrains, policies=args.policies, seed=args.seed, device=args.device)
    print(f"{len(settings)} settings x {len(args.terrains)} terrains x {len(args.policies)} policies, "
          f"{args.envs} envs x {args.steps} steps, device {args.device}, {args.jobs} jobs", file=sys.stderr, flush=True)
    t0 = time.time()
    work = [(s, opts) for s in settings]
    if args.jobs > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.jobs) as pool:
            results = pool.map(run_setting, work, chunksize=1)
    else:
        results = [run_setting(w) for w in work]
    _worker_init()
    timing = run_timing(sorted({s["substeps"] for s in settings} | {args.ref_substeps}), opts)
    rows = [summarize(r) for r in results]
    best = recommend(rows)
    text = table(rows, timing, args.ref_substeps)
    text += "\n\nthroughput [env-steps/s]: " + ", ".join(f"{s} substeps {v:.0f}" for s, v in sorted(timing.items()))
    text += f"\nbounds: {BOUNDS}\nrecommended: {best}"
    Path(args.out).write_text(json.dumps(dict(args=vars(args), bounds=BOUNDS, timing=timing, results=results,
                                              summary=rows, recommended=best), indent=1))
    if args.table:
        Path(args.table).write_text(text + "\n")
    print(text)
    print(f"\n{time.time() - t0:.0f} s; results in {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
