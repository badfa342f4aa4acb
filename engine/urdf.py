"""Export a design as a URDF, for ROS tools (robot_state_publisher, RViz, MoveIt, Gazebo).

Units are SI, angles radians. URDF joints have one axis and connect two links, so:

- each body is a link ``bNN_<part>`` with its ``<inertial>`` (mass, COM, full inertia tensor
  about the COM, in the body frame); the root link is the floating base (URDF has no free joint);
- a joint of k hinges becomes k revolute joints ``jNN_<joint>_<i>`` in series, joined by massless
  links ``bNN_<part>_hinge<i>``: the first joint's origin is the mount (``body_joint_pos``/
  ``body_joint_quat``), the others sit at the same point, and each axis is in the frame left by
  the hinges before it, as in :mod:`nlimb.grammar.morphology`, so URDF's chain gives our poses;
- a body with no hinge is attached by a fixed joint;
- ``<limit>``: lower/upper [rad], effort = gear [N m] (the torque at |action| = 1), velocity
  [rad/s]; ``<dynamics damping>`` [N m s/rad]. URDF has no joint spring or armature; they are
  left out (the MJCF and USD exports carry them);
- each capsule's collision (and visual) is a cylinder plus a sphere at each end, as URDF has no
  capsule primitive; a zero-length capsule is one sphere;
- friction goes in Gazebo's ``<gazebo reference>`` extension (``mu1``/``mu2``), which other
  URDF readers ignore.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..files import write_atomic
from ..grammar.morphology import Morphology, quat_to_matrix, rotation_between
from .mjcf import _morphology_and_id, _num, body_name, joint_names

__all__ = ["build_urdf", "export_urdf", "hinge_link_name"]


def hinge_link_name(m: Morphology, b: int, k: int) -> str:
    """The massless link after hinge k of body b's joint (all but the last hinge have one)."""
    return f"{body_name(m, b)}_hinge{k}"


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF's fixed-axis roll, pitch, yaw of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(R[2, 0]) < 1.0 - 1e-12:
        roll, yaw = np.arctan2(R[2, 1], R[2, 2]), np.arctan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put all of the remaining rotation in yaw
        roll, yaw = 0.0, np.arctan2(-R[0, 1], R[1, 1])
    return float(roll), float(pitch), float(yaw)


def _origin(parent: ET.Element, xyz, R=None):
    return ET.SubElement(parent, "origin", xyz=_num(xyz), rpy=_num(_rpy(np.eye(3) if R is None else R)))


def _capsule_shapes(link: ET.Element, a: np.ndarray, c: np.ndarray, radius: float):
    """A capsule from a to c as cylinder + end spheres, for both collision and visual."""
    length = float(np.linalg.norm(c - a))
    pieces = [(a, None, ("sphere", dict(radius=repr(radius))))]
    if length > 1e-9:
        R = rotation_between(np.array([0.0, 0.0, 1.0]), (c - a) / length)  # URDF cylinders run along z
        pieces += [(0.5 * (a + c), R, ("cylinder", dict(radius=repr(radius), length=repr(length)))),
                   (c, None, ("sphere", dict(radius=repr(radius))))]
    for kind in ("collision", "visual"):
        for center, R, (shape, attrs) in pieces:
            element = ET.SubElement(link, kind)
            _origin(element, center, R)
            ET.SubElement(ET.SubElement(element, "geometry"), shape, **attrs)


def build_urdf(design) -> str:
    """The design as URDF text (see the module docstring)."""
    m, design_id = _morphology_and_id(design)
    robot = ET.Element("robot", name=f"nlimb_{design_id}")
    names = joint_names(m)
    for b in range(m.num_bodies):
        link = ET.SubElement(robot, "link", name=body_name(m, b))
        inertial = ET.SubElement(link, "inertial")
        _origin(inertial, m.body_com[b])
        ET.SubElement(inertial, "mass", value=repr(float(m.body_mass[b])))
        I = m.body_inertia[b]
        ET.SubElement(inertial, "inertia", **{k: repr(float(I[i, j])) for k, (i, j) in
                                              dict(ixx=(0, 0), ixy=(0, 1), ixz=(0, 2), iyy=(1, 1), iyz=(1, 2), izz=(2, 2)).items()})
        for g in np.flatnonzero(m.geom_body == b):
            _capsule_shapes(link, m.geom_from[g], m.geom_to[g], float(m.geom_radius[g]))
        if b == 0:
            continue
        dofs = m.body_dofs(b)
        parent = body_name(m, m.body_parent[b])
        if len(dofs) == 0:
            joint = ET.SubElement(robot, "joint", name=f"j{b:02d}_{m.body_joint[b] or 'fixed'}", type="fixed")
            ET.SubElement(joint, "parent", link=parent)
            ET.SubElement(joint, "child", link=body_name(m, b))
            _origin(joint, m.body_joint_pos[b], quat_to_matrix(m.body_joint_quat[b]))
        for k, d in enumerate(dofs):
            child = body_name(m, b) if k == len(dofs) - 1 else hinge_link_name(m, b, k)
            if k < len(dofs) - 1:
                ET.SubElement(robot, "link", name=child)
            joint = ET.SubElement(robot, "joint", name=names[d], type="revolute")
            ET.SubElement(joint, "parent", link=parent)
            ET.SubElement(joint, "child", link=child)
            if k == 0:
                _origin(joint, m.body_joint_pos[b], quat_to_matrix(m.body_joint_quat[b]))
            else:
                _origin(joint, np.zeros(3))
            ET.SubElement(joint, "axis", xyz=_num(m.dof_axis[d]))
            ET.SubElement(joint, "limit", lower=repr(float(m.dof_lower[d])), upper=repr(float(m.dof_upper[d])),
                          effort=repr(float(m.dof_gear[d])), velocity=repr(float(m.dof_velocity_limit[d])))
            ET.SubElement(joint, "dynamics", damping=repr(float(m.dof_damping[d])), friction="0.0")
            parent = child
    for b in range(m.num_bodies):
        friction = m.geom_friction[m.geom_body == b]
        if len(friction):
            gazebo = ET.SubElement(robot, "gazebo", reference=body_name(m, b))
            for key in ("mu1", "mu2"):
                ET.SubElement(gazebo, key).text = repr(float(friction.max()))
    ET.indent(robot)
    return '<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n"


def export_urdf(design, path: str | os.PathLike) -> Path:
    """Write the design as a URDF file (``.urdf``), atomically; returns the path."""
    path = Path(path)
    if path.suffix.lower() != ".urdf":
        raise ValueError(f"unsupported URDF extension {path.suffix!r} (expected .urdf)")
    write_atomic(path, build_urdf(design))
    return path
