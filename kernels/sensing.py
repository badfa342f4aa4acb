"""Terrain sensing: the reference's 14 x 10 grid of terrain heights around the root.

Sample offsets in the root's heading frame (yaw only; pitch and roll are ignored so the grid
stays level) [m]:

- x (forward): -0.8 .. -0.2 and 0.2 .. 0.8 in 0.1 steps (14 values, ascending),
- y (left):    -0.5 .. -0.1 and 0.1 .. 0.5 in 0.1 steps (10 values, ascending).

Flattened x-major: observation column ``s = ix * 10 + iy`` (row ix of x samples, column iy of
y samples), the order of :func:`sensing_offsets`. Each value is the bilinear terrain height at
the sample minus the root's z [m], so ground below the root reads negative.
"""

import numpy as np
import warp as wp

from .heightfield import height_at

wp.set_module_options({"enable_backward": False})

SENSE_NX = wp.constant(14)
SENSE_NY = wp.constant(10)
SENSE_COUNT = wp.constant(140)
SENSE_SPACING = wp.constant(0.1)  # [m]
SENSE_X_INNER = wp.constant(0.2)  # [m] nearest |x| sample
SENSE_Y_INNER = wp.constant(0.1)  # [m] nearest |y| sample


def sensing_offsets() -> np.ndarray:
    """The 140 local (x, y) sample offsets [m], float32 (140, 2), in observation order."""
    half_x = SENSE_NX // 2
    half_y = SENSE_NY // 2
    xs = SENSE_X_INNER + SENSE_SPACING * np.arange(half_x)
    ys = SENSE_Y_INNER + SENSE_SPACING * np.arange(half_y)
    xs = np.concatenate([-xs[::-1], xs])
    ys = np.concatenate([-ys[::-1], ys])
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float32)


@wp.func
def _axis_offset(idx: int, half: int, inner: float) -> float:
    # idx < half: the negative side, ascending to -inner; then +inner ascending
    if idx < half:
        return -(inner + SENSE_SPACING * float(half - 1 - idx))
    return inner + SENSE_SPACING * float(idx - half)


@wp.kernel
def terrain_sensing(
    # Model:
    terrain_heights: wp.array3d(dtype=float),
    terrain_cell: float,
    terrain_origin: wp.vec2,
    env_terrain: wp.array(dtype=int),
    # State in:
    root_pos_in: wp.array(dtype=wp.vec3),
    root_quat_in: wp.array(dtype=wp.quat),
    # State out:
    terrain_obs_out: wp.array2d(dtype=float),
):
    """Launch over (SENSE_COUNT, E). Quaternions are Warp's (x, y, z, w)."""
    s, e = wp.tid()
    ox = _axis_offset(s // SENSE_NY, SENSE_NX // 2, SENSE_X_INNER)
    oy = _axis_offset(s % SENSE_NY, SENSE_NY // 2, SENSE_Y_INNER)

    p = root_pos_in[e]
    q = root_quat_in[e]
    # heading = the body x axis projected on the ground (the yaw of a z-y-x Euler split)
    hx = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])
    hy = 2.0 * (q[0] * q[1] + q[3] * q[2])
    n = wp.sqrt(hx * hx + hy * hy)
    # body x axis vertical: no heading, fall back to yaw 0
    c = 1.0
    sn = 0.0
    if n > 1.0e-6:
        c = hx / n
        sn = hy / n
    x = p[0] + c * ox - sn * oy
    y = p[1] + sn * ox + c * oy

    k = env_terrain[e]
    h = height_at(terrain_heights, k, terrain_cell, terrain_origin[0], terrain_origin[1], x, y)
    terrain_obs_out[e, s] = h - p[2]


def sense_terrain(terrain_heights, terrain_cell, terrain_origin, env_terrain, root_pos, root_quat, terrain_obs):
    """Launch :func:`terrain_sensing` for all E envs on the arrays' device.

    Args:
        terrain_heights: wp.array3d (N, nx, ny) [m].
        terrain_cell: grid spacing [m].
        terrain_origin: world (x0, y0) [m] of sample (0, 0).
        env_terrain: wp.array (E,) int, terrain index per e.
        root_pos: wp.array (E,) vec3 [m].
        root_quat: wp.array (E,) quat, (x, y, z, w).
        terrain_obs: wp.array2d (E, 140) float, written.
    """
    wp.launch(
        terrain_sensing,
        dim=(SENSE_COUNT, root_pos.shape[0]),
        inputs=[terrain_heights, float(terrain_cell), wp.vec2(*terrain_origin), env_terrain, root_pos, root_quat],
        outputs=[terrain_obs],
        device=root_pos.device,
    )
