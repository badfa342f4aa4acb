"""USD export: UsdPhysics schema checks, and Newton's importer reading back the same robot.

Newton is matched to our morphology by path (body prims carry ``nlimb:bodyIndex``, joints
``nlimb:dofIndex``), never by relying on both orders coinciding.
"""


import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
newton = pytest.importorskip("newton")
wp = pytest.importorskip("warp")

from engine_helpers import largest_hexapod  # noqa: E402
from pxr import Usd, UsdGeom, UsdPhysics  # noqa: E402

from nlimb.engine import export_usd  # noqa: E402
from nlimb.engine.usd import ROBOT_PATH, build_stage  # noqa: E402
from nlimb.grammar import load_grammar  # noqa: E402
from nlimb.grammar.morphology import quat_to_matrix  # noqa: E402

SEEDS = (0, 1, 2, 3, 4, 5)


@pytest.fixture(scope="module")
def grammar():
    return load_grammar("hexapod")


@pytest.fixture(scope="module")
def designs(grammar):
    out = [grammar.sample(seed=s) for s in SEEDS] + [largest_hexapod(grammar)]
    big = out[-1].morphology
    assert (big.num_bodies, big.num_dofs) == (15, 30)
    return out


def load_newton(path, **kwargs):
    """The exact import the engine's cross-checks use."""
    builder = newton.ModelBuilder()
    builder.add_usd(str(path), **kwargs)
    return builder.finalize(device="cpu")


def newton_to_ours(model, path):
    """Newton body index -> our body index, read from the prims Newton names its bodies after."""
    stage = Usd.Stage.Open(str(path))
    return np.array([stage.GetPrimAtPath(label).GetAttribute("nlimb:bodyIndex").Get() for label in model.body_label])


def hinge_joints(model, body_map, m):
    """(Newton joint, our DOFs, Newton's DOFs of them in our hinge order) for each jointed body."""
    child, qd_start = model.joint_child.numpy(), model.joint_qd_start.numpy()
    for j in range(model.joint_count):
        b = body_map[child[j]]
        if b != 0:
            ours = m.body_dofs(b)
            yield j, ours, qd_start[j] + np.arange(len(ours))


def rot(axis, angle):
    axis = np.asarray(axis, float)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def our_fk(m, root_pos, q):
    """Body world poses with our serial-hinge convention: R_child = R_parent R_mount R(a0,q0) R(a1,q1)..."""
    pos = np.zeros((m.num_bodies, 3))
    rots = np.zeros((m.num_bodies, 3, 3))
    pos[0], rots[0] = root_pos, np.eye(3)
    for b in range(1, m.num_bodies):
        p = m.body_parent[b]
        r = quat_to_matrix(m.body_joint_quat[b])
        for d in m.body_dofs(b):
            r = r @ rot(m.dof_axis[d], q[d])
        pos[b] = pos[p] + rots[p] @ m.body_joint_pos[b]
        rots[b] = rots[p] @ r
    return pos, rots


def tf_rot(tf):
    return quat_to_matrix(np.asarray(tf[3:7], float))


@pytest.fixture(scope="module")
def exported(designs, tmp_path_factory):
    """(design, path, Newton model, Newton->ours body map) for every design; one as binary crate."""
    root = tmp_path_factory.mktemp("usd")
    out = []
    for i, d in enumerate(designs):
        path = root / f"design_{i}.{'usdc' if i == 1 else 'usda'}"
        assert export_usd(d, path) == path
        model = load_newton(path)
        out.append((d, path, model, newton_to_ours(model, path)))
    return out


# ---- UsdPhysics schema checks ---------------------------------------------------------------
def test_stage_schema(designs, tmp_path):
    d = designs[-1]
    m = d.morphology
    path = export_usd(d, tmp_path / "robot.usda")
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdPhysics.GetStageKilogramsPerUnit(stage) == 1.0
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert stage.GetDefaultPrim().GetPath() == "/World"
    robot = stage.GetPrimAtPath(ROBOT_PATH)
    assert robot.HasAPI(UsdPhysics.ArticulationRootAPI)
    assert robot.GetAttribute("nlimb:designId").Get() == d.id
    assert len([p for p in stage.Traverse() if p.IsA(UsdPhysics.Scene)]) == 1

    bodies = [p for p in stage.Traverse() if p.HasAPI(UsdPhysics.RigidBodyAPI)]
    assert sorted(p.GetAttribute("nlimb:bodyIndex").Get() for p in bodies) == list(range(m.num_bodies))
    pos, rots = m.rest_transforms()
    cache = UsdGeom.XformCache()
    for p in bodies:
        b = p.GetAttribute("nlimb:bodyIndex").Get()
        assert p.HasAPI(UsdPhysics.MassAPI)
        mass = UsdPhysics.MassAPI(p)
        assert mass.GetMassAttr().Get() == pytest.approx(m.body_mass[b], rel=1e-6)
        np.testing.assert_allclose(mass.GetCenterOfMassAttr().Get(), m.body_com[b], atol=1e-6)
        pa = mass.GetPrincipalAxesAttr().Get()
        axes = quat_to_matrix([*pa.GetImaginary(), pa.GetReal()])
        assert np.linalg.det(axes) == pytest.approx(1.0, abs=1e-5)  # a proper rotation
        diag = np.array(mass.GetDiagonalInertiaAttr().Get())
        np.testing.assert_allclose(axes @ np.diag(diag) @ axes.T, m.body_inertia[b], atol=1e-6)
        world = np.array(cache.GetLocalToWorldTransform(p)).T  # Gf matrices are row-vector
        np.testing.assert_allclose(world[:3, 3], pos[b] + [0, 0, m.rest_root_height], atol=1e-9)
        np.testing.assert_allclose(world[:3, :3], rots[b], atol=1e-9)

    capsules = [p for p in stage.Traverse() if p.IsA(UsdGeom.Capsule)]
    assert len(capsules) == m.num_geoms
    for p in capsules:
        assert p.HasAPI(UsdPhysics.CollisionAPI)
        g = int(p.GetName().split("_")[-1])
        cap = UsdGeom.Capsule(p)
        assert cap.GetHeightAttr().Get() == pytest.approx(np.linalg.norm(m.geom_to[g] - m.geom_from[g]))
        assert cap.GetRadiusAttr().Get() == pytest.approx(m.geom_radius[g])
        local = np.array(UsdGeom.Xformable(p).GetLocalTransformation()).T
        ends = [local[:3, :3] @ [0, 0, s * cap.GetHeightAttr().Get() / 2] + local[:3, 3] for s in (-1, 1)]
        np.testing.assert_allclose(ends, [m.geom_from[g], m.geom_to[g]], atol=1e-9)
        mat = pxr.UsdShade.MaterialBindingAPI(p).ComputeBoundMaterial("physics")[0]
        friction = UsdPhysics.MaterialAPI(mat.GetPrim()).GetDynamicFrictionAttr().Get()
        assert friction == pytest.approx(m.geom_friction[g])

    joints = [p for p in stage.Traverse() if p.IsA(UsdPhysics.Joint)]
    assert len(joints) == m.num_joints
    children = {str(UsdPhysics.Joint(j).GetBody1Rel().GetTargets()[0]) for j in joints}
    root = next(str(p.GetPath()) for p in bodies if p.GetAttribute("nlimb:bodyIndex").Get() == 0)
    assert root not in children  # the root is floating: no joint to the world
    assert all(UsdPhysics.Joint(j).GetBody0Rel().GetTargets() for j in joints)
    for j in joints:
        dofs = list(j.GetAttribute("nlimb:dofIndex").Get())
        kind = UsdPhysics.RevoluteJoint if len(dofs) == 1 else UsdPhysics.Joint
        assert j.IsA(kind) and (len(dofs) == 1) == j.IsA(UsdPhysics.RevoluteJoint)
        assert list(j.GetAttribute("nlimb:dofSign").Get()) == [1] * len(dofs)  # reference triples are right-handed
        np.testing.assert_allclose(j.GetAttribute("nlimb:stiffness").Get(), m.dof_stiffness[dofs])


def test_extensions_and_atomic_write(designs, tmp_path):
    d = designs[0]
    for name in ("a.usda", "b.usd", "c.usdc"):
        path = export_usd(d, tmp_path / name)
        stage = Usd.Stage.Open(str(path))
        assert stage.GetDefaultPrim().GetPath() == "/World"
        assert (path.read_bytes()[:8] == b"PXR-USDC") == (path.suffix != ".usda")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.usda", "b.usd", "c.usdc"]  # no temp files left
    with pytest.raises(ValueError, match="extension"):
        export_usd(d, tmp_path / "robot.obj")
    # The stage is a plain function of the design.
    assert build_stage(d).GetRootLayer().ExportToString() == build_stage(d).GetRootLayer().ExportToString()


# ---- Newton reads the same robot ------------------------------------------------------------
def test_newton_counts_and_mass(exported):
    for d, _, model, body_map in exported:
        m = d.morphology
        assert model.body_count == m.num_bodies
        assert model.joint_count == m.num_bodies  # one per non-root body + the root's free joint
        assert model.joint_dof_count == m.num_dofs + 6
        assert sorted(body_map) == list(range(m.num_bodies))
        mass = model.body_mass.numpy()
        assert mass.sum() == pytest.approx(m.total_mass, rel=1e-4)
        np.testing.assert_allclose(mass, m.body_mass[body_map], rtol=1e-5)
        np.testing.assert_allclose(model.body_com.numpy(), m.body_com[body_map], atol=1e-6)
        np.testing.assert_allclose(model.body_inertia.numpy(), m.body_inertia[body_map], atol=1e-6)
        assert model.shape_count == m.num_geoms


def test_newton_joints_dof_by_dof(exported):
    for d, _, model, body_map in exported:
        m = d.morphology
        jtype, child = model.joint_type.numpy(), model.joint_child.numpy()
        parent, qd_start = model.joint_parent.numpy(), model.joint_qd_start.numpy()
        axis, X_p, X_c = model.joint_axis.numpy(), model.joint_X_p.numpy(), model.joint_X_c.numpy()
        lower, upper = model.joint_limit_lower.numpy(), model.joint_limit_upper.numpy()
        arrays = {k: getattr(model, f"joint_{k}").numpy() for k in ("effort_limit", "armature", "velocity_limit", "target_kd", "damping")}
        seen = []
        for j in range(model.joint_count):
            b = body_map[child[j]]
            n = (qd_start[j + 1] if j + 1 < model.joint_count else model.joint_dof_count) - qd_start[j]
            if b == 0:
                assert jtype[j] == newton.JointType.FREE and parent[j] == -1 and n == 6
                continue
            ours = m.body_dofs(b)
            seen.extend(ours)
            assert body_map[parent[j]] == m.body_parent[b]
            assert jtype[j] == (newton.JointType.REVOLUTE if len(ours) == 1 else newton.JointType.D6)
            assert n == len(ours)
            theirs = qd_start[j] + np.arange(n)  # Newton's DOFs of this joint, in our hinge order
            np.testing.assert_allclose(lower[theirs], m.dof_lower[ours], atol=1e-6)
            np.testing.assert_allclose(upper[theirs], m.dof_upper[ours], atol=1e-6)
            np.testing.assert_allclose(arrays["effort_limit"][theirs], m.dof_gear[ours], rtol=1e-6)
            np.testing.assert_allclose(arrays["armature"][theirs], m.dof_armature[ours], rtol=1e-6)
            np.testing.assert_allclose(arrays["velocity_limit"][theirs], m.dof_velocity_limit[ours], rtol=1e-6)
            np.testing.assert_allclose(arrays["target_kd"][theirs], m.dof_damping[ours], rtol=1e-5)  # damping="drive"
            np.testing.assert_allclose(arrays["damping"][theirs], 0.0)
            # Axes at rest, in the parent body frame: Newton's joint-frame axis vs R_mount a_k.
            mount = quat_to_matrix(m.body_joint_quat[b])
            np.testing.assert_allclose(axis[theirs] @ tf_rot(X_p[j]).T, m.dof_axis[ours] @ mount.T, atol=1e-6)
            # The child frame is the mount frame: X_p * inv(X_c) = mount transform.
            rel = tf_rot(X_p[j]) @ tf_rot(X_c[j]).T
            np.testing.assert_allclose(rel, mount, atol=1e-6)
            np.testing.assert_allclose(X_p[j][:3] - rel @ X_c[j][:3], m.body_joint_pos[b], atol=1e-6)
        assert sorted(seen) == list(range(m.num_dofs))


def test_newton_fk_matches_serial_hinges(exported):
    """Random joint angles within limits: Newton's FK equals ours, so the D6 composition order matches."""
    rng = np.random.default_rng(7)
    for d, _, model, body_map in exported:
        m = d.morphology
        q_ours = rng.uniform(m.dof_lower, m.dof_upper)
        root_pos = np.array([0.3, -0.2, m.rest_root_height])
        joint_q = model.joint_q.numpy().copy()
        q_start, child = model.joint_q_start.numpy(), model.joint_child.numpy()
        for j in range(model.joint_count):
            b = body_map[child[j]]
            if b == 0:
                joint_q[q_start[j] : q_start[j] + 7] = [*root_pos, 0, 0, 0, 1]
            else:
                ours = m.body_dofs(b)
                joint_q[q_start[j] : q_start[j] + len(ours)] = q_ours[ours]
        state = model.state()
        newton.eval_fk(model, wp.array(joint_q, dtype=float, device="cpu"), model.joint_qd, state)
        body_q = state.body_q.numpy()
        pos, rots = our_fk(m, root_pos, q_ours)
        np.testing.assert_allclose(body_q[:, :3], pos[body_map], atol=1e-5)
        for i, b in enumerate(body_map):
            np.testing.assert_allclose(tf_rot(body_q[i]), rots[b], atol=1e-5)
        # And back: Newton's IK (Euler decomposition for D6) recovers our angles within the limits.
        q_back = wp.zeros_like(model.joint_q)
        newton.eval_ik(model, state, q_back, wp.zeros_like(model.joint_qd))
        np.testing.assert_allclose(q_back.numpy(), joint_q, atol=1e-4)


def test_newton_rest_pose_and_colliders(exported):
    d, _, model, body_map = exported[-1]
    m = d.morphology
    pos, rots = m.rest_transforms()
    body_q = model.body_q.numpy()
    np.testing.assert_allclose(body_q[:, :3], pos[body_map] + [0, 0, m.rest_root_height], atol=1e-6)
    for i, b in enumerate(body_map):
        np.testing.assert_allclose(tf_rot(body_q[i]), rots[b], atol=1e-6)
    shape_body, shape_tf = model.shape_body.numpy(), model.shape_transform.numpy()
    scale, mu = model.shape_scale.numpy(), model.shape_material_mu.numpy()
    assert np.all(model.shape_type.numpy() == newton.GeoType.CAPSULE)
    ends = {}
    for s in range(model.shape_count):
        b = body_map[shape_body[s]]
        radius, half = scale[s][0], scale[s][1]
        a, c = (tf_rot(shape_tf[s]) @ [0, 0, k * half] + shape_tf[s][:3] for k in (-1, 1))
        ends.setdefault(b, []).append((round(float(radius), 6), np.round(np.concatenate([a, c]), 5).tolist()))
        assert mu[s] == pytest.approx(1.5)
    for b in range(m.num_bodies):
        geoms = np.flatnonzero(m.geom_body == b)
        want = sorted((round(float(m.geom_radius[g]), 6), np.round(np.concatenate([m.geom_from[g], m.geom_to[g]]), 5).tolist()) for g in geoms)
        assert sorted(ends[b]) == want


def test_passive_damping_and_mujoco_stiffness(designs, tmp_path):
    """damping="passive" moves damping to Newton's joint_damping; mjc:stiffness is the spring."""
    d = designs[-1]
    m = d.morphology
    path = export_usd(d, tmp_path / "passive.usda", damping="passive")
    resolvers = [newton.usd.SchemaResolverNewton(), newton.usd.SchemaResolverMjc()]
    model = load_newton(path, schema_resolvers=resolvers)
    body_map = newton_to_ours(model, path)
    damping, target_kd = model.joint_damping.numpy(), model.joint_target_kd.numpy()
    stiffness = model.joint_stiffness.numpy()
    for _, ours, theirs in hinge_joints(model, body_map, m):
        np.testing.assert_allclose(damping[theirs], m.dof_damping[ours], rtol=1e-5)
        np.testing.assert_allclose(target_kd[theirs], 0.0)
        np.testing.assert_allclose(stiffness[theirs], m.dof_stiffness[ours], rtol=1e-6)
    with pytest.raises(ValueError, match="damping"):
        build_stage(d, damping="both")


def test_left_handed_hinge_triple_flips_one_coordinate(designs, tmp_path):
    """A library joint with hinges (x, z, y) is left-handed: the D6 negates its third coordinate."""
    import copy

    d = designs[-1]
    m = copy.deepcopy(d.morphology)
    b = next(b for b in range(1, m.num_bodies) if len(m.body_dofs(b)) == 3)
    dofs = m.body_dofs(b)
    m.dof_axis[dofs] = [m.dof_axis[dofs[0]], m.dof_axis[dofs[2]], m.dof_axis[dofs[1]]]
    m.dof_lower[dofs[2]], m.dof_upper[dofs[2]] = -0.3, 0.7
    path = tmp_path / "left.usda"
    export_usd(m, path)
    stage = Usd.Stage.Open(str(path))
    joint = next(p for p in stage.Traverse() if p.IsA(UsdPhysics.Joint) and list(p.GetAttribute("nlimb:dofIndex").Get() or []) == list(dofs))
    assert list(joint.GetAttribute("nlimb:dofSign").Get()) == [1, 1, -1]
    model = load_newton(path)
    body_map = newton_to_ours(model, path)
    j = int(np.flatnonzero(body_map[model.joint_child.numpy()] == b)[0])
    k = model.joint_qd_start.numpy()[j] + 2
    assert model.joint_limit_lower.numpy()[k] == pytest.approx(-0.7, abs=1e-6)
    assert model.joint_limit_upper.numpy()[k] == pytest.approx(0.3, abs=1e-6)
    # With the sign applied, Newton's FK still equals ours.
    rng = np.random.default_rng(3)
    q_ours = rng.uniform(m.dof_lower, m.dof_upper)
    joint_q = model.joint_q.numpy().copy()
    q_start, child = model.joint_q_start.numpy(), model.joint_child.numpy()
    for jj in range(model.joint_count):
        bb = body_map[child[jj]]
        if bb == 0:
            joint_q[q_start[jj] : q_start[jj] + 7] = [0, 0, 1, 0, 0, 0, 1]
            continue
        ours = m.body_dofs(bb)
        sign = np.array([1, 1, -1]) if bb == b else np.ones(len(ours))
        joint_q[q_start[jj] : q_start[jj] + len(ours)] = sign * q_ours[ours]
    state = model.state()
    newton.eval_fk(model, wp.array(joint_q, dtype=float, device="cpu"), model.joint_qd, state)
    pos, rots = our_fk(m, np.array([0, 0, 1.0]), q_ours)
    body_q = state.body_q.numpy()
    np.testing.assert_allclose(body_q[:, :3], pos[body_map], atol=1e-5)
    for i, bb in enumerate(body_map):
        np.testing.assert_allclose(tf_rot(body_q[i]), rots[bb], atol=1e-5)


def test_non_orthogonal_multi_hinge_is_refused(designs):
    import copy

    m = copy.deepcopy(designs[-1].morphology)
    b = next(b for b in range(1, m.num_bodies) if len(m.body_dofs(b)) == 3)
    dofs = m.body_dofs(b)
    tilted = m.dof_axis[dofs[0]] + m.dof_axis[dofs[1]]
    m.dof_axis[dofs[1]] = tilted / np.linalg.norm(tilted)
    with pytest.raises(ValueError, match="orthogonal"):
        build_stage(m)


def test_newton_default_import_reads_every_engine_parameter(designs, tmp_path):
    """Newton's plain ``add_usd`` (its default resolver) reads the passive spring and its rest
    angle, damping, armature, limits and their gains, friction, contact gains and the substep."""
    from nlimb.engine.model import capsule_sphere_count
    from nlimb.engine.simulator import SimConfig

    config = SimConfig(limit_stiffness=321.0, limit_damping=3.5, contact_stiffness=3.0e4, terrain_friction=0.8, substeps=5,
                       gravity=(0.0, 0.0, -9.0))
    for d in designs[-2:]:
        m = d.morphology
        path = export_usd(d, tmp_path / f"{d.id}.usda", config=config)
        builder = newton.ModelBuilder()
        result = builder.add_usd(str(path))
        model = builder.finalize(device="cpu")
        assert result["physics_dt"] == pytest.approx(config.dt)
        np.testing.assert_allclose(model.gravity.numpy()[0], config.gravity, rtol=1e-6)
        body_map = newton_to_ours(model, path)
        q_start = model.joint_q_start.numpy()
        arrays = {k: getattr(model, f"joint_{k}").numpy() for k in
                  ("target_ke", "target_kd", "target_q", "limit_ke", "limit_kd", "limit_lower", "limit_upper", "armature",
                   "effort_limit", "velocity_limit", "stiffness", "damping")}
        assert len(arrays["target_q"]) == model.joint_coord_count  # per coordinate, like joint_q
        for j, ours, theirs in hinge_joints(model, body_map, m):
            np.testing.assert_allclose(arrays["target_ke"][theirs], m.dof_stiffness[ours], rtol=1e-5)  # the spring
            np.testing.assert_allclose(arrays["target_q"][q_start[j] + np.arange(len(ours))], 0.0)  # its rest angle
            np.testing.assert_allclose(arrays["target_kd"][theirs], m.dof_damping[ours], rtol=1e-5)
            np.testing.assert_allclose(arrays["stiffness"][theirs], 0.0)  # no second spring
            np.testing.assert_allclose(arrays["damping"][theirs], 0.0)
            np.testing.assert_allclose(arrays["limit_ke"][theirs], config.limit_stiffness, rtol=1e-5)
            np.testing.assert_allclose(arrays["limit_kd"][theirs], config.limit_damping, rtol=1e-5)
            np.testing.assert_allclose(arrays["limit_lower"][theirs], m.dof_lower[ours], atol=1e-6)
            np.testing.assert_allclose(arrays["limit_upper"][theirs], m.dof_upper[ours], atol=1e-6)
            np.testing.assert_allclose(arrays["armature"][theirs], m.dof_armature[ours], rtol=1e-6)
            np.testing.assert_allclose(arrays["effort_limit"][theirs], m.dof_gear[ours], rtol=1e-6)
            np.testing.assert_allclose(arrays["velocity_limit"][theirs], m.dof_velocity_limit[ours], rtol=1e-6)
        # Shapes: friction, contact spring-damper, no torsional/rolling friction, no restitution.
        shape_body = model.shape_body.numpy()
        # One damping per design: the engine's law at the design's mass over its contact spheres.
        spheres = sum(capsule_sphere_count(np.linalg.norm(m.geom_to[g] - m.geom_from[g]), m.geom_radius[g], config.sphere_spacing)
                      for g in range(m.num_geoms))
        damping = 2.0 * config.contact_damping_ratio * np.sqrt(config.contact_stiffness * m.total_mass / spheres)
        for s in range(model.shape_count):
            g = np.flatnonzero(m.geom_body == body_map[shape_body[s]])[0]  # a part's geoms share one material
            assert model.shape_material_mu.numpy()[s] == pytest.approx(m.geom_friction[g] * config.terrain_friction, rel=1e-6)
            assert model.shape_material_kd.numpy()[s] == pytest.approx(damping, rel=1e-6)
        np.testing.assert_allclose(model.shape_material_ke.numpy(), config.contact_stiffness, rtol=1e-6)
        np.testing.assert_allclose(model.shape_material_mu_torsional.numpy(), 0.0)
        np.testing.assert_allclose(model.shape_material_mu_rolling.numpy(), 0.0)
        np.testing.assert_allclose(model.shape_material_restitution.numpy(), 0.0)
