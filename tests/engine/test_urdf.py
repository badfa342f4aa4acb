"""URDF export: yourdfpy (a URDF parser from PyPI) reads the design's links, joints, limits,
inertias and collision capsules, and its forward kinematics gives our body poses."""

import numpy as np
import pytest

yourdfpy = pytest.importorskip("yourdfpy")

from engine_helpers import largest_hexapod, numpy_kinematics  # noqa: E402

from nlimb import cli  # noqa: E402
from nlimb.engine.mjcf import body_name, joint_names  # noqa: E402
from nlimb.engine.urdf import build_urdf, export_urdf, hinge_link_name  # noqa: E402
from nlimb.grammar import load_grammar  # noqa: E402

SEEDS = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def designs():
    grammar = load_grammar("hexapod")
    return [grammar.sample(seed=s) for s in SEEDS] + [largest_hexapod(grammar)]


@pytest.fixture(scope="module")
def loaded(designs, tmp_path_factory):
    root = tmp_path_factory.mktemp("urdf")
    out = []
    for i, d in enumerate(designs):
        path = export_urdf(d, root / f"design_{i}.urdf")
        out.append((d, yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=False)))
    return out


def test_links_joints_and_limits(loaded):
    for d, urdf in loaded:
        m = d.morphology
        assert urdf.validate()
        assert urdf.base_link == body_name(m, 0)  # the floating base
        hinge_links = sum(len(m.body_dofs(b)) - 1 for b in range(1, m.num_bodies) if len(m.body_dofs(b)))
        assert len(urdf.robot.links) == m.num_bodies + hinge_links
        names = joint_names(m)
        assert urdf.actuated_joint_names == names  # one revolute joint per hinge, in DOF order
        for d_, name in enumerate(names):
            joint = urdf.joint_map[name]
            assert joint.type == "revolute"
            np.testing.assert_allclose(joint.axis, m.dof_axis[d_], atol=1e-12)
            assert (joint.limit.lower, joint.limit.upper) == pytest.approx((m.dof_lower[d_], m.dof_upper[d_]), abs=1e-12)
            assert joint.limit.effort == pytest.approx(m.dof_gear[d_], rel=1e-12)
            assert joint.limit.velocity == pytest.approx(m.dof_velocity_limit[d_], rel=1e-12)
            assert float(joint.dynamics.damping) == pytest.approx(m.dof_damping[d_], rel=1e-12)
        # Each body's chain: the parent body, then its hinges in order.
        for b in range(1, m.num_bodies):
            dofs = m.body_dofs(b)
            if len(dofs) == 0:
                continue
            chain = [names[d_] for d_ in dofs]
            assert urdf.joint_map[chain[0]].parent == body_name(m, m.body_parent[b])
            assert urdf.joint_map[chain[-1]].child == body_name(m, b)
            for k in range(len(dofs) - 1):
                assert urdf.joint_map[chain[k]].child == urdf.joint_map[chain[k + 1]].parent == hinge_link_name(m, b, k)


def test_inertias(loaded):
    for d, urdf in loaded:
        m = d.morphology
        for b in range(m.num_bodies):
            inertial = urdf.link_map[body_name(m, b)].inertial
            assert inertial.mass == pytest.approx(m.body_mass[b], rel=1e-12)
            np.testing.assert_allclose(inertial.origin[:3, 3], m.body_com[b], atol=1e-12)
            np.testing.assert_allclose(inertial.origin[:3, :3] @ inertial.inertia @ inertial.origin[:3, :3].T,
                                       m.body_inertia[b], atol=1e-12)
        hinge_links = [l for l in urdf.robot.links if "_hinge" in l.name]
        assert all(l.inertial is None for l in hinge_links)  # massless links between hinges


def test_collision_capsules(loaded):
    """Each capsule is a cylinder between its end points plus a sphere on each end."""
    for d, urdf in loaded:
        m = d.morphology
        for b in range(m.num_bodies):
            collisions = urdf.link_map[body_name(m, b)].collisions
            spheres = sorted((round(float(c.geometry.sphere.radius), 9), tuple(np.round(c.origin[:3, 3], 9)))
                             for c in collisions if c.geometry.sphere is not None)
            cylinders = [c for c in collisions if c.geometry.cylinder is not None]
            geoms = np.flatnonzero(m.geom_body == b)
            want = sorted((round(float(m.geom_radius[g]), 9), tuple(np.round(p, 9))) for g in geoms for p in (m.geom_from[g], m.geom_to[g]))
            assert spheres == want
            assert len(cylinders) == len(geoms) == len(collisions) // 3
            ends = []
            for c in cylinders:
                axis, half = c.origin[:3, 2], c.geometry.cylinder.length / 2
                ends.append(sorted(tuple(np.round(c.origin[:3, 3] + s * half * axis, 9)) for s in (-1, 1)))
                assert c.geometry.cylinder.radius in [pytest.approx(r) for r in m.geom_radius[geoms]]
            assert sorted(ends) == sorted(sorted(tuple(np.round(p, 9)) for p in (m.geom_from[g], m.geom_to[g])) for g in geoms)


def test_forward_kinematics_match(loaded):
    rng = np.random.default_rng(11)
    for d, urdf in loaded:
        m = d.morphology
        q = rng.uniform(m.dof_lower, m.dof_upper)
        urdf.update_cfg(dict(zip(joint_names(m), q)))
        ours = numpy_kinematics(m, np.zeros(3), np.eye(3), q)
        for b in range(m.num_bodies):
            T = urdf.get_transform(body_name(m, b), urdf.base_link)
            np.testing.assert_allclose(T[:3, 3], ours["pos"][b], atol=1e-9)
            np.testing.assert_allclose(T[:3, :3], ours["R"][b], atol=1e-9)


def test_export_file_and_cli(designs, tmp_path, capsys):
    d = designs[0]
    path = export_urdf(d, tmp_path / "robot.urdf")
    assert path.read_text() == build_urdf(d)
    with pytest.raises(ValueError, match="extension"):
        export_urdf(d, tmp_path / "robot.xml")
    design_path = tmp_path / "design.json"
    d.save(design_path)
    out = tmp_path / "cli.urdf"
    assert cli.main(["export", str(design_path), "--urdf", str(out)]) == 0
    assert capsys.readouterr().out == f"wrote {out}\n"
    assert out.read_text() == build_urdf(d)
    assert cli.main(["export", str(design_path), "--urdf", str(tmp_path / "robot.txt")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("nlimb: error: ") and "robot.txt" in err and ".urdf" in err and err.count("\n") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cli.urdf", "design.json", "robot.urdf"]
