"""Kernel microbenchmarks of our engine and the Newton baseline on the same robots, in one run.

Ours, per env count (a pool of ``--designs`` distinct random designs repeated over the envs, on
``--terrain``):

- each stage of the control step on its own, by calling its stage function (engine/simulator.py
  ``contacts`` and ``articulation``, one substep each, a control step running ``--substeps`` of
  both; engine/env.py ``rewards``, ``resets``, ``observations`` and ``sensing``);
- the whole control step, ``VecEnv.step``: all substeps, reward, resets, observations and
  sensing (a CUDA graph on GPU, as in training), with fresh U(-1, 1) actions every step;
- design swaps: ``set_designs`` of min(2048, envs) envs with designs already packed (cached),
  and with fresh designs (never seen by the model: each is packed on the host and uploaded).

Newton, on the same designs and terrain: one articulation per env (each distinct design built
once by :func:`nlimb.engine.newton_bridge.design_builder` and copied with
``ModelBuilder.replicate``, one world per env, robots do not touch each other), the terrain as a
static Newton heightfield, ``SolverFeatherstone`` with ``--newton-substeps`` and the
``CollisionPipeline`` run before every substep (Featherstone uses penalty contacts: their
points must follow the bodies, as our contacts do every substep; ``--newton-collide step`` runs
it once per control step instead); fresh random torques
U(-1, 1) * gear as ``control.joint_f`` every control step. A control step is timed as one CUDA
graph replay on GPU, as Newton's examples capture ``simulate()``. Envs above
``--newton-max-envs`` are not built (a Newton model of 8192 envs takes ~12 s to build on the
host, and GPU memory for its dense per-articulation matrices and triangle-pair buffers); the
output says so.

Method: warm-up steps first (kernels compiled, graphs captured, robots on the ground), then the
simulation state is snapshotted and restored before every repeat, so each repeat of each stage
starts from the same realistic state. A repeat runs ``--steps`` calls (graph replays on CUDA)
between two device synchronisations; the reported time per call is the median over
``--repeats`` (Newton: ``--newton-steps`` x ``--newton-repeats``, its control steps being
~100x slower). env-steps/s = envs x control steps / s at 60 Hz control, all substeps included.

Writes ``--out`` (JSON: card, date, command line, versions, settings, every number) and ends
with a short table. Needs only numpy, torch, warp and newton (no usd-core): e.g.

    python tools/bench.py --device cpu --envs 16 64 --steps 20            # a quick CPU check
    python tools/bench.py --device cuda --envs 2048 8192 16384 --out bench_h100.json
"""

import argparse
import datetime
import json
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

ROOT = Path(__file__).resolve().parents[1]


@wp.kernel
def random_joint_f(seed: int, counter: wp.array(dtype=wp.int32), gear: wp.array(dtype=float), joint_f: wp.array(dtype=float)):
    """Newton's actions: U(-1, 1) * gear per DOF, a fresh draw every control step (graph replays too)."""
    i = wp.tid()
    state = wp.rand_init(seed, counter[0] * joint_f.shape[0] + i)
    joint_f[i] = (2.0 * wp.randf(state) - 1.0) * gear[i]


@wp.kernel
def bump(counter: wp.array(dtype=wp.int32)):
    counter[0] = counter[0] + 1


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda", help="cpu or cuda (cuda:N)")
    p.add_argument("--envs", type=int, nargs="+", default=[2048, 8192, 16384], help="env counts to time")
    p.add_argument("--terrain", default="gaps", help="flat, gaps, walls or a .npy/.png heightfield")
    p.add_argument("--terrain-count", type=int, default=1,
                   help="terrains in our bank (env e uses e %% count); Newton always gets terrain 0 only")
    p.add_argument("--designs", type=int, default=256, help="distinct random designs, repeated over the envs")
    p.add_argument("--grammar", default="hexapod")
    p.add_argument("--substeps", type=int, default=None, help="our substeps per control step (default: SimConfig's)")
    p.add_argument("--newton-substeps", type=int, default=8,
                   help="Newton Featherstone substeps per control step (it needs ~8 at 60 Hz on these robots)")
    p.add_argument("--steps", type=int, default=100, help="timed calls per repeat")
    p.add_argument("--repeats", type=int, default=None,
                   help="repeats per measurement, the median is reported (default: 5 on CUDA, 3 on CPU)")
    p.add_argument("--warmup", type=int, default=30, help="our control steps before timing (compile, capture, settle)")
    p.add_argument("--newton-warmup", type=int, default=10, help="Newton control steps before timing")
    p.add_argument("--newton-steps", type=int, default=10,
                   help="timed Newton control steps per repeat (its steps take ~0.5-2 s on an H100 and vary <1%%)")
    p.add_argument("--newton-repeats", type=int, default=3, help="repeats of the Newton timing (median)")
    p.add_argument("--newton-collide", choices=("substep", "step"), default="substep",
                   help="run Newton's collision pipeline before every substep (as our contacts) or once per control step")
    p.add_argument("--swap-envs", type=int, default=2048, help="envs whose designs one set_designs call swaps")
    p.add_argument("--skip-newton", action="store_true")
    p.add_argument("--newton-max-envs", type=int, default=16384, help="build Newton only up to this many envs")
    p.add_argument("--newton-contacts-per-shape", type=int, default=12,
                   help="rigid contact capacity per robot shape (capsule-heightfield pairs make several each)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON file to write (default: bench_<card>_<date>.json)")
    return p.parse_args(argv)


# ---- timing ---------------------------------------------------------------------------------
class Timer:
    """Median seconds per call of ``fn``: ``steps`` calls per repeat between device syncs."""

    def __init__(self, device, steps, repeats, restore=None):
        self.device, self.steps, self.repeats, self.restore = device, steps, repeats, restore

    def sync(self):
        wp.synchronize_device(self.device)

    def __call__(self, fn, *, graph: bool = False, steps: int | None = None, repeats: int | None = None):
        steps = steps or self.steps
        run = fn
        if graph and self.device.is_cuda:
            fn()  # eager once: modules loaded before capture
            with wp.ScopedCapture(device=self.device) as capture:
                fn()
            g = capture.graph
            run = lambda: wp.capture_launch(g)  # noqa: E731
        times = []
        for _ in range(repeats or self.repeats):
            if self.restore is not None:
                self.restore()
            run()  # one untimed call: caches warm, graph uploaded
            self.sync()
            t0 = time.perf_counter()
            for _ in range(steps):
                run()
            self.sync()
            times.append((time.perf_counter() - t0) / steps)
        return statistics.median(times), times


class Snapshot:
    """Copies of every Warp array attribute of some objects (state, not the model), to restore."""

    def __init__(self, *objects):
        self.pairs = []
        for obj in objects:
            for name, value in vars(obj).items():
                if isinstance(value, wp.array) and not name.startswith("_"):
                    self.pairs.append((value, wp.clone(value)))

    def restore(self):
        for dst, src in self.pairs:
            wp.copy(dst, src)


# ---- designs --------------------------------------------------------------------------------
def distinct_designs(grammar, n, rng, exclude=()):
    seen, out = set(exclude), []
    tries = 0
    while len(out) < n:
        d = grammar.sample(rng=rng)
        tries += 1
        if d.id not in seen:
            seen.add(d.id)
            out.append(d)
        if tries > 50 * n + 1000:
            raise RuntimeError(f"the grammar gave only {len(out)} distinct designs in {tries} samples")
    return out


# ---- ours -------------------------------------------------------------------------------------
def bench_ours(args, grammar, pool, fresh, bank, E, device, log):
    import torch

    from nlimb.engine.env import EnvConfig, VecEnv, observations, resets, rewards, sensing
    from nlimb.engine.simulator import SimConfig, articulation, contacts

    sim_cfg = SimConfig() if args.substeps is None else SimConfig(substeps=args.substeps)
    cfg = EnvConfig(num_envs=E, terrain=args.terrain, terrain_count=args.terrain_count, seed=args.seed, sim=sim_cfg)
    t0 = time.perf_counter()
    env = VecEnv(grammar, cfg, device=device, designs=[pool[e % len(pool)] for e in range(E)], terrain=bank)
    build_s = time.perf_counter() - t0
    tdev = env.torch_device
    gen = torch.Generator(device=tdev).manual_seed(args.seed)
    actions = torch.empty((E, env.sizes.dofs), device=tdev)

    def control_step():
        actions.uniform_(-1.0, 1.0, generator=gen)
        env.step(actions)

    env.reset()
    for _ in range(args.warmup):
        control_step()
    wp.synchronize_device(device)
    snap = Snapshot(env.sim.state, env.episode, env)
    timer = Timer(device, args.steps, args.repeats, restore=snap.restore)
    m, d, ep, grid, task = env.sim.model, env.sim.state, env.episode, env.sim.grid, env.task
    # VecEnv._control_step's stages, each called on its own
    stages = {
        "contacts": (lambda: contacts(m, d, grid, sim_cfg), sim_cfg.substeps),
        "articulation": (lambda: articulation(m, d, sim_cfg), sim_cfg.substeps),
        "reward_termination": (lambda: rewards(m, d, ep, grid, task), 1),
        "reset": (lambda: resets(m, d, ep, grid, task), 1),
        "observations": (lambda: observations(m, d, grid, task, env.obs_body, env.obs_geom, env.obs_dof,
                                              env.obs_global), 1),
        "sensing": (lambda: sensing(d, grid, env.obs_terrain), 1),
    }
    out = {"build_s": build_s, "substeps": sim_cfg.substeps, "stages": {}}
    for name, (fn, per_step) in stages.items():
        sec, reps = timer(fn, graph=True)
        out["stages"][name] = {"ms_per_call": sec * 1e3, "calls_per_control_step": per_step,
                               "ms_per_control_step": sec * 1e3 * per_step, "repeats_ms": [r * 1e3 for r in reps]}
        log(f"  ours {E:6d} envs  {name:18s} {sec * 1e3:9.3f} ms/call  x{per_step}")
    sec, reps = timer(control_step)
    out["control_step_ms"] = sec * 1e3
    out["control_step_repeats_ms"] = [r * 1e3 for r in reps]
    out["env_steps_per_s"] = E / sec
    out["stage_sum_ms"] = sum(s["ms_per_control_step"] for s in out["stages"].values())
    counters = env.info["counters"].cpu().numpy().tolist()
    out["counters_episodes_falls_timeouts_explosions"] = counters
    log(f"  ours {E:6d} envs  control step       {sec * 1e3:9.3f} ms  ({E / sec:,.0f} env-steps/s; stages sum "
        f"{out['stage_sum_ms']:.3f} ms)")

    # Design swaps. Each call swaps the first n envs and restarts them; timed one call at a time
    # between device syncs, after one untimed call.
    n = min(args.swap_envs, E)
    ids = np.arange(n)
    swap = {"envs": n}

    def time_calls(calls):
        times = []
        for k, call in enumerate(calls):
            wp.synchronize_device(device)
            t0 = time.perf_counter()
            call()
            wp.synchronize_device(device)
            if k > 0:
                times.append(time.perf_counter() - t0)
        return statistics.median(times), times

    cached = [pool[(e + 1) % len(pool)] for e in range(n)]  # all in the design table already
    sec, reps = time_calls([lambda: env.set_designs(ids, cached)] * (args.repeats + 1))
    swap["cached_ms"], swap["cached_repeats_ms"] = sec * 1e3, [r * 1e3 for r in reps]
    # Fresh: designs this model has never seen (one pre-sampled batch per call), so every one is
    # packed on the host and uploaded before the swap.
    sec, reps = time_calls([lambda b=b: env.set_designs(ids, b[:n]) for b in fresh])
    swap["fresh_ms"], swap["fresh_repeats_ms"] = sec * 1e3, [r * 1e3 for r in reps]
    swap["fresh_distinct_designs_per_call"] = len({d.id for d in fresh[0][:n]})
    out["design_swap"] = swap
    log(f"  ours {E:6d} envs  set_designs({n}) cached {swap['cached_ms']:.1f} ms, fresh {swap['fresh_ms']:.1f} ms")
    env = snap = None  # frees the device arrays before the next size (the closures above are done)
    return out


# ---- Newton ---------------------------------------------------------------------------------
def bench_newton(args, pool, field, E, device, log):
    import newton

    from nlimb.engine import newton_bridge as nb
    from nlimb.engine.simulator import SimConfig

    cfg = SimConfig()
    counts = np.bincount(np.arange(E) % len(pool), minlength=len(pool))
    t0 = time.perf_counter()
    model = nb.replicated_model([d.morphology for d in pool], counts, field, config=cfg, device=device)
    build_s = time.perf_counter() - t0
    shapes_per_env = [d.morphology.num_geoms for d in pool]
    contact_max = int(args.newton_contacts_per_shape * sum(c * s for c, s in zip(counts, shapes_per_env)))
    t0 = time.perf_counter()
    solver = newton.solvers.SolverFeatherstone(model)
    pipeline = newton.CollisionPipeline(model, rigid_contact_max=contact_max)
    contacts = pipeline.contacts()
    setup_s = time.perf_counter() - t0
    s0, s1 = model.state(), model.state()
    control = model.control()
    newton.eval_fk(model, model.joint_q, model.joint_qd, s0)
    gear = model.joint_effort_limit.numpy().copy()
    jt, qd_start = model.joint_type.numpy(), model.joint_qd_start.numpy()
    for j in np.flatnonzero(jt == newton.JointType.FREE):
        gear[qd_start[j] : qd_start[j] + 6] = 0.0  # no actuation on the floating root
    gear = wp.array(gear, dtype=float, device=device)
    counter = wp.zeros(1, dtype=wp.int32, device=device)
    sub = args.newton_substeps
    dt = cfg.control_dt / sub
    states = [s0, s1]

    def control_step():
        wp.launch(random_joint_f, dim=model.joint_dof_count, inputs=[args.seed, counter, gear], outputs=[control.joint_f],
                  device=device)
        wp.launch(bump, dim=1, inputs=[counter], device=device)
        a, b = states
        for k in range(sub):
            if k == 0 or args.newton_collide == "substep":
                pipeline.collide(a, contacts)
            a.clear_forces()
            solver.step(a, b, control, contacts, dt)
            if sub % 2 == 1 and k == sub - 1:
                a.assign(b)  # odd substeps: the result ends in the first state, as Newton's examples do
            else:
                a, b = b, a

    for _ in range(max(1, args.newton_warmup)):
        control_step()
    wp.synchronize_device(device)
    snap = Snapshot(s0, s1, control)
    timer = Timer(device, args.newton_steps, args.newton_repeats, restore=snap.restore)
    sec, reps = timer(control_step, graph=True)
    q = s0.joint_q.numpy()
    peak = int(contacts.rigid_contact_count.numpy()[0])
    out = {
        "build_s": build_s, "solver_pipeline_setup_s": setup_s, "substeps": sub,
        "bodies": model.body_count, "shapes": model.shape_count, "dofs": model.joint_dof_count,
        "rigid_contact_max": contact_max, "rigid_contacts_last_step": peak,
        "contact_overflow": peak >= contact_max, "finite": bool(np.all(np.isfinite(q))),
        "control_step_ms": sec * 1e3, "control_step_repeats_ms": [r * 1e3 for r in reps], "env_steps_per_s": E / sec,
        "terrain": "terrain 0 of our bank as a Newton heightfield", "collide": f"once per {args.newton_collide}",
    }
    log(f"  newton {E:6d} envs control step     {sec * 1e3:9.3f} ms  ({E / sec:,.0f} env-steps/s; build {build_s:.1f} s, "
        f"{peak}/{contact_max} contacts{', NOT FINITE' if not out['finite'] else ''})")
    solver = pipeline = contacts = model = snap = None  # frees the device arrays before the next size
    return out


# ---- main -----------------------------------------------------------------------------------
def card_name(device) -> str:
    if device.is_cuda:
        try:
            import torch

            return torch.cuda.get_device_name(device.ordinal)
        except Exception:  # noqa: BLE001
            return device.name
    return "cpu" + (f" ({platform.processor() or platform.machine()})")


def main(argv=None):
    args = parse_args(argv)
    import torch

    wp.config.quiet = True
    wp.init()
    device = wp.get_device(args.device)
    if args.repeats is None:
        args.repeats = 5 if device.is_cuda else 3
    from nlimb.grammar import load_grammar
    from nlimb.provenance import code_digest, git_commit

    def log(msg):
        print(msg, flush=True)

    from nlimb.engine.terrain import make_bank

    grammar = load_grammar(args.grammar)
    bank = make_bank(args.terrain, args.terrain_count, seed=0)  # EnvConfig's terrain_seed
    rng = np.random.default_rng(args.seed)
    pool = distinct_designs(grammar, args.designs, rng)
    # Design-swap batches of never-seen designs: one per timed repeat plus the untimed first call.
    n_swap = min(args.swap_envs, max(args.envs))
    fresh_all = distinct_designs(grammar, n_swap * (args.repeats + 1), rng, exclude={d.id for d in pool})
    fresh = [fresh_all[k * n_swap : (k + 1) * n_swap] for k in range(args.repeats + 1)]
    try:
        import newton

        newton_version = newton.__version__
    except ImportError:
        newton, newton_version = None, None
    report = {
        "card": card_name(device), "device": str(device), "date": datetime.datetime.now().astimezone().isoformat(),
        "command": " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv]),
        "versions": {"python": platform.python_version(), "warp": wp.config.version, "newton": newton_version,
                     "torch": torch.__version__, "numpy": np.__version__},
        "git_commit": git_commit(), "code": code_digest(), "host": platform.node(),
        "settings": {k: v for k, v in vars(args).items()}, "results": {},
    }
    log(f"bench on {report['card']}: envs {args.envs}, {len(pool)} designs, terrain {args.terrain}, "
        f"steps {args.steps} x {args.repeats} repeats (median)")
    for E in args.envs:
        row = {"ours": bench_ours(args, grammar, pool, fresh, bank, E, device, log)}
        if args.skip_newton or newton is None:
            row["newton"] = {"skipped": "--skip-newton" if args.skip_newton else "newton is not installed"}
        elif E > args.newton_max_envs:
            row["newton"] = {"skipped": f"{E} envs > --newton-max-envs {args.newton_max_envs}"}
        else:
            row["newton"] = bench_newton(args, pool, bank[0], E, device, log)
        if "env_steps_per_s" in row["newton"]:
            row["ours_over_newton"] = row["ours"]["env_steps_per_s"] / row["newton"]["env_steps_per_s"]
        report["results"][str(E)] = row

    out = Path(args.out or f"bench_{report['card'].split()[0].lower()}_{datetime.date.today().isoformat()}.json")
    out.write_text(json.dumps(report, indent=2))
    # The final lines: a short table (remote tools return only the tail).
    sub = report["results"][str(args.envs[0])]["ours"]["substeps"]
    log(f"\nwrote {out}")
    log(f"{report['card']} | ours {sub} substeps, Newton Featherstone {args.newton_substeps} substeps, collide per {args.newton_collide} | "
        f"terrain {args.terrain} | {len(pool)} designs | 60 Hz env-steps/s (median of {args.repeats}, Newton {args.newton_repeats})")
    log(f"{'envs':>6} {'ours ms':>9} {'ours steps/s':>13} {'newton ms':>10} {'newton steps/s':>15} {'ratio':>7} "
        f"{'swap cached/fresh ms':>21}")
    for E in args.envs:
        r = report["results"][str(E)]
        o, n = r["ours"], r["newton"]
        swap = f"{o['design_swap']['cached_ms']:.1f}/{o['design_swap']['fresh_ms']:.1f} ({o['design_swap']['envs']})"
        if "env_steps_per_s" in n:
            nn = f"{n['control_step_ms']:10.2f} {n['env_steps_per_s']:15,.0f} {r['ours_over_newton']:6.1f}x"
        else:
            nn = f"{'-':>10} {'skipped':>15} {'-':>7}"
        log(f"{E:6d} {o['control_step_ms']:9.3f} {o['env_steps_per_s']:13,.0f} {nn} {swap:>21}")
    return report


if __name__ == "__main__":
    main()
