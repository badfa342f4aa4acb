"""The STABILITY.md table: zero g, 20 m up, no contact, root twist, joints at rest, actions
U(-s, s) redrawn every control step (seeds 0-2), 120 control steps; worst relative drift of P."""
import sys
import numpy as np
sys.path.insert(0, "tests")
from engine_helpers import largest_hexapod, make_sim, set_state, with_joint_params, body_momentum_energy
from nlimb.engine.simulator import SimConfig
from nlimb.grammar import load_grammar
g = load_grammar("hexapod")
TWIST = [0.3, -0.2, 0.5, 0.5, 0.2, 0.1]
big = largest_hexapod(g).morphology; s3 = g.sample(seed=3).morphology
def run(m, integ, seed, substeps=6, scale=1.0, cm=False, steps=120):
    sim = make_sim([m], SimConfig(gravity=(0.0, 0.0, 0.0), conserve_momentum=cm, integrator=integ, substeps=substeps))
    set_state(sim, root_pos=[[0.0, 0.0, 20.0]], root_vel=[TWIST])
    P0, L0, _ = body_momentum_energy(sim, m)
    rng = np.random.default_rng(seed); w = np.zeros(2)
    for i in range(steps):
        sim.state.actions.assign((scale * rng.uniform(-1, 1, (1, m.num_dofs))).astype(np.float32))
        sim.step()
        P, L, _ = body_momentum_energy(sim, m)
        w = np.maximum(w, [np.linalg.norm(P - P0) / np.linalg.norm(P0), np.linalg.norm(L - L0) / np.linalg.norm(L0)])
    assert not sim.state.env_status.numpy().any() and sim.state.contact_depth.numpy().max() == 0
    return w
rows = [
    ("largest, its own damping, springs and limits", big, {}),
    ("the same, 12 substeps", big, dict(substeps=12)),
    ("largest, limits out of reach", with_joint_params(big, lower=-100.0, upper=100.0), {}),
    ("largest, no damping or springs", with_joint_params(big, damping=0.0, stiffness=0.0), {}),
    ("largest, no damping, springs or limits", with_joint_params(big, damping=0.0, stiffness=0.0, lower=-100.0, upper=100.0), {}),
    ("largest, actions U(-0.3, 0.3)", big, dict(scale=0.3)),
    ("sampled (seed 3), its own joints", s3, {}),
    ("sampled (seed 3), actions U(-0.3, 0.3)", s3, dict(scale=0.3)),
    ("largest, its own joints, projection on", big, dict(cm=True)),
]
for name, m, kw in rows:
    r = {i: [run(m, i, s, **kw) for s in range(3)] for i in ("euler", "verlet")}
    fmt = lambda ws, k: ", ".join(f"{w[k]:.2g}" for w in ws)  # noqa: E731
    print(f"| {name} | {fmt(r['euler'], 0)} | {fmt(r['verlet'], 0)} |   L: {fmt(r['euler'], 1)} | {fmt(r['verlet'], 1)}", flush=True)
