"""Export a design as a MuJoCo model (MJCF), with the engine's contact and limit parameters.

Units are SI, angles radians, the up axis Z. Layout::

    <option>          the engine's substep (timestep), gravity, implicitfast, elliptic cones, noslip
    <worldbody>
      floor           a plane at z = 0 (Flat), optional
      b00_<part>      the root at its rest pose, with a free joint; children nested inside
        b01_<part>    pos/quat = the mount (``body_joint_pos``/``body_joint_quat``)
          j01_<joint>_0, _1, ..   one hinge per DOF, at the body origin, in hinge order
    <actuator>        one motor per hinge: gear = the DOF's gear, ctrlrange -1..1
    <custom>          per-hinge velocity limits (MuJoCo motors have none)

Bodies carry explicit ``<inertial>`` (mass, COM, full inertia tensor), so MuJoCo ignores the
geoms' mass (``inertiafromgeom="false"``). Several hinges in one body compose in order, each
axis carried by the hinges before it: MuJoCo's rule and ours (see :mod:`nlimb.grammar.morphology`).

Joint parameters map one to one: ``range`` = [lower, upper], ``damping``, ``armature``,
``stiffness`` with ``springref`` 0 (the engine's spring pulls to q = 0, the rest pose), and
the motor ``gear``. The engine clamps the action to [-1, 1] (``ctrlrange``). A drive's
velocity limit has no MuJoCo counterpart; it is kept as ``nlimb_velocity_limit`` numerics.

Friction: MuJoCo takes a contact's friction from the geom of higher ``priority``, so robot
geoms get priority 1 and their friction is the part's coefficient times the engine's
``terrain_friction`` (the engine multiplies the two). Robot geoms never touch each other
(``conaffinity`` 0), as in the engine.

Contact and limit softness (how the engine's penalty laws become MuJoCo's soft constraints).
With a negative ``solref = (-k, -b)`` ("direct" mode), one MuJoCo contact evolves as the
mass-normalised spring-damper ``r'' + b r' + k r = (1 - d) g`` [#]_, where ``r`` is the
penetration and ``d`` the impedance (``solimp``, constant here). The engine's penalty law on a
load of mass ``m`` is ``m r'' + c r' + K r = m g``. So ``k = K/m`` and ``b = c/m`` give the same
frequency and damping ratio, which decide bounce and settling; MuJoCo's resting penetration is
then (1 - d) of the engine's, or less where contacts share a body (fractions of a mm here). The
load ``m`` is:

- contacts: the engine applies ``K`` = ``contact_stiffness`` and ``c = 2 zeta sqrt(K m_s)``
  (``SimConfig.contact_damping``, ``zeta`` = ``contact_damping_ratio``) per contact sphere,
  ``m_s`` the sphere's share of its body's mass (the engine's ``sphere_mass``). MuJoCo's ``k``
  acts per unit load, so each geom's load is ``m_s`` (:func:`geom_sphere_mass`, the body's mass
  over the body's spheres), ``k = K / m_s`` and ``b = c / m_s = 2 zeta sqrt(k)``: the engine's
  frequency and damping ratio per sphere;
- joint limits: ``limit_stiffness``/``limit_damping`` [N m/rad, N m s/rad] act on the hinge, and
  the load is the hinge's effective inertia at rest with the rest of the robot free,
  ``1 / (M^-1)_ii`` of the joint-space mass matrix M (armature included), per hinge: MuJoCo
  scales a limit's softness by that same inverse weight (``dof_invweight0``), so a limit
  holding a load deflects as far as the engine's ((1 - d) of it; using the diagonal ``M_ii``
  instead made it 1.7 times too soft on a test arm).

``k`` and ``b`` are capped at MuJoCo's stable rate (as its ``refsafe`` rule for time constants,
at least two steps: ``k <= 1/(2 dt)^2``; and ``b <= 1/dt``, since MuJoCo's soft constraint
updates the velocity explicitly, by about ``1 - d b dt`` per step). At the engine's default substep
and stiffness the ``k`` cap binds for every sphere lighter than 1.2 kg (all of the reference
designs'), which makes MuJoCo's contacts softer than the engine's, and the ``b`` cap then holds
MuJoCo's damping ratio ``b / (2 sqrt(k))`` at 1 (critical) where the engine's ``zeta`` is larger.
Pass a shorter ``timestep`` to lift both (``b`` needs ``dt < 1 / (2 zeta sqrt(k))``).

Contacts use ``d`` = :data:`IMPEDANCE` = 0.9, MuJoCo's usual value: a small ``d`` would also
match the resting penetration, but it made MuJoCo's step unstable at the engine's substep
(sampled hexapods blew up with d = 0.01 on contacts). Joint limits use ``d`` =
:data:`LIMIT_IMPEDANCE` = 0.01, so that a limit holding the robot's weight deflects as far as the
engine's penalty limit does ((1 - d) of it); with d = 0.9 it held 10 times stiffer, and robots
resting on their limits stood up to 2 cm higher than in the engine. ``noslip_iterations``
removes the creep of MuJoCo's soft friction, leaving Coulomb friction that sticks, like the
engine's anchored friction.

.. [#] Measured (one contact, MuJoCo 3.17): the oscillation frequency is sqrt(k) and its decay
   exp(-b t / 2) whatever ``d``, and the resting penetration (1 - d) g / k (tests/engine/test_mjcf.py).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..files import write_atomic
from ..grammar.morphology import Morphology
from .model import capsule_sphere_count
from .simulator import SimConfig

__all__ = ["build_mjcf", "export_mjcf", "contact_solref", "limit_solref", "hinge_inertia", "mass_matrix", "geom_sphere_mass",
           "IMPEDANCE", "LIMIT_IMPEDANCE", "body_name", "joint_names"]

IMPEDANCE = 0.9  # solimp d of contacts (MuJoCo's default range); see the module docstring
LIMIT_IMPEDANCE = 0.01  # solimp d of joint limits: small, so a limit holding a load gives the engine's deflection
NOSLIP_ITERATIONS = 10  # MuJoCo's post-solve friction projection: soft friction creeps without it
FLOOR_SIZE = 50.0  # m, half-extent of the floor plane as drawn (collision is infinite)


def _morphology_and_id(design) -> tuple[Morphology, str]:
    if isinstance(design, Morphology):
        return design, design.canonical_id()
    return design.morphology, design.id


def body_name(m: Morphology, b: int) -> str:
    return f"b{b:02d}_{m.body_part[b]}"


def joint_names(m: Morphology) -> list[str]:
    """The MJCF joint name of each hinge DOF, in DOF order."""
    names = []
    for b in range(1, m.num_bodies):
        names += [f"j{b:02d}_{m.body_joint[b]}_{k}" for k in range(len(m.body_dofs(b)))]
    return names


def mass_matrix(m: Morphology) -> np.ndarray:
    """The joint-space mass matrix (6 + D, 6 + D) at rest, armature included: coordinates are
    the root's world linear and angular velocity, then the hinges in DOF order."""
    pos, rot = m.rest_transforms()
    com = pos + np.einsum("bij,bj->bi", rot, m.body_com)
    axis = np.einsum("dij,dj->di", rot[m.dof_body], m.dof_axis)  # at rest the earlier hinges are at 0
    ancestors = [[b] for b in range(m.num_bodies)]
    for b in range(1, m.num_bodies):
        ancestors[b] = ancestors[m.body_parent[b]] + [b]
    M = np.diag(np.concatenate([np.zeros(6), m.dof_armature]))
    for c in range(m.num_bodies):
        # Jacobians of body c's COM velocity (Jv) and angular velocity (Jw).
        Jv, Jw = np.zeros((3, 6 + m.num_dofs)), np.zeros((3, 6 + m.num_dofs))
        Jv[:, :3], Jw[:, 3:6] = np.eye(3), np.eye(3)
        r = com[c] - pos[0]
        Jv[:, 3:6] = -np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])  # w x r
        for d in np.flatnonzero(np.isin(m.dof_body, ancestors[c])):
            Jw[:, 6 + d] = axis[d]
            Jv[:, 6 + d] = np.cross(axis[d], com[c] - pos[m.dof_body[d]])  # hinges sit at the mount
        inertia = rot[c] @ m.body_inertia[c] @ rot[c].T
        M += m.body_mass[c] * Jv.T @ Jv + Jw.T @ inertia @ Jw
    return M


def hinge_inertia(m: Morphology) -> np.ndarray:
    """Each hinge's effective inertia [kg m^2] at rest, the rest of the robot free:
    1 / (M^-1)_ii, which is what MuJoCo weights a limit by (``1 / dof_invweight0``)."""
    return 1.0 / np.diag(np.linalg.inv(mass_matrix(m)))[6:]


def _direct_solref(stiffness, damping, load, timestep: float) -> np.ndarray:
    """(-k, -b) for a penalty law on ``load``, k and b capped for a stable step (MuJoCo's refsafe
    rule, time constant >= 2 timesteps: k <= 1/(2 dt)^2 and b <= 1/dt)."""
    k = np.minimum(stiffness / load, 0.25 / timestep**2)
    b = np.minimum(damping / load, 1.0 / timestep)
    return -np.stack([k, b], axis=-1)


def geom_sphere_mass(m: Morphology, sphere_spacing: float) -> np.ndarray:
    """Each geom's contact-sphere mass [kg] (G,): its body's mass over the body's contact spheres."""
    count = [capsule_sphere_count(float(np.linalg.norm(m.geom_to[g] - m.geom_from[g])), float(m.geom_radius[g]), sphere_spacing)
             for g in range(m.num_geoms)]
    per_body = np.bincount(m.geom_body, weights=count, minlength=m.num_bodies)
    return m.body_mass[m.geom_body] / per_body[m.geom_body]


def contact_solref(m: Morphology, config: SimConfig, timestep: float | None = None) -> np.ndarray:
    """Direct-mode ``solref`` (G, 2) of each geom, (-k [1/s^2], -b [1/s]) (module docstring)."""
    load = geom_sphere_mass(m, config.sphere_spacing)
    return _direct_solref(config.contact_stiffness, config.contact_damping(load), load, timestep or config.dt)


def limit_solref(m: Morphology, config: SimConfig, timestep: float | None = None) -> np.ndarray:
    """Direct-mode ``solreflimit`` (D, 2) of each hinge (module docstring)."""
    return _direct_solref(config.limit_stiffness, config.limit_damping, hinge_inertia(m), timestep or config.dt)


def _num(*values) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(values))


def _wxyz(q_xyzw) -> str:
    x, y, z, w = q_xyzw
    return _num(w, x, y, z)


def build_mjcf(design, config: SimConfig | None = None, *, floor: bool = True,
               noslip_iterations: int = NOSLIP_ITERATIONS, timestep: float | None = None) -> str:
    """The design as MJCF text (see the module docstring).

    Args:
        design: a :class:`nlimb.grammar.Design` (or a bare ``Morphology``).
        config: the engine settings to carry (timestep, gravity, contact and limit gains,
            terrain friction); the defaults when None.
        floor: add the plane z = 0.
        noslip_iterations: MuJoCo's ``noslip_iterations`` option.
        timestep: MuJoCo's step [s]; the engine's substep ``config.dt`` when None.
    """
    m, design_id = _morphology_and_id(design)
    config = config or SimConfig()
    config.validate()
    imp = _num(IMPEDANCE, IMPEDANCE, 0.001)
    limit_imp = _num(LIMIT_IMPEDANCE, LIMIT_IMPEDANCE, 0.001)
    timestep = float(timestep or config.dt)

    root = ET.Element("mujoco", model=f"nlimb_{design_id}")
    ET.SubElement(root, "compiler", angle="radian", inertiafromgeom="false", autolimits="true")
    ET.SubElement(root, "option", timestep=repr(timestep), gravity=_num(config.gravity),
                  integrator="implicitfast", cone="elliptic", noslip_iterations=str(int(noslip_iterations)))
    world = ET.SubElement(root, "worldbody")
    if floor:
        ET.SubElement(world, "geom", name="floor", type="plane", size=_num(FLOOR_SIZE, FLOOR_SIZE, 0.1),
                      contype="0", conaffinity="1", friction=_num(config.terrain_friction, 0, 0))

    solref = contact_solref(m, config, timestep)
    limit_ref = limit_solref(m, config, timestep)
    names = joint_names(m)
    bodies = []
    for b in range(m.num_bodies):
        parent = world if b == 0 else bodies[m.body_parent[b]]
        pos = m.body_joint_pos[b] + (np.array([0.0, 0.0, m.rest_root_height]) if b == 0 else 0.0)
        body = ET.SubElement(parent, "body", name=body_name(m, b), pos=_num(pos), quat=_wxyz(m.body_joint_quat[b]))
        bodies.append(body)
        I = m.body_inertia[b]
        ET.SubElement(body, "inertial", pos=_num(m.body_com[b]), mass=repr(float(m.body_mass[b])),
                      fullinertia=_num(I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]))
        if b == 0:
            ET.SubElement(body, "freejoint", name="root")
        for d in m.body_dofs(b):
            ET.SubElement(body, "joint", name=names[d], type="hinge", pos="0 0 0", axis=_num(m.dof_axis[d]),
                          range=_num(m.dof_lower[d], m.dof_upper[d]), limited="true",
                          damping=repr(float(m.dof_damping[d])), armature=repr(float(m.dof_armature[d])),
                          stiffness=repr(float(m.dof_stiffness[d])), springref="0",
                          solreflimit=_num(limit_ref[d]), solimplimit=limit_imp)
        for g in np.flatnonzero(m.geom_body == b):
            a, c = m.geom_from[g], m.geom_to[g]
            shape = dict(type="capsule", fromto=_num(a, c)) if np.linalg.norm(c - a) > 1e-9 else dict(type="sphere", pos=_num(a))
            ET.SubElement(body, "geom", name=f"g{g:02d}", size=repr(float(m.geom_radius[g])), **shape,
                          contype="1", conaffinity="0", priority="1", condim="3",
                          friction=_num(m.geom_friction[g] * config.terrain_friction, 0, 0),
                          solref=_num(solref[g]), solimp=imp)

    actuators = ET.SubElement(root, "actuator")
    for d, name in enumerate(names):
        ET.SubElement(actuators, "motor", name=f"a_{name}", joint=name, gear=repr(float(m.dof_gear[d])),
                      ctrlrange="-1 1", ctrllimited="true")
    if m.num_dofs:
        custom = ET.SubElement(root, "custom")
        for d, name in enumerate(names):
            ET.SubElement(custom, "numeric", name=f"nlimb_velocity_limit_{name}", data=repr(float(m.dof_velocity_limit[d])))
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


def export_mjcf(design, path: str | os.PathLike, config: SimConfig | None = None, **kwargs) -> Path:
    """Write the design as an MJCF file (``.xml``), atomically; returns the path. See :func:`build_mjcf`."""
    path = Path(path)
    if path.suffix.lower() != ".xml":
        raise ValueError(f"unsupported MJCF extension {path.suffix!r} (expected .xml)")
    write_atomic(path, build_mjcf(design, config, **kwargs))
    return path
