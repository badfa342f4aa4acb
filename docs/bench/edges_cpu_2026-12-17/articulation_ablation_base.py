import sys, time, dataclasses
import numpy as np, torch, warp as wp
sys.path.insert(0, "/work/main/.base/tools")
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
sim = env.sim; d = sim; m = None
sim.contacts()
snap = [(v, wp.clone(v)) for v in vars(d).values() if isinstance(v, wp.array)]

base = sim.config
variants = {
    "default": (base, False),
    "no projection": (dataclasses.replace(base, conserve_momentum=False), False),
}
times = {k: [] for k in variants}
for rnd in range(150):
    for k, (cfg, zero_gain) in variants.items():
        for a, b in snap:
            wp.copy(a, b)
        if False:
            pass
        t = time.perf_counter()
        sim.config = cfg; sim.dynamics(cfg.dt)
        times[k].append(time.perf_counter() - t)
for k, v in times.items():
    v.sort()
    print(f"{k:26s} best {v[0]*1e3:.3f} ms  p10 {v[len(v)//10]*1e3:.3f}  median {v[len(v)//2]*1e3:.3f}")

