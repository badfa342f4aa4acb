"""Physical laws: momentum of a free-floating robot under internal torques, and energy of
undamped, unactuated systems, with the momentum projection on and off.

Momentum and energy are computed in numpy (float64) from the link poses and twists the kernels
write, with the model's per-link mass, COM and inertia, about a fixed world point.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from engine_helpers import (
    DEVICE,
    body_momentum_energy,
    body_morphology,
    energy,
    largest_hexapod,
    make_sim,
    momentum,
    set_state,
    with_joint_params,
)

from nlimb.engine.env import EnvConfig, VecEnv
from nlimb.engine.model import PaddedSizes
from nlimb.engine.simulator import SimConfig
from nlimb.grammar import Morphology, load_grammar

ROOT_TWIST = [0.3, -0.2, 0.5, 0.5, 0.2, 0.1]  # (omega [rad/s], v [m/s]) in root axes


@pytest.fixture(scope="module")
def grammar():
    return load_grammar("hexapod")


@pytest.fixture(scope="module")
def largest(grammar):
    d = largest_hexapod(grammar)
    assert (d.morphology.num_bodies, d.morphology.num_dofs) == (15, 30)
    return d


def drift(a, b):
    return float(np.linalg.norm(np.asarray(b) - np.asarray(a)) / np.linalg.norm(a))


def run_random_torques(designs, sizes, config, steps, seed=0):
    """Zero gravity, 10 m up (no contacts), a nonzero root twist, actions U(-1, 1) redrawn every
    control step. Returns the initial and final (P, L) per env and the largest |qd| seen."""
    sim = make_sim(designs, config, sizes=sizes)
    E = len(designs)
    set_state(sim, root_pos=[[0.0, 3.0 * e, 10.0] for e in range(E)], root_vel=[ROOT_TWIST] * E)
    start = [momentum(sim, e) for e in range(E)]
    rng = np.random.default_rng(seed)
    qd_max = 0.0
    for i in range(steps):
        sim.state.actions.assign(rng.uniform(-1, 1, (E, sizes.dofs)).astype(np.float32))
        sim.step()
        if i % 50 == 0:
            qd_max = max(qd_max, float(np.abs(sim.state.joint_qd.numpy()).max()))
    assert not sim.state.env_status.numpy().any()
    assert sim.state.contact_depth.numpy().max() == 0.0
    return start, [momentum(sim, e) for e in range(E)], qd_max


def test_momentum_conserved_with_projection(grammar, largest):
    """The largest design (15 bodies, 30 DOFs) and a sampled one, 1000 control steps at the
    default substeps, internal random torques at full gear (joint damping, springs and limit
    springs all act, all internal): linear and angular momentum (about the world origin) drift
    under 1e-4 relative. Measured ~1e-5-2e-5 (float32 round-off over 4000 projections)."""
    sizes = PaddedSizes.for_grammar(grammar)
    cfg = SimConfig(gravity=(0.0, 0.0, 0.0))
    assert cfg.conserve_momentum
    start, end, qd_max = run_random_torques([largest, grammar.sample(seed=3)], sizes, cfg, 1000)
    assert qd_max > 3.0  # the joints really moved
    for (P0, L0), (P, L) in zip(start, end):
        assert drift(P0, P) < 1e-4, drift(P0, P)
        assert drift(L0, L) < 1e-4, drift(L0, L)


def test_momentum_drift_first_order_without_projection(grammar, largest):
    """Without the projection, semi-implicit Euler in joint coordinates loses momentum at O(dt)
    (O(dt^2) a step): over 1 s of random torques the drift must halve (ratio < 0.65) each time
    dt halves. This also shows the articulated-body dynamics conserve momentum in the limit, so
    the projection corrects only integration error. Measured: ~5%, 2.5%, 1.2% (P) at 4/8/16
    substeps."""
    sizes = PaddedSizes.for_designs([largest])
    drifts = []
    for substeps in (4, 8, 16):
        cfg = SimConfig(gravity=(0.0, 0.0, 0.0), conserve_momentum=False, substeps=substeps)
        start, end, _ = run_random_torques([largest], sizes, cfg, 60)
        (P0, L0), (P, L) = start[0], end[0]
        drifts.append((drift(P0, P), drift(L0, L)))
    drifts = np.array(drifts)
    assert np.all(drifts[1:] < 0.65 * drifts[:-1]), drifts
    assert np.all(drifts[-1] < 0.02), drifts


def free_hexapod(largest) -> Morphology:
    """The largest design without damping, springs or reachable limits (|q| < 100 rad)."""
    m = with_joint_params(largest.morphology, damping=0.0, stiffness=0.0, lower=-100.0, upper=100.0)
    assert np.all(m.dof_armature > 0)  # armature stays: its energy is counted
    return m


def energy_drift(morph, config, joint_q, joint_qd, root_pos, root_vel, steps, gravity=(0.0, 0.0, 0.0), fixed=False):
    """max_t |E(t) - E(0)| / max_t KE(t): E is kinetic (links + armature) minus m g.x_com,
    sampled every control step; the kinetic peak sets the scale (the potential's zero is
    arbitrary)."""
    sim = make_sim([morph], config)
    if fixed:
        sim.state.env_fixed_base.assign(np.array([1], np.int32))
    q, qd = np.zeros((2, morph.num_dofs + 1, 1))
    q[1:, 0], qd[1:, 0] = joint_q, joint_qd
    set_state(sim, root_pos=[root_pos], root_vel=[root_vel], joint_q=q, joint_qd=qd)
    E0 = energy(sim, 0, gravity)
    worst, ke_peak = 0.0, energy(sim, 0)
    for _ in range(steps):
        sim.step()
        worst = max(worst, abs(energy(sim, 0, gravity) - E0))
        ke_peak = max(ke_peak, energy(sim, 0))
    assert not sim.state.env_status.numpy().any()
    assert sim.state.contact_depth.numpy().max() == 0.0
    return worst / ke_peak


@pytest.mark.parametrize("conserve_momentum", [False, True])
def test_energy_drift_shrinks_with_dt_floating(largest, conserve_momentum):
    """Zero gravity, no contact, no torques, no damping/springs/limits: the free-floating largest
    design with random joint speeds U(-2, 2) rad/s and a root twist conserves kinetic energy
    (links + armature) up to integration error. Over 2 s the worst drift must fall as dt falls
    (each step to under 0.75x: 4 -> 8 -> 32 substeps) and be under 10% (projection off) or 3% (on)
    at the default dt. Measured: off 8.3%, 4.8%, 1.1%; on 1.9%, 1.0%, 0.4%. The projection
    (momentum kept exactly) also keeps energy closer."""
    m = free_hexapod(largest)
    qd = np.random.default_rng(1).uniform(-2.0, 2.0, m.num_dofs)
    drifts = []
    for substeps in (4, 8, 32):
        cfg = SimConfig(gravity=(0.0, 0.0, 0.0), conserve_momentum=conserve_momentum, substeps=substeps)
        d = energy_drift(m, cfg, 0.0, qd, [0.0, 0.0, 10.0], ROOT_TWIST, 120)
        drifts.append(d)
    drifts = np.array(drifts)
    assert np.all(drifts[1:] < 0.75 * drifts[:-1]), drifts
    assert drifts[0] < (0.03 if conserve_momentum else 0.10), drifts


def test_energy_drift_shrinks_with_dt_chain_in_gravity():
    """A fixed-base chain of three capsules on hinges about y, x and y (a tilted mount), released
    from a bent pose in gravity, undamped, unactuated: kinetic + armature - m g.x stays constant
    up to integration error, shrinking with dt (4 -> 8 -> 16 substeps, each under 0.75x) and
    under 12% of the peak kinetic energy at the default dt. Measured 8.6%, 4.3%, 2.1%: a secular
    gain (semi-implicit Euler with explicit velocity-product terms is not symplectic for a
    configuration-dependent mass matrix), first order in dt, as expected."""
    tilt = (math.sin(math.radians(15)), 0.0, 0.0, math.cos(math.radians(15)))
    link = [((0, 0, 0), (0, 0, -0.25), 0.03)]
    chain = body_morphology([
        dict(geoms=[((0, 0, 0), (0.1, 0, 0), 0.03)]),
        dict(geoms=link, hinges=[((0, 1, 0), -100.0, 100.0)], armature=0.01),
        dict(geoms=link, pos=(0, 0, -0.25), quat=tilt, hinges=[((1, 0, 0), -100.0, 100.0)], armature=0.005),
        dict(geoms=link, pos=(0, 0, -0.25), hinges=[((0, 1, 0), -100.0, 100.0)], armature=0.005),
    ])
    q0 = np.array([1.0, 0.6, -0.8])
    g = (0.0, 0.0, -9.81)
    drifts = []
    for substeps in (4, 8, 16):
        cfg = SimConfig(substeps=substeps)
        d = energy_drift(chain, cfg, q0, 0.0, [0.0, 0.0, 2.0], [0.0] * 6, 120, gravity=g, fixed=True)
        drifts.append(d)
    drifts = np.array(drifts)
    assert np.all(drifts[1:] < 0.75 * drifts[:-1]), drifts
    assert drifts[0] < 0.12, drifts


@pytest.mark.parametrize("conserve_momentum", [False, True])
@pytest.mark.parametrize("integrator", ["rk4", "verlet"])
def test_conserves_without_projection(largest, integrator, conserve_momentum):
    """Zero gravity, 20 m up (no contact), no damping, springs or limits, no torques: the largest
    design with joint speeds U(-2, 2) rad/s and a root twist, 1000 control steps (6000 substeps).
    Linear and angular momentum (about the world origin) stay within 1e-3 relative and kinetic
    energy within 1%, with the projection off and on. Momentum and energy come from the reduced
    state and the Morphology alone (numpy kinematics), not from the engine's link arrays.
    Measured, P / L / E: rk4 off 1.7e-5, 1.6e-5, 2.6e-5, on 3.2e-5, 3.1e-5, 1.5e-4; verlet off
    2.0e-4, 1.7e-4, 9.8e-5, on 1.2e-5, 9.9e-6, 5.9e-5 (semi-implicit Euler, off: 0.40, 0.44,
    0.79: first order in dt)."""
    m = free_hexapod(largest)
    cfg = SimConfig(gravity=(0.0, 0.0, 0.0), conserve_momentum=conserve_momentum, integrator=integrator)
    sim = make_sim([m], cfg)
    qd = np.zeros((m.num_dofs + 1, 1))
    qd[1:, 0] = np.random.default_rng(1).uniform(-2.0, 2.0, m.num_dofs)
    set_state(sim, root_pos=[[0.0, 0.0, 20.0]], root_vel=[ROOT_TWIST], joint_qd=qd)
    P0, L0, E0 = body_momentum_energy(sim, m)
    worst = np.zeros(3)
    for i in range(1000):
        sim.step()
        if i % 20 == 19:
            P, L, E = body_momentum_energy(sim, m)
            assert sim.state.contact_depth.numpy().max() == 0.0
            worst = np.maximum(worst, [drift(P0, P), drift(L0, L), abs(E - E0) / E0])
    assert not sim.state.env_status.numpy().any()
    assert worst[0] < 1e-3 and worst[1] < 1e-3 and worst[2] < 1e-2, worst


def test_verlet_takes_euler_steps_in_contact():
    """Where a contact pushes, ``integrator="verlet"`` takes semi-implicit Euler steps (Verlet's
    first half-drift would run into the stiff contact at the old speed): a body put down 1 mm
    deep and left to settle for 0.5 s, touching throughout, follows Euler's trajectory exactly."""
    body = body_morphology([dict(geoms=[((0.15, 0, 0), (-0.15, 0, 0), 0.03)])])
    states = []
    for integrator in ("verlet", "euler"):
        sim = make_sim([body], SimConfig(integrator=integrator))
        set_state(sim, root_pos=[[0.0, 0.0, 0.029]], root_vel=[[0.0, 0.2, 0.0, 0.1, 0.0, 0.0]])
        for _ in range(30):
            sim.step()
            assert sim.state.contact_depth.numpy().max() > 0
        states.append([getattr(sim.state, k).numpy() for k in ("root_pos", "root_rot", "root_vel")])
    for verlet, euler in zip(*states):
        np.testing.assert_array_equal(verlet, euler)


def test_verlet_memory_is_saved_and_cleared_at_reset(grammar):
    """Verlet's memory (the last two substeps' accelerations) is checkpointed state, and a reset
    clears it, so a restarted episode does not extrapolate from the last one's motion."""
    design = grammar.sample(seed=3)
    env = VecEnv(grammar, EnvConfig(num_envs=2, sim=SimConfig(integrator="verlet")), device=DEVICE, designs=[design] * 2)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(3):
        env.step(torch.from_numpy(rng.uniform(-1, 1, (2, env.sizes.dofs)).astype(np.float32)))
    assert {"root_acc", "joint_qdd"} <= set(env.state_dict()["sim"])
    st = env.sim.state
    assert np.abs(st.joint_qdd.numpy()).max() > 0 and np.abs(st.root_acc.numpy()).max() > 0
    env.reset()
    assert not st.joint_qdd.numpy().any() and not st.root_acc.numpy().any()
