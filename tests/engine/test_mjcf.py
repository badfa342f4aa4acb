"""MJCF export: MuJoCo compiles it, and its model arrays hold the design's values.

MuJoCo is matched to our morphology by name (bodies ``bNN_<part>``, hinges
:func:`nlimb.engine.mjcf.joint_names`), never by relying on both orders coinciding.
"""

import re

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from engine_helpers import body_morphology, largest_hexapod, numpy_kinematics, quat_xyzw_to_matrix  # noqa: E402

from nlimb import cli  # noqa: E402
from nlimb.engine.mjcf import (  # noqa: E402
    IMPEDANCE,
    LIMIT_IMPEDANCE,
    body_name,
    build_mjcf,
    contact_solref,
    export_mjcf,
    geom_sphere_mass,
    hinge_inertia,
    joint_names,
    limit_solref,
    mass_matrix,
)
from nlimb.engine.model import capsule_sphere_count, pack_design  # noqa: E402
from nlimb.engine.simulator import SimConfig  # noqa: E402
from nlimb.grammar import load_grammar  # noqa: E402
from nlimb.grammar.morphology import quat_to_matrix  # noqa: E402

SEEDS = (0, 1, 2, 3, 4, 5)
NAME = mujoco.mjtObj


@pytest.fixture(scope="module")
def designs():
    grammar = load_grammar("hexapod")
    return [grammar.sample(seed=s) for s in SEEDS] + [largest_hexapod(grammar)]


def compile_mjcf(design, config=None, **kwargs):
    return mujoco.MjModel.from_xml_string(build_mjcf(design, config, **kwargs))


def ids(model, kind, names):
    return np.array([mujoco.mj_name2id(model, kind, n) for n in names])


def wxyz_to_matrix(q):
    return quat_to_matrix([q[1], q[2], q[3], q[0]])


def test_bodies_masses_and_inertias(designs):
    for d in designs:
        m = d.morphology
        model = compile_mjcf(d)
        b = ids(model, NAME.mjOBJ_BODY, [body_name(m, i) for i in range(m.num_bodies)])
        assert np.all(b > 0) and model.nbody == m.num_bodies + 1  # + the world body
        np.testing.assert_allclose(model.body_mass[b], m.body_mass, rtol=1e-12)
        np.testing.assert_allclose(model.body_ipos[b], m.body_com, atol=1e-12)
        # MuJoCo diagonalises the tensor: principal moments in body_inertia, axes in body_iquat.
        full = [wxyz_to_matrix(q) @ np.diag(i) @ wxyz_to_matrix(q).T for q, i in zip(model.body_iquat[b], model.body_inertia[b])]
        np.testing.assert_allclose(full, m.body_inertia, atol=1e-9)
        np.testing.assert_array_equal(model.body_parentid[b[1:]], b[m.body_parent[1:]])
        np.testing.assert_allclose(model.body_pos[b[1:]], m.body_joint_pos[1:], atol=1e-12)
        np.testing.assert_allclose(model.body_pos[b[0]], m.body_joint_pos[0] + [0, 0, m.rest_root_height], atol=1e-12)
        np.testing.assert_allclose([wxyz_to_matrix(q) for q in model.body_quat[b]],
                                   [quat_to_matrix(q) for q in m.body_joint_quat], atol=1e-12)
        assert model.jnt_type[model.body_jntadr[b[0]]] == mujoco.mjtJoint.mjJNT_FREE


def test_joints_actuators_and_passive_parameters(designs):
    config = SimConfig()
    for d in designs:
        m = d.morphology
        model = compile_mjcf(d, config)
        names = joint_names(m)
        j = ids(model, NAME.mjOBJ_JOINT, names)
        assert np.all(j > 0) and model.njnt == m.num_dofs + 1 and model.nv == m.num_dofs + 6
        dof = model.jnt_dofadr[j]
        assert np.all(model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE)
        np.testing.assert_array_equal(model.jnt_bodyid[j], ids(model, NAME.mjOBJ_BODY, [body_name(m, b) for b in m.dof_body]))
        np.testing.assert_allclose(model.jnt_axis[j], m.dof_axis, atol=1e-12)
        np.testing.assert_allclose(model.jnt_pos[j], 0.0)
        assert np.all(model.jnt_limited[j] == 1)
        np.testing.assert_allclose(model.jnt_range[j], np.column_stack([m.dof_lower, m.dof_upper]), atol=1e-12)
        np.testing.assert_allclose(model.dof_damping[dof], m.dof_damping, rtol=1e-12)
        np.testing.assert_allclose(model.dof_armature[dof], m.dof_armature, rtol=1e-12)
        np.testing.assert_allclose(model.jnt_stiffness[j], m.dof_stiffness, rtol=1e-12)
        np.testing.assert_allclose(model.qpos_spring[model.jnt_qposadr[j]], 0.0)  # rest angle: q = 0
        np.testing.assert_allclose(model.jnt_solref[j], limit_solref(m, config), rtol=1e-12)
        np.testing.assert_allclose(model.jnt_solimp[j, :2], LIMIT_IMPEDANCE)
        # Actuators: one motor per hinge, gear = the DOF's gear, action clamped to [-1, 1].
        a = ids(model, NAME.mjOBJ_ACTUATOR, [f"a_{n}" for n in names])
        assert model.nu == m.num_dofs and np.all(a >= 0)
        np.testing.assert_array_equal(model.actuator_trnid[a, 0], j)
        np.testing.assert_allclose(model.actuator_gear[a, 0], m.dof_gear, rtol=1e-12)
        np.testing.assert_allclose(model.actuator_ctrlrange[a], [[-1.0, 1.0]] * m.num_dofs)
        assert np.all(model.actuator_ctrllimited[a] == 1)
        limits = [model.numeric(f"nlimb_velocity_limit_{n}").data[0] for n in names]
        np.testing.assert_allclose(limits, m.dof_velocity_limit, rtol=1e-12)


def test_geoms_friction_and_contact_parameters(designs):
    config = SimConfig(terrain_friction=0.8)
    for d in designs:
        m = d.morphology
        model = compile_mjcf(d, config)
        g = ids(model, NAME.mjOBJ_GEOM, [f"g{i:02d}" for i in range(m.num_geoms)])
        floor = mujoco.mj_name2id(model, NAME.mjOBJ_GEOM, "floor")
        assert model.ngeom == m.num_geoms + 1 and floor >= 0 and np.all(g >= 0)
        np.testing.assert_allclose(model.geom_friction[g, 0], m.geom_friction * 0.8, rtol=1e-12)
        assert np.all(model.geom_priority[g] > model.geom_priority[floor])  # robot friction wins
        np.testing.assert_allclose(model.geom_size[g, 0], m.geom_radius, rtol=1e-12)
        np.testing.assert_allclose(model.geom_solref[g], contact_solref(m, config), rtol=1e-12)
        np.testing.assert_allclose(model.geom_solimp[g, :2], IMPEDANCE)
        # Self-collision is off, as in the engine: robot geoms collide with the floor only.
        assert np.all(model.geom_contype[g] & model.geom_conaffinity[g] == 0)
        assert np.all(model.geom_contype[g] & model.geom_conaffinity[floor])
        # Capsule ends: MuJoCo stores a centre, an orientation (local z) and a half-length.
        for i, gi in enumerate(g):
            axis = wxyz_to_matrix(model.geom_quat[gi])[:, 2]
            ends = np.array([model.geom_pos[gi] + s * model.geom_size[gi, 1] * axis for s in (-1, 1)])
            if np.linalg.norm(ends[0] - m.geom_from[i]) > np.linalg.norm(ends[1] - m.geom_from[i]):
                ends = ends[::-1]  # a capsule is symmetric: MuJoCo may point its axis either way
            np.testing.assert_allclose(ends, [m.geom_from[i], m.geom_to[i]], atol=1e-9)
        assert np.all(model.geom_bodyid[g] == ids(model, NAME.mjOBJ_BODY, [body_name(m, b) for b in m.geom_body]))
    assert model.opt.timestep == pytest.approx(config.dt)
    np.testing.assert_allclose(model.opt.gravity, config.gravity)
    assert model.opt.noslip_iterations > 0 and model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert compile_mjcf(d, floor=False).ngeom == m.num_geoms


def test_kinematics_match_serial_hinges(designs):
    """Random angles: MuJoCo's body poses equal the Morphology convention's (hinge order and axes)."""
    rng = np.random.default_rng(5)
    for d in designs:
        m = d.morphology
        model = compile_mjcf(d)
        data = mujoco.MjData(model)
        q = rng.uniform(m.dof_lower, m.dof_upper)
        rot = rng.normal(size=4)
        rot /= np.linalg.norm(rot)
        data.qpos[:7] = [0.3, -0.1, 0.6, rot[3], *rot[:3]]
        data.qpos[model.jnt_qposadr[ids(model, NAME.mjOBJ_JOINT, joint_names(m))]] = q
        mujoco.mj_kinematics(model, data)
        ours = numpy_kinematics(m, np.array([0.3, -0.1, 0.6]), quat_xyzw_to_matrix(rot), q)
        b = ids(model, NAME.mjOBJ_BODY, [body_name(m, i) for i in range(m.num_bodies)])
        np.testing.assert_allclose(data.xpos[b], ours["pos"], atol=1e-12)
        np.testing.assert_allclose(data.xmat[b].reshape(-1, 3, 3), ours["R"], atol=1e-12)


def test_contact_and_limit_mapping_follow_the_config(designs):
    m = designs[-1].morphology
    model = compile_mjcf(m)
    hinges = model.jnt_dofadr[ids(model, NAME.mjOBJ_JOINT, joint_names(m))]
    np.testing.assert_allclose(1.0 / hinge_inertia(m), model.dof_invweight0[hinges], rtol=1e-8)  # MuJoCo's weights
    M = np.zeros((model.nv, model.nv))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    mujoco.mj_fullM(model, data, M)
    np.testing.assert_allclose(mass_matrix(m)[6:, 6:], M[np.ix_(hinges, hinges)], atol=1e-12)  # the hinge block
    # The penalty law per unit load: k = K / m, b = c / m, m = the geom's contact-sphere mass.
    config = SimConfig(contact_stiffness=2.0e4, limit_stiffness=100.0, limit_damping=1.0)
    count = np.array([capsule_sphere_count(np.linalg.norm(m.geom_to[g] - m.geom_from[g]), m.geom_radius[g]) for g in range(m.num_geoms)])
    load = m.body_mass[m.geom_body] / np.array([count[m.geom_body == m.geom_body[g]].sum() for g in range(m.num_geoms)])
    np.testing.assert_allclose(geom_sphere_mass(m, config.sphere_spacing), load, rtol=1e-12)
    packed = pack_design(m, sphere_spacing=config.sphere_spacing).arrays  # the engine's own sphere masses
    np.testing.assert_allclose(packed["sphere_mass"], np.repeat(load, count), rtol=1e-6)
    # The engine's damping c = 2 zeta sqrt(K m_s) gives b = c / m_s = 2 zeta sqrt(k): at zeta = 5,
    # b passes the 1/dt cap unless the step is short, so none binds at dt/64.
    fine = config.dt / 64
    zeta = config.contact_damping_ratio
    np.testing.assert_allclose(contact_solref(m, config, fine),
                               -np.column_stack([2.0e4 / load, 2.0 * zeta * np.sqrt(2.0e4 / load)]), rtol=1e-12)
    np.testing.assert_allclose(limit_solref(m, config, fine), -np.column_stack([100.0 / hinge_inertia(m), 1.0 / hinge_inertia(m)]))
    # Capped at MuJoCo's stable rate: time constant >= 2 steps.
    stiff = SimConfig(contact_stiffness=1.0e9)
    capped = -contact_solref(m, stiff)
    np.testing.assert_allclose(capped[:, 0], 0.25 / stiff.dt**2, rtol=1e-12)
    assert np.all(capped[:, 1] <= 1.0 / stiff.dt * (1 + 1e-12))


def test_single_contact_follows_the_documented_law():
    """An upright capsule on the floor (one contact, under its lower end): with solref (-k, -b),
    MuJoCo's contact is the spring-damper r'' + b r' + k r = (1 - d) g of the module docstring."""
    m = body_morphology([dict(geoms=[((0, 0, 0), (0, 0, 0.1), 0.05)])])
    k, b, timestep = 1.0e4, 20.0, 2.5e-4
    xml = re.sub(r'solref="[^"]*"', f'solref="{-k} {-b}"', build_mjcf(m, timestep=timestep))
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    rest = (1 - IMPEDANCE) * 9.81 / k
    data.qpos[2] = 0.05 - 2 * rest  # twice the resting penetration
    depth = []
    for _ in range(int(1.0 / timestep)):
        mujoco.mj_step(model, data)
        depth.append(0.05 - data.qpos[2])
    depth = np.array(depth)
    assert depth[-1] == pytest.approx(rest, rel=0.01)
    # Damped oscillation about rest: period 2 pi / sqrt(k - b^2/4), from the upward crossings.
    crossings = np.flatnonzero((depth[:-1] < rest) & (depth[1:] >= rest))[:3]
    period = np.mean(np.diff(crossings)) * timestep
    assert period == pytest.approx(2 * np.pi / np.sqrt(k - b * b / 4), rel=0.03)


def test_export_file(designs, tmp_path):
    d = designs[0]
    path = export_mjcf(d, tmp_path / "robot.xml")
    assert path.read_text() == build_mjcf(d)
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.nbody == d.morphology.num_bodies + 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["robot.xml"]  # no temp files left
    with pytest.raises(ValueError, match="extension"):
        export_mjcf(d, tmp_path / "robot.mjcf")
    assert build_mjcf(d) == build_mjcf(d)  # a plain function of the design


def test_cli_writes_mjcf(capsys, designs, tmp_path):
    design_path = tmp_path / "design.json"
    designs[4].save(design_path)
    out = tmp_path / "robot.xml"
    assert cli.main(["export", str(design_path), "--mjcf", str(out)]) == 0
    assert capsys.readouterr().out == f"wrote {out}\n"
    assert mujoco.MjModel.from_xml_path(str(out)).nu == designs[4].morphology.num_dofs
    assert cli.main(["export", str(design_path), "--mjcf", str(tmp_path / "robot.txt")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("nlimb: error: ") and "robot.txt" in err and ".xml" in err and err.count("\n") == 1


def test_loaded_limit_deflects_as_the_engine():
    """An arm held level by its upper limit against gravity deflects past it by tau / K, the
    engine's penalty limit (K = limit_stiffness), within MuJoCo's (1 - d)."""
    m = body_morphology([
        dict(geoms=[((-0.2, 0, 0), (0.2, 0, 0), 0.05)]),
        dict(geoms=[((0, 0, 0), (0.3, 0, 0), 0.02)], pos=(0.2, 0, 0), hinges=[((0, 1, 0), -1.0, 0.0)]),
    ])
    config = SimConfig()
    timestep = config.dt / 4  # no cap on the limit's stiffness
    model = compile_mjcf(m, config, timestep=timestep)
    data = mujoco.MjData(model)
    data.qpos[2] = 0.05  # the body capsule resting on the floor
    for _ in range(int(2.0 / timestep)):
        mujoco.mj_step(model, data)
    torque = m.body_mass[1] * 9.81 * m.body_com[1][0]  # the arm's weight about the hinge
    assert data.qpos[7] == pytest.approx(torque / config.limit_stiffness, rel=0.05)
