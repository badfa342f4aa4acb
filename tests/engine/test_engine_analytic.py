"""The engine against closed-form mechanics: a physical pendulum's period, free fall, a body
resting on a plane, and sliding versus sticking on a slope (all on the CPU, at SimConfig's
defaults unless a test says otherwise)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from engine_helpers import body_morphology, make_sim, quat_xyzw_to_matrix, set_state, slope_bank, with_joint_params

from nlimb.engine.simulator import SimConfig
from nlimb.grammar import load_grammar

G = 9.81


def capsule_inertia_about_end(r: float, L: float, rho: float) -> tuple[float, float]:
    """Mass [kg] and moment of inertia [kg m^2] of a solid capsule (cylinder of length L, two
    hemispherical caps of radius r) about a transverse axis through one cylinder end centre.

    Written from textbook pieces, independently of the library: a cylinder about its end
    (m (L^2/3 + r^2/4)); a solid hemisphere about a transverse axis through its centroid
    (83/320 m r^2), whose centroid lies 3r/8 from the flat face.
    """
    m_cyl = rho * math.pi * r * r * L
    m_hemi = rho * 2.0 / 3.0 * math.pi * r**3
    I = m_cyl * (L * L / 3.0 + r * r / 4.0)
    for centroid in (L + 3.0 * r / 8.0, -3.0 * r / 8.0):  # far cap, near cap (behind the pivot)
        I += 83.0 / 320.0 * m_hemi * r * r + m_hemi * centroid**2
    return m_cyl + 2.0 * m_hemi, I


# ---- 1a: pendulum period ---------------------------------------------------------------------
def test_pendulum_period():
    """Fixed base, one hinge about y, a capsule hanging from the pivot: small swings have period
    2 pi sqrt(I_pivot / (m g d)), I_pivot including the hinge's armature, d = L/2.

    Tolerance 0.5% (the brief). Semi-implicit Euler is symplectic: its frequency error is
    O((omega dt)^2) ~ 1e-4 here, and the finite-amplitude correction (theta0^2/16 = 2.5e-5) is
    below that, so the measured error must be far smaller than the tolerance.
    """
    L, r, rho, armature, q0 = 0.3, 0.03, 1000.0, 0.01, 0.02
    pendulum = body_morphology([
        dict(geoms=[((0, 0, 0), (0.1, 0, 0), 0.03)]),
        dict(geoms=[((0, 0, 0), (0, 0, -L), r)], density=rho, hinges=[((0, 1, 0), -3.0, 3.0)], armature=armature),
    ])
    dt = 1.0 / 240.0
    sim = make_sim([pendulum], SimConfig(control_dt=dt, substeps=1))
    sim.state.env_fixed_base.assign(np.array([1], np.int32))
    q = np.zeros((2, 1))
    q[1, 0] = q0
    set_state(sim, root_pos=[[0.0, 0.0, 2.0]], joint_q=q)  # 1.6 m above the ground: no contact

    mass, I_end = capsule_inertia_about_end(r, L, rho)
    period = 2 * math.pi * math.sqrt((I_end + armature) / (mass * G * L / 2))
    n = int(8.5 * period / dt)
    qs = np.empty(n)
    for i in range(n):
        sim.step()
        qs[i] = sim.state.joint_q.numpy()[1, 0]
    # upward zero crossings, linearly interpolated between substeps
    k = np.flatnonzero((qs[:-1] < 0) & (qs[1:] >= 0))
    t_cross = (k + 1 + qs[k] / (qs[k] - qs[k + 1])) * dt
    measured = float(np.mean(np.diff(t_cross)))
    assert len(t_cross) >= 7
    assert abs(measured / period - 1) < 5e-3, (measured, period)
    # no damping, no stiffness: the amplitude stays (within 1% over 8 periods)
    assert abs(np.abs(qs[-int(period / dt):]).max() / q0 - 1) < 1e-2
    # the fixed root stays where it was put
    np.testing.assert_allclose(sim.state.root_pos.numpy()[0], [0.0, 0.0, 2.0], atol=1e-6)


# ---- 1b: free fall ---------------------------------------------------------------------------
def sled(friction: float = 1.0, density: float = 3000.0, r: float = 0.04):
    """A rigid "sled": two parallel capsules along x (0.3 m, y = +-0.1), no hinges.

    Density 3000 gives ~1.07 kg per contact sphere: a heavy, well-resolved contact
    (k dt^2 / m = 4e4 / 360^2 / 1.07 = 0.29 at the default dt).
    """
    return body_morphology([dict(geoms=[((0.15, 0.1, 0), (-0.15, 0.1, 0), r), ((0.15, -0.1, 0), (-0.15, -0.1, 0), r)],
                                 friction=friction, density=density)])


@pytest.mark.parametrize("integrator", ["verlet", "euler"])
@pytest.mark.parametrize("conserve_momentum", [True, False])
def test_free_fall(conserve_momentum, integrator):
    """A floating body without hinges dropped from rest at z0 = 10 m with a horizontal speed.

    Position Verlet (``integrator="verlet"``) is exact under a constant force: z_n = z0 - g t^2/2 and
    v_n = -g t. Semi-implicit Euler gives v_n = -g n dt and z_n = z0 - g dt^2 n(n+1)/2 exactly,
    i.e. z0 - g t^2/2 - g t dt/2: an O(dt) lag of g t dt / 2 = 14 mm after 1 s at dt = 1/360 s.
    Asserted: the exact discrete values within float32 round-off (1e-4 m, 1e-4 m/s), hence the
    continuous law within g t dt / 2 + 1e-4 m; x = vx t.

    Rotation: none without the momentum projection. With it, float32 positions near z = 10 m
    (ulp 1e-6 m) give the lever arms about the step's start point a rounding error of m v ulp,
    which the projection answers with a spurious spin of ~1e-3 rad/s (it grows with the speed,
    10 m/s here); bounded here by 5e-3.
    """
    cfg = SimConfig(conserve_momentum=conserve_momentum, integrator=integrator)
    sim = make_sim([sled()], cfg)
    z0, vx = 10.0, 1.0
    set_state(sim, root_pos=[[0.0, 0.0, z0]], root_vel=[[0, 0, 0, vx, 0, 0]])
    steps = 60
    for _ in range(steps):
        sim.step()
    n = steps * cfg.substeps
    dt, t = cfg.dt, steps * cfg.control_dt
    x, y, z = sim.state.root_pos.numpy()[0]
    quat = sim.state.root_rot.numpy()[0].astype(np.float64)
    twist = sim.state.root_vel.numpy()[0].astype(np.float64)
    v = quat_xyzw_to_matrix(quat) @ twist[3:]  # root twist is in root axes
    lag = G * dt * dt * n / 2 if integrator == "euler" else 0.0
    assert abs(z - (z0 - G * t * t / 2 - lag)) < 1e-4
    assert abs(z - (z0 - G * t * t / 2)) < G * t * dt / 2 + 1e-4
    assert abs(v[2] + G * t) < 1e-4 and abs(v[0] - vx) < 1e-4 and abs(v[1]) < 1e-6
    assert abs(x - vx * t) < 1e-4 and abs(y) < 1e-6
    spin_bound = 5e-3 if conserve_momentum else 1e-7
    assert np.linalg.norm(twist[:3]) < spin_bound
    assert 2 * np.arcsin(min(1.0, np.linalg.norm(quat[:3]))) < spin_bound
    assert sim.state.contact_depth.numpy().max() == 0.0


# ---- 1c: resting on a plane ------------------------------------------------------------------
def reference_part(name: str):
    """A reference library part as a free body, lying flat (limbs are turned to lie along x)."""
    part = load_grammar("hexapod").library.parts[name]
    geoms = [(g.start, g.end, g.radius) for g in part.geoms]
    m = body_morphology([dict(geoms=geoms, density=part.density, friction=part.friction)])
    lying = "limb" in name
    rot = [0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4)] if lying else [0.0, 0.0, 0.0, 1.0]
    return m, max(g.radius for g in part.geoms), rot


@pytest.mark.parametrize("body", ["sled", "big_body_link", "small_body_link", "big_limb_link", "small_limb_link"])
def test_resting_on_plane(body):
    """Dropped from 2 mm and settled for 1 s on flat ground at the default settings: penetration
    under 5 mm and the contact forces sum to m g within 1% (and horizontally to under 1% of m g),
    at each of the last 10 control steps. (The lightest parts, 0.19 kg per sphere, are what bound
    the substep count: docs/STABILITY.md.)"""
    if body == "sled":
        m, radius, rot = sled(), 0.04, [0.0, 0.0, 0.0, 1.0]
    else:
        m, radius, rot = reference_part(body)
    sim = make_sim([m], SimConfig())
    set_state(sim, root_pos=[[0.0, 0.0, radius + 0.002]], root_rot=[rot])
    weight = m.total_mass * G
    for step in range(60):
        sim.step()
        if step >= 50:
            f = sim.state.contact_force.numpy()[:, 0].astype(np.float64).sum(0)
            assert sim.state.env_status.numpy()[0] == 0
            assert sim.state.contact_depth.numpy().max() < 5e-3
            assert abs(f[2] / weight - 1) < 1e-2, (step, f, weight)
            assert np.hypot(f[0], f[1]) < 1e-2 * weight


# ---- 1d: sliding versus sticking on a slope --------------------------------------------------
THETA = math.radians(20.0)  # tan = 0.364


def slide(mu: float, seconds: float = 2.0, config: SimConfig | None = None):
    """The sled on a plane tilted by THETA about y (falling along +x), lying along the fall line;
    returns (times [s], displacement along the fall line [m]) per control step, and the config."""
    cfg = config or SimConfig()
    sim = make_sim([sled(friction=mu)], cfg, terrain=slope_bank(THETA))
    normal = np.array([math.sin(THETA), 0.0, math.cos(THETA)])
    down = np.array([math.cos(THETA), 0.0, -math.sin(THETA)])
    start = (0.04 + 0.001) * normal  # capsule axes 1 mm clear of the plane
    set_state(sim, root_pos=[start], root_rot=[[0.0, math.sin(THETA / 2), 0.0, math.cos(THETA / 2)]])
    steps = int(round(seconds / cfg.control_dt))
    s = np.empty(steps)
    for i in range(steps):
        sim.step()
        s[i] = (sim.state.root_pos.numpy()[0].astype(np.float64) - start) @ down
    assert sim.state.env_status.numpy()[0] == 0
    return (np.arange(steps) + 1) * cfg.control_dt, s, cfg


def test_slope_sliding():
    """mu = 0.2 < tan(20 deg): a = g (sin - mu cos) = 1.512 m/s^2 within 5%, fitted over 0.3-2 s
    (after the start, once sliding is well above the slip velocity)."""
    mu = 0.2
    t, s, _ = slide(mu)
    late = t > 0.3
    a = 2 * np.polyfit(t[late], s[late], 2)[0]
    expected = G * (math.sin(THETA) - mu * math.cos(THETA))
    assert abs(a / expected - 1) < 0.05, (a, expected)


def test_slope_sticking():
    """mu = 0.8 > tan(20 deg): the body holds. Friction is a stick-slip anchor spring, so once the
    spring has taken the load (within 0.2 s) the body does not move: under 0.1 mm over the last
    1.5 s, and its sag on the spring is m g sin / (n k_t) (sub-millimetre), far below the 3 m of
    the mu = 0.2 slide."""
    mu = 0.8
    t, s, cfg = slide(mu)
    late = t > 0.5
    assert np.ptp(s[late]) < 1e-4, np.ptp(s[late])
    assert abs(s[-1]) < 5e-3
    slide_distance = 0.5 * G * (math.sin(THETA) - 0.2 * math.cos(THETA)) * 2.0**2
    assert abs(s[-1]) < slide_distance / 500


def test_slope_creep_with_viscous_friction():
    """The velocity-regularised friction (friction_stiffness = 0) creeps at
    v = slip_velocity tan(theta) / mu on the same slope (force balance mu f_n v / v_slip =
    m g sin): within 5%. This is why the engine uses anchors."""
    mu = 0.8
    t, s, cfg = slide(mu, config=SimConfig(friction_stiffness=0.0))
    creep = np.polyfit(t[t > 0.5], s[t > 0.5], 1)[0]
    expected = cfg.slip_velocity * math.tan(THETA) / mu
    assert abs(creep / expected - 1) < 0.05, (creep, expected)

# ---- 1e: impacts and rolling -----------------------------------------------------------------
def per_substep(config: SimConfig | None = None) -> SimConfig:
    """The same dt as ``config`` (default SimConfig), one substep per step, to sample every substep."""
    cfg = config or SimConfig()
    return SimConfig(substeps=1, control_dt=cfg.dt)


@pytest.mark.parametrize("part", ["big_limb_link", "big_body_link"])
def test_drop_is_dead(part):
    """A reference limb capsule (0.95 kg over 4 spheres) and a body part (its 0.4 m capsule and
    cross-bar) dropped flat from 5 cm onto Flat: the coefficient of restitution (the fastest
    upward root speed after first contact over the impact speed) is at most 0.05, at the default
    stiffness and dt. Measured 0.018 and 0.038 (the explicit spring-damper of old: 0.39 and
    0.81). The contact then rests: depth under 5 mm and the forces sum to the weight."""
    m, radius, rot = reference_part(part)
    cfg = per_substep()
    sim = make_sim([m], cfg)
    set_state(sim, root_pos=[[0.0, 0.0, radius + 0.05]], root_rot=[rot])
    impact, rebound, touched = 0.0, 0.0, False
    for _ in range(360):
        sim.step()
        vz = float((quat_xyzw_to_matrix(sim.state.root_rot.numpy()[0]) @ sim.state.root_vel.numpy()[0][3:])[2])
        touched = touched or sim.state.contact_depth.numpy().max() > 0
        if touched:
            rebound = max(rebound, vz)
        else:
            impact = vz
    assert impact < -0.9  # sqrt(2 g 0.05) = 0.99 m/s
    assert rebound / -impact <= 0.05, rebound / -impact
    assert sim.state.contact_depth.numpy().max() < 5e-3
    assert abs(sim.state.contact_force.numpy()[:, 0, 2].sum() / (m.total_mass * G) - 1) < 1e-2


@pytest.mark.parametrize("friction_stiffness", [2.0e4, 0.0])
def test_rolling_capsule_keeps_speed(friction_stiffness):
    """A limb-sized capsule (r = 3.5 cm, axis along y) rolling without slip at 0.5 m/s on Flat
    keeps at least 99% of its speed over 1 s, with stick-slip friction (the spring follows the
    material point at the contact, which is at rest while rolling) and with viscous friction.
    Measured 1.0002 (stick-slip's old anchor at the moving lowest point: 0.50 and falling)."""
    r = 0.035
    m = body_morphology([dict(geoms=[((0.0, -0.1, 0.0), (0.0, 0.1, 0.0), r)], friction=1.5)])
    cfg = SimConfig(friction_stiffness=friction_stiffness)
    sim = make_sim([m], cfg)
    set_state(sim, root_pos=[[0.0, 0.0, r]])
    for _ in range(30):  # settle onto the contact
        sim.step()
    set_state(sim, root_pos=[sim.state.root_pos.numpy()[0]], root_vel=[[0.0, 0.5 / r, 0.0, 0.5, 0.0, 0.0]])
    x0 = float(sim.state.root_pos.numpy()[0][0])
    for _ in range(60):
        sim.step()
    speed = float(np.linalg.norm(sim.state.link_vel.numpy()[0, 0][3:]))
    assert 0.99 <= speed / 0.5 <= 1.01, speed
    assert abs(float(sim.state.root_pos.numpy()[0][0]) - x0 - 0.5) < 0.01
    assert sim.state.contact_depth.numpy().max() > 0  # it rolled on the ground, not above it


def test_standing_robot_holds_on_slope():
    """A sampled hexapod (9 bodies) standing on a 20 degree slope, its stiff passive joints
    holding its pose, mu = 1.5 > tan 20: once settled (1.5 s) its root moves under 0.1 mm over
    the next 2 s. Measured 0.6 um. It is put down square to the slope, 2 cm above it."""
    design = load_grammar("hexapod").sample(seed=2)
    m = with_joint_params(design.morphology, stiffness=300.0, damping=5.0)
    sim = make_sim([m], SimConfig(), terrain=slope_bank(THETA, x_range=(-3.0, 3.0), width=3.0))
    h = m.rest_root_height + 0.02
    tilt = [0.0, math.sin(THETA / 2), 0.0, math.cos(THETA / 2)]
    set_state(sim, root_pos=[[math.sin(THETA) * h, 0.0, math.cos(THETA) * h]], root_rot=[tilt])
    for _ in range(90):
        sim.step()
    start = sim.state.root_pos.numpy()[0].astype(np.float64)
    for _ in range(120):
        sim.step()
    assert sim.state.env_status.numpy()[0] == 0
    assert (sim.state.contact_depth.numpy() > 0).sum() >= 3
    assert abs(float(sim.state.root_rot.numpy()[0][1]) - tilt[1]) < 0.05  # still standing, not toppled
    moved = np.linalg.norm(sim.state.root_pos.numpy()[0] - start)
    assert moved < 1e-4, moved
