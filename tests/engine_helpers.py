"""Shared pieces of the engine tests: small hand-built robots, the largest reference hexapod, and
numpy references (forward kinematics, momentum, energy) written from the Morphology conventions,
independently of the packed model and the kernels."""

from __future__ import annotations

import numpy as np
import warp as wp

from nlimb.engine.model import PaddedSizes
from nlimb.engine.simulator import SimConfig, Simulator
from nlimb.engine.terrain import TerrainBank, heightfield_from_array, make_bank
from nlimb.grammar import Capsule, Design, Morphology, Part
from nlimb.grammar.morphology import quat_to_matrix

wp.config.quiet = True
DEVICE = "cpu"


# ---- robots ----------------------------------------------------------------------------------
def body_morphology(bodies: list[dict]) -> Morphology:
    """A Morphology from body specs (depth-first order, body 0 the root).

    Each spec: ``geoms`` [(from, to, radius)] in the body frame, optional ``parent``,
    ``pos`` (mount in the parent frame), ``quat`` (x, y, z, w), ``density`` (1000), ``friction``
    (1.0), ``hinges`` [(axis, lower, upper)] and per-joint ``damping``, ``armature``,
    ``stiffness``, ``gear``, ``velocity_limit``.
    """
    fields = {k: [] for k in ("body_part", "body_parent", "body_mount", "body_joint", "body_mirrored", "body_joint_pos",
                              "body_joint_quat", "body_mass", "body_com", "body_inertia", "geom_body", "geom_from",
                              "geom_to", "geom_radius", "geom_density", "geom_friction", "dof_body", "dof_axis",
                              "dof_lower", "dof_upper", "dof_gear", "dof_damping", "dof_armature", "dof_stiffness",
                              "dof_velocity_limit")}
    for b, spec in enumerate(bodies):
        density, friction = spec.get("density", 1000.0), spec.get("friction", 1.0)
        part = Part(f"p{b}", tuple(Capsule(tuple(a), tuple(c), r) for a, c, r in spec["geoms"]), density, friction)
        mass, com, inertia = part.mass_properties()
        fields["body_part"].append(part.name)
        fields["body_parent"].append(spec.get("parent", b - 1) if b else -1)
        fields["body_mount"].append("m" if b else "")
        fields["body_joint"].append(f"j{b}" if b else "")
        fields["body_mirrored"].append(False)
        fields["body_joint_pos"].append(spec.get("pos", (0.0, 0.0, 0.0)))
        fields["body_joint_quat"].append(spec.get("quat", (0.0, 0.0, 0.0, 1.0)))
        fields["body_mass"].append(mass)
        fields["body_com"].append(com)
        fields["body_inertia"].append(inertia)
        for a, c, r in spec["geoms"]:
            fields["geom_body"].append(b)
            fields["geom_from"].append(a)
            fields["geom_to"].append(c)
            fields["geom_radius"].append(r)
            fields["geom_density"].append(density)
            fields["geom_friction"].append(friction)
        for axis, lo, hi in spec.get("hinges", []) if b else []:
            fields["dof_body"].append(b)
            fields["dof_axis"].append(axis)
            fields["dof_lower"].append(lo)
            fields["dof_upper"].append(hi)
            for name, default in (("gear", 10.0), ("damping", 0.0), ("armature", 0.0), ("stiffness", 0.0),
                                  ("velocity_limit", 100.0)):
                fields[f"dof_{name}"].append(spec.get(name, default))
    ints = ("body_parent", "geom_body", "dof_body")
    arrays = {k: (list(v) if k in ("body_part", "body_mount", "body_joint") else
                  np.array(v, dtype=int if k in ints else bool if k == "body_mirrored" else float)) for k, v in fields.items()}
    for k, shape in (("dof_axis", (-1, 3)), ("geom_from", (-1, 3)), ("geom_to", (-1, 3))):
        arrays[k] = arrays[k].reshape(shape)
    m = Morphology(**arrays, rest_root_height=0.0)
    m.check()
    return m


def with_joint_params(m: Morphology, **values) -> Morphology:
    """A copy of ``m`` with every DOF's ``dof_<name>`` set to ``values[name]``."""
    d = m.to_dict()
    for name, v in values.items():
        d[f"dof_{name}"] = [float(v)] * m.num_dofs
    return Morphology.from_dict(d)


def build_design(grammar, choice: dict[str, str]) -> Design:
    """Expand the first nonterminal again and again with the rule named ``choice[symbol]``."""
    pd = grammar.start_design()
    while not pd.is_complete():
        index, options = pd.expansions()[0]
        symbol = pd.elements()[index].symbol
        rule = next(r for r in options if grammar.rules[r].name == choice[symbol])
        pd.apply(index, rule)
    return pd.to_design()


LARGEST = dict(START="three_segments", BODY_PART="big_body", BODY_JOINT="body_sphere", SHOULDER_JOINT="shoulder_sphere",
               FIRST_LIMB_PART="two_link_leg", SECOND_LIMB_PART="second_limb", LIMB_PART="big_limb",
               LIMB_JOINT="limb_knee")
SMALLEST = dict(START="two_segments", BODY_PART="small_body", BODY_JOINT="body_pitch", SHOULDER_JOINT="shoulder_yaw",
                FIRST_LIMB_PART="one_link_leg", SECOND_LIMB_PART="second_limb", LIMB_PART="small_limb",
                LIMB_JOINT="limb_pitch")


def largest_hexapod(grammar) -> Design:
    """15 bodies, 30 DOFs: three big segments, sphere body and shoulder joints, two-link legs."""
    return build_design(grammar, LARGEST)


def smallest_quadruped(grammar) -> Design:
    return build_design(grammar, SMALLEST)


# ---- simulators ------------------------------------------------------------------------------
def flat_bank() -> TerrainBank:
    return make_bank("flat", 1, seed=0)


def slope_bank(theta: float, x_range=(-2.0, 8.0), width=2.0, cell=0.1) -> TerrainBank:
    """A plane falling along +x at angle ``theta`` [rad]: h = -x tan(theta) (exact on the mesh)."""
    nx = int(round((x_range[1] - x_range[0]) / cell)) + 1
    ny = int(round(width / cell)) + 1
    xs = x_range[0] + cell * np.arange(nx)
    h = np.repeat((-xs * np.tan(theta))[:, None], ny, axis=1)
    field = heightfield_from_array(h, cell=cell, origin=(x_range[0], -width / 2), name="slope")
    return TerrainBank.from_heightfields([field])


def make_sim(designs, config: SimConfig | None = None, terrain: TerrainBank | None = None, sizes=None) -> Simulator:
    """A CPU simulator holding ``designs`` (Designs or Morphologies), one env each."""
    designs = [d if isinstance(d, Design) else Design(d) for d in designs]
    sizes = sizes or PaddedSizes.for_designs(designs)
    sim = Simulator(sizes, len(designs), terrain or flat_bank(), config=config or SimConfig(), device=DEVICE)
    sim.set_designs(np.arange(len(designs)), designs)
    return sim


def set_state(sim: Simulator, root_pos=None, root_rot=None, root_vel=None, joint_q=None, joint_qd=None):
    """Write state arrays from numpy (joint arrays are [link, env]) and recompute the link poses."""
    for name, value in (("root_pos", root_pos), ("root_rot", root_rot), ("root_vel", root_vel),
                        ("joint_q", joint_q), ("joint_qd", joint_qd)):
        if value is not None:
            getattr(sim.state, name).assign(np.asarray(value, np.float32))
    sim.state.env_status.zero_()
    sim.forward_kinematics()


# ---- numpy references ------------------------------------------------------------------------
def axis_angle(axis, angle) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def quat_xyzw_to_matrix(q) -> np.ndarray:
    q = np.asarray(q, float)
    return quat_to_matrix(q / np.linalg.norm(q))


def random_quat(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def numpy_kinematics(m: Morphology, root_pos, root_R, q, qd=None, omega0=None, v0=None) -> dict:
    """Forward kinematics of a morphology in float64, from the Morphology conventions only
    (body tree, mounts, hinges in series), not from the packed model.

    ``q``/``qd`` are per DOF; ``omega0``/``v0`` the root's angular velocity and origin velocity
    in world axes. Per body: world origin ``pos`` (B, 3), rotation ``R`` (B, 3, 3), angular
    velocity ``w`` and origin velocity ``v`` (B, 3). Per DOF, the frame after its hinge (the
    packed model's link for that DOF): ``dof_pos``, ``dof_R``, ``dof_w``, ``dof_v``, and the hinge
    axis in world axes ``dof_axis`` (the same before and after the hinge's own rotation).
    """
    B, D = m.num_bodies, m.num_dofs
    qd = np.zeros(D) if qd is None else qd
    out = {k: np.zeros((B, 3)) for k in ("pos", "w", "v")}
    out.update({k: np.zeros((D, 3)) for k in ("dof_pos", "dof_w", "dof_v", "dof_axis")})
    out["R"], out["dof_R"] = np.zeros((B, 3, 3)), np.zeros((D, 3, 3))
    out["pos"][0], out["R"][0] = root_pos, root_R
    out["w"][0] = np.zeros(3) if omega0 is None else omega0
    out["v"][0] = np.zeros(3) if v0 is None else v0
    for b in range(1, B):
        p = m.body_parent[b]
        pos = out["pos"][p] + out["R"][p] @ m.body_joint_pos[b]
        v = out["v"][p] + np.cross(out["w"][p], pos - out["pos"][p])  # hinges sit at the mount
        frame = out["R"][p] @ quat_to_matrix(m.body_joint_quat[b])
        w = out["w"][p].copy()
        for d in m.body_dofs(b):
            axis = frame @ m.dof_axis[d]
            frame = frame @ axis_angle(m.dof_axis[d], q[d])
            w = w + axis * qd[d]
            out["dof_axis"][d], out["dof_R"][d], out["dof_pos"][d], out["dof_w"][d], out["dof_v"][d] = axis, frame, pos, w, v
        out["pos"][b], out["R"][b], out["w"][b], out["v"][b] = pos, frame, w, v
    return out


def mirror_pairs(m: Morphology) -> list[tuple[int, int]]:
    """(original, mirror) body pairs over whole mirrored subtrees.

    A mirrored edge's subtree directly follows its original (depth-first order), so the
    original's subtree is bodies [twin, b) and the mirror's is [b, 2b - twin).
    """
    pairs = []
    for b in range(1, m.num_bodies):
        if m.body_mirrored[b]:
            twin = max(c for c in range(b) if m.body_parent[c] == m.body_parent[b] and not m.body_mirrored[c]
                       and m.body_mount[c] == m.body_mount[b])
            pairs += [(twin + k, b + k) for k in range(b - twin)]
    return pairs


def link_arrays(sim: Simulator, env: int) -> dict:
    """One env's link poses/twists and mass properties, as float64 numpy."""
    n = int(sim.model.env_num_links.numpy()[env])
    def col(a):
        return a.numpy()[:n, env].astype(np.float64)
    return dict(
        n=n, pos=col(sim.state.link_pos), rot=col(sim.state.link_rot), vel=col(sim.state.link_vel),
        mass=col(sim.model.link_mass), com=col(sim.model.link_com), inertia=col(sim.model.link_inertia),
        qd=col(sim.state.joint_qd), armature=col(sim.model.dof_armature),
    )


def momentum(sim: Simulator, env: int, point=(0.0, 0.0, 0.0)):
    """World linear momentum [kg m/s] and angular momentum about a fixed world point [kg m^2/s]."""
    a = link_arrays(sim, env)
    P, L = np.zeros(3), np.zeros(3)
    for l in range(a["n"]):
        R = quat_xyzw_to_matrix(a["rot"][l])
        w, v_origin = a["vel"][l][:3], a["vel"][l][3:]
        r = R @ a["com"][l]
        p = a["mass"][l] * (v_origin + np.cross(w, r))
        P += p
        L += R @ a["inertia"][l] @ R.T @ w + np.cross(a["pos"][l] + r - np.asarray(point), p)
    return P, L


def energy(sim: Simulator, env: int, gravity=(0.0, 0.0, 0.0)) -> float:
    """Kinetic energy of the links plus the joints' armature (rotor) energy, minus m g.x_com [J]."""
    a = link_arrays(sim, env)
    E = 0.5 * float(np.sum(a["armature"][1:] * a["qd"][1:] ** 2))
    g = np.asarray(gravity, float)
    for l in range(a["n"]):
        R = quat_xyzw_to_matrix(a["rot"][l])
        w, v_origin = a["vel"][l][:3], a["vel"][l][3:]
        r = R @ a["com"][l]
        v = v_origin + np.cross(w, r)
        E += 0.5 * a["mass"][l] * v @ v + 0.5 * w @ (R @ a["inertia"][l] @ R.T) @ w
        E -= a["mass"][l] * g @ (a["pos"][l] + r)
    return E


def body_momentum_energy(sim: Simulator, m: Morphology, env: int = 0, point=(0.0, 0.0, 0.0)):
    """World linear momentum [kg m/s], angular momentum about a fixed world point [kg m^2/s] and
    kinetic energy (bodies plus armature) [J] of one env, from its reduced state alone: body poses
    and velocities by :func:`numpy_kinematics`, masses and inertias from the Morphology. Nothing of
    the engine's link arrays or packed model is used, so it checks the dynamics, not the projection."""
    root_pos = sim.state.root_pos.numpy()[env].astype(np.float64)
    R0 = quat_xyzw_to_matrix(sim.state.root_rot.numpy()[env])
    twist = sim.state.root_vel.numpy()[env].astype(np.float64)  # root axes
    q = sim.state.joint_q.numpy()[1:m.num_dofs + 1, env].astype(np.float64)
    qd = sim.state.joint_qd.numpy()[1:m.num_dofs + 1, env].astype(np.float64)
    k = numpy_kinematics(m, root_pos, R0, q, qd, omega0=R0 @ twist[:3], v0=R0 @ twist[3:])
    P, L = np.zeros(3), np.zeros(3)
    E = 0.5 * float(np.sum(m.dof_armature * qd**2))
    for b in range(m.num_bodies):
        R, w = k["R"][b], k["w"][b]
        r = R @ m.body_com[b]
        v = k["v"][b] + np.cross(w, r)
        I = R @ m.body_inertia[b] @ R.T
        P += m.body_mass[b] * v
        L += I @ w + np.cross(k["pos"][b] + r - np.asarray(point), m.body_mass[b] * v)
        E += 0.5 * m.body_mass[b] * v @ v + 0.5 * w @ I @ w
    return P, L, E
