"""Newton models of our designs, built with ``newton.ModelBuilder`` straight from a Morphology.

Newton is the engine's reference for correctness and its speed baseline. This module builds the
same robot in Newton without USD (the GPU machines have no usd-core), so the cross-check test
(``tests/engine/test_newton_dynamics.py``) and the benchmark (``tools/bench.py``) share one mapping.
``newton`` is imported lazily: importing nlimb never needs it.

The mapping (Newton 1.8, see ``newton/_src/solvers/featherstone``):

- Bodies keep our order: Newton body ``b`` of a design is our body ``b``; mass, COM and inertia
  about the COM are copied as they are (capsules get density 0, so they add no mass).
- The root gets a FREE joint. Newton's free ``joint_q`` is the root origin's world position and
  quaternion (x, y, z, w), the same as ours; its public ``joint_qd`` is (v of the root COM,
  omega), both in world axes, where ours is (omega, v of the root origin) in root axes.
- Every other body gets one joint at its mount: ``parent_xform`` = (``body_joint_pos``,
  ``body_joint_quat``), ``child_xform`` = identity, so the child frame is the mount frame at
  q = 0. A 1-hinge joint is REVOLUTE about ``dof_axis``; a 2- or 3-hinge joint is a rotational
  D6 with ``angular_axes`` = our hinge axes. Newton composes a D6 intrinsically, each later axis
  carried by the rotations before it (``compute_3d_rotational_dofs``), and builds its motion
  subspace from those transported axes: our serial-hinge convention, for any orthogonal axes
  (also left-handed triples), so coordinates and velocities are ours, unsigned, DOF by DOF.
- Per DOF: ``armature`` = ours (Newton adds it to the mass-matrix diagonal, as we add it to
  D); limits = ours with ``limit_ke``/``limit_kd`` = ``SimConfig.limit_stiffness``/
  ``limit_damping`` (Newton's spring-damper past a limit is ours); our always-on passive damping
  and spring to q = 0 are Newton's ``joint_damping`` and ``joint_stiffness`` with
  ``rest_q`` = 0. They are *not* ``target_kd``/``target_ke``: Newton's ``joint_force`` drops the
  target PD term while a joint is past a limit, while our damping and spring stay on there.
  ``effort_limit`` = gear and ``velocity_limit`` = ours are recorded, but Featherstone enforces
  neither: the drive torque goes in as ``control.joint_f`` = clamp(action, -1, 1) * gear.
- Everything in Newton's Featherstone is explicit (forces from the state at the start of the
  step), so the matching SimConfig is ``implicit_joints=False``; its integrator is semi-implicit
  Euler on the root's COM and world twist with a first-order quaternion update, ours on the
  root-frame twist with an exact exponential: both first order, so they agree to O(dt).
"""

from __future__ import annotations

import numpy as np

from ..grammar.morphology import Morphology, quat_to_matrix, rotation_between
from .model import pack_design

__all__ = [
    "add_design",
    "add_terrain",
    "design_contact_damping",
    "design_builder",
    "replicated_model",
    "dof_maps",
    "root_qd_to_newton",
    "root_qd_from_newton",
]

_IDENTITY_QUAT = (0.0, 0.0, 0.0, 1.0)


def design_contact_damping(m: Morphology, config) -> float:
    """The design's one contact damping for Newton [N s/m]: the engine's law
    ``SimConfig.contact_damping`` at the design's mean sphere mass (its mass over its contact
    spheres). Newton averages a shape pair's two gains, robot and ground, so per-part values
    would not reach a contact as they are; one value per design keeps each robot's law whole."""
    spheres = pack_design(m, sphere_spacing=config.sphere_spacing).num_spheres
    return float(config.contact_damping(m.total_mass / max(spheres, 1)))


def _newton():
    import newton  # lazy: nlimb never needs Newton at import time

    return newton


def _matrix_to_quat(m: np.ndarray) -> tuple[float, float, float, float]:
    from ..grammar.morphology import matrix_to_quat

    return tuple(float(x) for x in matrix_to_quat(m))


def add_design(
    builder,
    m: Morphology,
    *,
    root_xform=None,
    limit_ke: float = 500.0,
    limit_kd: float = 5.0,
    shapes: bool = True,
    contact_ke: float = 2.0e4,
    contact_kd: float = 150.0,
    friction_scale: float = 1.0,
    label: str = "robot",
) -> int:
    """Add one design as a floating articulation to ``builder``; returns its root body index.

    ``root_xform`` (p, q) places the root (default: ``rest_root_height`` above the origin); the
    other bodies start at the rest pose (q = 0). With ``shapes`` the capsules become Newton
    capsules of density 0 with penalty-contact material ``contact_ke``/``contact_kd`` and
    friction ``geom_friction * friction_scale``; self-collision is left to the caller.
    """
    newton = _newton()
    import warp as wp

    if root_xform is None:
        root_xform = wp.transform(wp.vec3(0.0, 0.0, float(m.rest_root_height)), wp.quat(*_IDENTITY_QUAT))
    root_p = np.asarray(root_xform[:3] if not hasattr(root_xform, "p") else root_xform.p, float)
    root_q = np.asarray(root_xform[3:7] if not hasattr(root_xform, "q") else root_xform.q, float)
    pos, rot = m.rest_transforms()
    R0 = quat_to_matrix(root_q)

    bodies = []
    for b in range(m.num_bodies):
        p = root_p + R0 @ pos[b]
        q = _matrix_to_quat(R0 @ rot[b])
        bodies.append(
            builder.add_link(
                xform=wp.transform(wp.vec3(*p), wp.quat(*q)),
                com=wp.vec3(*map(float, m.body_com[b])),
                inertia=wp.mat33(*map(float, np.asarray(m.body_inertia[b], float).reshape(-1))),
                mass=float(m.body_mass[b]),
                label=f"{label}/b{b:02d}_{m.body_part[b]}",
                lock_inertia=True,
            )
        )
    joints = [builder.add_joint_free(bodies[0], label=f"{label}/root")]
    for b in range(1, m.num_bodies):
        dofs = m.body_dofs(b)
        cfgs = [
            newton.ModelBuilder.JointDofConfig(
                axis=wp.vec3(*map(float, m.dof_axis[d])),
                limit_lower=float(m.dof_lower[d]),
                limit_upper=float(m.dof_upper[d]),
                limit_ke=float(limit_ke),
                limit_kd=float(limit_kd),
                target_q=0.0,
                target_qd=0.0,
                target_ke=0.0,
                target_kd=0.0,
                damping=float(m.dof_damping[d]),
                stiffness=float(m.dof_stiffness[d]),
                rest_q=0.0,
                armature=float(m.dof_armature[d]),
                effort_limit=float(m.dof_gear[d]),
                velocity_limit=float(m.dof_velocity_limit[d]),
            )
            for d in dofs
        ]
        parent_xform = wp.transform(wp.vec3(*map(float, m.body_joint_pos[b])), wp.quat(*map(float, m.body_joint_quat[b])))
        child_xform = wp.transform_identity()
        name = f"{label}/j{b:02d}_{m.body_joint[b]}"
        parent = bodies[int(m.body_parent[b])]
        if len(cfgs) == 1:
            j = builder.add_joint_revolute(parent, bodies[b], parent_xform=parent_xform, child_xform=child_xform,
                                           axis=cfgs[0], label=name)
        elif 1 < len(cfgs) <= 3:
            j = builder.add_joint_d6(parent, bodies[b], angular_axes=cfgs, parent_xform=parent_xform,
                                     child_xform=child_xform, label=name)
        else:
            raise ValueError(f"body {b}: a joint of {len(cfgs)} hinges has no Newton joint type")
        joints.append(j)
    builder.add_articulation(joints, label=label)

    if shapes:
        for g in range(m.num_geoms):
            b = int(m.geom_body[g])
            a, c = np.asarray(m.geom_from[g], float), np.asarray(m.geom_to[g], float)
            length = float(np.linalg.norm(c - a))
            cfg = newton.ModelBuilder.ShapeConfig(
                density=0.0, ke=float(contact_ke), kd=float(contact_kd),
                mu=float(m.geom_friction[g] * friction_scale), collision_group=-1,
            )
            centre = wp.vec3(*(0.5 * (a + c)))
            if length > 1e-9:
                q = _matrix_to_quat(rotation_between(np.array([0.0, 0.0, 1.0]), (c - a) / length))
                builder.add_shape_capsule(bodies[b], xform=wp.transform(centre, wp.quat(*q)),
                                          radius=float(m.geom_radius[g]), half_height=0.5 * length, cfg=cfg,
                                          label=f"{label}/g{g:02d}")
            else:
                builder.add_shape_sphere(bodies[b], xform=wp.transform(centre, wp.quat_identity()),
                                         radius=float(m.geom_radius[g]), cfg=cfg, label=f"{label}/g{g:02d}")
    return bodies[0]


def design_builder(m: Morphology, **kwargs):
    """A fresh ``ModelBuilder`` (Z up) holding one design (see :func:`add_design`)."""
    newton = _newton()
    builder = newton.ModelBuilder(up_axis=newton.Axis.Z)
    add_design(builder, m, **kwargs)
    return builder


def add_terrain(builder, field, *, contact_ke: float = 2.0e4, contact_kd: float = 150.0, friction: float = 1.0) -> int:
    """Add one of our terrains (:class:`nlimb.engine.terrain.Heightfield`) as a static Newton heightfield.

    Our ``heights[i, j]`` is at (x0 + i cell, y0 + j cell); Newton's data[row, col] spans
    [-hx, hx] along x by column and [-hy, hy] along y by row, so the data is our grid transposed,
    centred by the shape transform. Collision group 1: robots (group -1) touch it, not each other.
    Newton averages the two shapes' contact materials, so the terrain gets the robots' ke/kd.
    """
    newton = _newton()
    import warp as wp

    h = np.asarray(field.heights, np.float32)
    nx, ny = h.shape
    hx, hy = 0.5 * (nx - 1) * field.cell, 0.5 * (ny - 1) * field.cell
    hf = newton.Heightfield(data=h.T, nrow=ny, ncol=nx, hx=hx, hy=hy)
    cfg = newton.ModelBuilder.ShapeConfig(ke=float(contact_ke), kd=float(contact_kd), mu=float(friction), collision_group=1)
    xform = wp.transform(wp.vec3(field.origin[0] + hx, field.origin[1] + hy, 0.0), wp.quat_identity())
    return builder.add_shape_heightfield(xform=xform, heightfield=hf, cfg=cfg, label="terrain")


def replicated_model(morphologies, counts, field=None, *, config=None, device=None):
    """A Newton model of ``counts[k]`` copies of ``morphologies[k]``, one world each, on one terrain.

    Each distinct design is built once (:func:`design_builder`) and copied with
    ``ModelBuilder.replicate``, so building stays fast for thousands of envs. Envs are grouped by
    design: the copies of design 0 first, then design 1, ... Robots start at the terrain's spawn
    point, ``rest_root_height`` above the ground, at rest. ``config`` is a
    :class:`nlimb.engine.simulator.SimConfig` (gravity, limit and contact gains, friction).
    """
    newton = _newton()
    import warp as wp

    from .simulator import SimConfig

    cfg = config or SimConfig()
    main = newton.ModelBuilder(up_axis=newton.Axis.Z, gravity=tuple(cfg.gravity))
    spawn, ground = (0.0, 0.0), 0.0
    # Newton's penalty damping is one value per shape pair (the two shapes' mean): each design's
    # own, and the terrain's at the designs' mean, so a pair is near its design's value.
    kd = [design_contact_damping(m, cfg) for m in morphologies]
    if field is not None:
        add_terrain(main, field, contact_ke=cfg.contact_stiffness, contact_kd=float(np.mean(kd)) if kd else 0.0,
                    friction=cfg.terrain_friction)
        spawn = field.spawn_xy
        ground = float(field.height_at(*spawn))
    for m, count, design_kd in zip(morphologies, counts, kd):
        if count <= 0:
            continue
        xform = wp.transform(wp.vec3(spawn[0], spawn[1], ground + float(m.rest_root_height)), wp.quat_identity())
        b = design_builder(m, root_xform=xform, limit_ke=cfg.limit_stiffness, limit_kd=cfg.limit_damping,
                           contact_ke=cfg.contact_stiffness, contact_kd=design_kd)
        main.replicate(b, int(count))
    return main.finalize(device=device)


def dof_maps(model, num_dofs_per_articulation) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Index maps for a model of articulations added by :func:`add_design`, in order.

    Returns ``(root_q, root_qd, hinge_q, hinge_qd)``: per articulation the start of its free
    joint's 7 coordinates and 6 velocities, and per articulation a list of our DOF d ->
    Newton coordinate / velocity index (object arrays, one int array per articulation).
    """
    start = model.articulation_start.numpy()
    q_start, qd_start = model.joint_q_start.numpy(), model.joint_qd_start.numpy()
    root_q, root_qd, hinge_q, hinge_qd = [], [], [], []
    for a, n in enumerate(num_dofs_per_articulation):
        j0 = int(start[a])
        root_q.append(q_start[j0])
        root_qd.append(qd_start[j0])
        # Joints follow the root in body order and hinge DOFs in our DOF order, so the hinge
        # coordinates are the n that follow the free joint's 7 (velocities: its 6).
        hinge_q.append(q_start[j0] + 7 + np.arange(n))
        hinge_qd.append(qd_start[j0] + 6 + np.arange(n))
    return np.array(root_q), np.array(root_qd), hinge_q, hinge_qd


def root_qd_to_newton(R: np.ndarray, com: np.ndarray, twist_ours: np.ndarray) -> np.ndarray:
    """Our root twist (omega, v of the origin; root axes) -> Newton's free qd (v of the COM, omega; world)."""
    w = R @ twist_ours[:3]
    v = R @ twist_ours[3:]
    return np.concatenate([v + np.cross(w, R @ com), w])


def root_qd_from_newton(R: np.ndarray, com: np.ndarray, qd_newton: np.ndarray) -> np.ndarray:
    """Inverse of :func:`root_qd_to_newton`."""
    v_com, w = qd_newton[:3], qd_newton[3:]
    v = v_com - np.cross(w, R @ com)
    return np.concatenate([R.T @ w, R.T @ v])
