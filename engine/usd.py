"""Export a design as a USD physics asset (UsdPhysics schemas), loadable by Newton and PhysX.

Units are SI (metersPerUnit = kilogramsPerUnit = 1) and the up axis is Z; as USD requires,
joint limits are in degrees, angular drive and limit gains per degree and velocity limits in
deg/s.

Stage layout (``/World`` is the default prim)::

    /World/PhysicsScene                     the engine's gravity and substep rate
    /World/Robot                            ArticulationRootAPI, nlimb:designId
    /World/Robot/b00_<part> ...             one Xform per body (RigidBodyAPI, MassAPI),
        collider_<g>                        flat (not nested), at its rest pose
    /World/Robot/Materials/<part>           physics material of each part (friction, contact gains)
    /World/Robot/Joints/j01_<joint> ...     one joint per non-root body

The root body gets no joint, so importers make it floating (Newton adds a free joint).

Joints. A single-hinge joint is a ``PhysicsRevoluteJoint``. A multi-hinge joint (2 or 3
mutually orthogonal hinges at one point, e.g. the reference's sphere joints) is one generic
``PhysicsJoint`` (a D6): translations locked, one ``PhysicsLimitAPI`` per rotation axis, and the
joint frame (``localRot0``/``localRot1``) rotated so that hinge k is the frame's k-th axis:
hinge 0 -> rotX, hinge 1 -> rotY, hinge 2 -> rotZ (a 2-hinge joint locks rotZ). For a left-handed
hinge triple the frame takes -a2 as its Z axis, and that DOF's coordinate is negated
(``nlimb:dofSign`` = -1, limits flipped). Mirrored legs' triples such as (-x, y, -z) are
right-handed, so every reference joint maps with sign +1.

How Newton 1.8 reads it (``newton/_src/usd/_joints.py`` and ``sim/articulation.py``):

- ``UsdPhysics`` lists a D6 joint's limits in the order TransX..TransZ, RotX, RotY, RotZ
  whatever order the limits were applied in; Newton keeps the free ones (low < high) in that
  order, so the DOF order is rotX, rotY, rotZ = our hinge order. Each DOF's axis is the unit
  X, Y or Z of the joint frame (``joint_axis``), and ``joint_X_p`` carries the frame rotation.
- Newton composes a 2- or 3-axis rotational D6 intrinsically, each later axis carried by the
  rotations before it: ``R = R(a0, q0) R(a1, q1) R(a2, q2)``. That is our serial-hinge convention
  (``dof_axis[k]`` is in the frame left by hinges 0..k-1), so with sign +1 the coordinates, limits
  and body poses agree for every q, not only at rest.
- Where they differ: Newton recovers D6 coordinates from body poses by an Euler decomposition
  (maximal-coordinate solvers, ``eval_ik``), which is ambiguous past +-90 deg on the middle axis
  (gimbal lock); our hinges are plain serial coordinates with no such branch. Newton also puts a
  D6 joint's linear DOFs first (none here). A 1-hinge joint is Newton's REVOLUTE type, not a D6.
- The root gets Newton's FREE joint: q = root body origin [m] + quaternion (x, y, z, w), but
  qd = (linear velocity of the root's COM, angular velocity), both in the world frame.
- Newton names bodies and joints by prim path (``model.body_label``/``joint_label``); its order
  follows its own DFS over joints, so match by path (``nlimb:bodyIndex``), not by position.

Drives and passive parameters. Each hinge gets an angular ``PhysicsDriveAPI`` (``angular`` on a
revolute joint, ``rotX``/``rotY``/``rotZ`` on a D6) with ``maxForce`` = gear [N m] (the torque at
|action| = 1, also the effort limit) and target position and velocity 0. With
``damping="drive"`` (default, the PhysX convention) the drive carries the passive spring and
damping: stiffness = the joint stiffness and damping = the joint damping (both per degree), so
Newton's default ``add_usd`` reads ``joint_target_ke``/``joint_target_kd`` and the rest angle
``joint_target_pos`` = 0 (the rest pose). Caveats of the drive form: PhysX clamps the drive's
whole force at ``maxForce``, and Newton drops the target PD term while a joint is past a limit;
ours keeps spring and damping on everywhere. With ``damping="passive"`` the drive has no gains
(Newton: effort mode), the damping is ``newton:damping`` (Newton's ``joint_damping``) and the
spring ``mjc:stiffness`` [N m/rad] (``joint_stiffness``, read with ``SchemaResolverMjc``),
which is the engine's law exactly. Armature [kg m^2], velocity limit [deg/s] and the limit
spring-damper (``newton:limitStiffness``/``newton:limitDamping``, per degree, from
``SimConfig.limit_stiffness``/``limit_damping``) use Newton's ``NewtonJointAPI``, which
broadcasts one value to all DOFs of a joint.

Contacts. Each part's physics material has its friction coefficient (times
``SimConfig.terrain_friction``, which the engine multiplies in) as static and dynamic friction,
restitution 0, and in Newton's ``NewtonMaterialAPI`` the contact spring-damper
``newton:contactStiffness`` [N/m] and ``newton:contactDamping`` [N s/m], and no torsional or
rolling friction. The engine applies both per contact sphere, its damping
``2 zeta sqrt(k m_s)`` for the sphere's mass share ``m_s`` (``SimConfig.contact_damping``);
Newton applies them per contact point and averages a pair's two values, so every material of a
design carries one damping, the engine's at the design's mean sphere mass (its mass over its
contact spheres), the value :func:`nlimb.engine.newton_bridge.replicated_model` gives Newton. The scene's ``newton:timeStepsPerSecond`` is the engine's substep rate and its
gravity the engine's.

Every joint also stores our per-hinge values in SI units (rad) as ``nlimb:`` custom attributes,
the lossless record of the morphology: ``nlimb:dofIndex``, ``nlimb:hingeAxis`` (``dof_axis``,
body frame), ``nlimb:dofSign``, ``nlimb:lower``/``nlimb:upper`` [rad], ``nlimb:gear`` [N m],
``nlimb:damping`` [N m s/rad], ``nlimb:armature`` [kg m^2], ``nlimb:stiffness`` [N m/rad],
``nlimb:velocityLimit`` [rad/s]. Bodies store ``nlimb:bodyIndex`` and ``nlimb:part``.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Literal

import numpy as np

from ..files import write_atomic
from ..grammar.morphology import Morphology, matrix_to_quat, quat_to_matrix, rotation_between
from .newton_bridge import design_contact_damping
from .simulator import SimConfig

__all__ = ["export_usd", "build_stage", "ROBOT_PATH", "JOINTS_PATH"]

WORLD_PATH = "/World"
ROBOT_PATH = "/World/Robot"
JOINTS_PATH = "/World/Robot/Joints"
MATERIALS_PATH = "/World/Robot/Materials"

_ROT_DOFS = ("rotX", "rotY", "rotZ")
_AXIS_TOKENS = ("X", "Y", "Z")
_ORTHO_TOL = 1e-6


# ---- small rotation helpers (numpy; quaternions (x, y, z, w)) --------------------------------
def _principal_axes(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues and a *proper* rotation R (columns = principal axes) with I = R diag(d) R^T."""
    d, r = np.linalg.eigh(0.5 * (inertia + inertia.T))
    if np.linalg.det(r) < 0:  # eigh may return a reflection; flipping one axis keeps I
        r[:, 2] = -r[:, 2]
    return d, r


def _hinge_frame(axes: np.ndarray, path: str) -> tuple[np.ndarray, list[str], list[int]]:
    """Joint-frame rotation (in the body frame) putting hinge k on a frame axis.

    Returns (R, axis tokens or D6 DOF names per hinge, sign per hinge): a hinge's coordinate
    in the USD joint equals sign * our coordinate.
    """
    n = len(axes)
    if n == 1:
        # Keep the nearest principal axis, so an axis-aligned hinge reads naturally ("Y").
        k = int(np.argmax(np.abs(axes[0])))
        return rotation_between(np.eye(3)[k], axes[0]), [_AXIS_TOKENS[k]], [1]
    if n > 3:
        raise ValueError(f"{path}: a joint of {n} hinges cannot be one USD joint (at most 3 rotations)")
    gram = axes @ axes.T
    if np.max(np.abs(gram - np.eye(n))) > _ORTHO_TOL:
        raise ValueError(f"{path}: a multi-hinge joint needs mutually orthogonal hinge axes to become a USD D6 joint")
    x, y = axes[0], axes[1]
    z = np.cross(x, y)
    signs = [1, 1]
    if n == 3:
        signs.append(1 if np.dot(z, axes[2]) > 0 else -1)
    return np.column_stack([x, y, z]), list(_ROT_DOFS[:n]), signs


def _joint_scalar(values: np.ndarray, what: str, path: str) -> float:
    # NewtonJointAPI attributes broadcast to every DOF of a joint.
    if np.ptp(values) > 1e-12 * max(1.0, float(np.max(np.abs(values)))):
        raise ValueError(f"{path}: hinges of one joint have different {what}; NewtonJointAPI holds one value per joint")
    return float(values[0])


# ---- stage construction ---------------------------------------------------------------------
def _morphology_and_id(design) -> tuple[Morphology, str]:
    if isinstance(design, Morphology):
        return design, design.canonical_id()
    return design.morphology, design.id


def build_stage(design, *, damping: Literal["drive", "passive"] = "drive", config: SimConfig | None = None):
    """The design as an in-memory ``Usd.Stage`` (see the module docstring for its layout).

    Args:
        design: a :class:`nlimb.grammar.Design` (or a bare ``Morphology``).
        damping: ``"drive"`` puts the joint damping [N m s/rad] and the passive spring in the
            angular drives (PhysX convention, read by Newton's default import);
            ``"passive"`` puts them in ``newton:damping`` and ``mjc:stiffness``.
        config: the engine settings to carry (substep, gravity, contact and limit gains,
            terrain friction); the defaults when None.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, UsdShade

    if damping not in ("drive", "passive"):
        raise ValueError(f"damping must be 'drive' or 'passive', not {damping!r}")
    m, design_id = _morphology_and_id(design)
    config = config or SimConfig()
    config.validate()
    deg = 180.0 / np.pi

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, WORLD_PATH)
    stage.SetDefaultPrim(world.GetPrim())

    def f3(v):
        return Gf.Vec3f(*map(float, v))
    def quatf(q):
        return Gf.Quatf(float(q[3]), float(q[0]), float(q[1]), float(q[2]))

    scene = UsdPhysics.Scene.Define(stage, f"{WORLD_PATH}/PhysicsScene")
    gravity = np.asarray(config.gravity, float)
    g = float(np.linalg.norm(gravity))
    scene.CreateGravityDirectionAttr(f3(gravity / g if g > 0 else [0.0, 0.0, -1.0]))
    scene.CreateGravityMagnitudeAttr(g)
    scene.GetPrim().AddAppliedSchema("NewtonSceneAPI")
    scene.GetPrim().CreateAttribute("newton:timeStepsPerSecond", Sdf.ValueTypeNames.Int, custom=True).Set(
        int(round(1.0 / config.dt)))

    robot = UsdGeom.Xform.Define(stage, ROBOT_PATH)
    UsdPhysics.ArticulationRootAPI.Apply(robot.GetPrim())
    robot.GetPrim().CreateAttribute("nlimb:designId", Sdf.ValueTypeNames.String, custom=True).Set(design_id)

    UsdGeom.Scope.Define(stage, MATERIALS_PATH)
    UsdGeom.Scope.Define(stage, JOINTS_PATH)

    # One physics material per part (friction is a part property).
    materials = {}
    contact_damping = design_contact_damping(m, config)
    for g in range(m.num_geoms):
        part = m.body_part[m.geom_body[g]]
        if part in materials:
            continue
        mat = UsdShade.Material.Define(stage, f"{MATERIALS_PATH}/{part}")
        api = UsdPhysics.MaterialAPI.Apply(mat.GetPrim())
        mu = float(m.geom_friction[g] * config.terrain_friction)  # the engine multiplies the two
        api.CreateStaticFrictionAttr(mu)
        api.CreateDynamicFrictionAttr(mu)
        api.CreateRestitutionAttr(0.0)
        # Newton's material schema: the contact spring-damper, and no torsional or rolling friction.
        mat.GetPrim().AddAppliedSchema("NewtonMaterialAPI")
        for name, value in (("newton:contactStiffness", config.contact_stiffness), ("newton:contactDamping", contact_damping),
                            ("newton:torsionalFriction", 0.0), ("newton:rollingFriction", 0.0)):
            mat.GetPrim().CreateAttribute(name, Sdf.ValueTypeNames.Float, custom=True).Set(float(value))
        materials[part] = mat

    # Bodies: flat Xforms at their rest pose in the world.
    pos, rot = m.rest_transforms()
    pos = pos + np.array([0.0, 0.0, m.rest_root_height])
    body_paths = [f"{ROBOT_PATH}/b{b:02d}_{m.body_part[b]}" for b in range(m.num_bodies)]
    for b, path in enumerate(body_paths):
        xf = UsdGeom.Xform.Define(stage, path)
        xf.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*pos[b]))
        q = matrix_to_quat(rot[b])
        xf.AddOrientOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Quatd(q[3], q[0], q[1], q[2]))
        prim = xf.GetPrim()
        UsdPhysics.RigidBodyAPI.Apply(prim)
        mass = UsdPhysics.MassAPI.Apply(prim)
        mass.CreateMassAttr(float(m.body_mass[b]))
        mass.CreateCenterOfMassAttr(f3(m.body_com[b]))
        diag, axes = _principal_axes(m.body_inertia[b])
        mass.CreateDiagonalInertiaAttr(f3(diag))
        mass.CreatePrincipalAxesAttr(quatf(matrix_to_quat(axes)))
        prim.CreateAttribute("nlimb:bodyIndex", Sdf.ValueTypeNames.Int, custom=True).Set(b)
        prim.CreateAttribute("nlimb:part", Sdf.ValueTypeNames.String, custom=True).Set(m.body_part[b])

    # Capsule colliders: USD capsules run along a local axis, so each gets its own frame.
    for g in range(m.num_geoms):
        b = int(m.geom_body[g])
        a, c = m.geom_from[g], m.geom_to[g]
        length = float(np.linalg.norm(c - a))
        path = f"{body_paths[b]}/collider_{g:02d}"
        if length > 1e-9:
            geom = UsdGeom.Capsule.Define(stage, path)
            geom.CreateAxisAttr(UsdGeom.Tokens.z)
            geom.CreateHeightAttr(length)  # the cylinder part; the caps add the radius at each end
            geom.CreateRadiusAttr(float(m.geom_radius[g]))
            q = matrix_to_quat(rotation_between(np.array([0.0, 0.0, 1.0]), (c - a) / length))
        else:
            geom = UsdGeom.Sphere.Define(stage, path)
            geom.CreateRadiusAttr(float(m.geom_radius[g]))
            q = np.array([0.0, 0.0, 0.0, 1.0])
        geom.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*(0.5 * (a + c))))
        geom.AddOrientOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Quatd(q[3], q[0], q[1], q[2]))
        UsdPhysics.CollisionAPI.Apply(geom.GetPrim())
        UsdShade.MaterialBindingAPI.Apply(geom.GetPrim()).Bind(
            materials[m.body_part[b]], UsdShade.Tokens.weakerThanDescendants, "physics"
        )

    # Joints: the child body's frame is its mount frame at q = 0, so the joint frame sits at the
    # mount (localPos1 = 0) and both sides share the hinge-frame rotation.
    for b in range(1, m.num_bodies):
        dofs = m.body_dofs(b)
        path = f"{JOINTS_PATH}/j{b:02d}_{m.body_joint[b] or 'fixed'}"
        if len(dofs) == 0:
            joint = UsdPhysics.FixedJoint.Define(stage, path)
            frame, names, signs = np.eye(3), [], []
        else:
            frame, names, signs = _hinge_frame(m.dof_axis[dofs], path)
            joint = (UsdPhysics.RevoluteJoint if len(dofs) == 1 else UsdPhysics.Joint).Define(stage, path)
        prim = joint.GetPrim()
        joint.CreateBody0Rel().SetTargets([body_paths[m.body_parent[b]]])
        joint.CreateBody1Rel().SetTargets([body_paths[b]])
        joint.CreateLocalPos0Attr(f3(m.body_joint_pos[b]))
        joint.CreateLocalRot0Attr(quatf(matrix_to_quat(quat_to_matrix(m.body_joint_quat[b]) @ frame)))
        joint.CreateLocalPos1Attr(Gf.Vec3f(0.0, 0.0, 0.0))
        joint.CreateLocalRot1Attr(quatf(matrix_to_quat(frame)))
        if len(dofs) == 0:
            continue

        lower = np.where(np.array(signs) > 0, m.dof_lower[dofs], -m.dof_upper[dofs]) * deg
        upper = np.where(np.array(signs) > 0, m.dof_upper[dofs], -m.dof_lower[dofs]) * deg
        if len(dofs) == 1:
            joint.CreateAxisAttr(names[0])
            joint.CreateLowerLimitAttr(float(lower[0]))
            joint.CreateUpperLimitAttr(float(upper[0]))
            drive_names = ["angular"]
        else:
            for axis in ("transX", "transY", "transZ"):  # low > high locks a DOF
                lim = UsdPhysics.LimitAPI.Apply(prim, axis)
                lim.CreateLowAttr(1.0)
                lim.CreateHighAttr(-1.0)
            for k, axis in enumerate(_ROT_DOFS):
                lim = UsdPhysics.LimitAPI.Apply(prim, axis)
                lim.CreateLowAttr(float(lower[k]) if k < len(dofs) else 1.0)
                lim.CreateHighAttr(float(upper[k]) if k < len(dofs) else -1.0)
            drive_names = names
        gains = damping == "drive"
        for k, name in enumerate(drive_names):
            drive = UsdPhysics.DriveAPI.Apply(prim, name)
            drive.CreateTypeAttr("force")
            drive.CreateMaxForceAttr(float(m.dof_gear[dofs[k]]))
            # USD angular drive gains are per degree: N m/deg = N m/rad * (pi/180). The target
            # position 0 is the spring's rest angle (the rest pose).
            drive.CreateStiffnessAttr(float(m.dof_stiffness[dofs[k]]) / deg if gains else 0.0)
            drive.CreateDampingAttr(float(m.dof_damping[dofs[k]]) / deg if gains else 0.0)
            drive.CreateTargetPositionAttr(0.0)
            drive.CreateTargetVelocityAttr(0.0)

        # Newton's joint schema: one value per joint, broadcast to its DOFs.
        prim.AddAppliedSchema("NewtonJointAPI")
        def float_attr(name, v):
            return prim.CreateAttribute(name, Sdf.ValueTypeNames.Float, custom=True).Set(float(v))
        float_attr("newton:armature", _joint_scalar(m.dof_armature[dofs], "armature", path))
        float_attr("newton:velocityLimit", _joint_scalar(m.dof_velocity_limit[dofs], "velocity limits", path) * deg)
        float_attr("newton:limitStiffness", config.limit_stiffness / deg)  # N m/deg, as USD angles
        float_attr("newton:limitDamping", config.limit_damping / deg)
        if not gains:
            float_attr("newton:damping", _joint_scalar(m.dof_damping[dofs], "damping", path) / deg)
            float_attr("mjc:stiffness", _joint_scalar(m.dof_stiffness[dofs], "stiffness", path))

        # Lossless per-hinge record in our own units.
        def farr(name, v):
            return prim.CreateAttribute(name, Sdf.ValueTypeNames.DoubleArray, custom=True).Set(
                    [float(x) for x in v]
                )
        prim.CreateAttribute("nlimb:dofIndex", Sdf.ValueTypeNames.IntArray, custom=True).Set([int(d) for d in dofs])
        prim.CreateAttribute("nlimb:dofSign", Sdf.ValueTypeNames.IntArray, custom=True).Set(signs)
        prim.CreateAttribute("nlimb:hingeAxis", Sdf.ValueTypeNames.Vector3dArray, custom=True).Set(
            [Gf.Vec3d(*map(float, m.dof_axis[d])) for d in dofs]
        )
        farr("nlimb:lower", m.dof_lower[dofs])
        farr("nlimb:upper", m.dof_upper[dofs])
        farr("nlimb:gear", m.dof_gear[dofs])
        farr("nlimb:damping", m.dof_damping[dofs])
        farr("nlimb:armature", m.dof_armature[dofs])
        farr("nlimb:stiffness", m.dof_stiffness[dofs])
        farr("nlimb:velocityLimit", m.dof_velocity_limit[dofs])
    return stage


def export_usd(design, path: str | os.PathLike, *, damping: Literal["drive", "passive"] = "drive",
               config: SimConfig | None = None) -> Path:
    """Write the design as a USD file, atomically; returns the path.

    ``.usda`` is written as text, ``.usd``/``.usdc`` as binary crate. See :func:`build_stage`.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".usda", ".usd", ".usdc"):
        raise ValueError(f"unsupported USD extension {path.suffix!r} (expected .usda, .usd or .usdc)")
    stage = build_stage(design, damping=damping, config=config)
    layer = stage.GetRootLayer()
    if suffix == ".usda":
        write_atomic(path, layer.ExportToString())
        return path
    # Crate files are binary; USD writes them itself, so export to a temporary file and rename.
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".usdc")
    os.close(fd)
    try:
        if not layer.Export(tmp, args={"format": "usdc"}):
            raise OSError(f"USD could not write {path}")
        with open(tmp, "rb") as f:
            data = f.read()
    finally:
        os.unlink(tmp)
    write_atomic(path, data)
    return path
