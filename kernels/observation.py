"""Observation kernels: per-body, per-geom and per-DOF tokens and global features, padded with zeros.

Layouts are env-major so that torch sees (env, slot, feature) tensors:

- body  (E, B, 17): mass [kg], 1/mass, COM relative to the root (world axes) [m] (3), inertia
  about the COM in world axes [kg m^2] (xx, yy, zz, xy, xz, yz), COM velocity [m/s] (3), angular
  velocity [rad/s] (3), both world;
- geom  (E, G, 9): capsule end points relative to the root (world axes) [m] (3 + 3), radius [m],
  density [kg/m^3], friction;
- dof   (E, D, 12): q [rad], qd [rad/s], hinge axis in world (3), lower, upper [rad], gear [N m],
  armature [kg m^2], stiffness [N m/rad], damping [N m s/rad], q scaled to [-1, 1] by its limits;
- global (E, 14): root height above the terrain [m], root quaternion (x, y, z, w), root linear
  and angular velocity in root axes (3 + 3), unit direction to the target in root axes (3).
"""

import warp as wp

from .heightfield import height_at

wp.set_module_options({"enable_backward": False})

BODY_FEATURES = wp.constant(17)
GEOM_FEATURES = wp.constant(9)
DOF_FEATURES = wp.constant(12)
GLOBAL_FEATURES = wp.constant(14)


@wp.func
def scaled_position(q: float, lower: float, upper: float):
    """q mapped to [-1, 1] over its limits (0 for a joint without range)."""
    half = 0.5 * (upper - lower)
    if half <= 0.0:
        return 0.0
    return (q - 0.5 * (upper + lower)) / half


@wp.kernel
def body_observations(
    # Model:
    body_link: wp.array2d(dtype=wp.int32),
    link_mass: wp.array2d(dtype=float),
    link_com: wp.array2d(dtype=wp.vec3),
    link_inertia: wp.array2d(dtype=wp.mat33),
    env_num_bodies: wp.array(dtype=wp.int32),
    # State in:
    link_pos_in: wp.array2d(dtype=wp.vec3),
    link_rot_in: wp.array2d(dtype=wp.quat),
    link_vel_in: wp.array2d(dtype=wp.spatial_vector),
    # State out:
    body_obs_out: wp.array3d(dtype=float),
):
    """Launch over (bodies, envs)."""
    b, e = wp.tid()
    if b >= env_num_bodies[e]:
        for f in range(BODY_FEATURES):
            body_obs_out[e, b, f] = 0.0
        return
    l = int(body_link[b, e])
    R = wp.quat_to_matrix(link_rot_in[l, e])
    m = link_mass[l, e]
    r = R * link_com[l, e]
    rel = link_pos_in[l, e] + r - link_pos_in[0, e]
    I = R * link_inertia[l, e] * wp.transpose(R)
    twist = link_vel_in[l, e]
    w = wp.spatial_top(twist)
    v = wp.spatial_bottom(twist) + wp.cross(w, r)
    body_obs_out[e, b, 0] = m
    body_obs_out[e, b, 1] = 1.0 / m
    for i in range(3):
        body_obs_out[e, b, 2 + i] = rel[i]
        body_obs_out[e, b, 5 + i] = I[i, i]
        body_obs_out[e, b, 11 + i] = v[i]
        body_obs_out[e, b, 14 + i] = w[i]
    body_obs_out[e, b, 8] = I[0, 1]
    body_obs_out[e, b, 9] = I[0, 2]
    body_obs_out[e, b, 10] = I[1, 2]


@wp.kernel
def geom_observations(
    # Model:
    geom_link: wp.array2d(dtype=wp.int32),
    geom_from: wp.array2d(dtype=wp.vec3),
    geom_to: wp.array2d(dtype=wp.vec3),
    geom_radius: wp.array2d(dtype=float),
    geom_density: wp.array2d(dtype=float),
    geom_friction: wp.array2d(dtype=float),
    env_num_geoms: wp.array(dtype=wp.int32),
    # State in:
    link_pos_in: wp.array2d(dtype=wp.vec3),
    link_rot_in: wp.array2d(dtype=wp.quat),
    # State out:
    geom_obs_out: wp.array3d(dtype=float),
):
    """Launch over (geoms, envs)."""
    g, e = wp.tid()
    if g >= env_num_geoms[e]:
        for f in range(GEOM_FEATURES):
            geom_obs_out[e, g, f] = 0.0
        return
    l = int(geom_link[g, e])
    q = link_rot_in[l, e]
    origin = link_pos_in[l, e] - link_pos_in[0, e]
    a = origin + wp.quat_rotate(q, geom_from[g, e])
    b = origin + wp.quat_rotate(q, geom_to[g, e])
    for i in range(3):
        geom_obs_out[e, g, i] = a[i]
        geom_obs_out[e, g, 3 + i] = b[i]
    geom_obs_out[e, g, 6] = geom_radius[g, e]
    geom_obs_out[e, g, 7] = geom_density[g, e]
    geom_obs_out[e, g, 8] = geom_friction[g, e]


@wp.kernel
def dof_observations(
    # Model:
    link_axis: wp.array2d(dtype=wp.vec3),
    dof_lower: wp.array2d(dtype=float),
    dof_upper: wp.array2d(dtype=float),
    dof_gear: wp.array2d(dtype=float),
    dof_armature: wp.array2d(dtype=float),
    dof_stiffness: wp.array2d(dtype=float),
    dof_damping: wp.array2d(dtype=float),
    env_num_dofs: wp.array(dtype=wp.int32),
    # State in:
    joint_q_in: wp.array2d(dtype=float),
    joint_qd_in: wp.array2d(dtype=float),
    link_rot_in: wp.array2d(dtype=wp.quat),
    # State out:
    dof_obs_out: wp.array3d(dtype=float),
):
    """Launch over (dofs, envs). DOF d is hinge link d + 1."""
    d, e = wp.tid()
    if d >= env_num_dofs[e]:
        for f in range(DOF_FEATURES):
            dof_obs_out[e, d, f] = 0.0
        return
    l = d + 1
    q = joint_q_in[l, e]
    axis = wp.quat_rotate(link_rot_in[l, e], link_axis[l, e])
    lo = dof_lower[l, e]
    hi = dof_upper[l, e]
    dof_obs_out[e, d, 0] = q
    dof_obs_out[e, d, 1] = joint_qd_in[l, e]
    for i in range(3):
        dof_obs_out[e, d, 2 + i] = axis[i]
    dof_obs_out[e, d, 5] = lo
    dof_obs_out[e, d, 6] = hi
    dof_obs_out[e, d, 7] = dof_gear[l, e]
    dof_obs_out[e, d, 8] = dof_armature[l, e]
    dof_obs_out[e, d, 9] = dof_stiffness[l, e]
    dof_obs_out[e, d, 10] = dof_damping[l, e]
    dof_obs_out[e, d, 11] = scaled_position(q, lo, hi)


@wp.kernel
def global_observations(
    # Model:
    terrain_heights: wp.array3d(dtype=float),
    terrain_cell: float,
    terrain_origin: wp.vec2,
    env_terrain: wp.array(dtype=wp.int32),
    target_xy: wp.vec2,
    # State in:
    root_pos_in: wp.array(dtype=wp.vec3),
    root_rot_in: wp.array(dtype=wp.quat),
    root_vel_in: wp.array(dtype=wp.spatial_vector),
    # State out:
    global_obs_out: wp.array2d(dtype=float),
):
    """Launch over envs."""
    e = wp.tid()
    x = root_pos_in[e]
    q = root_rot_in[e]
    ground = height_at(terrain_heights, env_terrain[e], terrain_cell, terrain_origin[0], terrain_origin[1], x[0], x[1])
    to_target = wp.vec3(target_xy[0] - x[0], target_xy[1] - x[1], 0.0)
    direction = wp.quat_rotate_inv(q, wp.normalize(to_target))
    v = root_vel_in[e]
    global_obs_out[e, 0] = x[2] - ground
    for i in range(4):
        global_obs_out[e, 1 + i] = q[i]
    for i in range(3):
        global_obs_out[e, 5 + i] = wp.spatial_bottom(v)[i]
        global_obs_out[e, 8 + i] = wp.spatial_top(v)[i]
        global_obs_out[e, 11 + i] = direction[i]
