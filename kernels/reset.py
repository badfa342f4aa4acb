"""Episode resets: done (or flagged) envs restart at the spawn point with the reference's noise,
raised where that noise would put a contact sphere inside the terrain."""

import warp as wp

from .dynamics import ArticulationModel, LinkPoses, ReducedState, propagate_kinematics
from .heightfield import terrain_top
from .reward import EpisodeTotals

wp.set_module_options({"enable_backward": False})


@wp.kernel
def advance_counter(
    # State out:
    counter_inout: wp.array(dtype=wp.int32),
):
    """Bump the step counter that seeds reset noise, so graph replays draw fresh noise."""
    counter_inout[0] = counter_inout[0] + 1


@wp.kernel
def reset_envs(
    # Model:
    model: ArticulationModel,
    env_rest_height: wp.array(dtype=float),
    sphere_radius: wp.array2d(dtype=float),
    terrain_heights: wp.array3d(dtype=float),
    terrain_cell: float,
    terrain_origin: wp.vec2,
    env_terrain: wp.array(dtype=wp.int32),
    spawn_ground: wp.array(dtype=float),
    spawn_xy: wp.vec2,
    joint_position_noise: float,
    joint_velocity_noise: float,
    seed: int,
    use_done: int,
    # State in:
    counter_in: wp.array(dtype=wp.int32),
    done_in: wp.array(dtype=wp.bool),
    # State out:
    force_reset_inout: wp.array(dtype=wp.int32),
    state_inout: ReducedState,
    episode_inout: EpisodeTotals,
    contact_anchored_inout: wp.array2d(dtype=wp.int32),
    scratch_v_out: wp.array2d(dtype=wp.spatial_vector),
    scratch_Rw_out: wp.array2d(dtype=wp.mat33),
    links_out: LinkPoses,
):
    """Launch over envs; resets those with force_reset, and the done ones if use_done (inside the
    control step). Joint angles get U(-noise, noise) [rad], clipped to the limits; speeds U(-noise, noise) [rad/s]."""
    e = wp.tid()
    if not ((use_done != 0 and done_in[e]) or force_reset_inout[e] != 0):
        return
    force_reset_inout[e] = 0
    rng = wp.rand_init(seed, counter_in[0] * state_inout.root_pos.shape[0] + e)
    n = model.env_num_links[e]
    for l in range(1, n):
        q = wp.randf(rng, -joint_position_noise, joint_position_noise)
        state_inout.joint_q[l, e] = wp.clamp(q, model.dof_lower[l, e], model.dof_upper[l, e])
        state_inout.joint_qd[l, e] = wp.randf(rng, -joint_velocity_noise, joint_velocity_noise)
    x = wp.vec3(spawn_xy[0], spawn_xy[1], spawn_ground[env_terrain[e]] + env_rest_height[e])
    rot = wp.quat_identity()
    vel = wp.spatial_vector()
    state_inout.root_pos[e] = x
    state_inout.root_rot[e] = rot
    state_inout.root_vel[e] = vel
    state_inout.env_status[e] = 0
    for k in range(state_inout.root_acc.shape[0]):  # Verlet's memory (no rows otherwise) is of the last episode
        state_inout.root_acc[k, e] = wp.spatial_vector()
        for l in range(n):
            state_inout.joint_qdd[k, l, e] = 0.0
    episode_inout.prev_root_pos[e] = x
    episode_inout.episode_step[e] = 0
    episode_inout.episode_return[e] = 0.0
    for k in range(episode_inout.episode_terms.shape[1]):
        episode_inout.episode_terms[e, k] = 0.0
    for s in range(model.env_num_spheres[e]):
        contact_anchored_inout[s, e] = 0  # friction springs belong to the last episode's contacts
    propagate_kinematics(
        e, n, model.link_parent, model.link_joint_pos, model.link_joint_rot, model.link_axis, x, rot, vel,
        state_inout.joint_q, state_inout.joint_qd,
        scratch_v_out, scratch_Rw_out, links_out,
    )
    # The rest height holds for the straight rest pose only: the joint noise on body joints
    # tilts later segments, whose legs can then start up to ~0.19 m inside the ground, and the
    # penalty contact would launch them. Lift the whole robot by the largest shortfall of any
    # sphere below the highest terrain sample under it (the contact broad phase's bound).
    k = env_terrain[e]
    lift = float(0.0)
    for s in range(model.env_num_spheres[e]):
        l = int(model.sphere_link[s, e])
        c = links_out.pos[l, e] + wp.quat_rotate(links_out.rot[l, e], model.sphere_pos[s, e])
        r = sphere_radius[s, e]
        top = terrain_top(terrain_heights, k, terrain_cell, terrain_origin[0], terrain_origin[1], c, r, r)
        lift = wp.max(lift, top + r - c[2])
    if lift > 0.0:
        x = x + wp.vec3(0.0, 0.0, lift)
        state_inout.root_pos[e] = x
        episode_inout.prev_root_pos[e] = x
        # FK again rather than shifting links, so link arrays stay exactly FK(state).
        propagate_kinematics(
            e, n, model.link_parent, model.link_joint_pos, model.link_joint_rot, model.link_axis, x, rot, vel,
        state_inout.joint_q, state_inout.joint_qd,
            scratch_v_out, scratch_Rw_out, links_out,
        )
