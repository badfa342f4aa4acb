"""Our articulated dynamics against Newton's SolverFeatherstone on the same robots (CPU).

The Newton model is built by :mod:`nlimb.engine.newton_bridge` straight from each Morphology
(the builder the benchmark uses on GPU machines without usd-core); where usd-core is installed,
the first test checks that it is the same model Newton's USD importer makes of our
``export_usd`` file. Bodies map one to one (Newton body b = our body b, our link
``body_link[b]``), hinge DOFs in our order.

The runs are contact-free: the robots fall under gravity near the origin and the contact
kernel is never launched, so no force but gravity, joint torques and joint passives acts. Why
near the origin and not "high in the air": at z = 100 m a float32 position has a 7.6e-6 m ulp,
and with dt = 1/7680 s each substep's displacement is only ~1e-4 m, so rounding alone would
make millimetre errors on both sides.

Both sides get the same random actions, held for each 1/60 s control step, as the same torques
(clamp(a, -1, 1) * gear, Newton's ``control.joint_f``). Newton's Featherstone has no velocity
limit, so the designs here have their velocity limits lifted (else our drive cut-off would act
and Newton's would not); every other parameter is as designed: limits with their spring-damper,
passive damping and spring to q = 0, armature.

Measures, per env, from the 30 control-step samples of a 0.5 s run (t = k/60 s):

- ``pos``: max over t and bodies of |x_ours - x_newton| [m], divided by the largest body
  displacement in Newton apart from the common free fall, max |x(t) - x(0) - g t^2 / 2|;
- ``rot``: max body orientation difference [rad] divided by the largest body rotation from
  its initial orientation;
- ``q``: max |q_ours - q_newton| over hinges [rad] divided by the largest hinge excursion.

What agrees and why not everything at 60 Hz x 4: orientations and joint angles agree to ~1e-5
relative even at 4 substeps (our default is 6) (the articulated-body algorithm and Newton's
CRBA/Cholesky give the same accelerations). Body positions differ at first order in dt: Newton
integrates the root's COM with its world twist and a first-order quaternion step, we move the
root's COM with its new world velocity and turn the body with an exact exponential. Both are semi-implicit
Euler, so they converge to the same continuous solution with errors O(dt): ~2e-2 relative at
dt = 1/240 s, falling 4x for every 4x smaller dt. The 1e-3 comparison therefore runs both at
128 substeps (dt = 1/7680 s), and a second test checks that first-order convergence.

Our defaults (implicit joint damping/springs/limits and momentum projection) are a different
first-order scheme from Newton's fully explicit one. With the reference joints' inertia
(armature + link) over damping ~ 5 ms, about one default substep, that difference is large at
dt = 1/240 s (joint angles ~0.4 rad apart after 0.5 s of random torques); the third test checks
that it too vanishes as O(dt).

SolverMuJoCo (mujoco_warp, from the test extra's ``newton[sim]``) is compared with the position
limits lifted; see that test.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

newton = pytest.importorskip("newton")
wp = pytest.importorskip("warp")

from engine_helpers import largest_hexapod  # noqa: E402

from nlimb.engine import newton_bridge as nb  # noqa: E402
from nlimb.engine.model import PaddedSizes, pack_design  # noqa: E402
from nlimb.engine.simulator import SimConfig, Simulator  # noqa: E402
from nlimb.engine.terrain import make_bank  # noqa: E402
from nlimb.grammar import Design, Morphology, load_grammar  # noqa: E402
from nlimb.grammar.morphology import quat_to_matrix  # noqa: E402

wp.config.quiet = True

CONTROL_DT = 1.0 / 60.0
CONTROL_STEPS = 30  # 0.5 s
FINE_SUBSTEPS = 128  # dt = 1/7680 s: where first-order integrator differences are < 1e-3
TOLERANCE = 1e-3
# Body positions at 128 substeps: the two root updates are first-order apart (~1e-3 here).
POSITION_TOLERANCE = 2e-3
GRAVITY = (0.0, 0.0, -9.81)


# ---- designs --------------------------------------------------------------------------------
def _drop_dof(m: Morphology, d: int) -> Morphology:
    keep = np.arange(m.num_dofs) != d
    kw = {f: getattr(m, f) for f in m.__dataclass_fields__}
    for f in kw:
        if f.startswith("dof_"):
            kw[f] = kw[f][keep]
    return Morphology(**kw)


def two_hinge_and_left_handed(m: Morphology) -> Morphology:
    """Exercise Newton's 2-axis D6 and a left-handed 3-axis one: no reference joint is either."""
    m = copy.deepcopy(m)
    spheres = [b for b in range(1, m.num_bodies) if len(m.body_dofs(b)) == 3]
    assert len(spheres) >= 2
    dofs = m.body_dofs(spheres[1])
    m.dof_axis[dofs] = m.dof_axis[[dofs[0], dofs[2], dofs[1]]]  # (x, z, y): left-handed
    return _drop_dof(m, int(m.body_dofs(spheres[0])[2]))  # the first sphere keeps two hinges


def lift_velocity_limits(m: Morphology) -> Morphology:
    m = copy.deepcopy(m)
    m.dof_velocity_limit[:] = 1.0e9  # Featherstone enforces no velocity limit
    return m


@pytest.fixture(scope="module")
def morphologies():
    g = load_grammar("hexapod")
    sampled = {s: g.sample(seed=s).morphology for s in (0, 4, 10, 27)}
    out = {
        "seed0": sampled[0],
        "seed4_hinges_only": sampled[4],
        "seed10_sphere_heavy": sampled[10],  # 7 sphere joints: 21 of its 26 DOFs
        "seed27_2hinge_lefthanded": two_hinge_and_left_handed(sampled[27]),
        "largest_15b_30dof": largest_hexapod(g).morphology,
    }
    big = out["largest_15b_30dof"]
    assert (big.num_bodies, big.num_dofs) == (15, 30)
    sphere_dofs = sum(len(out["seed10_sphere_heavy"].body_dofs(b)) for b in range(1, out["seed10_sphere_heavy"].num_bodies)
                      if len(out["seed10_sphere_heavy"].body_dofs(b)) == 3)
    assert sphere_dofs >= 18
    return {k: lift_velocity_limits(m) for k, m in out.items()}


# ---- initial state and actions, shared by both sides ----------------------------------------
def initial_state(morphs, rng):
    E = len(morphs)
    root_pos = np.tile([0.0, 0.0, 0.5], (E, 1))
    axis = rng.normal(size=(E, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = rng.uniform(0.0, np.pi, E)
    root_rot = np.concatenate([np.sin(angle / 2)[:, None] * axis, np.cos(angle / 2)[:, None]], axis=1)
    root_vel = rng.normal(scale=0.5, size=(E, 6))  # (omega, v of the root origin), root axes
    q = [0.5 * rng.uniform(m.dof_lower, m.dof_upper) for m in morphs]
    qd = [rng.normal(scale=1.0, size=m.num_dofs) for m in morphs]
    return root_pos, root_rot, root_vel, q, qd


def random_actions(morphs, rng):
    D = max(m.num_dofs for m in morphs)
    return rng.uniform(-1.0, 1.0, (CONTROL_STEPS, len(morphs), D)).astype(np.float32)


@pytest.fixture(scope="module")
def scenario(morphologies):
    names = list(morphologies)
    morphs = [morphologies[k] for k in names]
    rng = np.random.default_rng(2024)
    return names, morphs, initial_state(morphs, rng), random_actions(morphs, rng)


# ---- the two simulators ---------------------------------------------------------------------
def run_ours(morphs, init, actions, substeps, *, implicit_joints, conserve_momentum):
    """Body world positions (T, E, B, 3), quaternions (T, E, B, 4), joint angles per env (T, D)."""
    cfg = SimConfig(control_dt=CONTROL_DT, substeps=substeps, gravity=GRAVITY,
                    implicit_joints=implicit_joints, conserve_momentum=conserve_momentum)
    E = len(morphs)
    sizes = PaddedSizes.for_designs(morphs)
    sim = Simulator(sizes, E, make_bank("flat", 1), config=cfg, device="cpu")
    sim.set_designs(np.arange(E), [Design(m) for m in morphs])
    root_pos, root_rot, root_vel, q, qd = init
    jq = np.zeros((sizes.links, E), np.float32)
    jqd = np.zeros((sizes.links, E), np.float32)
    for e, m in enumerate(morphs):
        jq[1 : m.num_dofs + 1, e] = q[e]
        jqd[1 : m.num_dofs + 1, e] = qd[e]
    sim.state.root_pos.assign(root_pos.astype(np.float32))
    sim.state.root_rot.assign(root_rot.astype(np.float32))
    sim.state.root_vel.assign(root_vel.astype(np.float32))
    sim.state.joint_q.assign(jq)
    sim.state.joint_qd.assign(jqd)
    links = [pack_design(m).arrays["body_link"] for m in morphs]

    def sample():
        lp, lr, q_now = sim.state.link_pos.numpy(), sim.state.link_rot.numpy(), sim.state.joint_q.numpy()
        return ([lp[links[e], e].copy() for e in range(E)], [lr[links[e], e].copy() for e in range(E)],
                [q_now[1 : m.num_dofs + 1, e].copy() for e, m in enumerate(morphs)])

    sim.forward_kinematics()
    out = [sample()]
    for a in actions:
        sim.state.actions.assign(a)
        for _ in range(substeps):
            sim.dynamics(cfg.dt)  # contact-free: the contact kernel never runs, its forces stay 0
        assert not sim.state.env_status.numpy().any(), "our simulator flagged an explosion"
        out.append(sample())
    return out


def build_newton(morphs, limit_ke, limit_kd):
    builder = newton.ModelBuilder(up_axis=newton.Axis.Z, gravity=GRAVITY)
    for e, m in enumerate(morphs):
        nb.add_design(builder, m, limit_ke=limit_ke, limit_kd=limit_kd, shapes=False, label=f"env{e}")
    return builder.finalize(device="cpu")


def run_newton(morphs, init, actions, substeps, solver_cls=None):
    cfg = SimConfig()
    model = build_newton(morphs, cfg.limit_stiffness, cfg.limit_damping)
    solver = (solver_cls or newton.solvers.SolverFeatherstone)(model)
    s0, s1 = model.state(), model.state()
    control = model.control()
    root_q, root_qd, hinge_q, hinge_qd = nb.dof_maps(model, [m.num_dofs for m in morphs])
    root_pos, root_rot, root_vel, q, qd = init
    joint_q, joint_qd = model.joint_q.numpy().copy(), model.joint_qd.numpy().copy()
    for e, m in enumerate(morphs):
        joint_q[root_q[e] : root_q[e] + 7] = [*root_pos[e], *root_rot[e]]
        joint_qd[root_qd[e] : root_qd[e] + 6] = nb.root_qd_to_newton(quat_to_matrix(root_rot[e]), m.body_com[0], root_vel[e])
        joint_q[hinge_q[e]] = q[e]
        joint_qd[hinge_qd[e]] = qd[e]
    s0.joint_q.assign(joint_q)
    s0.joint_qd.assign(joint_qd)
    newton.eval_fk(model, s0.joint_q, s0.joint_qd, s0)
    start = np.cumsum([0] + [m.num_bodies for m in morphs])

    def sample(s):
        bq, jq_now = s.body_q.numpy(), s.joint_q.numpy()
        return ([bq[start[e] : start[e + 1], :3].copy() for e in range(len(morphs))],
                [bq[start[e] : start[e + 1], 3:].copy() for e in range(len(morphs))],
                [jq_now[hinge_q[e]].copy() for e in range(len(morphs))])

    out = [sample(s0)]
    dt = CONTROL_DT / substeps
    joint_f = np.zeros(model.joint_dof_count, np.float32)
    for a in actions:
        for e, m in enumerate(morphs):
            joint_f[hinge_qd[e]] = np.clip(a[e, : m.num_dofs], -1.0, 1.0) * m.dof_gear
        control.joint_f.assign(joint_f)
        for _ in range(substeps):
            solver.step(s0, s1, control, None, dt)
            s0, s1 = s1, s0
        assert np.all(np.isfinite(s0.joint_q.numpy())), "Newton diverged"
        out.append(sample(s0))
    return out


# ---- measures -------------------------------------------------------------------------------
def quat_angle(a, b):
    """Rotation angle [rad] between quaternions (x, y, z, w), robust near zero."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    w = np.sum(a * b, axis=-1)
    v = a[..., 3:4] * b[..., :3] - b[..., 3:4] * a[..., :3] - np.cross(a[..., :3], b[..., :3])
    return 2.0 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(w))


def compare(ours, theirs):
    """Per env: dict of absolute and relative pos / rot / q errors (see the module docstring)."""
    g = np.asarray(GRAVITY)
    E = len(ours[0][0])
    res = []
    for e in range(E):
        err = dict(pos=0.0, rot=0.0, q=0.0)
        scale = dict(pos=0.0, rot=0.0, q=0.0)
        x0, r0, q0 = theirs[0][0][e], theirs[0][1][e], theirs[0][2][e]
        for k, ((xo, ro, qo), (xn, rn, qn)) in enumerate(zip(ours, theirs)):
            t = k * CONTROL_DT
            err["pos"] = max(err["pos"], np.linalg.norm(xo[e] - xn[e], axis=1).max())
            err["rot"] = max(err["rot"], quat_angle(ro[e], rn[e]).max())
            err["q"] = max(err["q"], np.abs(qo[e] - qn[e]).max(initial=0.0))
            scale["pos"] = max(scale["pos"], np.linalg.norm(xn[e] - x0 - 0.5 * g * t * t, axis=1).max())
            scale["rot"] = max(scale["rot"], quat_angle(r0, rn[e]).max())
            scale["q"] = max(scale["q"], np.abs(qn[e] - q0).max(initial=0.0))
        res.append({**{f"{k}_abs": v for k, v in err.items()}, **{k: err[k] / scale[k] for k in err},
                    **{f"{k}_scale": v for k, v in scale.items()}})
    return res


def report(title, names, rows):
    print(f"\n{title}")
    print(f"  {'design':28s} {'pos rel':>9s} {'rot rel':>9s} {'q rel':>9s} {'pos [m]':>9s} {'rot [rad]':>9s} {'q [rad]':>9s}")
    for n, r in zip(names, rows):
        print(f"  {n:28s} {r['pos']:9.2e} {r['rot']:9.2e} {r['q']:9.2e} {r['pos_abs']:9.2e} {r['rot_abs']:9.2e} {r['q_abs']:9.2e}")


@pytest.fixture(scope="module")
def newton_runs(scenario):
    """Newton Featherstone trajectories by substep count, each computed once (they dominate the run time)."""
    _, morphs, init, actions = scenario
    cache = {}

    def get(substeps):
        if substeps not in cache:
            cache[substeps] = run_newton(morphs, init, actions, substeps)
        return cache[substeps]

    return get


# ---- tests ----------------------------------------------------------------------------------
def test_builder_is_the_usd_import(morphologies, tmp_path):
    """The ModelBuilder model is physically the one Newton's importer makes of our USD file."""
    pytest.importorskip("pxr")
    from pxr import Usd

    from nlimb.engine import export_usd

    rng = np.random.default_rng(5)
    for name, m in morphologies.items():
        if name.startswith("seed27"):
            continue  # a 2-hinge joint's USD frame is another test's business (test_usd.py)
        path = export_usd(m, tmp_path / f"{name}.usda", damping="passive")
        b = newton.ModelBuilder()
        b.add_usd(str(path), schema_resolvers=[newton.usd.SchemaResolverNewton(), newton.usd.SchemaResolverMjc()])
        usd = b.finalize(device="cpu")
        ours = build_newton([m], SimConfig().limit_stiffness, SimConfig().limit_damping)
        stage = Usd.Stage.Open(str(path))
        to_ours = np.array([stage.GetPrimAtPath(lbl).GetAttribute("nlimb:bodyIndex").Get() for lbl in usd.body_label])
        for field in ("body_mass", "body_com", "body_inertia"):
            np.testing.assert_allclose(getattr(usd, field).numpy(), getattr(ours, field).numpy()[to_ours], atol=1e-6, err_msg=field)
        # Per DOF, in our order on both sides (USD joints are matched by their child body).
        child, qd_start = usd.joint_child.numpy(), usd.joint_qd_start.numpy()
        usd_dof = np.zeros(m.num_dofs, int)
        for j in range(usd.joint_count):
            b_ours = to_ours[child[j]]
            if b_ours > 0:
                usd_dof[m.body_dofs(b_ours)] = qd_start[j] + np.arange(len(m.body_dofs(b_ours)))
        _, _, _, hinge_qd = nb.dof_maps(ours, [m.num_dofs])
        for field in ("joint_limit_lower", "joint_limit_upper", "joint_armature", "joint_damping", "joint_stiffness",
                      "joint_effort_limit", "joint_velocity_limit", "joint_target_ke", "joint_target_kd"):
            a, c = getattr(usd, field).numpy()[usd_dof], getattr(ours, field).numpy()[hinge_qd[0]]
            np.testing.assert_allclose(a, c, rtol=2e-5, atol=1e-6, err_msg=field)
        # Same kinematics: random angles within the limits give the same body poses.
        q = rng.uniform(m.dof_lower, m.dof_upper)
        poses = []
        for model, dof_q in ((usd, None), (ours, hinge_qd[0] + 1)):
            joint_q = model.joint_q.numpy().copy()
            free = int(np.flatnonzero(model.joint_type.numpy() == newton.JointType.FREE)[0])
            start = model.joint_q_start.numpy()[free]
            joint_q[start : start + 7] = [0.1, 0.2, 0.7, 0, 0, 0, 1]
            if dof_q is None:  # USD model: coordinates = DOFs shifted by the free joint's extra quaternion slot
                joint_q[usd_dof + 1] = q
            else:
                joint_q[dof_q] = q
            state = model.state()
            newton.eval_fk(model, wp.array(joint_q, dtype=float, device="cpu"), model.joint_qd, state)
            poses.append(state.body_q.numpy())
        usd_q, ours_q = poses
        np.testing.assert_allclose(usd_q[:, :3], ours_q[to_ours, :3], atol=1e-5)
        assert quat_angle(usd_q[:, 3:], ours_q[to_ours, 3:]).max() < 1e-5


@pytest.mark.slow
def test_explicit_matches_featherstone(scenario, newton_runs):
    """Same model, same torques, same dt (1/7680 s): orientations and joint angles within 1e-3,
    body positions within 2e-3 (measured up to 1.04e-3)."""
    names, morphs, init, actions = scenario
    ours = run_ours(morphs, init, actions, FINE_SUBSTEPS, implicit_joints=False, conserve_momentum=False)
    rows = compare(ours, newton_runs(FINE_SUBSTEPS))
    report(f"explicit joints, no projection, both at {FINE_SUBSTEPS} substeps (dt = 1/{60 * FINE_SUBSTEPS} s)", names, rows)
    for n, r in zip(names, rows):
        assert r["pos"] < POSITION_TOLERANCE and r["rot"] < TOLERANCE and r["q"] < TOLERANCE, (n, r)
        assert r["pos_scale"] > 0.1 and r["rot_scale"] > 0.3 and r["q_scale"] > 0.5, (n, r)  # the robots really move


def test_explicit_converges_at_first_order(scenario, newton_runs):
    """At our default dt orientations and angles already agree; positions differ O(dt): ~32x less at dt/32."""
    names, morphs, init, actions = scenario
    coarse = SimConfig().substeps
    rows = compare(run_ours(morphs, init, actions, coarse, implicit_joints=False, conserve_momentum=False), newton_runs(coarse))
    report(f"explicit joints, no projection, both at {coarse} substeps (dt = 1/{60 * coarse} s)", names, rows)
    fine = compare(run_ours(morphs, init, actions, FINE_SUBSTEPS, implicit_joints=False, conserve_momentum=False),
                   newton_runs(FINE_SUBSTEPS))
    ratio = FINE_SUBSTEPS / coarse
    for n, r, f in zip(names, rows, fine):
        assert r["rot"] < TOLERANCE and r["q"] < TOLERANCE, (n, r)
        assert r["pos"] < 0.1, (n, r)
        assert r["pos_abs"] / f["pos_abs"] > ratio / 4, (n, r["pos_abs"], f["pos_abs"])  # first order: ~ratio


@pytest.mark.slow
def test_default_settings_converge_to_newton(scenario, newton_runs):
    """Implicit joints + momentum projection (our defaults) vs Newton at the same dt: the gap is O(dt).

    Compared at equal dt because each scheme's own O(dt) error in the joint angles (~3e-3 rad
    at 128 substeps, the same in both explicit schemes) would floor a comparison against one
    fine Newton run.
    """
    names, morphs, init, actions = scenario
    counts = (4, 16, 64)
    errs = {}
    for n in counts:
        errs[n] = compare(run_ours(morphs, init, actions, n, implicit_joints=True, conserve_momentum=True), newton_runs(n))
        report(f"our defaults vs Newton Featherstone, both at {n} substeps (dt = 1/{60 * n} s)", names, errs[n])
    for e, name in enumerate(names):
        for key in ("pos", "rot", "q"):
            seq = [errs[n][e][key] for n in counts]
            assert seq[0] / seq[1] > 2.5 and seq[1] / seq[2] > 2.5, (name, key, seq)  # first order: 4x per 4x
        assert max(errs[64][e][k] for k in ("pos", "rot", "q")) < 2e-2, (name, errs[64][e])


def lift_position_limits(m: Morphology) -> Morphology:
    m = copy.deepcopy(m)
    m.dof_lower[:], m.dof_upper[:] = -50.0, 50.0  # never reached in 0.5 s
    return m


@pytest.mark.slow
def test_mujoco_solver(morphologies):
    """Ours against Newton's SolverMuJoCo (mujoco_warp), with the hinges' position limits lifted:
    MuJoCo's limits are soft constraints (solref/solimp), another model than our spring-damper,
    and would differ by ~0.2 rad once a limit is hit. Everything else is in play: the free root,
    gravity, torques, passive damping and spring, armature.

    MuJoCo's implicitfast integrator treats joint damping implicitly, as our default does, so
    joint angles and orientations agree closely at every dt (their small gap grows with the step
    count rather than shrinking with dt: a float32-level difference per step). Body positions
    differ at first order in dt, as against Featherstone (module docstring): halving dt halves it.
    """
    pytest.importorskip("mujoco_warp", reason="mujoco_warp is not installed (pip install 'newton[sim]')")
    names = list(morphologies)
    morphs = [lift_position_limits(morphologies[k]) for k in names]
    rng = np.random.default_rng(2024)
    init, actions = initial_state(morphs, rng), random_actions(morphs, rng)
    rows = {}
    for n in (16, 64):
        theirs = run_newton(morphs, init, actions, n, solver_cls=newton.solvers.SolverMuJoCo)
        rows[n] = compare(run_ours(morphs, init, actions, n, implicit_joints=True, conserve_momentum=False), theirs)
        report(f"ours (implicit joints) vs SolverMuJoCo, both at {n} substeps, position limits lifted", names, rows[n])
    for e, name in enumerate(names):
        for n in rows:
            assert rows[n][e]["q"] < 1e-3 and rows[n][e]["rot"] < 3e-3, (name, n, rows[n][e])
        assert rows[16][e]["pos"] / rows[64][e]["pos"] > 2.5 and rows[64][e]["pos"] < 4e-2, (name, rows[16][e], rows[64][e])
