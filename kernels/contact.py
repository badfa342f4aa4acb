"""Contacts between robot capsules and the terrain: penalty normal force and stick-slip Coulomb friction.

Each capsule is covered by contact spheres (see the packed model). Every sphere that touches
terrain k's triangle-mesh heightfield gets

- a normal force ``max(0, k_n * depth - c_n * v_n)`` [N] along the terrain normal, where
  ``v_n`` is the separating speed of the sphere's lowest point: no adhesion;
- a friction force from a tangential spring-damper anchored where the contact began
  (``-k_t * d_t - c_t * v_t``), capped at ``mu * f_n``; past the cap the sphere slides and the
  anchor follows it, so the force is Coulomb's. A body within the friction cone truly sticks:
  no creep, whatever the load, which a velocity-regularised friction cannot give at a usable
  time step (its viscous slope mu f_n / v_slip grows with the load and chatters on light links).
  The anchors are per-sphere state, kept across substeps and cleared when contact ends.

Where a sphere sits in an inside corner of the terrain (the foot of a wall, the floor of a gap)
it gets a second normal force from the other face, with velocity-regularised friction (below
``v_slip`` viscous): see :func:`terrain_contacts`.

Robots never touch each other (self-collision is off, as in the reference implementation, and
envs share the terrain), so contacts are independent per sphere: one thread each. Forces go
out per sphere and the dynamics kernel sums them per link, so no atomics are needed.
"""

import warp as wp

from .heightfield import _cell_window, _sample, sphere_heightfield_contact


@wp.func
def terrain_top(heights: wp.array3d(dtype=float), k: int, cell: float, x0: float, y0: float, center: wp.vec3, radius: float):
    """Highest sample under a sphere's footprint: the mesh there is never higher."""
    i_lo, i_hi = _cell_window((center[0] - x0) / cell, radius / cell)
    j_lo, j_hi = _cell_window((center[1] - y0) / cell, radius / cell)
    top = float(-1.0e30)
    for i in range(i_lo, i_hi + 2):
        for j in range(j_lo, j_hi + 2):
            top = wp.max(top, _sample(heights, k, i, j))
    return top


# A second contact counts only if it penetrates by more than this [m] along a normal this far
# from the first (cos): a sphere moved out of a single face is left exactly touching it.
CORNER_MIN_DEPTH = wp.constant(1.0e-5)
CORNER_MAX_COS = wp.constant(0.99)


@wp.func
def normal_force(
    depth: float, normal: wp.vec3, center: wp.vec3, r: float, x: wp.vec3, twist: wp.spatial_vector,
    stiffness: float, damping: float,
):
    """The sphere's lowest point [m], its normal spring-damper force magnitude [N] (no adhesion)
    and its sliding velocity [m/s], for one face; ``x`` is the link origin moving with ``twist``."""
    lowest = center - normal * r
    v = wp.spatial_bottom(twist) + wp.cross(wp.spatial_top(twist), lowest - x)
    vn = wp.dot(v, normal)
    return lowest, wp.max(stiffness * depth - damping * vn, 0.0), v - normal * vn


@wp.func
def penalty_force(
    depth: float, normal: wp.vec3, center: wp.vec3, r: float, x: wp.vec3, twist: wp.spatial_vector, mu: float,
    stiffness: float, damping: float, slip_velocity: float,
):
    """Normal spring-damper plus regularised Coulomb friction [N] for one sphere and one face."""
    lowest, fn, vt = normal_force(depth, normal, center, r, x, twist, stiffness, damping)
    return normal * fn - vt * (mu * fn / wp.max(wp.length(vt), slip_velocity))


@wp.func
def stick_slip_force(
    depth: float, normal: wp.vec3, center: wp.vec3, r: float, x: wp.vec3, twist: wp.spatial_vector, mu: float,
    stiffness: float, damping: float, friction_stiffness: float, friction_damping: float,
    anchor: wp.vec3, anchored: int,
):
    """Normal spring-damper plus anchored tangential spring-damper capped by Coulomb [N]; the new anchor."""
    lowest, fn, vt = normal_force(depth, normal, center, r, x, twist, stiffness, damping)
    a = anchor
    if anchored == 0:
        a = lowest
    d = lowest - a
    dt = d - normal * wp.dot(d, normal)
    ft = -friction_stiffness * dt - friction_damping * vt
    limit = mu * fn
    magnitude = wp.length(ft)
    if magnitude > limit:
        ft = ft * (limit / wp.max(magnitude, 1.0e-12))
        # Sliding: move the anchor so that the spring alone carries the Coulomb force.
        a = lowest + ft / friction_stiffness
    return normal * fn + ft, a


@wp.kernel
def terrain_contacts(
    # model
    sphere_link: wp.array2d(dtype=wp.int32),
    sphere_pos: wp.array2d(dtype=wp.vec3),
    sphere_radius: wp.array2d(dtype=float),
    sphere_friction: wp.array2d(dtype=float),
    env_num_spheres: wp.array(dtype=wp.int32),
    terrain_heights: wp.array3d(dtype=float),
    terrain_cell: float,
    terrain_origin: wp.vec2,
    env_terrain: wp.array(dtype=wp.int32),
    # options
    stiffness: float,
    damping: float,
    slip_velocity: float,
    terrain_friction: float,
    friction_stiffness: float,
    friction_damping: float,
    # state
    link_pos_in: wp.array2d(dtype=wp.vec3),
    link_rot_in: wp.array2d(dtype=wp.quat),
    link_vel_in: wp.array2d(dtype=wp.spatial_vector),
    # friction anchors, updated in place: world point [m] and whether it is set
    contact_anchor: wp.array2d(dtype=wp.vec3),
    contact_anchored: wp.array2d(dtype=wp.int32),
    # outputs
    contact_force_out: wp.array2d(dtype=wp.vec3),
    contact_point_out: wp.array2d(dtype=wp.vec3),
    contact_depth_out: wp.array2d(dtype=float),
):
    """Launch over (spheres, envs): world force [N] and its world application point [m] per sphere."""
    s, e = wp.tid()
    if s >= env_num_spheres[e]:
        return
    l = int(sphere_link[s, e])
    x = link_pos_in[l, e]
    rot = link_rot_in[l, e]
    center = x + wp.quat_rotate(rot, sphere_pos[s, e])
    r = sphere_radius[s, e]
    k = env_terrain[e]
    x0 = terrain_origin[0]
    y0 = terrain_origin[1]
    force = wp.vec3()
    point = center
    depth = float(0.0)
    anchored = int(0)
    # Most spheres are well clear of the ground: skip the triangle search for them.
    if center[2] - r < terrain_top(terrain_heights, k, terrain_cell, x0, y0, center, r):
        depth, normal, surface = sphere_heightfield_contact(terrain_heights, k, terrain_cell, x0, y0, center, r)
        if depth > 0.0:
            twist = link_vel_in[l, e]
            mu = sphere_friction[s, e] * terrain_friction
            if friction_stiffness > 0.0:
                force, anchor = stick_slip_force(depth, normal, center, r, x, twist, mu, stiffness, damping,
                                                 friction_stiffness, friction_damping, contact_anchor[s, e],
                                                 contact_anchored[s, e])
                contact_anchor[s, e] = anchor
                anchored = 1
            else:
                force = penalty_force(depth, normal, center, r, x, twist, mu, stiffness, damping, slip_velocity)
            point = surface
            # An inside corner (a wall's foot, a gap's floor) touches two faces, but the query
            # reports the nearer one only: alone, the sphere is pushed out of one face into the
            # other, next substep back, gaining energy each time. Query again from the centre
            # moved out of the first face; what is still penetrated is the second face.
            moved = center + normal * depth
            depth2, normal2, surface2 = sphere_heightfield_contact(terrain_heights, k, terrain_cell, x0, y0, moved, r)
            if depth2 > CORNER_MIN_DEPTH and wp.dot(normal, normal2) < CORNER_MAX_COS:
                force2 = penalty_force(depth2, normal2, center, r, x, twist, mu, stiffness, damping, slip_velocity)
                point2 = surface2 - normal * depth
                # one force and point per sphere: apply the sum at the force-weighted mean point
                w1 = wp.length(force)
                w2 = wp.length(force2)
                if w1 + w2 > 0.0:
                    point = (surface * w1 + point2 * w2) / (w1 + w2)
                force = force + force2
    contact_anchored[s, e] = anchored
    contact_force_out[s, e] = force
    contact_point_out[s, e] = point
    contact_depth_out[s, e] = wp.max(depth, 0.0)
