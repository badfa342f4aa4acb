"""A/B worker: builds 256 envs on a terrain, steps 10 random control steps, snapshots; then for
each line on stdin times 'articulation', 'contacts' or 'step' (a control step) N times from the
snapshot and prints the best ms."""
import sys, time
import numpy as np, torch, warp as wp
root, terrain = sys.argv[1], sys.argv[2]
sys.path.insert(0, root + "/tools")
from bench import distinct_designs
from nlimb.engine.env import EnvConfig, VecEnv
from nlimb.engine.terrain import make_bank
from nlimb.grammar import load_grammar
wp.config.quiet = True
E = 256
g = load_grammar("hexapod")
pool = distinct_designs(g, 64, np.random.default_rng(0))
env = VecEnv(g, EnvConfig(num_envs=E, terrain=terrain, seed=0), device="cpu", designs=[pool[e % len(pool)] for e in range(E)], terrain=make_bank(terrain, 1, seed=0))
env.reset()
gen = torch.Generator().manual_seed(0)
for _ in range(10):
    env.step(torch.rand(env.actions.shape, generator=gen) * 2 - 1)
sim = env.sim
holders = [getattr(sim, "state", sim), env]
if hasattr(env, "episode"):
    holders.append(env.episode)
snap = [(v, wp.clone(v)) for h in holders for v in vars(h).values() if isinstance(v, wp.array)]
actions = torch.rand(env.actions.shape, generator=gen) * 2 - 1
torch.set_num_threads(1)
fns = {"articulation": lambda: sim.dynamics(sim.config.dt), "contacts": lambda: sim.contacts(), "step": lambda: env.step(actions)}
print("ready", flush=True)
for line in sys.stdin:
    what, n = line.split()
    best = 1e9
    for _ in range(int(n)):
        for a, b in snap:
            wp.copy(a, b)
        t = time.perf_counter()
        fns[what]()
        best = min(best, time.perf_counter() - t)
    print(f"{best * 1e3:.4f}", flush=True)
