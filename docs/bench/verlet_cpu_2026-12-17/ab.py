"""A/B in one process: main's engine (as package nlimbA) and the branch's (nlimbB), timed in
alternation so the shared box's drift hits both alike. python ab.py [E] [rounds]"""
import importlib, sys, time, types
import numpy as np, torch, warp as wp
wp.config.quiet = True

def alias(name, root):
    pkg = types.ModuleType(name); pkg.__path__ = [f"{root}/nlimb"]; sys.modules[name] = pkg
    for sub in ("grammar", "engine", "kernels", "learn", "assets"):
        m = types.ModuleType(f"{name}.{sub}"); m.__path__ = [f"{root}/{sub}"]; m.__package__ = f"{name}.{sub}"
        sys.modules[f"{name}.{sub}"] = m
        # run the real __init__ so lazy exports work
        init = f"{root}/{sub}/__init__.py"
        try:
            code = open(init).read()
        except FileNotFoundError:
            continue
        m.__file__ = init
        exec(compile(code, init, "exec"), m.__dict__)
alias("nlimbA", "/work/main"); alias("nlimbB", "/work/wt/integrator")

E = int(sys.argv[1]) if len(sys.argv) > 1 else 64
ROUNDS = int(sys.argv[2]) if len(sys.argv) > 2 else 15

def make(pkg, integ):
    envm = importlib.import_module(f"{pkg}.engine.env"); simm = importlib.import_module(f"{pkg}.engine.simulator")
    g = importlib.import_module(f"{pkg}.grammar").load_grammar("hexapod")
    designs = [g.sample(seed=s) for s in range(8)]
    cfg = simm.SimConfig(integrator=integ)
    env = envm.VecEnv(g, envm.EnvConfig(num_envs=E, sim=cfg, seed=0), device="cpu", designs=[designs[e % 8] for e in range(E)])
    gen = torch.Generator().manual_seed(0)
    acts = [torch.rand((E, env.sizes.dofs), generator=gen) * 2 - 1 for _ in range(30)]
    env.reset()
    for a in acts[:20]:
        env.step(a)
    snap = [(v, wp.clone(v)) for o in (env.sim.state, env.episode, env) for k, v in vars(o).items()
            if isinstance(v, wp.array) and not k.startswith("_")]
    m, d, ep = env.sim.model, env.sim.state, env.episode
    def restore():
        for dst, src in snap:
            wp.copy(dst, src)
    def full_reset(i):
        ep.force_reset.fill_(1)
        envm.resets(m, d, ep, env.sim.grid, env.task, use_done=False)
    fns = dict(step=(lambda i: env.step(acts[i % 30]), 20), artic=(lambda i: simm.articulation(m, d, cfg), 120), reset=(full_reset, 100))
    return restore, fns

variants = {"main euler": make("nlimbA", "euler"), "branch euler": make("nlimbB", "euler"), "branch verlet": make("nlimbB", "verlet")}
best = {v: {} for v in variants}
for r in range(ROUNDS):
    for v, (restore, fns) in variants.items():
        for k, (fn, n) in fns.items():
            restore(); fn(0); wp.synchronize()
            t0 = time.perf_counter()
            for i in range(n):
                fn(i)
            wp.synchronize()
            t = (time.perf_counter() - t0) / n * 1e3
            best[v].setdefault(k, []).append(t)
for v in variants:
    print(f"{v:14s} " + " ".join(f"{k} min {min(ts):.4f} med {np.median(ts):.4f} ms" for k, ts in best[v].items()))
b, m_, vv = best["branch euler"], best["main euler"], best["branch verlet"]
for k in b:
    print(f"{k}: branch/main euler min {min(b[k]) / min(m_[k]):.3f} med {np.median(b[k]) / np.median(m_[k]):.3f}; "
          f"verlet/euler (branch) min {min(vv[k]) / min(b[k]):.3f} med {np.median(vv[k]) / np.median(b[k]):.3f}; "
          f"paired median of per-round ratios branch/main {np.median(np.array(b[k]) / np.array(m_[k])):.3f}")
