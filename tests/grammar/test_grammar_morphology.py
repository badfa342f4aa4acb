"""Mass properties against closed forms, and the compiled morphology: order, mirrors, rest pose."""

from __future__ import annotations

import math

import numpy as np
import pytest
from grammar_files import SMALL_GRAMMAR, load_text

from nlimb.grammar import Capsule, Sizes, load_grammar
from nlimb.grammar.library import capsule_mass_properties
from nlimb.grammar.morphology import REST_CLEARANCE

M = np.diag([1.0, -1.0, 1.0])  # reflection in the x-z plane


@pytest.fixture(scope="module")
def hexapod():
    return load_grammar("hexapod")


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return load_text(tmp_path_factory.mktemp("small"), SMALL_GRAMMAR)


# ---- closed forms, written independently of the library's --------------------------------
def capsule_closed_form(r, h, density):
    """Mass, axial and transverse (about the centre) inertia of a capsule: a cylinder plus two
    hemispheres, each hemisphere taken about its flat face (2/5 m r^2), moved to its centroid
    (3r/8 from the face), then to the capsule's centre (h/2 + 3r/8 away)."""
    m_cyl = density * math.pi * r * r * h
    m_hemi = density * 2.0 / 3.0 * math.pi * r**3
    axial = m_cyl * r * r / 2 + 2 * (2 / 5 * m_hemi * r * r)
    hemi_centroid = 2 / 5 * m_hemi * r * r - m_hemi * (3 * r / 8) ** 2
    transverse = m_cyl * (3 * r * r + h * h) / 12 + 2 * (hemi_centroid + m_hemi * (h / 2 + 3 * r / 8) ** 2)
    return m_cyl + 2 * m_hemi, axial, transverse


def voxel_mass_properties(start, end, r, density, n=110):
    """Mass, COM and inertia of a capsule by counting grid cells inside it (about 1% accurate)."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    lo, hi = np.minimum(start, end) - r, np.maximum(start, end) + r
    axes = [np.linspace(a, b, n, endpoint=False) + (b - a) / (2 * n) for a, b in zip(lo, hi)]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    seg = end - start
    t = np.clip((p - start) @ seg / (seg @ seg), 0, 1)
    p = p[np.linalg.norm(p - (start + t[:, None] * seg), axis=1) <= r]
    dm = density * np.prod((hi - lo) / n)
    com = p.mean(axis=0)
    d = p - com
    inertia = dm * ((d * d).sum() * np.eye(3) - d.T @ d)
    return dm * len(p), com, inertia


def test_capsule_along_its_axis():
    r, h, rho = 0.045, 0.40, 1000.0
    mass, com, inertia = capsule_mass_properties(Capsule((0, 0, 0), (-h, 0, 0), r), rho)
    m, axial, transverse = capsule_closed_form(r, h, rho)
    assert mass == pytest.approx(m, rel=1e-12)
    assert com == pytest.approx([-h / 2, 0, 0])
    assert inertia == pytest.approx(np.diag([axial, transverse, transverse]), rel=1e-12, abs=1e-15)


def test_capsule_along_a_tilted_direction():
    r, h, rho = 0.03, 0.12, 700.0
    u = np.array([1.0, -2.0, 2.0]) / 3.0
    start = np.array([0.1, 0.2, -0.3])
    mass, com, inertia = capsule_mass_properties(Capsule(tuple(start), tuple(start + h * u), r), rho)
    m, axial, transverse = capsule_closed_form(r, h, rho)
    assert mass == pytest.approx(m, rel=1e-12)
    assert com == pytest.approx(start + h / 2 * u)
    # Principal axes: u with the axial moment, every direction across it with the transverse one.
    v = np.cross(u, [0, 0, 1.0])
    v /= np.linalg.norm(v)
    w = np.cross(u, v)
    R = np.column_stack([v, w, u])
    assert inertia == pytest.approx(R @ np.diag([transverse, transverse, axial]) @ R.T, rel=1e-12, abs=1e-15)
    assert inertia == pytest.approx(inertia.T)


@pytest.mark.parametrize("h", [0.02, 0.1, 0.4])
def test_capsule_against_numerical_integration(h):
    # A short capsule is mostly caps: this checks the hemisphere terms, not just the cylinder.
    r, rho = 0.05, 1000.0
    start, end = (0.0, 0.0, 0.0), tuple(h * np.array([0.6, 0.0, -0.8]))
    mass, com, inertia = capsule_mass_properties(Capsule(start, end, r), rho)
    v_mass, v_com, v_inertia = voxel_mass_properties(start, end, r, rho)
    assert mass == pytest.approx(v_mass, rel=0.01)
    assert com == pytest.approx(v_com, abs=1e-3)
    assert inertia == pytest.approx(v_inertia, rel=0.02, abs=0.02 * np.abs(inertia).max())


def test_reference_part_masses(hexapod):
    masses = {name: part.mass_properties()[0] for name, part in hexapod.library.parts.items()}
    assert masses == pytest.approx(
        {"big_body_link": 4.65, "small_body_link": 4.01, "big_limb_link": 0.95, "small_limb_link": 0.76}, abs=0.006
    )


def test_two_capsule_part_parallel_axis(hexapod):
    # big_body_link: a spine along -x (r 0.045, 0.40 long) and a cross-bar along y at x = -0.40.
    mass, com, inertia = hexapod.library.parts["big_body_link"].mass_properties()
    m1, ax1, tr1 = capsule_closed_form(0.045, 0.40, 1000.0)
    m2, ax2, tr2 = capsule_closed_form(0.035, 0.40, 1000.0)
    x = (m1 * -0.20 + m2 * -0.40) / (m1 + m2)
    d1, d2 = -0.20 - x, -0.40 - x  # both centroids lie on the x axis
    shift = m1 * d1**2 + m2 * d2**2
    assert mass == pytest.approx(m1 + m2, rel=1e-12)
    assert com == pytest.approx([x, 0, 0], abs=1e-15)
    expected = np.diag([ax1 + tr2, tr1 + ax2 + shift, tr1 + tr2 + shift])
    assert inertia == pytest.approx(expected, rel=1e-12, abs=1e-15)


# ---- the compiled morphology ------------------------------------------------------------
def derive(grammar, preferred_rules):
    """The design that picks the named rule for every nonterminal it names (others: the first rule)."""
    pd = grammar.start_design()
    while not pd.is_complete():
        index, options = pd.expansions()[0]
        names = [grammar.rules[r].name for r in options]
        pick = next((r for r, name in zip(options, names) if name in preferred_rules), options[0])
        pd.apply(index, pick)
    return pd.to_design()


LARGEST = {"three_segments", "big_body", "two_link_leg", "big_limb", "body_sphere", "shoulder_sphere", "limb_knee"}


def test_largest_reference_design(hexapod):
    m = derive(hexapod, LARGEST).morphology
    assert (m.num_bodies, m.num_joints, m.num_dofs, m.num_geoms) == (15, 14, 30, 18)
    assert hexapod.max_sizes == Sizes(15, 14, 30, 18)
    assert m.total_mass == pytest.approx(3 * 4.65 + 12 * 0.95, abs=0.05)


def subtree_sizes(m):
    size = np.ones(m.num_bodies, int)
    for b in range(m.num_bodies - 1, 0, -1):
        size[m.body_parent[b]] += size[b]
    return size


def ancestors(m, b):
    out = []
    while m.body_parent[b] >= 0:
        b = m.body_parent[b]
        out.append(b)
    return out


def sample_designs(grammar, n=25):
    return [grammar.sample(seed=s, mode="uniform") for s in range(n)]


@pytest.mark.parametrize("grammar_name", ["hexapod", "small"])
def test_bodies_are_depth_first(hexapod, small, grammar_name):
    for design in sample_designs(hexapod if grammar_name == "hexapod" else small):
        m = design.morphology
        assert m.body_parent[0] == -1 and all(0 <= m.body_parent[b] < b for b in range(1, m.num_bodies))
        size = subtree_sizes(m)
        for b in range(m.num_bodies):  # every subtree is one contiguous block starting at its root
            assert [c for c in range(m.num_bodies) if c == b or b in ancestors(m, c)] == list(range(b, b + size[b]))
        assert np.all(np.diff(m.dof_body) >= 0) and set(m.dof_body) <= set(range(1, m.num_bodies))


def test_dofs_come_from_the_library(hexapod):
    m = derive(hexapod, LARGEST).morphology
    for b in range(1, m.num_bodies):
        joint = hexapod.library.joints[m.body_joint[b]]
        dofs = m.body_dofs(b)
        assert len(dofs) == len(joint.hinges)
        for d, hinge in zip(dofs, joint.hinges):
            assert (m.dof_lower[d], m.dof_upper[d]) == (hinge.lower, hinge.upper)
            assert (m.dof_gear[d], m.dof_damping[d], m.dof_armature[d], m.dof_stiffness[d]) == (
                joint.gear, joint.damping, joint.armature, joint.stiffness)
            assert m.dof_velocity_limit[d] == pytest.approx(2 * math.pi)
    sphere = m.body_dofs(m.body_joint.index("body_sphere"))
    assert m.dof_gear[sphere] == pytest.approx([45.0] * 3)
    assert m.dof_upper[sphere] == pytest.approx([math.radians(60)] * 3)


def test_bodies_carry_their_parts_mass(small):
    for design in sample_designs(small):
        m = design.morphology
        for b, name in enumerate(m.body_part):
            part = small.library.parts[name]
            mass, com, inertia = part.mass_properties()
            flip = M if mirror_parity(m, b) else np.eye(3)
            assert m.body_mass[b] == mass
            assert m.body_com[b] == pytest.approx(flip @ com)
            assert m.body_inertia[b] == pytest.approx(flip @ inertia @ flip)
        assert m.num_geoms == sum(len(small.library.parts[p].geoms) for p in m.body_part)


def mirror_parity(m, b) -> bool:
    """Whether body b lies under an odd number of mirror copies."""
    return bool(sum(m.body_mirrored[c] for c in [b] + ancestors(m, b)) % 2)


def mirror_roots(m):
    """(original, mirror copy, subtree size): a mirror edge stores the original subtree, then its copy."""
    size = subtree_sizes(m)
    for c in np.flatnonzero(m.body_mirrored):
        o = c - size[c]
        assert m.body_parent[o] == m.body_parent[c] and not m.body_mirrored[o] and size[o] == size[c]
        yield o, c, size[c]


def twin_pairs(m):
    """Every (original, mirror copy) body pair, subtrees included."""
    for o, c, n in mirror_roots(m):
        for k in range(n):
            yield o + k, c + k


# Independent of the package's helpers, so a shared mistake cannot cancel out.
def quat_matrix(q):
    x, y, z, w = q
    v = np.array([x, y, z])
    cross = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return (w * w - v @ v) * np.eye(3) + 2 * np.outer(v, v) + 2 * w * cross


def axis_angle(axis, angle):
    a = np.asarray(axis, float)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def forward_kinematics(m, q):
    """Body positions and rotations in the root frame at joint angles q (hinges in series)."""
    pos, rot = np.zeros((m.num_bodies, 3)), np.zeros((m.num_bodies, 3, 3))
    for b in range(m.num_bodies):
        local = quat_matrix(m.body_joint_quat[b])
        for d in m.body_dofs(b):
            local = local @ axis_angle(m.dof_axis[d], q[d])
        p = m.body_parent[b]
        if p < 0:
            pos[b], rot[b] = m.body_joint_pos[b], local
        else:
            pos[b], rot[b] = pos[p] + rot[p] @ m.body_joint_pos[b], rot[p] @ local
    return pos, rot


def geom_points(m, pos, rot, b):
    g = np.flatnonzero(m.geom_body == b)
    return np.concatenate([pos[b] + m.geom_from[g] @ rot[b].T, pos[b] + m.geom_to[g] @ rot[b].T])


@pytest.mark.parametrize("grammar_name", ["hexapod", "small"])
def test_mirror_copies_are_reflected_arrays(hexapod, small, grammar_name):
    for design in sample_designs(hexapod if grammar_name == "hexapod" else small):
        m = design.morphology
        assert m.body_mirrored.sum() > 0
        for o, c in twin_pairs(m):
            assert (m.body_part[c], m.body_mount[c], m.body_joint[c]) == (m.body_part[o], m.body_mount[o], m.body_joint[o])
            assert m.body_joint_pos[c] == pytest.approx(M @ m.body_joint_pos[o])
            assert quat_matrix(m.body_joint_quat[c]) == pytest.approx(M @ quat_matrix(m.body_joint_quat[o]) @ M)
            # Axial vectors reflect as -M a, so equal angles move both sides as mirror images.
            assert m.dof_axis[m.body_dofs(c)] == pytest.approx(m.dof_axis[m.body_dofs(o)] @ -M)
            for name in ("dof_lower", "dof_upper", "dof_gear"):
                assert np.array_equal(getattr(m, name)[m.body_dofs(c)], getattr(m, name)[m.body_dofs(o)])
            go, gc = np.flatnonzero(m.geom_body == o), np.flatnonzero(m.geom_body == c)
            assert m.geom_from[gc] == pytest.approx(m.geom_from[go] @ M)
            assert m.geom_to[gc] == pytest.approx(m.geom_to[go] @ M)


def test_rest_pose_mirrors_legs_across_the_body_plane(hexapod):
    for design in sample_designs(hexapod):
        m = design.morphology
        pos, rot = m.rest_transforms()
        fk_pos, fk_rot = forward_kinematics(m, np.zeros(m.num_dofs))
        assert pos == pytest.approx(fk_pos) and rot == pytest.approx(fk_rot)
        for o, c in twin_pairs(m):
            assert pos[o][1] > 0 and pos[c][1] < 0  # the original leg is on the left (+y)
            assert geom_points(m, pos, rot, c) == pytest.approx(geom_points(m, pos, rot, o) @ M)


def test_equal_joint_angles_give_mirror_image_poses(hexapod, small):
    rng = np.random.default_rng(0)
    for design in sample_designs(hexapod, 15) + sample_designs(small, 15):
        m = design.morphology
        q = rng.uniform(m.dof_lower, m.dof_upper)
        for o, c in twin_pairs(m):
            q[m.body_dofs(c)] = q[m.body_dofs(o)]
        pos, rot = forward_kinematics(m, q)
        for o, c, n in mirror_roots(m):
            # Reflected in the x-z plane of the shared parent, which the body joints may have tilted.
            p = m.body_parent[o]
            for k in range(n):
                left = (geom_points(m, pos, rot, o + k) - pos[p]) @ rot[p]
                right = (geom_points(m, pos, rot, c + k) - pos[p]) @ rot[p]
                assert right == pytest.approx(left @ M, abs=1e-12)


def test_rest_pose_stands_just_above_the_ground(hexapod, small):
    for design in sample_designs(hexapod, 50) + sample_designs(small, 20):
        m = design.morphology
        pos, rot = m.rest_transforms()
        pos = pos + [0, 0, m.rest_root_height]
        lowest = min(
            min(geom_points(m, pos, rot, b)[:, 2]) - m.geom_radius[m.geom_body == b].max() for b in range(m.num_bodies)
        )
        assert lowest == pytest.approx(REST_CLEARANCE, abs=1e-12) and lowest > 0


def test_reference_legs_hang_straight_down(hexapod):
    m = derive(hexapod, LARGEST).morphology
    pos, rot = m.rest_transforms()
    for b, name in enumerate(m.body_part):
        if name.endswith("limb_link"):
            g = np.flatnonzero(m.geom_body == b)[0]
            direction = rot[b] @ (m.geom_to[g] - m.geom_from[g])
            assert direction / np.linalg.norm(direction) == pytest.approx([0, 0, -1])
    assert m.rest_root_height == pytest.approx(REST_CLEARANCE + 0.20 + 0.20 + 0.035)


def test_a_segments_legs_come_before_the_next_segment(hexapod):
    # A node's own fragment edges (the legs) precede the edges it inherited (to the next segment).
    m = derive(hexapod, LARGEST).morphology
    segment = ["big_body_link"] + ["big_limb_link"] * 4
    assert m.body_part == segment * 3
    assert m.body_mount == ["", "leg", "end", "leg", "end"] + ["rear", "leg", "end", "leg", "end"] * 2
    assert m.body_mirrored.tolist() == [False, False, False, True, False] * 3
    assert m.body_parent.tolist() == [-1, 0, 1, 0, 3, 0, 5, 6, 5, 8, 5, 10, 11, 10, 13]


def test_pickled_morphologies_come_back_exactly(hexapod, small):
    """Workers send morphologies packed into one buffer per dtype: every field returns with its
    dtype, shape and values, and the copies are independent."""
    import copy
    import pickle

    designs = sample_designs(hexapod, 10) + sample_designs(small, 10)
    back = pickle.loads(pickle.dumps(designs, protocol=pickle.HIGHEST_PROTOCOL))
    assert all(b.id == a.id == b.morphology.canonical_id() for a, b in zip(designs, back))
    rigid = copy.copy(designs[0].morphology)  # empty arrays too (as a design without hinges has)
    for f, v in vars(rigid).items():
        if f.startswith("dof_"):
            setattr(rigid, f, v[:0])
    originals = [d.morphology for d in designs] + [rigid]
    for a, b in zip(originals, pickle.loads(pickle.dumps(originals, protocol=pickle.HIGHEST_PROTOCOL))):
        for f, v in vars(a).items():
            w = getattr(b, f)
            if isinstance(v, np.ndarray):
                assert w.dtype == v.dtype and w.shape == v.shape and np.array_equal(w, v), f
            else:
                assert w == v, f
    plain = type(rigid).__new__(type(rigid))  # a pickle from before the buffers: the field dict
    plain.__setstate__(dict(vars(designs[0].morphology)))
    assert plain.canonical_id() == designs[0].id
    m = copy.deepcopy(designs[0].morphology)
    m.body_mass += 1.0
    m.dof_axis[:] = 0.0
    assert not np.array_equal(m.body_mass, designs[0].morphology.body_mass)
    assert np.array_equal(back[0].morphology.dof_axis, designs[0].morphology.dof_axis)
