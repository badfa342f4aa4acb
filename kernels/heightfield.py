"""Heightfield queries shared by terrain sensing and contact (Warp device functions).

A bank of terrains is one ``wp.array3d(dtype=float)`` of shape (N, nx, ny) [m]: sample
``heights[k, i, j]`` of terrain k sits at world ``(x0 + i*cell, y0 + j*cell)`` [m].

Two surfaces are defined over the same samples, equal at the samples and along cell edges:

- :func:`height_at`: bilinear, for sensing.
- :func:`surface_height` / :func:`sphere_heightfield_contact`: a triangle mesh, each cell
  (i, j) split along the diagonal from sample (i, j) to (i+1, j+1) into triangles
  [(i,j), (i+1,j), (i+1,j+1)] (where fu >= fv, the fractions of the cell along x and y)
  and [(i,j), (i+1,j+1), (i,j+1)] (fu < fv).

Outside the grid both extend the edge samples (indices are clamped), so the mesh continues
as flat strips and every query is defined everywhere.
"""

import warp as wp

# Contact searches at most this many cells per axis around a sphere: exact for radius <= 1.5 cell.
CONTACT_MAX_CELLS = wp.constant(4)

# A capsule piece's contact stays at its middle unless another of its points is this much
# closer [m] (the depth error this allows is far below a millimetre).
PIECE_TIE_TOLERANCE = wp.constant(2.0e-4)

# below this distance [m] the closest-point direction is noise: use the face normal
_EPS = wp.constant(1.0e-6)


@wp.func
def sample(heights: wp.array3d(dtype=float), k: int, i: int, j: int) -> float:
    """Sample (i, j) of terrain k [m]; indices are clamped, which extends the edge beyond the grid."""
    ic = wp.clamp(i, 0, heights.shape[1] - 1)
    jc = wp.clamp(j, 0, heights.shape[2] - 1)
    return heights[k, ic, jc]


@wp.func
def height_at(
    heights: wp.array3d(dtype=float), k: int, cell: float, x0: float, y0: float, x: float, y: float
) -> float:
    """Bilinear height [m] of terrain k at world (x, y) [m]; outside the grid the edge value extends.

    Needs nx, ny >= 2.
    """
    nx = heights.shape[1]
    ny = heights.shape[2]
    u = wp.clamp((x - x0) / cell, 0.0, float(nx - 1))
    v = wp.clamp((y - y0) / cell, 0.0, float(ny - 1))
    i = wp.min(int(wp.floor(u)), nx - 2)
    j = wp.min(int(wp.floor(v)), ny - 2)
    fu = u - float(i)
    fv = v - float(j)
    h00 = heights[k, i, j]
    h10 = heights[k, i + 1, j]
    h01 = heights[k, i, j + 1]
    h11 = heights[k, i + 1, j + 1]
    return (1.0 - fv) * ((1.0 - fu) * h00 + fu * h10) + fv * ((1.0 - fu) * h01 + fu * h11)


@wp.func
def _surface_height_uv(heights: wp.array3d(dtype=float), k: int, u: float, v: float) -> float:
    # u, v: position in cell units from sample (0, 0)
    fi = wp.floor(u)
    fj = wp.floor(v)
    i = int(fi)
    j = int(fj)
    fu = u - fi
    fv = v - fj
    h00 = sample(heights, k, i, j)
    h11 = sample(heights, k, i + 1, j + 1)
    if fu >= fv:
        h10 = sample(heights, k, i + 1, j)
        return h00 + fu * (h10 - h00) + fv * (h11 - h10)
    h01 = sample(heights, k, i, j + 1)
    return h00 + fv * (h01 - h00) + fu * (h11 - h01)


@wp.func
def surface_height(
    heights: wp.array3d(dtype=float), k: int, cell: float, x0: float, y0: float, x: float, y: float
) -> float:
    """Height [m] of terrain k's triangle mesh at world (x, y) [m] (the contact surface)."""
    return _surface_height_uv(heights, k, (x - x0) / cell, (y - y0) / cell)


@wp.func
def closest_point_triangle(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3):
    """Closest point to p on triangle abc (Voronoi-region walk, Ericson 5.1.5).

    Returns ``(point, interior)``; ``interior`` is 1 when the point is inside the face (not on
    an edge or vertex), where the face normal is the exact contact direction.
    """
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return a, 0
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return b, 0
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        return a + ab * (d1 / (d1 - d3)), 0
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return c, 0
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        return a + ac * (d2 / (d2 - d6)), 0
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        return b + (c - b) * ((d4 - d3) / ((d4 - d3) + (d5 - d6))), 0
    denom = 1.0 / (va + vb + vc)
    return a + ab * (vb * denom) + ac * (vc * denom), 1


@wp.func
def cell_window(u: float, r: float):
    """Cells overlapping [u - r, u + r] (in cell units), capped to the CONTACT_MAX_CELLS nearest u."""
    lo = int(wp.floor(u - r))
    hi = int(wp.floor(u + r))
    if hi - lo + 1 > CONTACT_MAX_CELLS:
        fu = wp.floor(u)
        lo = int(fu) - CONTACT_MAX_CELLS // 2
        if u - fu >= 0.5:
            lo = lo + 1
        hi = lo + CONTACT_MAX_CELLS - 1
    return lo, hi


@wp.func
def window_is_capped(u: float, r: float) -> bool:
    """Whether :func:`cell_window` (u, r) drops cells: the exact search then still reads samples
    outside the window (the sphere query around a buried end), so a level window proves nothing."""
    return int(wp.floor(u + r)) - int(wp.floor(u - r)) + 1 > CONTACT_MAX_CELLS


@wp.func
def cell_corners(heights: wp.array3d(dtype=float), k: int, cell: float, i: int, j: int, u: float, v: float, z: float):
    """Cell (i, j)'s four mesh vertices relative to the point at (u, v) cells and height z [m]
    (world coordinates, tens of metres, would cost float32 digits): p00, p10, p01, p11."""
    xa = (float(i) - u) * cell
    xb = (float(i + 1) - u) * cell
    ya = (float(j) - v) * cell
    yb = (float(j + 1) - v) * cell
    p00 = wp.vec3(xa, ya, sample(heights, k, i, j) - z)
    p10 = wp.vec3(xb, ya, sample(heights, k, i + 1, j) - z)
    p01 = wp.vec3(xa, yb, sample(heights, k, i, j + 1) - z)
    p11 = wp.vec3(xb, yb, sample(heights, k, i + 1, j + 1) - z)
    return p00, p10, p01, p11


@wp.func
def sphere_heightfield_contact(
    heights: wp.array3d(dtype=float),
    k: int,
    cell: float,
    x0: float,
    y0: float,
    center: wp.vec3,
    radius: float,
):
    """Deepest contact of a sphere with terrain k's triangle mesh.

    Args:
        heights: (N, nx, ny) heights [m].
        k: terrain index.
        cell: grid spacing [m].
        x0, y0: world position [m] of sample (0, 0).
        center: sphere centre, world [m].
        radius: sphere radius [m].

    Returns:
        ``(depth, normal, point)``: ``depth`` [m] is positive when penetrating (it is
        ``radius + distance`` when the centre is below the surface, so it can exceed the radius)
        and ``radius - distance`` (<= 0) when separated; ``normal`` is the unit normal pointing
        out of the terrain towards the sphere; ``point`` is the closest point on the terrain
        surface, world [m].

    Only the cells under the sphere's xy footprint are searched (at most CONTACT_MAX_CELLS per
    axis), so the answer is exact whenever the closest surface point is within ``radius``
    (all shallow contacts). A centre buried deeper than ``radius`` gets the nearest surface
    point in that window instead, still pointing out of the terrain. One contact per call: a
    sphere in an inside corner (wall base) gets only the nearer of ground and face.
    """
    u = (center[0] - x0) / cell
    v = (center[1] - y0) / cell
    rc = radius / cell
    i_lo, i_hi = cell_window(u, rc)
    j_lo, j_hi = cell_window(v, rc)

    # work relative to the centre: world coordinates (tens of m) would cost float32 digits
    best_d2 = float(1.0e30)
    best_q = wp.vec3(0.0)
    best_n = wp.vec3(0.0, 0.0, 1.0)
    best_interior = int(0)
    origin = wp.vec3(0.0)
    int(0)
    wp.vec3(0.0)
    for i in range(i_lo, i_hi + 1):
        for j in range(j_lo, j_hi + 1):
            p00, p10, p01, p11 = cell_corners(heights, k, cell, i, j, u, v, center[2])
            # two triangles, both wound counter-clockwise seen from above (normal z > 0)
            q, interior = closest_point_triangle(p00, p10, p11, origin)
            d2 = wp.length_sq(q)
            if d2 < best_d2:
                best_d2 = d2
                best_q = q
                best_n = wp.normalize(wp.cross(p10 - p00, p11 - p00))
                best_interior = interior
            q, interior = closest_point_triangle(p00, p11, p01, origin)
            d2 = wp.length_sq(q)
            if d2 < best_d2:
                best_d2 = d2
                best_q = q
                best_n = wp.normalize(wp.cross(p11 - p00, p01 - p00))
                best_interior = interior

    below = center[2] < _surface_height_uv(heights, k, u, v)
    d = wp.sqrt(best_d2)
    normal = best_n
    # on a face the face normal is exact and cheaper to trust than -q / d
    if best_interior == 0 and d > _EPS:
        normal = -best_q / d
        if below:
            normal = -normal
    depth = radius - d
    if below:
        depth = radius + d
    return depth, normal, center + best_q



@wp.func
def closest_points_segments(p1: wp.vec3, q1: wp.vec3, p2: wp.vec3, q2: wp.vec3):
    """Closest points of segments p1q1 and p2q2 (Ericson 5.1.9): ``(on the first, on the second)``."""
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = wp.dot(d1, d1)
    e = wp.dot(d2, d2)
    f = wp.dot(d2, r)
    s = float(0.0)
    t = float(0.0)
    if a <= _EPS * _EPS:
        if e > _EPS * _EPS:
            t = wp.clamp(f / e, 0.0, 1.0)
    else:
        c = wp.dot(d1, r)
        if e <= _EPS * _EPS:
            s = wp.clamp(-c / a, 0.0, 1.0)
        else:
            b = wp.dot(d1, d2)
            denom = a * e - b * b
            if denom > 0.0:
                s = wp.clamp((b * f - c * e) / denom, 0.0, 1.0)
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = wp.clamp(-c / a, 0.0, 1.0)
            elif t > 1.0:
                t = 1.0
                s = wp.clamp((b - c) / a, 0.0, 1.0)
    return p1 + d1 * s, p2 + d2 * t


@wp.func
def closest_points_segment_triangle(p: wp.vec3, q: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Closest points of segment pq and triangle abc, for a segment that does not cross the
    triangle: the nearest of its ends to the face and of its distances to the three edges.
    Returns ``(on the segment, on the triangle, 1 if the latter is inside the face)``."""
    tp, interior = closest_point_triangle(a, b, c, p)
    best_s = p
    best_t = tp
    best_i = interior
    best = wp.length_sq(tp - p)
    tq, interior_q = closest_point_triangle(a, b, c, q)
    if wp.length_sq(tq - q) < best:
        best = wp.length_sq(tq - q)
        best_s = q
        best_t = tq
        best_i = interior_q
    for k in range(3):
        e0 = a
        e1 = b
        if k == 1:
            e0 = b
            e1 = c
        elif k == 2:
            e0 = c
            e1 = a
        sp, ep = closest_points_segments(p, q, e0, e1)
        if wp.length_sq(ep - sp) < best:
            best = wp.length_sq(ep - sp)
            best_s = sp
            best_t = ep
            best_i = 0
    return best_s, best_t, best_i


@wp.func
def segment_crosses_triangle(p: wp.vec3, q: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Where segment pq crosses triangle abc (Moller-Trumbore): ``(1, point)`` or ``(0, p)``."""
    d = q - p
    e1 = b - a
    e2 = c - a
    h = wp.cross(d, e2)
    det = wp.dot(e1, h)
    hit = int(0)
    point = p
    if wp.abs(det) > 1.0e-12:
        f = 1.0 / det
        w = p - a
        u = f * wp.dot(w, h)
        g = wp.cross(w, e1)
        v = f * wp.dot(d, g)
        t = f * wp.dot(e2, g)
        if u >= 0.0 and v >= 0.0 and u + v <= 1.0 and t >= 0.0 and t <= 1.0:
            hit = 1
            point = p + d * t
    return hit, point


@wp.func
def nearer_point_on_triangle(
    a: wp.vec3, b: wp.vec3, c: wp.vec3, point: wp.vec3,
    best_d2: float, best_t: wp.vec3, best_n: wp.vec3, best_interior: int,
):
    """Triangle abc's closest point to ``point``, and the closest so far (squared distance, point,
    face normal, inside the face) replaced by it where it is nearer."""
    m, inside = closest_point_triangle(a, b, c, point)
    if wp.length_sq(m - point) < best_d2:
        return m, wp.length_sq(m - point), m, wp.normalize(wp.cross(b - a, c - a)), inside
    return m, best_d2, best_t, best_n, best_interior


@wp.func
def count_crossing(p: wp.vec3, q: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3, crossings: int, total: wp.vec3):
    """(crossings, sum of crossing points) with segment pq's crossing of triangle abc added, if any."""
    hit, x = segment_crosses_triangle(p, q, a, b, c)
    if hit != 0:
        return crossings + 1, total + x
    return crossings, total


@wp.func
def nearer_on_triangle(
    p: wp.vec3, q: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3,
    best_d2: float, best_s: wp.vec3, best_t: wp.vec3, best_n: wp.vec3, best_interior: int,
):
    """The closest approach so far (squared distance, point on pq, point on the mesh, face normal,
    inside the face), replaced by segment pq's to triangle abc where that is nearer."""
    s, t, inside = closest_points_segment_triangle(p, q, a, b, c)
    if wp.length_sq(t - s) < best_d2:
        return wp.length_sq(t - s), s, t, wp.normalize(wp.cross(b - a, c - a)), inside
    return best_d2, best_s, best_t, best_n, best_interior


@wp.func
def segment_heightfield_contact(
    heights: wp.array3d(dtype=float),
    k: int,
    cell: float,
    x0: float,
    y0: float,
    seg_from: wp.vec3,
    seg_to: wp.vec3,
    radius: float,
):
    """Deepest contact of the swept sphere (capsule piece) of ``radius`` [m] around the world
    segment seg_from-seg_to with terrain k's triangle mesh: exact against faces, edges and
    vertices, so a ridge or corner between two points of the segment is found.

    Returns ``(depth, normal, point, center)`` as :func:`sphere_heightfield_contact` does, plus
    the segment point the contact is centred on (world [m]). Where the segment's middle or an
    end is below the surface (a contact deeper than the radius) it falls back to the sphere
    query at the deepest of those three points.
    """
    mid = 0.5 * (seg_from + seg_to)
    h_from = surface_height(heights, k, cell, x0, y0, seg_from[0], seg_from[1]) - seg_from[2]
    h_mid = surface_height(heights, k, cell, x0, y0, mid[0], mid[1]) - mid[2]
    h_to = surface_height(heights, k, cell, x0, y0, seg_to[0], seg_to[1]) - seg_to[2]
    if h_from > 0.0 or h_mid > 0.0 or h_to > 0.0:
        center = mid
        if h_from > h_mid and h_from >= h_to:
            center = seg_from
        elif h_to > h_mid:
            center = seg_to
        depth, normal, point = sphere_heightfield_contact(heights, k, cell, x0, y0, center, radius)
        return depth, normal, point, center

    u = (mid[0] - x0) / cell
    v = (mid[1] - y0) / cell
    i_lo, i_hi = cell_window(u, (0.5 * wp.abs(seg_to[0] - seg_from[0]) + radius) / cell)
    j_lo, j_hi = cell_window(v, (0.5 * wp.abs(seg_to[1] - seg_from[1]) + radius) / cell)
    # work relative to the middle: world coordinates (tens of m) would cost float32 digits
    p = seg_from - mid
    q = seg_to - mid
    half = wp.length(q)
    best_d2 = float(1.0e30)
    best_s = wp.vec3(0.0)
    best_t = wp.vec3(0.0, 0.0, -1.0e30)
    best_n = wp.vec3(0.0, 0.0, 1.0)
    best_interior = int(0)
    # the middle's own closest approach, preferred unless the segment comes clearly closer
    mid_d2 = float(1.0e30)
    mid_t = wp.vec3(0.0, 0.0, -1.0e30)
    mid_n = wp.vec3(0.0, 0.0, 1.0)
    mid_interior = int(0)
    origin = wp.vec3(0.0)
    crossings = int(0)
    crossing_sum = wp.vec3(0.0)
    for i in range(i_lo, i_hi + 1):
        for j in range(j_lo, j_hi + 1):
            p00, p10, p01, p11 = cell_corners(heights, k, cell, i, j, u, v, mid[2])
            m1, mid_d2, mid_t, mid_n, mid_interior = nearer_point_on_triangle(
                p00, p10, p11, origin, mid_d2, mid_t, mid_n, mid_interior)
            m2, mid_d2, mid_t, mid_n, mid_interior = nearer_point_on_triangle(
                p00, p11, p01, origin, mid_d2, mid_t, mid_n, mid_interior)
            # No point of the piece is nearer a triangle than its middle's distance minus the
            # half-length: skip the exact search where that bound is beyond the radius or the
            # best so far, and the crossing test where it is positive.
            bound = wp.min(radius, wp.sqrt(best_d2))
            lower1 = wp.length(m1) - half
            lower2 = wp.length(m2) - half
            if lower1 <= 0.0:
                crossings, crossing_sum = count_crossing(p, q, p00, p10, p11, crossings, crossing_sum)
            if lower2 <= 0.0:
                crossings, crossing_sum = count_crossing(p, q, p00, p11, p01, crossings, crossing_sum)
            if lower1 < bound:
                best_d2, best_s, best_t, best_n, best_interior = nearer_on_triangle(
                    p, q, p00, p10, p11, best_d2, best_s, best_t, best_n, best_interior)
            if lower2 < wp.min(radius, wp.sqrt(best_d2)):
                best_d2, best_s, best_t, best_n, best_interior = nearer_on_triangle(
                    p, q, p00, p11, p01, best_d2, best_s, best_t, best_n, best_interior)
    if crossings > 0:
        # The segment passes through the surface between its middle and ends (a steep face or a
        # sharp ridge), so part of it is deeper than the radius: the sphere query at the mean
        # of its crossings, which lies in the buried part or on its rim.
        center = mid + crossing_sum / float(crossings)
        depth, normal, point = sphere_heightfield_contact(heights, k, cell, x0, y0, center, radius)
        return depth, normal, point, center
    d = wp.sqrt(best_d2)
    # A piece lying (nearly) parallel to a face is equally close all along: keep its contact at
    # the middle then, or the contact point would jump between its ends as it rocks.
    if wp.sqrt(mid_d2) - d < PIECE_TIE_TOLERANCE:
        d = wp.sqrt(mid_d2)
        best_s = origin
        best_t = mid_t
        best_n = mid_n
        best_interior = mid_interior
    normal = best_n
    if best_interior == 0 and d > _EPS:
        normal = (best_s - best_t) / d
    return radius - d, normal, mid + best_t, mid + best_s

@wp.func
def terrain_span(
    heights: wp.array3d(dtype=float), k: int, cell: float, x0: float, y0: float, center: wp.vec3, half_x: float,
    half_y: float,
):
    """Lowest and highest sample [m] of the cells under the box of half-widths half_x, half_y [m]
    around center (the window the contact queries search): the mesh there lies between them,
    and is the level plane at that height where they are equal. The third value is 1 where
    either axis of the window is capped (:func:`window_is_capped`)."""
    u = (center[0] - x0) / cell
    v = (center[1] - y0) / cell
    i_lo, i_hi = cell_window(u, half_x / cell)
    j_lo, j_hi = cell_window(v, half_y / cell)
    capped = int(0)
    if window_is_capped(u, half_x / cell) or window_is_capped(v, half_y / cell):
        capped = 1
    top = float(-1.0e30)
    bottom = float(1.0e30)
    for i in range(i_lo, i_hi + 2):
        for j in range(j_lo, j_hi + 2):
            h = sample(heights, k, i, j)
            top = wp.max(top, h)
            bottom = wp.min(bottom, h)
    return bottom, top, capped


@wp.func
def terrain_top(
    heights: wp.array3d(dtype=float), k: int, cell: float, x0: float, y0: float, center: wp.vec3, half_x: float,
    half_y: float,
):
    """Highest sample under the box of half-widths half_x, half_y [m] around center: the mesh
    there is never higher."""
    bottom, top, capped = terrain_span(heights, k, cell, x0, y0, center, half_x, half_y)
    return top


@wp.func
def segment_level_contact(seg_from: wp.vec3, seg_to: wp.vec3, radius: float, level: float):
    """:func:`segment_heightfield_contact` where the whole search window, uncapped, is the level
    plane z = ``level`` [m]: the same answer to float round-off (the lower end, or the middle
    where the piece lies within PIECE_TIE_TOLERANCE of level or an end is no lower than it)
    without the triangle search. Returns ``(depth, normal, point, center)``."""
    mid = 0.5 * (seg_from + seg_to)
    lower = seg_from
    if seg_to[2] < seg_from[2]:
        lower = seg_to
    center = mid
    if lower[2] < level:
        # an end below the surface: the deepest of the ends and the middle, the middle on a tie
        if lower[2] < mid[2]:
            center = lower
    elif mid[2] - lower[2] >= PIECE_TIE_TOLERANCE:
        center = lower
    return radius - (center[2] - level), wp.vec3(0.0, 0.0, 1.0), wp.vec3(center[0], center[1], level), center
