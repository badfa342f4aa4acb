"""Heightfield device functions against numpy references (brute force, different algorithms)."""

import numpy as np
import pytest
import warp as wp

from nlimb.engine.terrain import height_at_np
from nlimb.kernels import contact
from nlimb.kernels import heightfield as hf

wp.init()
wp.set_module_options({"enable_backward": False})
DEVICE = "cpu"


# --- kernels under test -----------------------------------------------------------------------


@wp.kernel
def _heights_kernel(
    heights: wp.array3d(dtype=float),
    cell: float,
    x0: float,
    y0: float,
    k_in: wp.array(dtype=int),
    xy_in: wp.array(dtype=wp.vec2),
    bilinear_out: wp.array(dtype=float),
    surface_out: wp.array(dtype=float),
):
    t = wp.tid()
    p = xy_in[t]
    bilinear_out[t] = hf.height_at(heights, k_in[t], cell, x0, y0, p[0], p[1])
    surface_out[t] = hf.surface_height(heights, k_in[t], cell, x0, y0, p[0], p[1])


@wp.kernel
def _contact_kernel(
    heights: wp.array3d(dtype=float),
    cell: float,
    x0: float,
    y0: float,
    k_in: wp.array(dtype=int),
    center_in: wp.array(dtype=wp.vec3),
    radius_in: wp.array(dtype=float),
    depth_out: wp.array(dtype=float),
    normal_out: wp.array(dtype=wp.vec3),
    point_out: wp.array(dtype=wp.vec3),
):
    t = wp.tid()
    d, n, p = hf.sphere_heightfield_contact(heights, k_in[t], cell, x0, y0, center_in[t], radius_in[t])
    depth_out[t] = d
    normal_out[t] = n
    point_out[t] = p


def run_heights(h, cell, origin, k, xy):
    n = len(xy)
    b = wp.zeros(n, dtype=float, device=DEVICE)
    s = wp.zeros(n, dtype=float, device=DEVICE)
    wp.launch(
        _heights_kernel,
        dim=n,
        inputs=[
            wp.array(np.asarray(h, np.float32), dtype=float, device=DEVICE),
            cell,
            origin[0],
            origin[1],
            wp.array(np.broadcast_to(k, (n,)).astype(np.int32), dtype=int, device=DEVICE),
            wp.array(np.asarray(xy, np.float32), dtype=wp.vec2, device=DEVICE),
        ],
        outputs=[b, s],
        device=DEVICE,
    )
    return b.numpy(), s.numpy()


def run_contact(h, cell, origin, k, centers, radii):
    n = len(centers)
    d = wp.zeros(n, dtype=float, device=DEVICE)
    nrm = wp.zeros(n, dtype=wp.vec3, device=DEVICE)
    p = wp.zeros(n, dtype=wp.vec3, device=DEVICE)
    wp.launch(
        _contact_kernel,
        dim=n,
        inputs=[
            wp.array(np.asarray(h, np.float32), dtype=float, device=DEVICE),
            cell,
            origin[0],
            origin[1],
            wp.array(np.broadcast_to(k, (n,)).astype(np.int32), dtype=int, device=DEVICE),
            wp.array(np.asarray(centers, np.float32), dtype=wp.vec3, device=DEVICE),
            wp.array(np.broadcast_to(radii, (n,)).astype(np.float32), dtype=float, device=DEVICE),
        ],
        outputs=[d, nrm, p],
        device=DEVICE,
    )
    return d.numpy(), nrm.numpy(), p.numpy()


# --- numpy reference --------------------------------------------------------------------------


def sample_np(h, k, i, j):
    nx, ny = h.shape[1:]
    return h[k, np.clip(i, 0, nx - 1), np.clip(j, 0, ny - 1)]


def cell_triangles_np(h, k, cell, origin, i, j):
    """(..., 2, 3, 3) triangles of cells (i, j): same split as the kernel, edge-clamped."""
    xa = origin[0] + i * cell
    ya = origin[1] + j * cell

    def v(di, dj):
        return np.stack(
            np.broadcast_arrays(xa + di * cell, ya + dj * cell, sample_np(h, k, i + di, j + dj)), axis=-1
        )

    p00, p10, p01, p11 = v(0, 0), v(1, 0), v(0, 1), v(1, 1)
    return np.stack([np.stack([p00, p10, p11], -2), np.stack([p00, p11, p01], -2)], -3)


def closest_on_segment_np(p, a, b):
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-30), 0.0, 1.0)
    return a + t[..., None] * ab


def closest_on_triangle_np(p, tri):
    """Closest point: plane projection if inside, else the best of the three edges."""
    a, b, c = tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]
    n = np.cross(b - a, c - a)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    q = p - np.sum((p - a) * n, -1)[..., None] * n
    inside = np.ones(q.shape[:-1], bool)
    for u, w in ((a, b), (b, c), (c, a)):
        inside &= np.sum(np.cross(w - u, q - u) * n, -1) >= 0.0
    best = q
    best_d = np.where(inside, np.linalg.norm(p - q, axis=-1), np.inf)
    for u, w in ((a, b), (b, c), (c, a)):
        e = closest_on_segment_np(p, u, w)
        d = np.linalg.norm(p - e, axis=-1)
        better = (d < best_d) & ~inside
        best = np.where(better[..., None], e, best)
        best_d = np.where(better, d, best_d)
    return best, best_d


def surface_height_np(h, k, cell, origin, x, y):
    """Mesh height by barycentric interpolation over whichever triangle holds (x, y)."""
    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    i = np.floor((x - origin[0]) / cell).astype(int)
    j = np.floor((y - origin[1]) / cell).astype(int)
    tris = cell_triangles_np(h, k, cell, origin, i, j)  # (..., 2, 3, 3)
    out = np.full(x.shape, np.nan)
    for t in range(2):
        a, b, c = (tris[..., t, m, :] for m in range(3))
        det = (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (c[..., 0] - a[..., 0]) * (b[..., 1] - a[..., 1])
        l1 = ((x - a[..., 0]) * (c[..., 1] - a[..., 1]) - (c[..., 0] - a[..., 0]) * (y - a[..., 1])) / det
        l2 = ((b[..., 0] - a[..., 0]) * (y - a[..., 1]) - (x - a[..., 0]) * (b[..., 1] - a[..., 1])) / det
        l0 = 1 - l1 - l2
        ok = (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9) & np.isnan(out)
        z = l0 * a[..., 2] + l1 * b[..., 2] + l2 * c[..., 2]
        out = np.where(ok, z, out)
    return out


def contact_np(h, k, cell, origin, center, radius, window=8):
    """Brute force over a wide window of cells: exact closest surface point and signed depth."""
    center = np.asarray(center, float)
    ci = int(np.floor((center[0] - origin[0]) / cell))
    cj = int(np.floor((center[1] - origin[1]) / cell))
    i, j = np.meshgrid(np.arange(ci - window, ci + window + 1), np.arange(cj - window, cj + window + 1), indexing="ij")
    tris = cell_triangles_np(h, k, cell, origin, i, j).reshape(-1, 3, 3)
    q, d = closest_on_triangle_np(center[None], tris)
    m = int(np.argmin(d))
    below = center[2] < surface_height_np(h, k, cell, origin, center[0], center[1])
    dist = d[m]
    with np.errstate(invalid="ignore", divide="ignore"):  # centre on the surface: no direction
        nrm = (center - q[m]) / dist
    if below:
        nrm = -nrm
    depth = radius + dist if below else radius - dist
    return depth, nrm, q[m], dist, below


# --- tests ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def field():
    rng = np.random.default_rng(0)
    h = rng.uniform(-0.3, 0.3, size=(3, 12, 9))
    return h.astype(np.float32).astype(np.float64), 0.1, (0.37, -0.21)


def test_height_at_matches_numpy(field):
    h, cell, origin = field
    rng = np.random.default_rng(1)
    n = 600
    k = rng.integers(0, 3, n)
    # inside, on samples and well beyond the edges
    xy = np.stack([rng.uniform(origin[0] - 0.5, origin[0] + 1.6, n), rng.uniform(origin[1] - 0.5, origin[1] + 1.3, n)], 1)
    xy[:20, 0] = origin[0] + rng.integers(0, 12, 20) * cell
    xy[:20, 1] = origin[1] + rng.integers(0, 9, 20) * cell
    b, s = run_heights(h, cell, origin, k, xy)
    np.testing.assert_allclose(b, height_at_np(h, k, cell, origin, xy[:, 0], xy[:, 1]), atol=2e-5)
    ref = np.array([surface_height_np(h, kk, cell, origin, x, y) for kk, (x, y) in zip(k, xy)])
    np.testing.assert_allclose(s, ref, atol=2e-5)
    # both surfaces agree at samples
    np.testing.assert_allclose(b[:20], s[:20], atol=2e-5)


def test_contact_random_spheres(field):
    h, cell, origin = field
    rng = np.random.default_rng(2)
    n = 1500
    k = rng.integers(0, 3, n)
    r = rng.uniform(0.02, 0.15, n)
    x = rng.uniform(origin[0] - 0.3, origin[0] + 1.4, n)
    y = rng.uniform(origin[1] - 0.3, origin[1] + 1.1, n)
    zs = np.array([surface_height_np(h, kk, cell, origin, a, b) for kk, a, b in zip(k, x, y)])
    z = zs + rng.uniform(-1.2, 1.5, n) * r
    c = np.stack([x, y, z], 1)
    d, nrm, p = run_contact(h, cell, origin, k, c, r)

    exact = 0
    for t in range(n):
        rd, rn, rp, dist, below = contact_np(h, k[t], cell, origin, c[t], r[t])
        # the kernel's window must find any closest point within the radius
        assert np.sign(d[t]) == np.sign(rd) or abs(rd) < 1e-5, t
        np.testing.assert_allclose(np.linalg.norm(nrm[t]), 1.0, atol=1e-5)
        if dist < r[t] and dist > 1e-3:
            exact += 1
            np.testing.assert_allclose(d[t], rd, atol=3e-5, err_msg=str(t))
            np.testing.assert_allclose(p[t], rp, atol=3e-5, err_msg=str(t))
            np.testing.assert_allclose(nrm[t], rn, atol=2e-3, err_msg=str(t))
        else:
            # deep or separated: a point on the surface, no closer than the true one
            assert d[t] <= rd + 3e-5 if not below else d[t] >= rd - 3e-5
            zsurf = surface_height_np(h, k[t], cell, origin, p[t][0], p[t][1])
            assert abs(zsurf - p[t][2]) < 3e-5
        if below:
            assert d[t] > r[t] - 1e-5
            # normal leaves the terrain: moving the centre along it reaches the surface point
            assert np.dot(nrm[t], p[t] - c[t]) >= -1e-5
    assert exact > n // 3


def test_flat_plane_exact():
    h = np.full((1, 6, 6), 0.25)
    cell, origin = 0.1, (0.0, 0.0)
    r = 0.05
    # above/touching, below, separated, inside and far outside the grid
    c = np.array(
        [
            [0.23, 0.31, 0.28],
            [0.23, 0.31, 0.21],
            [0.23, 0.31, 0.33],
            [0.1, 0.1, 0.25],
            [-3.0, 7.0, 0.26],
            [0.5, 0.5, -0.75],
        ]
    )
    d, nrm, p = run_contact(h, cell, origin, 0, c, r)
    np.testing.assert_allclose(d, [0.02, 0.09, -0.03, 0.05, 0.04, 1.05], atol=1e-5)
    np.testing.assert_allclose(nrm, np.tile([0.0, 0.0, 1.0], (6, 1)), atol=1e-5)
    np.testing.assert_allclose(p, np.c_[c[:, :2], np.full(6, 0.25)], atol=1e-5)


@pytest.mark.parametrize("slope", [(0.6, -0.3), (-2.0, 0.5), (0.0, 1.5)])
def test_tilted_plane(slope):
    a, b = slope
    cell, origin = 0.1, (-0.55, -0.45)
    nx, ny = 12, 10
    xs = origin[0] + np.arange(nx) * cell
    ys = origin[1] + np.arange(ny) * cell
    plane = 0.1 + a * xs[:, None] + b * ys[None, :]
    h = plane[None]
    n_true = np.array([-a, -b, 1.0]) / np.sqrt(1 + a * a + b * b)
    rng = np.random.default_rng(3)
    m = 200
    r = rng.uniform(0.02, 0.08, m)
    xy = np.stack([rng.uniform(-0.2, 0.2, m), rng.uniform(-0.15, 0.15, m)], 1)
    sd = rng.uniform(-0.9, 0.9, m) * r  # signed distance from the plane
    c = np.c_[xy, 0.1 + a * xy[:, 0] + b * xy[:, 1]] + sd[:, None] * n_true
    d, nrm, p = run_contact(h, cell, origin, 0, c, r)
    np.testing.assert_allclose(d, r - sd, atol=3e-5)
    np.testing.assert_allclose(nrm, np.tile(n_true, (m, 1)), atol=1e-3)
    np.testing.assert_allclose(p, c - sd[:, None] * n_true, atol=3e-5)


def _wall_field():
    # ground z = 0 for x < 1.0, a 0.75 m block from x = 1.0 (one-cell face from x = 0.9 to 1.0)
    cell, origin = 0.1, (0.0, -0.5)
    h = np.zeros((1, 20, 11))
    h[0, 10:16] = 0.75
    return h, cell, origin


def test_sphere_against_wall_face():
    h, cell, origin = _wall_field()
    face_n = np.array([-0.75, 0.0, 0.1]) / np.hypot(0.75, 0.1)  # out of the face, towards -x
    r = 0.035
    # centres beside the face at mid height: touching (above the slope) and pushed in (below it)
    face_x = 0.9 + 0.4 / 7.5  # face height 0.4 m
    sd = np.array([0.02, 0.0, -0.01, -0.03, -0.06])
    c = np.array([face_x, 0.03, 0.4]) + sd[:, None] * face_n
    d, nrm, p = run_contact(h, cell, origin, 0, c, r)
    np.testing.assert_allclose(d, r - sd, atol=3e-5)
    np.testing.assert_allclose(nrm, np.tile(face_n, (len(sd), 1)), atol=1e-3)
    assert np.all(nrm[:, 0] < -0.99)
    for t in range(len(sd)):
        rd, rn, rp, _, below = contact_np(h, 0, cell, origin, c[t], r)
        if sd[t] != 0.0:  # on the surface, 'below' is rounding
            assert below == (sd[t] < 0)
        np.testing.assert_allclose(p[t], rp, atol=3e-5)

    # a centre buried in the block's top: pushed up, depth > r
    d, nrm, p = run_contact(h, cell, origin, 0, [[1.25, 0.0, 0.7]], r)
    np.testing.assert_allclose(d, [r + 0.05], atol=1e-5)
    np.testing.assert_allclose(nrm[0], [0, 0, 1], atol=1e-5)

    # resting in the inside corner: ground below wins when nearer than the face
    d, nrm, p = run_contact(h, cell, origin, 0, [[0.85, 0.0, 0.03]], r)
    np.testing.assert_allclose(d, [0.005], atol=1e-5)
    np.testing.assert_allclose(nrm[0], [0, 0, 1], atol=1e-5)


def test_grid_edges_extend():
    # the edge rows vary along y only; beyond x the mesh continues as that profile
    cell, origin = 0.1, (0.0, 0.0)
    nx, ny = 6, 8
    ys = origin[1] + np.arange(ny) * cell
    h = np.zeros((1, nx, ny))
    h[0, 0] = 0.4 * ys  # slope dz/dy = 0.4 at x = 0 edge
    h[0, -1] = 0.2
    r = 0.05
    n_true = np.array([0.0, -0.4, 1.0]) / np.hypot(0.4, 1.0)
    base = np.array([-1.5, 0.35, 0.4 * 0.35])
    c = np.array([base + 0.02 * n_true, base - 0.02 * n_true])
    d, nrm, p = run_contact(h, cell, origin, 0, c, r)
    np.testing.assert_allclose(d, [r - 0.02, r + 0.02], atol=3e-5)
    np.testing.assert_allclose(nrm, [n_true, n_true], atol=1e-3)
    # far corner beyond x and y: constant corner value
    d, nrm, p = run_contact(h, cell, origin, 0, [[2.0, 3.0, 0.23]], r)
    np.testing.assert_allclose(d, [0.02], atol=1e-5)
    np.testing.assert_allclose(nrm[0], [0, 0, 1], atol=1e-5)
    # straddling the x edge at x0: matches brute force with clamped virtual cells
    rng = np.random.default_rng(4)
    hr = rng.uniform(-0.1, 0.1, (1, nx, ny))
    c = np.stack([rng.uniform(-0.15, 0.15, 50), rng.uniform(-0.15, 0.85, 50), rng.uniform(-0.05, 0.1, 50)], 1)
    d, nrm, p = run_contact(hr, cell, origin, 0, c, r)
    for t in range(len(c)):
        rd, rn, rp, dist, _ = contact_np(hr, 0, cell, origin, c[t], r)
        if 1e-3 < dist < r:
            np.testing.assert_allclose(d[t], rd, atol=3e-5)
            np.testing.assert_allclose(p[t], rp, atol=3e-5)
            np.testing.assert_allclose(nrm[t], rn, atol=2e-3)


def test_large_sphere_window_is_capped():
    # radius beyond 1.5 cells: still finds the surface below (window capped around the centre)
    h = np.zeros((1, 30, 30))
    d, nrm, p = run_contact(h, 0.1, (0.0, 0.0), 0, [[1.5, 1.5, 0.3]], 0.5)
    np.testing.assert_allclose(d, [0.2], atol=1e-5)
    np.testing.assert_allclose(nrm[0], [0, 0, 1], atol=1e-5)


@wp.kernel
def _segment_kernel(
    heights: wp.array3d(dtype=float),
    cell: float,
    x0: float,
    y0: float,
    from_in: wp.array(dtype=wp.vec3),
    to_in: wp.array(dtype=wp.vec3),
    radius: float,
    level: float,
    mesh_out: wp.array2d(dtype=wp.vec3),
    level_out: wp.array2d(dtype=wp.vec3),
):
    t = wp.tid()
    d, n, p, c = hf.segment_heightfield_contact(heights, 0, cell, x0, y0, from_in[t], to_in[t], radius)
    mesh_out[t, 0] = wp.vec3(d, 0.0, 0.0)
    mesh_out[t, 1] = n
    mesh_out[t, 2] = p
    mesh_out[t, 3] = c
    d, n, p, c = hf.segment_level_contact(from_in[t], to_in[t], radius, level)
    level_out[t, 0] = wp.vec3(d, 0.0, 0.0)
    level_out[t, 1] = n
    level_out[t, 2] = p
    level_out[t, 3] = c


def test_segment_level_contact_matches_the_mesh_search():
    """On level ground the closed-form capsule-piece contact (the contact kernel's fast path)
    gives the triangle search's depth, normal, surface point and centre wherever it touches: pieces lying flat,
    tilted, with an end below the surface, with both ends below, and just under or over the
    tie tolerance that keeps the contact at the middle."""
    level, cell, r = 0.25, 0.1, 0.035
    h = np.full((1, 12, 12), level)
    rng = np.random.default_rng(4)
    n = 400
    mid = np.c_[rng.uniform(0.3, 0.8, (n, 2)), level + rng.uniform(-0.03, 0.08, n)]
    half = rng.uniform(0.0, 0.04, n)[:, None] * np.c_[rng.normal(size=(n, 2)), np.zeros(n)]
    # |dz| / 2 = mid - lower: 1.95e-4 and 2.05e-4 straddle the tie tolerance; either end may be the lower
    dz = rng.choice([0.0, 1e-4, 3.9e-4, 4.1e-4, 5e-3, 0.03], n) * rng.choice([-1, 1], n)
    half[:, 2] = dz / 2
    a, b = mid - half, mid + half
    out = [wp.zeros((n, 4), dtype=wp.vec3, device=DEVICE) for _ in range(2)]
    wp.launch(_segment_kernel, dim=n, device=DEVICE, outputs=out, inputs=[
        wp.array(h.astype(np.float32), dtype=float, device=DEVICE), cell, 0.0, 0.0,
        wp.array(a.astype(np.float32), dtype=wp.vec3, device=DEVICE),
        wp.array(b.astype(np.float32), dtype=wp.vec3, device=DEVICE), r, level])
    mesh, flat = (o.numpy() for o in out)
    lower = np.minimum(a[:, 2], b[:, 2])
    assert (lower < level).sum() > n // 10 and (mesh[:, 0, 0] > 0).sum() > n // 3 and (mesh[:, 0, 0] <= 0).sum() > n // 4
    # Where the piece touches: the same answer, to the mesh search's float32 round-off (far below
    # the tie tolerance, 2e-4 m). Farther than the radius, the mesh search stops refining (its
    # answer is unused): both only say "separated" there.
    touching = np.maximum(mesh[:, 0, 0], flat[:, 0, 0]) > 0
    np.testing.assert_allclose(flat[touching], mesh[touching], atol=2e-5)
    assert (flat[~touching, 0, 0] <= 0).all()


@wp.kernel
def _piece_path_kernel(
    heights: wp.array3d(dtype=float),
    top: float,
    cell: float,
    from_in: wp.array(dtype=wp.vec3),
    to_in: wp.array(dtype=wp.vec3),
    radius: float,
    path_out: wp.array(dtype=int),
):
    t = wp.tid()
    a, b, path, window_top = contact.piece_query(heights, top, 0, cell, 0.0, 0.0, wp.vec3(0.0), wp.quat_identity(),
                                                 from_in[t], to_in[t], radius)
    path_out[t] = path


def piece_paths(h, cell, pieces, radius):
    pieces = np.asarray(pieces, np.float32)
    out = wp.zeros(len(pieces), dtype=int, device=DEVICE)
    wp.launch(_piece_path_kernel, dim=len(pieces), device=DEVICE, outputs=[out], inputs=[
        wp.array(np.asarray(h, np.float32), dtype=float, device=DEVICE), float(np.max(h)), cell,
        wp.array(pieces[:, 0], dtype=wp.vec3, device=DEVICE), wp.array(pieces[:, 1], dtype=wp.vec3, device=DEVICE),
        radius])
    return out.numpy().tolist()


def test_piece_query_takes_the_closed_form_only_on_an_uncapped_level_window():
    """The contact kernel's path choice: clear above the window's highest sample; the closed form
    only where every sample of the window has one height; the triangle search where a step is
    inside the window (even one the piece is not above) or where the window is capped, so that
    samples the exact search reads lie outside it."""
    r = 0.035
    h = np.zeros((1, 20, 20))
    h[0, 10:, :] = 0.1  # a step at x = 1.0 (cell 0.1)
    z = r - 0.001  # touching the floor
    piece = lambda x, z=z, half=0.03: ((x - half, 0.5, z), (x + half, 0.5, z))  # noqa: E731
    # x = 0.5: level around; 0.93: the step's samples in the window, not under the piece; high up:
    # clear (above the whole terrain); below the step's top but above its own window: clear too
    assert piece_paths(h, 0.1, [piece(0.5), piece(0.93), piece(0.5, z=0.2), piece(0.5, z=0.05)], r) == [
        contact.PATH_LEVEL, contact.PATH_SEARCH, contact.PATH_CLEAR, contact.PATH_CLEAR]
    # a fine grid (2 cm): a long piece's window spans 9 cells along x, capped to 4; a short one's
    # 4 at most, uncapped
    flat = np.zeros((1, 60, 60))
    assert piece_paths(flat, 0.02, [piece(0.5, half=0.045), piece(0.5, half=0.0)], r) == [
        contact.PATH_SEARCH, contact.PATH_LEVEL]
    assert piece_paths(flat, 0.1, [piece(0.5, half=0.045)], r) == [contact.PATH_LEVEL]
