"""Capsule-terrain contact is exact between contact spheres: a ridge, a step's edge and a
pillar's apex that meet a capsule between two of its spheres are found at their true depth,
against a numpy reference (closest distance of the capsule's segment to the triangle mesh)."""

from __future__ import annotations

import numpy as np
import pytest
from engine_helpers import body_morphology, make_sim, set_state
from test_heightfield import cell_triangles_np, closest_on_triangle_np

from nlimb.engine.simulator import SimConfig
from nlimb.engine.terrain import TerrainBank, heightfield_from_array

CELL = 0.1
ORIGIN = (-1.0, -0.5)
R = 0.035
HALF = 0.15  # the capsule's segment runs x in [-HALF, HALF] in its frame: 6 spheres, 6 cm apart


def terrain(feature: str) -> np.ndarray:
    """Heights [m], (21, 11) samples 0.1 m apart, sample (10, j) at x = 0."""
    h = np.zeros((21, 11))
    if feature == "ridge":  # a 45 degree ridge along y at x = 0
        h[10, :] = 0.1
    elif feature == "step":  # a 0.1 m step up at x = 0 (a one-cell 45 degree ramp below it)
        h[10:, :] = 0.1
    elif feature == "pillar":  # a 0.3 m spike (four steep faces meeting at a vertex)
        h[10, 5] = 0.3
    return h


def exact_depth(h: np.ndarray, a: np.ndarray, b: np.ndarray, samples: int = 601) -> float:
    """Penetration [m] of the capsule (segment ab, radius R) into the mesh: R minus the smallest
    distance of 601 points along ab to every triangle of the cells around it (the brute-force
    numpy mesh of test_heightfield.py, the kernels' split)."""
    pts = a + np.linspace(0.0, 1.0, samples)[:, None] * (b - a)
    i, j = np.meshgrid(np.arange(h.shape[0] - 1), np.arange(h.shape[1] - 1), indexing="ij")
    tris = cell_triangles_np(h[None], 0, CELL, ORIGIN, i, j).reshape(-1, 3, 3)
    _, d = closest_on_triangle_np(pts[:, None], tris[None])
    return R - float(d.min())


# Each case: the capsule centre and its tilt about y [rad], chosen so that the feature meets the
# capsule between its spheres at x = -0.03 and 0.03 (or, tilted, between two others).
CASES = {
    "ridge": ((0.0, 0.03, 0.1 + R - 0.005), 0.0),
    # rising towards +x, so that its closest approach is the step's top edge, at x = 0
    "step": ((0.012, 0.03, 0.1 + R - 0.004 + 0.012 * np.tan(0.2)), -0.2),
    "pillar": ((0.0, 0.0, 0.3 + R - 0.006), 0.0),
}


@pytest.mark.parametrize("feature", list(CASES))
def test_capsule_depth_is_exact_between_spheres(feature):
    """The engine's deepest contact over the capsule's spheres equals the exact penetration of
    the capsule within 1 mm (the sphere cover alone missed these by 4-6 mm)."""
    h = terrain(feature)
    bank = TerrainBank.from_heightfields([heightfield_from_array(h, cell=CELL, origin=ORIGIN, name=feature)])
    m = body_morphology([dict(geoms=[((-HALF, 0.0, 0.0), (HALF, 0.0, 0.0), R)])])
    sim = make_sim([m], SimConfig(), terrain=bank)
    center, tilt = CASES[feature]
    quat = [0.0, np.sin(tilt / 2), 0.0, np.cos(tilt / 2)]
    set_state(sim, root_pos=[center], root_rot=[quat])
    sim.contacts()
    measured = float(sim.state.contact_depth.numpy()[:, 0].max())
    axis = np.array([np.cos(tilt), 0.0, -np.sin(tilt)])  # the body x axis after the tilt about y
    a, b = np.asarray(center) - HALF * axis, np.asarray(center) + HALF * axis
    expected = exact_depth(h, a, b)
    assert expected > 0.003, expected  # the case really penetrates
    assert abs(measured - expected) < 1e-3, (measured, expected)


def test_search_queue_holds_each_searching_sphere_once_and_company_does_not_matter():
    """The first contact kernel queues exactly the spheres whose query needs the triangle search,
    once each, and the second gives each the outputs it gets alone: neither the queue's order
    nor the other envs change a sphere's contact."""
    from nlimb.kernels.contact import PATH_CLEAR, PATH_LEVEL, PATH_SEARCH

    h = terrain("step")
    bank = TerrainBank.from_heightfields([heightfield_from_array(h, cell=CELL, origin=ORIGIN, name="step")])
    m = body_morphology([dict(geoms=[((-HALF, 0.0, 0.0), (HALF, 0.0, 0.0), R)])])
    (cx, cy, cz), tilt = CASES["step"]
    level = [0.0, 0.0, 0.0, 1.0]
    tilted = [0.0, np.sin(tilt / 2), 0.0, np.cos(tilt / 2)]
    poses = [((cx, cy, cz), tilted), ((cx, cy + 0.2, cz), tilted), ((-0.6, 0.0, R - 0.002), level), ((0.0, 0.0, 1.0), level)]
    sim = make_sim([m] * len(poses), SimConfig(), terrain=bank)
    set_state(sim, root_pos=[p for p, _ in poses], root_rot=[q for _, q in poses])
    sim.contacts()
    d = sim.state
    E = len(poses)
    path = d.contact_path.numpy()
    queued = d.contact_search_queue.numpy()[: int(d.contact_search_count.numpy()[0])]
    assert sorted(queued) == sorted(s * E + e for s, e in np.argwhere(path == PATH_SEARCH))
    assert np.any(path[:, :2] == PATH_SEARCH) and np.all(path[:, 2] == PATH_LEVEL) and np.all(path[:, 3] == PATH_CLEAR)
    for e, (pos, quat) in enumerate(poses):
        alone = make_sim([m], SimConfig(), terrain=bank)
        set_state(alone, root_pos=[pos], root_rot=[quat])
        alone.contacts()
        for name in ("contact_force", "contact_point", "contact_gain", "contact_depth"):
            np.testing.assert_allclose(getattr(d, name).numpy()[:, e], getattr(alone.state, name).numpy()[:, 0],
                                       rtol=1e-6, atol=1e-9, err_msg=f"env {e} {name}")


def test_every_implicit_gain_comes_with_a_force():
    """The dynamics loads a sphere's implicit gain only where its explicit force is non-zero
    (kernels/dynamics.py, has_gain): robots landing on and walking over steps and a gap's inside
    corners, under random torques, never have a gain without a force."""
    from nlimb.grammar import load_grammar

    rng = np.random.default_rng(0)
    h = np.zeros((60, 30))
    h[20:23, :] = -0.3  # a gap with inside corners at its floor
    h[30:, :] = 0.1  # a step up
    h[40:, 10:20] = 0.2  # and a block on it
    bank = TerrainBank.from_heightfields([heightfield_from_array(h, cell=CELL, origin=(-2.5, -1.5), name="edges")])
    designs = [load_grammar("hexapod").sample(seed=s) for s in range(6)]
    sim = make_sim(designs, SimConfig(), terrain=bank)
    starts = [(-0.4 + 0.4 * k, 0.0, 0.6) for k in range(len(designs))]  # over the gap, the step and the block
    set_state(sim, root_pos=starts)
    touching = 0
    for _ in range(90):
        sim.state.actions.assign(rng.uniform(-1, 1, sim.state.actions.shape).astype(np.float32))
        sim.step()
        gain = np.abs(sim.state.contact_gain.numpy()).sum(axis=(2, 3))
        force = np.abs(sim.state.contact_force.numpy()).sum(axis=2)
        assert not np.any((gain > 0) & (force == 0))
        touching += int((gain > 0).sum())
    assert touching > 100 and np.all(sim.state.env_status.numpy() == 0)
