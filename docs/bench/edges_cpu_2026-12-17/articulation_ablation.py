"""The articulation substep under variants, alternating in one process, 256 envs on Gaps after 10
random control steps. Usage: articulation_ablation.py TREE (the repo root of the tree whose nlimb
is on the path: this checkout, or .base/ with PYTHONPATH=/tmp/nlimb-src-base). A tree without
implicit contact gains (5dc225b) times the projection variants only."""
import sys, time, dataclasses
import numpy as np, torch, warp as wp
sys.path.insert(0, sys.argv[1] + "/tools")
from bench import distinct_designs
from nlimb.engine.env import EnvConfig, VecEnv
from nlimb.engine.simulator import SimConfig
from nlimb.engine.terrain import make_bank
from nlimb.grammar import load_grammar
wp.config.quiet = True
E = 256
g = load_grammar("hexapod")
pool = distinct_designs(g, 64, np.random.default_rng(0))
env = VecEnv(g, EnvConfig(num_envs=E, terrain="gaps", seed=0), device="cpu", designs=[pool[e % len(pool)] for e in range(E)], terrain=make_bank("gaps", 1, seed=0))
env.reset()
gen = torch.Generator().manual_seed(0)
for _ in range(10):
    env.step(torch.rand(env.actions.shape, generator=gen) * 2 - 1)
sim = env.sim; d = getattr(sim, "state", sim)
has_gains = hasattr(d, "contact_gain")
sim.contacts()
snap = [(v, wp.clone(v)) for v in vars(d).values() if isinstance(v, wp.array)]
gain0 = wp.zeros_like(d.contact_gain) if has_gains else None
base = sim.config
variants = {
    "default": (base, False),
    "no projection": (dataclasses.replace(base, conserve_momentum=False), False),
}
if has_gains:
    variants["no contact gains"] = (base, True)
    variants["no projection, no gains"] = (dataclasses.replace(base, conserve_momentum=False), True)
times = {k: [] for k in variants}
for rnd in range(150):
    for k, (cfg, zero_gain) in variants.items():
        for a, b in snap:
            wp.copy(a, b)
        if zero_gain:
            wp.copy(d.contact_gain, gain0)
        sim.config = cfg
        t = time.perf_counter()
        sim.dynamics(cfg.dt)
        times[k].append(time.perf_counter() - t)
for k, v in times.items():
    v.sort()
    print(f"{k:26s} best {v[0]*1e3:.3f} ms  p10 {v[len(v)//10]*1e3:.3f}  median {v[len(v)//2]*1e3:.3f}")

