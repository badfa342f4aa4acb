"""Joint terms against closed forms on a single fixed-base hinge in zero gravity: the passive
spring-damper (with the linearly implicit integration on and off), the limit spring against a
geared drive, and the drive's velocity limit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from engine_helpers import body_morphology, make_sim, set_state

from nlimb.engine.simulator import SimConfig

L, R, RHO = 0.3, 0.03, 1000.0
DT = 1.0 / 240.0  # the default substep


def hinge(**joint):
    """A capsule of length L along x on a hinge about z at the fixed root."""
    return body_morphology([
        dict(geoms=[((0, 0, 0), (0, 0.1, 0), 0.03)]),
        dict(geoms=[((0, 0, 0), (L, 0, 0), R)], density=RHO, hinges=[((0, 0, 1), *joint.pop("limits", (-100.0, 100.0)))],
             **joint),
    ])


def inertia_about_hinge(m) -> float:
    """Link inertia about the hinge axis (parallel-axis from the morphology's COM inertia) plus armature."""
    c = m.body_com[1]
    return float(m.body_inertia[1][2, 2] + m.body_mass[1] * (c[0] ** 2 + c[1] ** 2) + m.dof_armature[0])


def run_hinge(morphs, config, steps, q0=0.0, action=0.0):
    """Fixed-base hinges, one env each, sampled every substep (control_dt = dt, 1 substep)."""
    sim = make_sim(morphs, config)
    n = len(morphs)
    sim.state.env_fixed_base.assign(np.ones(n, np.int32))
    q = np.zeros((2, n))
    q[1] = q0
    set_state(sim, root_pos=[[0.0, 0.0, 2.0]] * n, joint_q=q)
    sim.state.actions.assign(np.broadcast_to(np.asarray(action, np.float32).reshape(-1, 1), (n, 1)).copy())
    qs, qds = np.empty((steps, n)), np.empty((steps, n))
    for i in range(steps):
        sim.step()
        qs[i], qds[i] = sim.state.joint_q.numpy()[1], sim.state.joint_qd.numpy()[1]
    assert not sim.state.env_status.numpy().any()
    return qs, qds


@pytest.mark.parametrize("implicit", [True, False])
def test_spring_damper_oscillation(implicit):
    """Stiffness k = 2 N m/rad, damping c = 0.05 N m s/rad, armature 0.01 kg m^2, released from
    0.3 rad: q = A exp(-gamma t) cos(omega_d t) with gamma = c / 2I and omega_d =
    sqrt(k/I - gamma^2). Frequency within 0.5% and decay rate within 2% at the default dt
    (omega dt = 0.03; the implicit terms' O(dt) error in the decay is c dt / 2I = 0.3%)."""
    k, c, arm = 2.0, 0.05, 0.01
    m = hinge(stiffness=k, damping=c, armature=arm)
    I = inertia_about_hinge(m)
    gamma = c / (2 * I)
    omega_d = math.sqrt(k / I - gamma**2)
    steps = int(6 * 2 * math.pi / omega_d / DT)
    qs, _ = run_hinge([m], SimConfig(control_dt=DT, substeps=1, implicit_joints=implicit), steps, q0=0.3)
    q = qs[:, 0]
    # zero crossings (upward) give the period; parabolic peaks give the decay
    z = np.flatnonzero((q[:-1] < 0) & (q[1:] >= 0))
    t_cross = (z + 1 + q[z] / (q[z] - q[z + 1])) * DT
    omega = 2 * math.pi / np.mean(np.diff(t_cross))
    p = np.flatnonzero((q[1:-1] > q[:-2]) & (q[1:-1] >= q[2:])) + 1
    y0, y1, y2 = q[p - 1], q[p], q[p + 1]
    peak = y1 - 0.25 * (y0 - y2) ** 2 / (y0 - 2 * y1 + y2)
    t_peak = (p + 1 + 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)) * DT
    decay = -np.polyfit(t_peak, np.log(peak), 1)[0]
    assert len(t_cross) >= 5 and len(p) >= 5
    assert abs(omega / omega_d - 1) < 5e-3, (omega, omega_d)
    assert abs(decay / gamma - 1) < 2e-2, (decay, gamma)


def test_drive_against_limit_equilibrium():
    """A geared drive (gear 22.5 N m) pushing a hinge past its limit (+-0.5 rad) settles where the
    drive balances the joint spring and the limit spring: a G = k q + k_lim (q - limit). Actions
    0.5 and -2 (clipped to -1) in two envs; within 1e-4 rad after 2 s."""
    k, gear, limit = 2.0, 22.5, 0.5
    m = hinge(stiffness=k, damping=1.0, armature=0.005, gear=gear, limits=(-limit, limit))
    cfg = SimConfig(control_dt=DT, substeps=1)
    qs, qds = run_hinge([m, m], cfg, int(2.0 / DT), action=np.array([0.5, -2.0]))
    ke = cfg.limit_stiffness
    expected = [(0.5 * gear + ke * limit) / (k + ke), (-1.0 * gear - ke * limit) / (k + ke)]
    np.testing.assert_allclose(qs[-1], expected, atol=1e-4)
    np.testing.assert_allclose(qds[-1], 0.0, atol=1e-4)


def test_drive_velocity_limit():
    """Undamped, unsprung hinge under full drive (gear 1 N m, velocity limit 3 rad/s): it
    accelerates at G / I, then the drive cuts out at the limit, so the speed stays within one
    substep's gain above the limit (between 3 and 3 + G dt / I) and constant thereafter."""
    vlim, gear = 3.0, 1.0
    m = hinge(gear=gear, armature=0.01, velocity_limit=vlim)
    I = inertia_about_hinge(m)
    _, qds = run_hinge([m], SimConfig(control_dt=DT, substeps=1), int(1.0 / DT), action=1.0)
    qd = qds[:, 0]
    n_accel = int(math.ceil(vlim / (gear / I * DT)))
    np.testing.assert_allclose(qd[: n_accel - 2], gear / I * DT * np.arange(1, n_accel - 1), rtol=1e-4)
    assert vlim <= qd[-1] <= vlim + gear / I * DT
    assert np.all(qd[n_accel + 1:] == qd[-1])
