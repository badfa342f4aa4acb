"""Terrain sensing kernel against numpy: yaw-only rotation, bilinear heights, edges."""

import numpy as np
import pytest
import warp as wp

from nlimb.engine.terrain import height_at_np, make_bank
from nlimb.kernels import sensing

wp.init()
DEVICE = "cpu"


def quat_xyzw(yaw, pitch, roll):
    """Hamilton quaternion (x, y, z, w) of Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    w = cy * cp * cr + sy * sp * sr
    x = cy * cp * sr - sy * sp * cr
    y = cy * sp * cr + sy * cp * sr
    z = sy * cp * cr - cy * sp * sr
    return np.stack([x, y, z, w], -1)


def expected_obs(heights, cell, origin, env_terrain, pos, yaw):
    off = sensing_offsets_ref()
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = pos[:, :1] + c * off[None, :, 0] - s * off[None, :, 1]
    y = pos[:, 1:2] + s * off[None, :, 0] + c * off[None, :, 1]
    h = height_at_np(heights, env_terrain[:, None], cell, origin, x, y)
    return h - pos[:, 2:3]


def sensing_offsets_ref():
    xs = np.r_[np.arange(-8, -1), np.arange(2, 9)] / 10.0
    ys = np.r_[np.arange(-5, 0), np.arange(1, 6)] / 10.0
    return np.array([(x, y) for x in xs for y in ys])


def run(heights, cell, origin, env_terrain, pos, quat):
    e = len(pos)
    out = wp.zeros((e, sensing.SENSE_COUNT), dtype=float, device=DEVICE)
    sensing.sense_terrain(
        wp.array(np.asarray(heights, np.float32), dtype=float, device=DEVICE),
        cell,
        origin,
        wp.array(np.asarray(env_terrain, np.int32), dtype=int, device=DEVICE),
        wp.array(np.asarray(pos, np.float32), dtype=wp.vec3, device=DEVICE),
        wp.array(np.asarray(quat, np.float32), dtype=wp.quat, device=DEVICE),
        out,
    )
    return out.numpy()


@pytest.fixture(scope="module")
def field():
    rng = np.random.default_rng(0)
    heights = rng.uniform(-0.5, 0.5, size=(3, 40, 25)).astype(np.float32)
    return heights, 0.1, (-1.2, -1.1)


def test_offsets():
    off = sensing.sensing_offsets()
    assert off.shape == (140, 2) and off.dtype == np.float32
    np.testing.assert_allclose(off, sensing_offsets_ref(), atol=1e-7)
    # x-major: row ix = x sample, column iy = y sample
    grid = off.reshape(14, 10, 2)
    assert np.all(grid[:, :, 0] == grid[:, :1, 0])
    assert np.all(grid[:, :, 1] == grid[:1, :, 1])
    assert len({tuple(o) for o in np.round(off, 6)}) == 140


def test_random_poses(field):
    heights, cell, origin = field
    rng = np.random.default_rng(1)
    e = 96
    # some roots deep inside, some straddling or beyond the grid's edges
    pos = np.stack([rng.uniform(-2.5, 4.0, e), rng.uniform(-2.5, 2.5, e), rng.uniform(-0.5, 1.5, e)], 1)
    yaw = rng.uniform(-np.pi, np.pi, e)
    pitch = rng.uniform(-1.4, 1.4, e)  # below 90 deg: yaw is the heading of the body x axis
    roll = rng.uniform(-np.pi, np.pi, e)
    k = rng.integers(0, 3, e)
    quat = quat_xyzw(yaw, pitch, roll)
    out = run(heights, cell, origin, k, pos, quat)
    assert out.shape == (e, 140) and out.dtype == np.float32
    np.testing.assert_allclose(out, expected_obs(heights, cell, origin, k, pos, yaw), atol=2e-5)


def test_pitch_and_roll_do_not_move_samples(field):
    heights, cell, origin = field
    rng = np.random.default_rng(2)
    e = 32
    pos = np.stack([rng.uniform(-0.5, 2.5, e), rng.uniform(-0.5, 1.0, e), np.full(e, 0.4)], 1)
    yaw = rng.uniform(-np.pi, np.pi, e)
    level = run(heights, cell, origin, np.zeros(e), pos, quat_xyzw(yaw, 0 * yaw, 0 * yaw))
    tilted = run(heights, cell, origin, np.zeros(e), pos, quat_xyzw(yaw, rng.uniform(-1.3, 1.3, e), rng.uniform(-3, 3, e)))
    np.testing.assert_allclose(tilted, level, atol=2e-5)


def test_sign_and_yaw_direction():
    # terrain z = y: a quarter turn left puts the forward samples at +y
    cell, origin = 0.1, (-3.0, -3.0)
    ys = origin[1] + np.arange(61) * cell
    heights = np.broadcast_to(ys[None, None, :], (1, 61, 61)).astype(np.float32)
    pos = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    quat = quat_xyzw(np.array([0.0, np.pi / 2]), np.zeros(2), np.zeros(2))
    out = run(heights, cell, origin, [0, 0], pos, quat).reshape(2, 14, 10)
    off = sensing.sensing_offsets().reshape(14, 10, 2)
    np.testing.assert_allclose(out[0], off[:, :, 1] - 1.0, atol=1e-5)  # height = y_local
    np.testing.assert_allclose(out[1], off[:, :, 0] - 1.0, atol=1e-5)  # height = x_local
    # flat ground below a root at 0.5 m reads -0.5
    flat = run(np.zeros((1, 4, 4)), 0.1, (0.0, 0.0), [0], [[0.1, 0.1, 0.5]], quat_xyzw(*np.zeros((3, 1))))
    np.testing.assert_allclose(flat, -0.5, atol=1e-6)


def test_env_terrain_index_and_bank():
    bank = make_bank("walls", 3, seed=5)
    e = 6
    k = np.array([0, 1, 2, 2, 1, 0])
    pos = np.array([[4.0 + 3 * i, 0.3 * i - 1, 0.15] for i in range(e)])  # the first walls are low
    yaw = np.linspace(-0.4, 0.4, e)
    out = run(bank.heights, bank.cell, bank.origin, k, pos, quat_xyzw(yaw, 0 * yaw, 0 * yaw))
    np.testing.assert_allclose(out, expected_obs(bank.heights, bank.cell, bank.origin, k, pos, yaw), atol=2e-5)
    assert out.max() > 0.0  # some walls seen above the root


def test_beyond_edges_extend(field):
    heights, cell, origin = field
    pos = np.array([[-20.0, 0.3, 0.2], [0.5, 30.0, 0.2], [50.0, -40.0, 0.2]])
    yaw = np.array([0.3, -2.0, 1.0])
    out = run(heights, cell, origin, [1, 1, 1], pos, quat_xyzw(yaw, 0 * yaw, 0 * yaw))
    np.testing.assert_allclose(out, expected_obs(heights, cell, origin, np.array([1, 1, 1]), pos, yaw), atol=2e-5)
    # far corner: every sample sees the corner height
    np.testing.assert_allclose(out[2], heights[1, -1, 0] - 0.2, atol=2e-5)
