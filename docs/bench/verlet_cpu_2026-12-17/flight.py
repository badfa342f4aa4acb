"""Articulation substep in flight (zero g, 20 m up, no contact): euler vs verlet vs rk4, branch only, alternating."""
import sys, time
import numpy as np, warp as wp
wp.config.quiet = True
sys.path.insert(0, "tests")
from engine_helpers import make_sim, set_state
from nlimb.engine.simulator import SimConfig, articulation
from nlimb.grammar import load_grammar
g = load_grammar("hexapod"); E = 64
designs = [g.sample(seed=s) for s in range(E)]
rng = np.random.default_rng(0)
sims = {}
for integ in ("euler", "verlet", "rk4"):
    cfg = SimConfig(gravity=(0.0, 0.0, 0.0), integrator=integ)
    sim = make_sim(designs, cfg)
    L = sim.sizes.links
    set_state(sim, root_pos=[[3.0 * e, 0.0, 20.0] for e in range(E)], root_vel=[[0.3, -0.2, 0.5, 0.5, 0.2, 0.1]] * E,
              joint_qd=np.random.default_rng(1).uniform(-1, 1, (L, E)))
    sim.state.actions.assign(rng.uniform(-0.3, 0.3, sim.state.actions.shape).astype(np.float32))
    for _ in range(12):
        articulation(sim.model, sim.state, cfg)
    snap = [(v, wp.clone(v)) for k, v in vars(sim.state).items() if isinstance(v, wp.array)]
    sims[integ] = (sim, cfg, snap)
times = {k: [] for k in sims}
for r in range(30):
    for integ, (sim, cfg, snap) in sims.items():
        for dst, src in snap:
            wp.copy(dst, src)
        wp.synchronize(); t0 = time.perf_counter()
        for _ in range(60):
            articulation(sim.model, sim.state, cfg)
        wp.synchronize(); times[integ].append((time.perf_counter() - t0) / 60 * 1e3)
for k, ts in times.items():
    print(f"{k:6s} flight substep min {min(ts):.4f} med {np.median(ts):.4f} ms; vs euler min {min(ts) / min(times['euler']):.3f} paired med {np.median(np.array(ts) / np.array(times['euler'])):.3f}")
print("envs flagged:", {k: int(s[0].state.env_status.numpy().astype(bool).sum()) for k, s in sims.items()})
