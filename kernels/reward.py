"""Reward, termination and episode bookkeeping for locomotion toward a far target along +x.

Terms (the reference's, per control step; weights are arguments):

- progress: ``w * (d_prev - d) / dt``, the speed [m/s] toward the target (computed without
  cancelling the two large distances);
- alive ``w``, upright ``max(0, w * up_z)``, heading ``max(0, w * heading . target_dir)``: on a fall
  these three are replaced by the death term;
- action ``-w * sum(a^2)``, energy ``-w * sum(|a * qd|)``;
- joint limits ``-w * (number of joints past limit_fraction of their own range)``. The reference
  compared raw |q| > 0.99 rad, which ignores each joint's limits; here q is scaled by its limits.

An env is done when its root is less than ``termination_height`` [m] above the ground (the
terrain under it, or with ``termination_from_start`` the ground at the spawn point, as the
reference judged falls) or ``fall_depth`` [m] below the ground at the spawn point (a fall, e.g.
into a gap); when it reaches ``max_episode_steps`` (a timeout); or when its dynamics exploded
(counted, and reported as a timeout so the learner bootstraps rather than learning from it).
``spawn_ground[k]`` [m] is terrain k's height at the spawn point.
"""

import enum

import warp as wp

from .dynamics import ReducedState
from .heightfield import height_at
from .observation import scaled_position

wp.set_module_options({"enable_backward": False})


class EpisodeCounter(enum.IntEnum):
    """Indices of the cumulative episode counters (``VecEnv.counters``, ``info["counters"]``)."""

    FINISHED = 0  # episodes ended, for any reason
    FALLS = 1
    TIMEOUTS = 2
    EXPLOSIONS = 3  # dynamics flagged EnvStatus.EXPLODED (reported to the learner as timeouts)


NUM_COUNTERS = len(EpisodeCounter)
COUNTER_FINISHED = wp.constant(int(EpisodeCounter.FINISHED))
COUNTER_FALLS = wp.constant(int(EpisodeCounter.FALLS))
COUNTER_TIMEOUTS = wp.constant(int(EpisodeCounter.TIMEOUTS))
COUNTER_EXPLOSIONS = wp.constant(int(EpisodeCounter.EXPLOSIONS))
NUM_TERMS = wp.constant(8)
TERM_NAMES = ("progress", "alive", "upright", "heading", "action", "energy", "joint_limits", "death")


@wp.struct
class RewardWeights:
    progress: float
    alive: float
    upright: float
    heading: float
    action: float
    energy: float
    joint_limits: float
    death: float
    limit_fraction: float
    termination_height: float
    fall_depth: float
    termination_from_start: int  # 1: termination_height is measured from spawn_ground, 0: from the terrain under the root


@wp.struct
class EpisodeTotals:
    """Each env's running episode: the root position at the previous control step [m], control
    steps taken, the return and each reward term summed, [env, term]."""

    prev_root_pos: wp.array(dtype=wp.vec3)
    episode_step: wp.array(dtype=wp.int32)
    episode_return: wp.array(dtype=float)
    episode_terms: wp.array2d(dtype=float)


@wp.kernel
def reward_and_termination(
    # Model:
    dof_lower: wp.array2d(dtype=float),
    dof_upper: wp.array2d(dtype=float),
    env_num_dofs: wp.array(dtype=wp.int32),
    terrain_heights: wp.array3d(dtype=float),
    terrain_cell: float,
    terrain_origin: wp.vec2,
    env_terrain: wp.array(dtype=wp.int32),
    spawn_ground: wp.array(dtype=float),
    weights: RewardWeights,
    target_xy: wp.vec2,
    control_dt: float,
    max_episode_steps: int,
    # State in:
    state_in: ReducedState,
    actions_in: wp.array2d(dtype=float),
    # State out:
    episode_inout: EpisodeTotals,
    reward_out: wp.array(dtype=float),
    reward_terms_out: wp.array2d(dtype=float),
    done_out: wp.array(dtype=wp.bool),
    timeout_out: wp.array(dtype=wp.bool),
    finished_return_out: wp.array(dtype=float),
    finished_length_out: wp.array(dtype=wp.int32),
    finished_terms_out: wp.array2d(dtype=float),
    counters_inout: wp.array(dtype=wp.int32),
):
    """Launch over envs. ``counters_inout``: cumulative, indexed by :class:`EpisodeCounter`."""
    e = wp.tid()
    x = state_in.root_pos[e]
    q = state_in.root_rot[e]
    exploded = state_in.env_status[e] != 0
    terms = wp.vector(dtype=float, length=8)
    if not exploded:
        xp = episode_inout.prev_root_pos[e]
        to_prev = wp.vec2(target_xy[0] - xp[0], target_xy[1] - xp[1])
        to_now = wp.vec2(target_xy[0] - x[0], target_xy[1] - x[1])
        # d_prev - d_now as (|a|^2 - |b|^2) / (|a| + |b|) with a - b = x - xp: subtracting two
        # float32 distances of ~1000 m would quantise the speed to 6e-5 m / dt = 3.7 mm/s.
        moved = wp.vec2(x[0] - xp[0], x[1] - xp[1])
        closer = wp.dot(moved, to_prev + to_now) / wp.max(wp.length(to_prev) + wp.length(to_now), 1.0e-6)
        terms[0] = weights.progress * closer / control_dt
        up_z = wp.quat_rotate(q, wp.vec3(0.0, 0.0, 1.0))[2]
        forward = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
        heading = wp.vec2(forward[0], forward[1])
        to_target = wp.vec2(target_xy[0] - x[0], target_xy[1] - x[1])
        alignment = float(0.0)
        if wp.length(heading) > 1.0e-6:
            alignment = wp.dot(wp.normalize(heading), wp.normalize(to_target))
        terms[1] = weights.alive
        terms[2] = wp.max(0.0, weights.upright * up_z)
        terms[3] = wp.max(0.0, weights.heading * alignment)
        action_sq = float(0.0)
        energy = float(0.0)
        at_limit = float(0.0)
        for d in range(env_num_dofs[e]):
            a = wp.clamp(actions_in[e, d], -1.0, 1.0)
            action_sq += a * a
            energy += wp.abs(a * state_in.joint_qd[d + 1, e])
            scaled = scaled_position(state_in.joint_q[d + 1, e], dof_lower[d + 1, e], dof_upper[d + 1, e])
            if wp.abs(scaled) > weights.limit_fraction:
                at_limit += 1.0
        terms[4] = -weights.action * action_sq
        terms[5] = -weights.energy * energy
        terms[6] = -weights.joint_limits * at_limit
    start_ground = spawn_ground[env_terrain[e]]
    ground = start_ground
    if weights.termination_from_start == 0:
        ground = height_at(terrain_heights, env_terrain[e], terrain_cell, terrain_origin[0], terrain_origin[1], x[0], x[1])
    # Falling into a gap leaves the root high above the gap's floor: count a drop of fall_depth
    # below the start's ground as a fall too.
    fell = (not exploded) and (x[2] - ground < weights.termination_height or x[2] < start_ground - weights.fall_depth)
    if fell:
        terms[1] = 0.0
        terms[2] = 0.0
        terms[3] = 0.0
        terms[7] = weights.death
    step = episode_inout.episode_step[e] + 1
    timeout = exploded or step >= max_episode_steps
    done = fell or timeout
    total = float(0.0)
    for k in range(NUM_TERMS):
        total += terms[k]
        reward_terms_out[e, k] = terms[k]
        episode_inout.episode_terms[e, k] = episode_inout.episode_terms[e, k] + terms[k]
    reward_out[e] = total
    episode_inout.episode_return[e] = episode_inout.episode_return[e] + total
    episode_inout.episode_step[e] = step
    episode_inout.prev_root_pos[e] = x
    done_out[e] = done
    timeout_out[e] = timeout and not fell
    if done:
        finished_return_out[e] = episode_inout.episode_return[e]
        finished_length_out[e] = step
        for k in range(NUM_TERMS):
            finished_terms_out[e, k] = episode_inout.episode_terms[e, k]
        wp.atomic_add(counters_inout, COUNTER_FINISHED, 1)
        if fell:
            wp.atomic_add(counters_inout, COUNTER_FALLS, 1)
        elif exploded:
            wp.atomic_add(counters_inout, COUNTER_EXPLOSIONS, 1)
        else:
            wp.atomic_add(counters_inout, COUNTER_TIMEOUTS, 1)
