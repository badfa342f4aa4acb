"""Forward kinematics and the observation kernels against numpy references built from the
Morphology (body tree, mounts, serial hinges, mirrored legs), not from the packed model, at
random states of several designs (the largest, the smallest, sampled ones)."""

from __future__ import annotations

import numpy as np
import pytest
from engine_helpers import (
    DEVICE,
    largest_hexapod,
    mirror_pairs,
    numpy_kinematics,
    quat_xyzw_to_matrix,
    random_quat,
    smallest_quadruped,
)

from nlimb.engine.env import EnvConfig, VecEnv
from nlimb.engine.terrain import height_at_np
from nlimb.grammar import load_grammar

E = 4
# float32 kernels: positions are differences of world coordinates up to ~20 m (ulp 2e-6 m)
POS_TOL = dict(atol=2e-5, rtol=0)
ROT_TOL = dict(atol=2e-6, rtol=0)
VEL_TOL = dict(atol=1e-4, rtol=1e-5)


@pytest.fixture(scope="module")
def env():
    g = load_grammar("hexapod")
    designs = [largest_hexapod(g), smallest_quadruped(g), g.sample(seed=11), g.sample(seed=12)]
    return VecEnv(g, EnvConfig(num_envs=E, terrain="walls", terrain_count=2), device=DEVICE, designs=designs)


def random_state(env, seed):
    """Random root poses and twists over the walls terrain, joint angles uniform in each DOF's
    limits, joint speeds U(-3, 3) rad/s; written to the sim, then forward kinematics."""
    rng = np.random.default_rng(seed)
    sim, L = env.sim, env.sizes.links
    pos = np.column_stack([rng.uniform(-1.0, 20.0, E), rng.uniform(-3.0, 3.0, E), rng.uniform(0.5, 3.0, E)])
    # env 0 (terrain 0) above a wall, so the height-above-terrain feature sees non-zero ground
    bank = env.terrain
    wall = np.flatnonzero(bank.heights[0, :, 0] > 0.4)
    pos[0, 0] = bank.origin[0] + bank.cell * rng.choice(wall)
    pos[0, 2] += bank.heights[0].max()
    rot = np.array([random_quat(rng) for _ in range(E)])
    twist = rng.uniform(-2.0, 2.0, (E, 6))
    q, qd = np.zeros((L, E)), np.zeros((L, E))
    for e, d in enumerate(env.designs):
        m = d.morphology
        q[1:m.num_dofs + 1, e] = rng.uniform(m.dof_lower, m.dof_upper)
        qd[1:m.num_dofs + 1, e] = rng.uniform(-3.0, 3.0, m.num_dofs)
    for name, value in (("root_pos", pos), ("root_rot", rot), ("root_vel", twist), ("joint_q", q), ("joint_qd", qd)):
        getattr(sim.state, name).assign(value.astype(np.float32))
    sim.forward_kinematics()
    return read_state(sim)


def read_state(sim):
    """The state as float64 numpy, from what is stored (float32), so the reference sees the same inputs."""
    def f(a):
        return a.numpy().astype(np.float64)
    d = sim.state
    return dict(pos=f(d.root_pos), rot=f(d.root_rot), twist=f(d.root_vel), q=f(d.joint_q), qd=f(d.joint_qd))


def reference(design, state, e):
    m = design.morphology
    R0 = quat_xyzw_to_matrix(state["rot"][e])
    D = m.num_dofs
    return numpy_kinematics(m, state["pos"][e], R0, state["q"][1:D + 1, e], state["qd"][1:D + 1, e],
                            R0 @ state["twist"][e][:3], R0 @ state["twist"][e][3:])


def check_links(env, state):
    """Every link's world pose and twist: link 0 is the root, link d + 1 the frame after DOF d."""
    sim = env.sim
    d = sim.state
    link_pos, link_rot, link_vel = (a.numpy().astype(np.float64) for a in (d.link_pos, d.link_rot, d.link_vel))
    for e, design in enumerate(env.designs):
        ref = reference(design, state, e)
        D = design.morphology.num_dofs
        pos = np.vstack([ref["pos"][:1], ref["dof_pos"]])
        R = np.concatenate([ref["R"][:1], ref["dof_R"]])
        w = np.vstack([ref["w"][:1], ref["dof_w"]])
        v = np.vstack([ref["v"][:1], ref["dof_v"]])
        np.testing.assert_allclose(link_pos[:D + 1, e], pos, **POS_TOL)
        np.testing.assert_allclose(np.array([quat_xyzw_to_matrix(x) for x in link_rot[:D + 1, e]]), R, **ROT_TOL)
        np.testing.assert_allclose(link_vel[:D + 1, e, :3], w, **VEL_TOL)
        np.testing.assert_allclose(link_vel[:D + 1, e, 3:], v, **VEL_TOL)
        # every body's own frame is its last hinge's link (or the root)
        body_link = sim.model.body_link.numpy()[:, e]
        B = design.morphology.num_bodies
        np.testing.assert_allclose(link_pos[body_link[:B], e], ref["pos"], **POS_TOL)


# ---- 7: forward kinematics -------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forward_kinematics_kernel(env, seed):
    """The forward_kinematics kernel at random states: link poses within 2e-5 m / 2e-6 (rotation
    matrix entries), twists within 1e-4."""
    check_links(env, random_state(env, seed))


def test_step_kinematics_output(env):
    """The link poses the dynamics kernel writes after a substep (used for contacts and
    observations) are the forward kinematics of the state it leaves, momentum correction included."""
    random_state(env, 3)
    env.sim.dynamics(env.sim.config.dt)
    assert not env.sim.state.env_status.numpy().any()
    check_links(env, read_state(env.sim))


def test_mirrored_legs_are_mirror_images(env):
    """Equal joint angles on a mirrored pair of legs give mirror-image poses about the carrying
    body's x-z plane: in that body's frame, p' = M p and R' = M R M (M = diag(1, -1, 1)). Checked
    on the kernel's output directly (not through the numpy kinematics), for every design, at
    random angles elsewhere (body joints included) and a random root pose."""
    sim, M = env.sim, np.diag([1.0, -1.0, 1.0])
    rng = np.random.default_rng(5)
    q = np.zeros((env.sizes.links, E))
    pairs_per_env = []
    for e, d in enumerate(env.designs):
        m = d.morphology
        q[1:m.num_dofs + 1, e] = rng.uniform(m.dof_lower, m.dof_upper)
        pairs = mirror_pairs(m)
        for a, b in pairs:
            da, db = m.body_dofs(a), m.body_dofs(b)
            assert len(da) == len(db)
            q[db + 1, e] = q[da + 1, e]
        pairs_per_env.append(pairs)
    root_pos = np.column_stack([rng.uniform(0, 5, E), rng.uniform(-1, 1, E), np.ones(E)])
    sim.state.root_pos.assign(root_pos.astype(np.float32))
    sim.state.root_rot.assign(np.array([random_quat(rng) for _ in range(E)], np.float32))
    sim.state.root_vel.zero_()
    sim.state.joint_q.assign(q.astype(np.float32))
    sim.state.joint_qd.zero_()
    sim.forward_kinematics()
    link_pos, link_rot = sim.state.link_pos.numpy().astype(np.float64), sim.state.link_rot.numpy().astype(np.float64)
    body_link = sim.model.body_link.numpy()
    for e, (d, pairs) in enumerate(zip(env.designs, pairs_per_env)):
        m = d.morphology
        assert len(pairs) >= 2  # every design has two or three mirrored pairs of legs
        carrier = {}
        for a, b in pairs:  # the body both legs hang from: the parent of the mirror subtree's root
            carrier[b] = m.body_parent[b] if m.body_mirrored[b] else carrier[m.body_parent[b]]
        for a, b in pairs:
            lc = body_link[carrier[b], e]
            Rc = quat_xyzw_to_matrix(link_rot[lc, e])
            def local(l):
                return (Rc.T @ (link_pos[l, e] - link_pos[lc, e]), Rc.T @ quat_xyzw_to_matrix(link_rot[l, e]))
            (pa, Ra), (pb, Rb) = local(body_link[a, e]), local(body_link[b, e])
            np.testing.assert_allclose(pb, M @ pa, atol=1e-5)
            np.testing.assert_allclose(Rb, M @ Ra @ M, atol=2e-6)


# ---- 6: observation kernels ------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_observations_match_numpy(env, seed):
    """Body, geom, DOF and global features from a numpy forward kinematics and the morphology,
    at random states: within 2e-5 (positions, inertia), 1e-4 (velocities), 1e-6 (the rest);
    padded slots exactly zero."""
    state = random_state(env, 10 + seed)
    env.observe()
    obs = {k: v.numpy().astype(np.float64) for k, v in env.obs.items()}
    bank, target = env.terrain, np.asarray(env.task.target_xy)
    env_terrain = env.sim.state.env_terrain.numpy()
    for e, design in enumerate(env.designs):
        m = design.morphology
        B, G, D = m.num_bodies, m.num_geoms, m.num_dofs
        ref = reference(design, state, e)
        root, R0 = state["pos"][e], quat_xyzw_to_matrix(state["rot"][e])

        # bodies: mass, 1/mass, COM - root (world), world inertia (xx yy zz xy xz yz), COM velocity, omega
        R = ref["R"]
        com = np.einsum("bij,bj->bi", R, m.body_com)
        I = R @ m.body_inertia @ R.transpose(0, 2, 1)
        body = np.column_stack([
            m.body_mass, 1.0 / m.body_mass, ref["pos"] + com - root, I[:, 0, 0], I[:, 1, 1], I[:, 2, 2],
            I[:, 0, 1], I[:, 0, 2], I[:, 1, 2], ref["v"] + np.cross(ref["w"], com), ref["w"],
        ])
        np.testing.assert_allclose(obs["body"][e, :B, :2], body[:, :2], rtol=1e-6)
        np.testing.assert_allclose(obs["body"][e, :B, 2:11], body[:, 2:11], **POS_TOL)
        np.testing.assert_allclose(obs["body"][e, :B, 11:], body[:, 11:], **VEL_TOL)

        # geoms: end points - root (world), radius, density, friction
        gb = m.geom_body
        ends = [ref["pos"][gb] + np.einsum("gij,gj->gi", R[gb], x) - root for x in (m.geom_from, m.geom_to)]
        np.testing.assert_allclose(obs["geom"][e, :G, :6], np.hstack(ends), **POS_TOL)
        np.testing.assert_allclose(obs["geom"][e, :G, 6:], np.column_stack([m.geom_radius, m.geom_density, m.geom_friction]),
                                   rtol=1e-6)

        # DOFs: q, qd, world axis, lower, upper, gear, armature, stiffness, damping, q scaled by its limits
        q, qd = state["q"][1:D + 1, e], state["qd"][1:D + 1, e]
        mid, half = (m.dof_upper + m.dof_lower) / 2, (m.dof_upper - m.dof_lower) / 2
        dof = np.column_stack([q, qd, ref["dof_axis"], m.dof_lower, m.dof_upper, m.dof_gear, m.dof_armature,
                               m.dof_stiffness, m.dof_damping, (q - mid) / half])
        np.testing.assert_allclose(obs["dof"][e, :D], dof, atol=2e-6, rtol=1e-6)

        # global: height above the terrain (bilinear), quaternion, root-axes twist (v, omega), target direction
        ground = height_at_np(bank.heights, env_terrain[e], bank.cell, bank.origin, root[0], root[1])
        assert e != 0 or ground > 0.4
        to_target = np.array([target[0] - root[0], target[1] - root[1], 0.0])
        glob = np.concatenate([[root[2] - ground], state["rot"][e], state["twist"][e][3:], state["twist"][e][:3],
                               R0.T @ to_target / np.linalg.norm(to_target)])
        np.testing.assert_allclose(obs["global"][e], glob, atol=2e-6, rtol=1e-6)

        # padding
        for key, n in (("body", B), ("geom", G), ("dof", D)):
            assert not obs[key][e, n:].any(), key
