"""Forward dynamics of floating-base trees: Featherstone's articulated-body algorithm, one thread per env.

Why the articulated-body algorithm (ABA) and not mass matrix + Cholesky: a reference design has
up to 31 links (a floating root and 30 hinges). ABA costs O(n): three passes over the links with
6x6 work each, about 31 * ~1.5k flops per env, and it keeps only per-link 6-vectors and one 6x6
per link. The mass-matrix route (CRBA + dense Cholesky) is O(n^2) to build and O(n^3) to factor
a 36x36 matrix (~8k flops for the factor alone, plus 36x36 = 1296 floats of scratch per env),
and it needs the padded matrix even for small designs. On the GPU each env is one thread, so
ABA's smaller scratch (which lives in L1/L2) and lower flop count win; padded links past a
design's own count cost nothing because each thread loops only over its own links.

Every link carries one hinge (a sphere joint is three links, the first two massless); link 0 is
the floating root. Arrays are link-major, indexed [link, env], so that the threads of a warp
(consecutive envs) read consecutive addresses.

Joint damping, passive stiffness and limit springs are integrated linearly-implicitly by adding
``dt * kd + dt^2 * ke`` to the joint's articulated inertia D (MuJoCo's implicit damping, in ABA
form): it is stable for any gain and, being internal, keeps momentum. ``implicit_joints = 0``
switches that off for comparisons with explicit integrators.

Integration (``Integrator``) is semi-implicit Euler by default: velocities first, then positions
with the new velocities. Position Verlet is second order at one ABA a substep where nothing stiff
acts, and RK4 fourth order at four. The root's twist is in root-body coordinates, whose time
derivative equals the spatial acceleration in those coordinates, so it integrates directly.
"""

import enum
from typing import Any

import warp as wp

from .spatial import (
    force_cross,
    force_to_parent,
    inertia_to_parent,
    motion_cross,
    motion_to_child,
    point_inertia,
    quat_integrate_body,
    rigid_body_inertia,
    solve_spatial,
)

wp.set_module_options({"enable_backward": False})

class EnvStatus(enum.IntEnum):
    """Bits of each env's status word, ``env_status``."""

    EXPLODED = 1


class Integrator(enum.IntEnum):
    """``SimConfig.integrator``: how ``step_articulations`` advances the state."""

    SEMI_IMPLICIT_EULER = 0  # implicit joint and contact gains, the momentum projection
    RK4 = 1  # fourth order, all forces explicit: accurate where nothing is stiff
    VERLET = 2  # position Verlet, second order, one ABA; semi-implicit Euler where stiff


STATUS_EXPLODED = wp.constant(int(EnvStatus.EXPLODED))
INTEGRATOR_RK4 = wp.constant(int(Integrator.RK4))
INTEGRATOR_VERLET = wp.constant(int(Integrator.VERLET))

#: An env whose speeds pass these is reported as exploded and reset.
MAX_ROOT_SPEED = 50.0  # m/s
MAX_JOINT_SPEED = 500.0  # rad/s


@wp.func
def link_placement(joint_pos: wp.vec3, joint_rot: wp.quat, axis: wp.vec3, q: float):
    """Rotation of a link in its parent and the link origin in the parent [m]."""
    R = wp.quat_to_matrix(joint_rot * wp.quat_from_axis_angle(axis, q))
    return R, joint_pos


@wp.func
def joint_torque(
    action: float, q: float, qd: float, lower: float, upper: float, gear: float, damping: float,
    stiffness: float, velocity_limit: float, limit_ke: float, limit_kd: float,
):
    """Generalised joint force [N m] and its implicit gains (kd, ke) for one hinge.

    Drive: clamp(action, -1, 1) * gear, so the torque never exceeds the effort limit; at or past
    its velocity limit a drive gives no torque in the direction of motion. Passive: damping and a
    spring to q = 0. Limits: a spring-damper past either limit.
    """
    a = wp.clamp(action, -1.0, 1.0)
    drive = a * gear
    if wp.abs(qd) >= velocity_limit and drive * qd > 0.0:
        drive = 0.0
    tau = drive - damping * qd - stiffness * q
    kd = damping
    ke = stiffness
    if q > upper:
        tau += -limit_ke * (q - upper) - limit_kd * qd
        kd += limit_kd
        ke += limit_ke
    elif q < lower:
        tau += -limit_ke * (q - lower) - limit_kd * qd
        kd += limit_kd
        ke += limit_ke
    return tau, kd, ke


@wp.struct
class LinkPoses:
    """World pose of every link, [link, env]: origin [m], orientation (link axes to world) and
    twist (omega [rad/s], velocity of the link origin [m/s]), both in world axes."""

    pos: wp.array2d(dtype=wp.vec3)
    rot: wp.array2d(dtype=wp.quat)
    vel: wp.array2d(dtype=wp.spatial_vector)


@wp.func
def write_link_world(l: int, e: int, R_w: wp.mat33, x_w: wp.vec3, v_local: wp.spatial_vector, links_out: LinkPoses):
    links_out.pos[l, e] = x_w
    links_out.rot[l, e] = wp.quat_from_matrix(R_w)
    # World-frame twist: (omega, velocity of the link origin), both in world axes.
    links_out.vel[l, e] = wp.spatial_vector(R_w * wp.spatial_top(v_local), R_w * wp.spatial_bottom(v_local))


@wp.func
def propagate_kinematics(
    e: int,
    n: int,
    link_parent: wp.array2d(dtype=wp.int32),
    link_joint_pos: wp.array2d(dtype=wp.vec3),
    link_joint_rot: wp.array2d(dtype=wp.quat),
    link_axis: wp.array2d(dtype=wp.vec3),
    root_pos: wp.vec3,
    root_rot: wp.quat,
    root_vel: wp.spatial_vector,
    joint_q: wp.array2d(dtype=float),
    joint_qd: wp.array2d(dtype=float),
    scratch_v: wp.array2d(dtype=wp.spatial_vector),
    scratch_Rw: wp.array2d(dtype=wp.mat33),
    links_out: LinkPoses,
):
    """World poses [m] and world twists of env e's links, root to leaves."""
    R0 = wp.quat_to_matrix(root_rot)
    scratch_v[0, e] = root_vel
    scratch_Rw[0, e] = R0
    write_link_world(0, e, R0, root_pos, root_vel, links_out)
    for l in range(1, n):
        p = int(link_parent[l, e])
        R, r = link_placement(link_joint_pos[l, e], link_joint_rot[l, e], link_axis[l, e], joint_q[l, e])
        v = motion_to_child(R, r, scratch_v[p, e]) + wp.spatial_vector(link_axis[l, e] * joint_qd[l, e], wp.vec3())
        Rw_p = scratch_Rw[p, e]
        Rw = Rw_p * R
        scratch_v[l, e] = v
        scratch_Rw[l, e] = Rw
        write_link_world(l, e, Rw, links_out.pos[p, e] + Rw_p * r, v, links_out)


@wp.func
def link_momentum(m: float, com: wp.vec3, inertia: wp.mat33, Rw: wp.mat33, xw: wp.vec3, w_world: wp.vec3, v_origin_world: wp.vec3, point: wp.vec3):
    """Spatial momentum (angular about ``point``, linear) [kg m^2/s, kg m/s] of one link, world axes."""
    r = Rw * com
    v_com = v_origin_world + wp.cross(w_world, r)
    lin = m * v_com
    ang = Rw * inertia * wp.transpose(Rw) * w_world + wp.cross(xw + r - point, lin)
    return wp.spatial_vector(ang, lin)


@wp.func
def link_world_inertia(m: float, com: wp.vec3, inertia: wp.mat33, Rw: wp.mat33, xw: wp.vec3, point: wp.vec3):
    """Spatial inertia of one link about ``point`` in world axes."""
    return rigid_body_inertia(m, xw + Rw * com - point, Rw * inertia * wp.transpose(Rw))


@wp.func
def contact_implicit_terms(center: wp.vec3, H: wp.mat33, v: wp.spatial_vector):
    """A contact's implicit force ``-H a_c``, with ``a_c`` the classical acceleration of the
    sphere's centre (link coordinates [m]) and ``H`` [kg] in link axes, as the inertia and bias
    force [N] it adds to its link of twist ``v``. The centre, not the contact's material point:
    the surface of a rolling sphere keeps its place while its lowest point leaves the ground."""
    w = wp.spatial_top(v)
    velocity_product = wp.cross(w, wp.spatial_bottom(v) + wp.cross(w, center))  # a_c minus the spatial one
    f = H * velocity_product
    return point_inertia(center, H), wp.spatial_vector(wp.cross(center, f), f)


@wp.func
def has_gain(contact_force: wp.vec3):
    """Whether a sphere may have an implicit contact gain: only a pushing face gives one, and
    then the sphere's explicit force is non-zero (its normal part is; an inside corner's two
    faces would have to cancel to the last bit). Testing the force, already read, spares
    loading the 36-byte gain of every sphere in the air."""
    return contact_force[0] != 0.0 or contact_force[1] != 0.0 or contact_force[2] != 0.0


@wp.struct
class ArticulationModel:
    """The packed model's arrays the articulated-body algorithm reads, [slot, env] (engine/model.py)."""

    link_parent: wp.array2d(dtype=wp.int32)
    link_joint_pos: wp.array2d(dtype=wp.vec3)
    link_joint_rot: wp.array2d(dtype=wp.quat)
    link_axis: wp.array2d(dtype=wp.vec3)
    link_mass: wp.array2d(dtype=float)
    link_com: wp.array2d(dtype=wp.vec3)
    link_inertia: wp.array2d(dtype=wp.mat33)
    dof_lower: wp.array2d(dtype=float)
    dof_upper: wp.array2d(dtype=float)
    dof_gear: wp.array2d(dtype=float)
    dof_damping: wp.array2d(dtype=float)
    dof_armature: wp.array2d(dtype=float)
    dof_stiffness: wp.array2d(dtype=float)
    dof_velocity_limit: wp.array2d(dtype=float)
    env_num_links: wp.array(dtype=wp.int32)
    sphere_link: wp.array2d(dtype=wp.int32)
    sphere_pos: wp.array2d(dtype=wp.vec3)
    env_num_spheres: wp.array(dtype=wp.int32)


@wp.struct
class ReducedState:
    """Each env's reduced-coordinate state: root pose [m] and twist (root coordinates, omega
    [rad/s], v [m/s]), hinge angles [rad] and speeds [rad/s] as [link, env], the status bits
    (:class:`EnvStatus`), and the Verlet integrator's memory: the root's acceleration (root
    coordinates, [rad/s^2, m/s^2]) as [substep, env] and the hinges' [rad/s^2] as [substep, link,
    env], of the last two substeps (0: the latest; zero after a reset; no rows unless Verlet)."""

    root_pos: wp.array(dtype=wp.vec3)
    root_rot: wp.array(dtype=wp.quat)
    root_vel: wp.array(dtype=wp.spatial_vector)
    joint_q: wp.array2d(dtype=float)
    joint_qd: wp.array2d(dtype=float)
    env_status: wp.array(dtype=wp.int32)
    root_acc: wp.array2d(dtype=wp.spatial_vector)
    joint_qdd: wp.array3d(dtype=float)


@wp.struct
class AbaScratch:
    """Per-link working arrays of the articulated-body algorithm, [link, env]: placements in the
    parent (R) and world (Rw, xw), twists (v), velocity-product terms (c), articulated inertias
    and bias forces (IA, pA), U = IA S, D, u, spatial accelerations (a) and joint accelerations (qdd)."""

    R: wp.array2d(dtype=wp.mat33)
    Rw: wp.array2d(dtype=wp.mat33)
    xw: wp.array2d(dtype=wp.vec3)
    v: wp.array2d(dtype=wp.spatial_vector)
    c: wp.array2d(dtype=wp.spatial_vector)
    IA: wp.array2d(dtype=wp.spatial_matrix)
    pA: wp.array2d(dtype=wp.spatial_vector)
    U: wp.array2d(dtype=wp.spatial_vector)
    D: wp.array2d(dtype=float)
    u: wp.array2d(dtype=float)
    a: wp.array2d(dtype=wp.spatial_vector)
    qdd: wp.array2d(dtype=float)


@wp.kernel
def forward_kinematics(
    # Model:
    model: ArticulationModel,
    # State in:
    state_in: ReducedState,
    # State out:
    scratch_v_out: wp.array2d(dtype=wp.spatial_vector),
    scratch_Rw_out: wp.array2d(dtype=wp.mat33),
    links_out: LinkPoses,
):
    """World poses [m] and twists of every link from the reduced state."""
    e = wp.tid()
    propagate_kinematics(
        e, model.env_num_links[e], model.link_parent, model.link_joint_pos, model.link_joint_rot, model.link_axis,
        state_in.root_pos[e], state_in.root_rot[e], state_in.root_vel[e], state_in.joint_q, state_in.joint_qd,
        scratch_v_out, scratch_Rw_out, links_out,
    )


@wp.func
def articulated_accelerations(
    e: int,
    n: int,
    model: ArticulationModel,
    gravity: wp.vec3,
    dt: float,
    implicit_dt: float,
    limit_ke: float,
    limit_kd: float,
    fixed: int,
    actions_in: wp.array2d(dtype=float),
    contact_force_in: wp.array2d(dtype=wp.vec3),
    contact_point_in: wp.array2d(dtype=wp.vec3),
    contact_gain_in: wp.array2d(dtype=wp.mat33),
    root_pos: wp.vec3,
    root_rot: wp.quat,
    root_vel: wp.spatial_vector,
    joint_q: wp.array2d(dtype=float),
    joint_qd: wp.array2d(dtype=float),
    joint_qd_torque: wp.array2d(dtype=float),
    x_ref: wp.vec3,
    scratch: AbaScratch,
):
    """The ABA at one state of env e: writes the joint accelerations [rad/s^2] to ``scratch.qdd``
    and returns the root's spatial acceleration (root coordinates), the momentum at this state and
    the external impulse over ``dt``, both about ``x_ref`` in world axes (the projection's target
    is their sum, taken at the substep's start).

    ``joint_qd`` gives the velocity-product terms, ``joint_qd_torque`` the joint torques (damping
    and limits: the speeds their implicit gains start from). ``implicit_dt`` is the step the joint
    and contact gains are implicit over (0: explicit).
    """
    # Pass 1, root to leaves: placements, velocities, velocity-product terms, bias forces.
    momentum = wp.spatial_vector()
    impulse = wp.spatial_vector()
    R0 = wp.quat_to_matrix(root_rot)
    for l in range(n):
        R = R0
        r = root_pos
        v = root_vel
        c = wp.spatial_vector()
        Rw = R0
        xw = r
        if l > 0:
            p = int(model.link_parent[l, e])
            R, r = link_placement(model.link_joint_pos[l, e], model.link_joint_rot[l, e], model.link_axis[l, e], joint_q[l, e])
            vj = wp.spatial_vector(model.link_axis[l, e] * joint_qd[l, e], wp.vec3())
            v = motion_to_child(R, r, scratch.v[p, e]) + vj
            c = motion_cross(v, vj)
            Rw = scratch.Rw[p, e] * R
            xw = scratch.xw[p, e] + scratch.Rw[p, e] * r
        scratch.R[l, e] = R
        scratch.Rw[l, e] = Rw
        scratch.xw[l, e] = xw
        scratch.v[l, e] = v
        scratch.c[l, e] = c
        m = model.link_mass[l, e]
        com = model.link_com[l, e]
        I = rigid_body_inertia(m, com, model.link_inertia[l, e])
        g_local = wp.transpose(Rw) * gravity * m
        scratch.IA[l, e] = I
        scratch.pA[l, e] = force_cross(v, I * v) - wp.spatial_vector(wp.cross(com, g_local), g_local)
        g_world = gravity * m
        momentum += link_momentum(m, com, model.link_inertia[l, e], Rw, xw, Rw * wp.spatial_top(v), Rw * wp.spatial_bottom(v), x_ref)
        impulse += dt * wp.spatial_vector(wp.cross(xw + Rw * com - x_ref, g_world), g_world)

    # External contact forces (world force at a world point) into link coordinates, and the
    # contacts' implicit part: a force -dt G a_p against the contact point's acceleration is
    # an inertia dt G at that point, added to the link's (backward Euler, see kernels/contact.py).
    for s in range(model.env_num_spheres[e]):
        l = int(model.sphere_link[s, e])
        f = contact_force_in[s, e]
        Rw = scratch.Rw[l, e]
        RwT = wp.transpose(Rw)
        point = contact_point_in[s, e]
        moment = wp.cross(point - scratch.xw[l, e], f)
        scratch.pA[l, e] = scratch.pA[l, e] - wp.spatial_vector(RwT * moment, RwT * f)
        impulse += dt * wp.spatial_vector(wp.cross(point - x_ref, f), f)
        if implicit_dt > 0.0 and has_gain(f):
            G = contact_gain_in[s, e]
            I_c, f_c = contact_implicit_terms(model.sphere_pos[s, e], RwT * (G * implicit_dt) * Rw, scratch.v[l, e])
            scratch.IA[l, e] = scratch.IA[l, e] + I_c
            scratch.pA[l, e] = scratch.pA[l, e] + f_c

    # Pass 2, leaves to root: articulated inertias and bias forces.
    for k in range(n - 1):
        l = n - 1 - k
        p = int(model.link_parent[l, e])
        S = wp.spatial_vector(model.link_axis[l, e], wp.vec3())
        IA = scratch.IA[l, e]
        pA = scratch.pA[l, e]
        U = IA * S
        tau, kd, ke = joint_torque(
            actions_in[e, l - 1], joint_q[l, e], joint_qd_torque[l, e], model.dof_lower[l, e], model.dof_upper[l, e], model.dof_gear[l, e],
            model.dof_damping[l, e], model.dof_stiffness[l, e], model.dof_velocity_limit[l, e], limit_ke, limit_kd,
        )
        D = wp.dot(S, U) + model.dof_armature[l, e] + implicit_dt * kd + implicit_dt * implicit_dt * ke
        u = tau - wp.dot(S, pA)
        scratch.U[l, e] = U
        scratch.D[l, e] = D
        scratch.u[l, e] = u
        Ia = IA - wp.outer(U, U) / D
        pa = pA + Ia * scratch.c[l, e] + U * (u / D)
        R = scratch.R[l, e]
        r = model.link_joint_pos[l, e]
        scratch.IA[p, e] = scratch.IA[p, e] + inertia_to_parent(R, r, Ia)
        scratch.pA[p, e] = scratch.pA[p, e] + force_to_parent(R, r, pa)

    # Pass 3, root to leaves: accelerations.
    a0 = wp.spatial_vector()
    if fixed == 0:
        a0 = -solve_spatial(scratch.IA[0, e], scratch.pA[0, e])
    scratch.a[0, e] = a0
    for l in range(1, n):
        p = int(model.link_parent[l, e])
        S = wp.spatial_vector(model.link_axis[l, e], wp.vec3())
        a = motion_to_child(scratch.R[l, e], model.link_joint_pos[l, e], scratch.a[p, e]) + scratch.c[l, e]
        qdd = (scratch.u[l, e] - wp.dot(scratch.U[l, e], a)) / scratch.D[l, e]
        scratch.a[l, e] = a + S * qdd
        scratch.qdd[l, e] = qdd

    if implicit_dt > 0.0 and fixed == 0:
        # The contacts' implicit impulses, -dt^2 G a_p, are external too.
        for s in range(model.env_num_spheres[e]):
            if has_gain(contact_force_in[s, e]):
                G = contact_gain_in[s, e]
                l = int(model.sphere_link[s, e])
                Rw = scratch.Rw[l, e]
                RwT = wp.transpose(Rw)
                I_c, f_c = contact_implicit_terms(model.sphere_pos[s, e], RwT * (G * implicit_dt) * Rw, scratch.v[l, e])
                f_local = -(I_c * scratch.a[l, e] + f_c)
                f = Rw * wp.spatial_bottom(f_local)
                moment = Rw * wp.spatial_top(f_local) + wp.cross(scratch.xw[l, e] - x_ref, f)
                impulse += dt * wp.spatial_vector(moment, f)
    return a0, momentum, impulse


@wp.func
def quat_rate(q: wp.quat, w_body: wp.vec3):
    """dq/dt [1/s] of an orientation turning at body-frame angular velocity ``w_body`` [rad/s]."""
    return 0.5 * (q * wp.quat(w_body[0], w_body[1], w_body[2], 0.0))


@wp.func
def midpoint_velocity_step(a_last: Any, a_before: Any, dt: float):
    """v(t + dt/2) - v(t) from the accelerations of the last two substeps, taken at t - dt/2 and
    t - 3 dt/2: the linear extrapolation of a, integrated over [t, t + dt/2]."""
    return dt * (0.875 * a_last - 0.375 * a_before)


@wp.func
def drift_root(x: wp.vec3, q: wp.quat, v: wp.spatial_vector, com: wp.vec3, h: float):
    """The root pose [m] after ``h`` [s] at the constant body twist ``v``: the exact turn, and
    the centre of mass moved by its body-frame velocity seen in the turn's midpoint orientation
    (the screw motion's position to O(h^3), as a Verlet drift needs)."""
    w = wp.spatial_top(v)
    v_com = wp.spatial_bottom(v) + wp.cross(w, com)
    com_world = x + wp.quat_rotate(q, com) + wp.quat_rotate(quat_integrate_body(q, w, 0.5 * h), v_com) * h
    q_new = quat_integrate_body(q, w, h)
    return com_world - wp.quat_rotate(q_new, com), q_new


@wp.func
def stiff_contact_or_limit(
    e: int, n: int, model: ArticulationModel, contact_force_in: wp.array2d(dtype=wp.vec3),
    joint_q: wp.array2d(dtype=float),
):
    """Whether env e has a contact pushing (a force, which every gain comes with: :func:`has_gain`)
    or a joint past a limit this substep."""
    for s in range(model.env_num_spheres[e]):
        if has_gain(contact_force_in[s, e]):
            return True
    for l in range(1, n):
        q = joint_q[l, e]
        if q > model.dof_upper[l, e] or q < model.dof_lower[l, e]:
            return True
    return False


@wp.func
def tree_momentum(e: int, n: int, model: ArticulationModel, links_in: LinkPoses, point: wp.vec3):
    """Spatial momentum of env e's tree about ``point`` [m], world axes, from its link poses."""
    h = wp.spatial_vector()
    for l in range(n):
        vw = links_in.vel[l, e]
        h += link_momentum(model.link_mass[l, e], model.link_com[l, e], model.link_inertia[l, e],
                           wp.quat_to_matrix(links_in.rot[l, e]), links_in.pos[l, e], wp.spatial_top(vw), wp.spatial_bottom(vw), point)
    return h


@wp.kernel
def step_articulations(
    # Model:
    model: ArticulationModel,
    gravity: wp.vec3,
    dt: float,
    limit_ke: float,
    limit_kd: float,
    implicit_joints: int,
    integrator: int,
    conserve_momentum: int,
    env_fixed_base: wp.array(dtype=wp.int32),
    # State in:
    actions_in: wp.array2d(dtype=float),
    contact_force_in: wp.array2d(dtype=wp.vec3),
    contact_point_in: wp.array2d(dtype=wp.vec3),
    contact_gain_in: wp.array2d(dtype=wp.mat33),
    # State out:
    state_inout: ReducedState,
    scratch_out: AbaScratch,
    stage_q_out: wp.array2d(dtype=float),
    stage_qd_out: wp.array2d(dtype=float),
    stage_dq_out: wp.array2d(dtype=float),
    stage_dqd_out: wp.array2d(dtype=float),
    links_out: LinkPoses,
):
    """One substep of every env: contact and gravity forces in, ABA, integration, FK out.

    The reduced state (root pose and twist, joint_q, joint_qd) advances in place by dt [s].
    ``integrator`` is an :class:`Integrator`; scratch and stage arrays are [link, env].
    """
    e = wp.tid()
    if state_inout.env_status[e] != 0:
        return
    n = model.env_num_links[e]
    fixed = env_fixed_base[e]
    x0 = state_inout.root_pos[e]
    q0 = state_inout.root_rot[e]
    v0 = state_inout.root_vel[e]
    momentum_target = wp.spatial_vector()
    ok = int(1)
    if integrator == INTEGRATOR_RK4:
        # Classical fourth-order Runge-Kutta on (root pose, root twist, q, qd), forces explicit
        # and contact forces held over the substep. stage_dq/dqd accumulate the weighted slopes.
        x = x0
        q = q0
        v = v0
        dx = wp.vec3()
        dquat = wp.quat(0.0, 0.0, 0.0, 0.0)
        dv = wp.spatial_vector()
        for l in range(1, n):
            stage_q_out[l, e] = state_inout.joint_q[l, e]
            stage_qd_out[l, e] = state_inout.joint_qd[l, e]
            stage_dq_out[l, e] = 0.0
            stage_dqd_out[l, e] = 0.0
        for k in range(4):
            a, momentum, impulse = articulated_accelerations(
                e, n, model, gravity, dt, 0.0, limit_ke, limit_kd, fixed,
                actions_in, contact_force_in, contact_point_in, contact_gain_in, x, q, v, stage_q_out, stage_qd_out,
                stage_qd_out, x0, scratch_out,
            )
            if k == 0:
                momentum_target = momentum + impulse
            weight = 1.0 / 6.0
            step = 0.5 * dt
            if k == 1 or k == 2:
                weight = 1.0 / 3.0
            if k == 2:
                step = dt
            kx = wp.quat_to_matrix(q) * wp.spatial_bottom(v)
            kq = quat_rate(q, wp.spatial_top(v))
            dx = dx + weight * kx
            dquat = dquat + weight * kq
            dv = dv + weight * a
            x = x0 + step * kx
            q = wp.normalize(q0 + step * kq)
            v = v0 + step * a
            for l in range(1, n):
                kqd = stage_qd_out[l, e]
                kqdd = scratch_out.qdd[l, e]
                stage_dq_out[l, e] = stage_dq_out[l, e] + weight * kqd
                stage_dqd_out[l, e] = stage_dqd_out[l, e] + weight * kqdd
                stage_q_out[l, e] = state_inout.joint_q[l, e] + step * kqd
                stage_qd_out[l, e] = state_inout.joint_qd[l, e] + step * kqdd
        for l in range(1, n):
            qd = state_inout.joint_qd[l, e] + dt * stage_dqd_out[l, e]
            state_inout.joint_q[l, e] = state_inout.joint_q[l, e] + dt * stage_dq_out[l, e]
            state_inout.joint_qd[l, e] = qd
            if not (wp.abs(qd) < MAX_JOINT_SPEED):  # also catches NaN
                ok = 0
        if fixed == 0:
            x0 = x0 + dt * dx
            q0 = wp.normalize(q0 + dt * dquat)
            v0 = v0 + dt * dv
    else:
        # Semi-implicit Euler, or position Verlet (drift, kick, drift) where nothing stiff acts:
        # half a substep of positions at the old velocities, one ABA there, a full kick of the
        # velocities, half a substep at the new ones; second order with one force evaluation.
        # A touching contact or a joint past its limit is a stiff, overdamped spring whose fast
        # mode dt does not resolve: Verlet's first half-drift runs into it at the old speed, and
        # the deeper spring then pushes back out (a bounce, docs/STABILITY.md), so such substeps
        # take semi-implicit Euler, which damps that mode in one step.
        # Velocity-product terms take the midpoint velocity: the start velocity plus the last two
        # substeps' accelerations extrapolated to the midpoint, good to O(dt^3) (half a step of
        # the last one alone is only O(dt^2)). Torques take the start speeds,
        # from which the implicit damping is measured: the estimate there makes stiff damping ring.
        half = 0.5 * dt
        implicit_dt = float(0.0)
        if implicit_joints != 0:
            implicit_dt = dt
        keep_history = integrator == INTEGRATOR_VERLET  # Euler itself needs no memory
        verlet = int(0)
        if keep_history and not stiff_contact_or_limit(e, n, model, contact_force_in, state_inout.joint_q):
            verlet = 1
        com = model.link_com[0, e]
        x_eval = x0
        q_eval = q0
        v_eval = v0
        if verlet != 0:
            if conserve_momentum != 0 and fixed == 0:
                momentum_target = tree_momentum(e, n, model, links_out, x0)
            v_eval = v0 + midpoint_velocity_step(state_inout.root_acc[0, e], state_inout.root_acc[1, e], dt)
            x_eval, q_eval = drift_root(x0, q0, v0, com, half)
        if keep_history:
            state_inout.root_acc[1, e] = state_inout.root_acc[0, e]
        qd_eval = state_inout.joint_qd  # Euler's velocity-product speeds: the start speeds themselves
        if verlet != 0:
            qd_eval = stage_qd_out
        if keep_history:
            for l in range(1, n):
                if verlet != 0:
                    qd = state_inout.joint_qd[l, e]
                    state_inout.joint_q[l, e] = state_inout.joint_q[l, e] + half * qd
                    stage_qd_out[l, e] = qd + midpoint_velocity_step(state_inout.joint_qdd[0, l, e], state_inout.joint_qdd[1, l, e], dt)
                state_inout.joint_qdd[1, l, e] = state_inout.joint_qdd[0, l, e]
        a0, momentum, impulse = articulated_accelerations(
            e, n, model, gravity, dt, implicit_dt, limit_ke, limit_kd, fixed,
            actions_in, contact_force_in, contact_point_in, contact_gain_in, x_eval, q_eval, v_eval,
            state_inout.joint_q, qd_eval, state_inout.joint_qd, x0, scratch_out,
        )
        if verlet == 0:
            momentum_target = momentum  # at the start state, as the ABA saw it
        momentum_target += impulse
        # Velocities first, then positions with the new velocities (Verlet: the second half).
        if keep_history:
            state_inout.root_acc[0, e] = a0
        position_step = dt
        if verlet != 0:
            position_step = half
        for l in range(1, n):
            qdd = scratch_out.qdd[l, e]
            if keep_history:
                state_inout.joint_qdd[0, l, e] = qdd
            qd = state_inout.joint_qd[l, e] + qdd * dt
            state_inout.joint_qd[l, e] = qd
            state_inout.joint_q[l, e] = state_inout.joint_q[l, e] + position_step * qd
            if not (wp.abs(qd) < MAX_JOINT_SPEED):  # also catches NaN
                ok = 0
        v0 = v0 + a0 * dt
        if verlet != 0:
            x0, q0 = drift_root(x_eval, q_eval, v0, com, half)
        else:
            # In world axes: the root's centre of mass moves with its new world velocity (the new
            # body-frame velocity seen in the new orientation), and the origin follows the turned
            # body. Moving the origin along the old orientation's axes instead turned its velocity
            # by omega dt, which lifted a rolling wheel by r (1 - cos(omega dt)) a step.
            com_old = x0 + wp.quat_rotate(q0, com)
            q0 = quat_integrate_body(q0, wp.spatial_top(v0), dt)
            R_new = wp.quat_to_matrix(q0)
            v_com = R_new * (wp.spatial_bottom(v0) + wp.cross(wp.spatial_top(v0), com))
            x0 = com_old + v_com * dt - R_new * com
    x_ref = state_inout.root_pos[e]
    state_inout.root_vel[e] = v0
    state_inout.root_pos[e] = x0
    state_inout.root_rot[e] = q0
    if not (wp.length(wp.spatial_bottom(v0)) < MAX_ROOT_SPEED and wp.length(wp.spatial_top(v0)) < MAX_JOINT_SPEED):
        ok = 0
    if not (wp.isfinite(x0) and wp.isfinite(q0)):
        ok = 0
    if ok == 0:
        state_inout.env_status[e] = STATUS_EXPLODED
        return

    # Forward kinematics at the new state, for contacts, sensing and observations.
    propagate_kinematics(
        e, n, model.link_parent, model.link_joint_pos, model.link_joint_rot, model.link_axis, x0, q0, v0,
        state_inout.joint_q, state_inout.joint_qd, scratch_out.v, scratch_out.Rw, links_out,
    )
    if conserve_momentum == 0 or fixed != 0:
        return

    # Momentum projection: semi-implicit Euler changes a free tree's momentum by O(dt^2) per
    # step (RK4 by O(dt^5)). Correct the root's twist by the rigid motion that makes the new momentum equal the
    # old one plus the external impulse, so momentum changes only by what forces put in.
    h = wp.spatial_vector()
    I_sys = wp.spatial_matrix()
    for l in range(n):
        Rw = wp.quat_to_matrix(links_out.rot[l, e])
        xw = links_out.pos[l, e]
        vw = links_out.vel[l, e]
        m = model.link_mass[l, e]
        h += link_momentum(m, model.link_com[l, e], model.link_inertia[l, e], Rw, xw, wp.spatial_top(vw), wp.spatial_bottom(vw), x_ref)
        I_sys += link_world_inertia(m, model.link_com[l, e], model.link_inertia[l, e], Rw, xw, x_ref)
    dv = solve_spatial(I_sys, momentum_target - h)  # (omega, velocity at x_ref), world axes
    dw = wp.spatial_top(dv)
    dvp = wp.spatial_bottom(dv)
    R0T = wp.transpose(wp.quat_to_matrix(q0))
    v0 = v0 + wp.spatial_vector(R0T * dw, R0T * (dvp + wp.cross(dw, x0 - x_ref)))
    state_inout.root_vel[e] = v0
    # Kinematics again from the corrected state, so link arrays are always exactly FK(state):
    # a checkpoint then needs only the reduced state.
    propagate_kinematics(
        e, n, model.link_parent, model.link_joint_pos, model.link_joint_rot, model.link_axis, x0, q0, v0,
        state_inout.joint_q, state_inout.joint_qd, scratch_out.v, scratch_out.Rw, links_out,
    )
