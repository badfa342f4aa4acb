"""Contacts between robot capsules and the terrain: an implicit spring-damper normal law and
stick-slip Coulomb friction that follows the material point.

Each capsule is covered by contact spheres (see the packed model), and each sphere stands for
the piece of the capsule's segment halfway to its neighbours (``sphere_from``/``sphere_to``):
its contact is the exact closest approach of that piece to terrain k's triangle-mesh
heightfield, faces, edges and vertices, so a ridge or a corner between two spheres is found
where it is. Every piece that touches gets, per touching face with unit normal ``n``:

- a normal force, backward Euler of a spring-damper: ``f_n = k d - (c + k dt) v_n`` [N] at the
  start of the substep, clamped at ``f_n >= 0`` (no adhesion), plus the implicit part
  ``-(c + k dt) dt a_n`` that the dynamics kernel solves with the articulated inertia (the
  contact's gain ``G = (c + k dt) n n^T`` goes out per sphere and is added to its link's
  spatial inertia, as joint damping is added to the joint's). ``d`` is the depth and ``v_n``
  the separating speed of the sphere's lowest (material) point. Being implicit, the law is
  stable for any stiffness and damping, with the true effective mass of every contact.
  The damping is ``c = 2 zeta sqrt(k m_s)``: a damping ratio ``zeta`` of the sphere's share
  ``m_s`` of its link's mass (``sphere_mass``), so light and heavy links alike land dead;
- a friction force from a tangential spring-damper ``-k_t s - c_t v_t``, capped at
  ``mu f_n``. ``s`` is the spring's elongation, integrated from the tangential velocity
  ``v_t`` of the material point at the contact (``s += v_t dt``), so a sphere rolling without
  slip has ``v_t = 0`` and feels no friction, and a body within the friction cone truly
  sticks (no creep, whatever the load). Past the cap the sphere slides and the elongation is
  reset to what the spring alone carries (``s = -f_t / k_t``): Coulomb friction. The
  elongation is per-sphere state, kept across substeps and cleared when contact ends.

Where a sphere sits in an inside corner of the terrain (the foot of a wall, the floor of a gap)
it gets a second normal force from the other face, with velocity-regularised friction (below
``v_slip`` viscous, its slope capped at ``m_s / dt``): see :func:`terrain_contacts`.

Robots never touch each other (self-collision is off, as in the reference implementation, and
envs share the terrain), so contacts are independent per sphere: one thread each. Forces go
out per sphere and the dynamics kernel sums them per link, so no atomics are needed.
"""

import warp as wp

from .dynamics import LinkPoses
from .heightfield import segment_heightfield_contact, segment_level_contact, terrain_span

wp.set_module_options({"enable_backward": False})

# A second contact counts only if it penetrates by more than this [m] along a normal this far
# from the first (cos): a sphere moved out of a single face is left exactly touching it.
CORNER_MIN_DEPTH = wp.constant(1.0e-5)
CORNER_MAX_COS = wp.constant(0.99)


@wp.func
def contact_damping(stiffness: float, damping_ratio: float, sphere_mass: float):
    """Normal damping [N s/m] of a sphere: ``damping_ratio`` of critical for its mass share [kg]."""
    return 2.0 * damping_ratio * wp.sqrt(stiffness * sphere_mass)


@wp.func
def material_point_velocity(point: wp.vec3, x: wp.vec3, twist: wp.spatial_vector):
    """World velocity [m/s] of the body point at ``point`` of a link at ``x`` moving with world ``twist``."""
    return wp.spatial_bottom(twist) + wp.cross(wp.spatial_top(twist), point - x)


@wp.func
def normal_force(depth: float, vn: float, stiffness: float, damping: float, dt: float):
    """Backward-Euler normal force magnitude [N] at the substep's start, no adhesion."""
    return wp.max(stiffness * depth - (damping + stiffness * dt) * vn, 0.0)


@wp.func
def stick_slip_friction(
    fn: float, vt: wp.vec3, normal: wp.vec3, mu: float, friction_stiffness: float, friction_damping: float,
    spring: wp.vec3, dt: float,
):
    """Tangential spring-damper capped by Coulomb [N], and the spring's new elongation [m]."""
    s = spring + vt * dt
    s = s - normal * wp.dot(s, normal)  # the face may have turned: keep the spring in its plane
    ft = -friction_stiffness * s - friction_damping * vt
    limit = mu * fn
    magnitude = wp.length(ft)
    if magnitude > limit:
        ft = ft * (limit / wp.max(magnitude, 1.0e-12))
        # Sliding: the spring alone carries the Coulomb force.
        s = -ft / friction_stiffness
    return ft, s


@wp.func
def viscous_friction(fn: float, vt: wp.vec3, mu: float, slip_velocity: float, mass: float, dt: float):
    """Coulomb friction regularised below ``slip_velocity`` [m/s] into a viscous one [N]. It is
    explicit, so its slope is capped at ``mass / dt`` [N s/m]: under a large normal force it
    would otherwise reverse the sliding velocity of a light link every step, and grow."""
    slope = wp.min(mu * fn / wp.max(wp.length(vt), slip_velocity), mass / dt)
    return -vt * slope


# The three paths a sphere's contact query takes (the census tool counts them).
PATH_CLEAR = wp.constant(0)  # well clear of the ground: no query
PATH_LEVEL = wp.constant(1)  # touching ground whose whole (uncapped) search window is one height: closed form
PATH_SEARCH = wp.constant(2)  # the exact segment-triangle search


@wp.func
def piece_ends(x: wp.vec3, rot: wp.quat, local_from: wp.vec3, local_to: wp.vec3):
    """A sphere's capsule piece in world coordinates [m]: its link-frame ends carried by the
    link at ``x``, ``rot``."""
    return x + wp.quat_rotate(rot, local_from), x + wp.quat_rotate(rot, local_to)


@wp.func
def piece_query(
    terrain_heights: wp.array3d(dtype=float), terrain_top: float, k: int, terrain_cell: float, x0: float, y0: float,
    x: wp.vec3, rot: wp.quat, local_from: wp.vec3, local_to: wp.vec3, r: float,
):
    """A sphere's capsule piece in world coordinates [m] (:func:`piece_ends`), the path its
    query takes, and the height of its window's highest sample (``terrain_top``, terrain k's
    highest sample [m], for a piece above it)."""
    seg_from, seg_to = piece_ends(x, rot, local_from, local_to)
    if wp.min(seg_from[2], seg_to[2]) - r >= terrain_top:
        # Above the whole terrain, as most pieces are on Flat and Gaps: clear, whatever its window holds.
        return seg_from, seg_to, PATH_CLEAR, terrain_top
    mid = 0.5 * (seg_from + seg_to)
    half_x = r + 0.5 * wp.abs(seg_to[0] - seg_from[0])
    half_y = r + 0.5 * wp.abs(seg_to[1] - seg_from[1])
    bottom, top, capped = terrain_span(terrain_heights, k, terrain_cell, x0, y0, mid, half_x, half_y)
    path = PATH_CLEAR
    if wp.min(seg_from[2], seg_to[2]) - r < top:
        path = PATH_SEARCH
        if bottom == top and capped == 0:
            path = PATH_LEVEL
    return seg_from, seg_to, path, top


@wp.struct
class ContactSpheres:
    """The packed model's contact spheres, [sphere, env] (engine/model.py): each one's link, the
    link-frame ends of its capsule piece [m], radius [m], friction coefficient and share of its
    link's mass [kg]; and each env's sphere count."""

    sphere_link: wp.array2d(dtype=wp.int32)
    sphere_from: wp.array2d(dtype=wp.vec3)
    sphere_to: wp.array2d(dtype=wp.vec3)
    sphere_radius: wp.array2d(dtype=float)
    sphere_friction: wp.array2d(dtype=float)
    sphere_mass: wp.array2d(dtype=float)
    env_num_spheres: wp.array(dtype=wp.int32)


@wp.struct
class TerrainHeights:
    """The bank of terrains: heights [m] as (terrain, nx, ny), sample (i, j) at world
    ``origin + (i, j) * cell`` [m], and each terrain's highest sample [m]."""

    heights: wp.array3d(dtype=float)
    top: wp.array(dtype=float)
    cell: float
    origin: wp.vec2


@wp.struct
class ContactLaw:
    """The contact law's parameters (SimConfig): substep [s], normal stiffness [N/m] and damping
    ratio, viscous slip velocity [m/s], terrain friction factor, friction spring [N/m] and
    damper [N s/m] (spring 0: viscous friction)."""

    dt: float
    stiffness: float
    damping_ratio: float
    slip_velocity: float
    terrain_friction: float
    friction_stiffness: float
    friction_damping: float


@wp.struct
class ContactOutputs:
    """Per sphere and substep, [sphere, env]: the friction spring's elongation [m] and whether it
    is anchored (state kept across substeps), the explicit world force [N], the world point it
    acts at [m], the implicit gain [N s/m] and the depth [m] (0 out of contact)."""

    spring: wp.array2d(dtype=wp.vec3)
    anchored: wp.array2d(dtype=wp.int32)
    force: wp.array2d(dtype=wp.vec3)
    point: wp.array2d(dtype=wp.vec3)
    gain: wp.array2d(dtype=wp.mat33)
    depth: wp.array2d(dtype=float)


@wp.func
def write_contact(s: int, e: int, force: wp.vec3, point: wp.vec3, gain: wp.mat33, depth: float, spring: wp.vec3,
                  anchored: int, contact_out: ContactOutputs):
    contact_out.anchored[s, e] = anchored
    contact_out.spring[s, e] = spring
    contact_out.force[s, e] = force
    contact_out.point[s, e] = point
    contact_out.gain[s, e] = gain
    contact_out.depth[s, e] = wp.max(depth, 0.0)


@wp.func
def normal_law(depth: float, vn: float, normal: wp.vec3, sphere_mass: float, law: ContactLaw):
    """One face's normal force magnitude [N] and implicit gain [N s/m] (zero unless it pushes)."""
    c = contact_damping(law.stiffness, law.damping_ratio, sphere_mass)
    fn = normal_force(depth, vn, law.stiffness, c, law.dt)
    gain = wp.mat33()
    if fn > 0.0:
        gain = (c + law.stiffness * law.dt) * wp.outer(normal, normal)
    return fn, gain


@wp.func
def face_response(
    depth: float, normal: wp.vec3, center: wp.vec3, r: float, x: wp.vec3, twist: wp.spatial_vector, mu: float,
    sphere_mass: float, anchored_in: int, spring_in: wp.vec3, law: ContactLaw,
):
    """A penetrating piece's response at its first face: the explicit force [N] (normal law and
    friction), the implicit gain [N s/m], and the friction spring [m] and anchor after it."""
    v = material_point_velocity(center - normal * r, x, twist)
    vn = wp.dot(v, normal)
    vt = v - normal * vn
    fn, gain = normal_law(depth, vn, normal, sphere_mass, law)
    spring = wp.vec3()
    anchored = int(0)
    if law.friction_stiffness > 0.0:
        if anchored_in != 0:
            spring = spring_in
        ft, spring = stick_slip_friction(fn, vt, normal, mu, law.friction_stiffness, law.friction_damping, spring,
                                         law.dt)
        anchored = 1
    else:
        ft = viscous_friction(fn, vt, mu, law.slip_velocity, sphere_mass, law.dt)
    return normal * fn + ft, gain, spring, anchored


@wp.kernel
def terrain_contacts(
    # Model:
    spheres: ContactSpheres,
    terrain: TerrainHeights,
    env_terrain: wp.array(dtype=wp.int32),
    law: ContactLaw,
    # State in:
    links_in: LinkPoses,
    # State out:
    contact_inout: ContactOutputs,
    contact_path_out: wp.array2d(dtype=wp.int32),
    search_queue_out: wp.array(dtype=wp.int32),
    search_count_out: wp.array(dtype=wp.int32),
):
    """Launch over (spheres, envs), ``search_count_out`` zeroed: each sphere's query path, and,
    for those clear of the ground or on level ground, its explicit world force [N], the world
    point it acts at [m], its implicit gain [N s/m] and its depth [m]; the friction spring is
    state. Spheres that need the triangle search are queued, as ``s * E + e`` in the first
    ``search_count_out[0]`` entries of ``search_queue_out`` (in no set order), for
    :func:`terrain_contacts_search`: in a kernel of its own the search's registers do not lower
    the occupancy of every thread, and packed into a queue the few searching spheres fill whole
    warps instead of stalling one thread in each of many."""
    s, e = wp.tid()
    if s >= spheres.env_num_spheres[e]:
        return
    l = int(spheres.sphere_link[s, e])
    x = links_in.pos[l, e]
    r = spheres.sphere_radius[s, e]
    # Most spheres are well clear of the ground; most of the rest touch level ground (Flat, a
    # gap's rim, a wall's top), where the answer is closed-form and there is no second face.
    k = env_terrain[e]
    seg_from, seg_to, path, top = piece_query(
        terrain.heights, terrain.top[k], k, terrain.cell, terrain.origin[0], terrain.origin[1], x, links_in.rot[l, e],
        spheres.sphere_from[s, e], spheres.sphere_to[s, e], r)
    contact_path_out[s, e] = path
    if path == PATH_SEARCH:
        search_queue_out[wp.atomic_add(search_count_out, 0, 1)] = s * env_terrain.shape[0] + e
        return
    force = wp.vec3()
    point = 0.5 * (seg_from + seg_to)
    gain = wp.mat33()
    depth = float(0.0)
    anchored = int(0)
    spring = wp.vec3()
    if path == PATH_LEVEL:
        depth, normal, surface, center = segment_level_contact(seg_from, seg_to, r, top)
        if depth > 0.0:
            force, gain, spring, anchored = face_response(
                depth, normal, center, r, x, links_in.vel[l, e], spheres.sphere_friction[s, e] * law.terrain_friction,
                spheres.sphere_mass[s, e], contact_inout.anchored[s, e], contact_inout.spring[s, e], law)
            point = surface
    write_contact(s, e, force, point, gain, depth, spring, anchored, contact_inout)


@wp.kernel
def terrain_contacts_search(
    # Model:
    spheres: ContactSpheres,
    terrain: TerrainHeights,
    env_terrain: wp.array(dtype=wp.int32),
    law: ContactLaw,
    # State in:
    links_in: LinkPoses,
    search_queue_in: wp.array(dtype=wp.int32),
    search_count_in: wp.array(dtype=wp.int32),
    # State out:
    contact_inout: ContactOutputs,
):
    """Launch over (spheres, envs) after :func:`terrain_contacts`: thread ``s * E + e`` (launch
    order, so the queue fills whole warps) gives the queue's entry of that index, a sphere left
    to the exact triangle search, its outputs, as the first kernel gives the others; threads
    past the queue's length return at once. Each queued sphere writes only its own outputs, so
    the queue's order does not change the results."""
    s, e = wp.tid()
    num_envs = env_terrain.shape[0]
    item = s * num_envs + e
    if item >= search_count_in[0]:
        return
    entry = search_queue_in[item]
    s = entry // num_envs
    e = entry % num_envs
    l = int(spheres.sphere_link[s, e])
    x = links_in.pos[l, e]
    r = spheres.sphere_radius[s, e]
    k = env_terrain[e]
    x0 = terrain.origin[0]
    y0 = terrain.origin[1]
    seg_from, seg_to = piece_ends(x, links_in.rot[l, e], spheres.sphere_from[s, e], spheres.sphere_to[s, e])
    force = wp.vec3()
    point = 0.5 * (seg_from + seg_to)
    gain = wp.mat33()
    anchored = int(0)
    spring = wp.vec3()
    depth, normal, surface, center = segment_heightfield_contact(
        terrain.heights, k, terrain.cell, x0, y0, seg_from, seg_to, r)
    if depth > 0.0:
        twist = links_in.vel[l, e]
        mu = spheres.sphere_friction[s, e] * law.terrain_friction
        force, gain, spring, anchored = face_response(
            depth, normal, center, r, x, twist, mu, spheres.sphere_mass[s, e], contact_inout.anchored[s, e],
            contact_inout.spring[s, e], law)
        point = surface
        # An inside corner (a wall's foot, a gap's floor) touches two faces, but the query
        # reports the nearer one only: alone, the sphere is pushed out of one face into the
        # other, next substep back, gaining energy each time. Query again from the centre
        # moved out of the first face; what is still penetrated is the second face.
        moved = normal * depth
        depth2, normal2, surface2, center2 = segment_heightfield_contact(
            terrain.heights, k, terrain.cell, x0, y0, seg_from + moved, seg_to + moved, r)
        if depth2 > CORNER_MIN_DEPTH and wp.dot(normal, normal2) < CORNER_MAX_COS:
            v2 = material_point_velocity(center2 - moved - normal2 * r, x, twist)
            vn2 = wp.dot(v2, normal2)
            fn2, gain2 = normal_law(depth2, vn2, normal2, spheres.sphere_mass[s, e], law)
            gain = gain + gain2
            force2 = normal2 * fn2 + viscous_friction(
                fn2, v2 - normal2 * vn2, mu, law.slip_velocity, spheres.sphere_mass[s, e], law.dt)
            point2 = surface2 - normal * depth
            # one force and point per sphere: apply the sum at the force-weighted mean point
            w1 = wp.length(force)
            w2 = wp.length(force2)
            if w1 + w2 > 0.0:
                point = (surface * w1 + point2 * w2) / (w1 + w2)
            force = force + force2
    write_contact(s, e, force, point, gain, depth, spring, anchored, contact_inout)
