"""Spatial (6-D) algebra for articulated bodies, after Featherstone's *Rigid Body Dynamics Algorithms*.

Convention: a spatial vector is (angular, linear), stored in ``wp.spatial_vector`` with the
angular part on top. Motion vectors are (omega, v) with v the velocity of the body-fixed point
at the frame origin; force vectors are (moment about the origin, force). A link's placement in
its parent is (R, r): R rotates link axes into parent axes and r is the link origin in parent
coordinates [m].
"""

import warp as wp


@wp.func
def motion_cross(v: wp.spatial_vector, m: wp.spatial_vector):
    """v x m for motion vectors."""
    w = wp.spatial_top(v)
    v0 = wp.spatial_bottom(v)
    mw = wp.spatial_top(m)
    mv = wp.spatial_bottom(m)
    return wp.spatial_vector(wp.cross(w, mw), wp.cross(w, mv) + wp.cross(v0, mw))


@wp.func
def force_cross(v: wp.spatial_vector, f: wp.spatial_vector):
    """v x* f for a motion vector v and a force vector f."""
    w = wp.spatial_top(v)
    v0 = wp.spatial_bottom(v)
    n = wp.spatial_top(f)
    f0 = wp.spatial_bottom(f)
    return wp.spatial_vector(wp.cross(w, n) + wp.cross(v0, f0), wp.cross(w, f0))


@wp.func
def motion_to_child(R: wp.mat33, r: wp.vec3, m: wp.spatial_vector):
    """A motion vector in parent coordinates, expressed in the child link's coordinates."""
    w = wp.spatial_top(m)
    v = wp.spatial_bottom(m) - wp.cross(r, w)
    Rt = wp.transpose(R)
    return wp.spatial_vector(Rt * w, Rt * v)


@wp.func
def force_to_parent(R: wp.mat33, r: wp.vec3, f: wp.spatial_vector):
    """A force vector in child coordinates, expressed in the parent link's coordinates."""
    f0 = R * wp.spatial_bottom(f)
    return wp.spatial_vector(R * wp.spatial_top(f) + wp.cross(r, f0), f0)


@wp.func
def skew(v: wp.vec3):
    return wp.mat33(0.0, -v[2], v[1], v[2], 0.0, -v[0], -v[1], v[0], 0.0)


@wp.func
def motion_transform_matrix(R: wp.mat33, r: wp.vec3):
    """The 6x6 matrix X with X m == motion_to_child(R, r, m)."""
    E = wp.transpose(R)
    B = -E * skew(r)
    X = wp.spatial_matrix()
    for i in range(3):
        for j in range(3):
            X[i, j] = E[i, j]
            X[i + 3, j + 3] = E[i, j]
            X[i + 3, j] = B[i, j]
    return X


@wp.func
def inertia_to_parent(R: wp.mat33, r: wp.vec3, I: wp.spatial_matrix):
    """X^T I X: a child-coordinate spatial inertia, expressed in parent coordinates."""
    X = motion_transform_matrix(R, r)
    return wp.transpose(X) * I * X


@wp.func
def symmetric_spatial_matrix(top_left: wp.mat33, top_right: wp.mat33, bottom_right: wp.mat33):
    """The symmetric 6x6 matrix [[top_left, top_right], [top_right^T, bottom_right]]."""
    I = wp.spatial_matrix()
    for i in range(3):
        for j in range(3):
            I[i, j] = top_left[i, j]
            I[i, j + 3] = top_right[i, j]
            I[i + 3, j] = top_right[j, i]
            I[i + 3, j + 3] = bottom_right[i, j]
    return I


@wp.func
def rigid_body_inertia(mass: float, com: wp.vec3, inertia_com: wp.mat33):
    """Spatial inertia at the frame origin of a body with mass [kg], COM [m], inertia about the COM [kg m^2]."""
    C = skew(com)
    return symmetric_spatial_matrix(inertia_com + mass * C * wp.transpose(C), mass * C, wp.identity(n=3, dtype=float) * mass)


@wp.func
def point_inertia(r: wp.vec3, H: wp.mat33):
    """Spatial inertia at the frame origin of a force ``-H a_p`` that opposes the linear
    acceleration ``a_p`` of the body point at ``r`` [m]; ``H`` [kg] is symmetric."""
    C = skew(r)
    return symmetric_spatial_matrix(C * H * wp.transpose(C), C * H, H)


@wp.func
def solve_spatial(I: wp.spatial_matrix, b: wp.spatial_vector):
    """Solve I x = b for a symmetric positive definite spatial inertia, by 3x3 blocks."""
    A = wp.mat33()
    B = wp.mat33()
    C = wp.mat33()
    for i in range(3):
        for j in range(3):
            A[i, j] = I[i, j]
            B[i, j] = I[i, j + 3]
            C[i, j] = I[i + 3, j + 3]
    Ainv = wp.inverse(A)
    S = C - wp.transpose(B) * Ainv * B
    top = wp.spatial_top(b)
    y = wp.inverse(S) * (wp.spatial_bottom(b) - wp.transpose(B) * (Ainv * top))
    x = Ainv * (top - B * y)
    return wp.spatial_vector(x, y)


@wp.func
def quat_integrate_body(q: wp.quat, w_body: wp.vec3, dt: float):
    """Advance an orientation by a body-frame angular velocity [rad/s] over dt [s] (exact for constant w)."""
    angle = wp.length(w_body) * dt
    dq = wp.quat_identity()
    if angle > 1.0e-12:
        dq = wp.quat_from_axis_angle(wp.normalize(w_body), angle)
    return wp.normalize(q * dq)

