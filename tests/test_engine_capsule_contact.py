"""Capsule-terrain contact is exact between contact spheres: a ridge, a step's edge and a
pillar's apex that meet a capsule between two of its spheres are found at their true depth,
against a numpy reference (closest distance of the capsule's segment to the triangle mesh)."""

from __future__ import annotations

import numpy as np
import pytest

from engine_helpers import body_morphology, make_sim, set_state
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


def closest_point_triangle(a, b, c, p):
    """Ericson 5.1.5, in float64."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        return a
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        return a + ab * d1 / (d1 - d3)
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        return a + ac * d2 / (d2 - d6)
    va = d3 * d6 - d5 * d4
    if va <= 0 and d4 - d3 >= 0 and d5 - d6 >= 0:
        return b + (c - b) * (d4 - d3) / ((d4 - d3) + (d5 - d6))
    denom = 1.0 / (va + vb + vc)
    return a + ab * vb * denom + ac * vc * denom


def exact_depth(h: np.ndarray, a: np.ndarray, b: np.ndarray, samples: int = 601) -> float:
    """Penetration [m] of the capsule (segment ab, radius R) into the mesh: R minus the smallest
    distance of 601 points along ab to every triangle near it (the mesh of
    kernels/heightfield.py: each cell split along its (i, j)-(i+1, j+1) diagonal)."""
    pts = a + np.linspace(0.0, 1.0, samples)[:, None] * (b - a)
    lo = np.floor((np.minimum(a, b)[:2] - R - ORIGIN) / CELL).astype(int) - 1
    hi = np.floor((np.maximum(a, b)[:2] + R - ORIGIN) / CELL).astype(int) + 1
    best = np.inf
    for i in range(max(lo[0], 0), min(hi[0], h.shape[0] - 2) + 1):
        for j in range(max(lo[1], 0), min(hi[1], h.shape[1] - 2) + 1):
            corner = lambda di, dj: np.array([ORIGIN[0] + (i + di) * CELL, ORIGIN[1] + (j + dj) * CELL, h[i + di, j + dj]])
            p00, p10, p01, p11 = corner(0, 0), corner(1, 0), corner(0, 1), corner(1, 1)
            for tri in ((p00, p10, p11), (p00, p11, p01)):
                for p in pts:
                    best = min(best, float(np.linalg.norm(closest_point_triangle(*tri, p) - p)))
    return R - best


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
    measured = float(sim.contact_depth.numpy()[:, 0].max())
    axis = np.array([np.cos(tilt), 0.0, -np.sin(tilt)])  # the body x axis after the tilt about y
    a, b = np.asarray(center) - HALF * axis, np.asarray(center) + HALF * axis
    expected = exact_depth(h, a, b)
    assert expected > 0.003, expected  # the case really penetrates
    assert abs(measured - expected) < 1e-3, (measured, expected)
