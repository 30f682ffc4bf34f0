"""Compiled loops that fill the condensed QP in place (numba): the arithmetic of the controller's parts (the tracking
cost, the barrier rows, the limits' bounds), written as loops so that one call replaces some sixty small numpy calls
per control step.

The mathematics is documented in the parts that call them (costs.PoseTracking, barriers, limits); these functions
only place it into the arrays of a fixed-size QP, in the layout of `layout.ProblemLayout`.
Compiled once and cached beside this file (numba `cache=True`); the first call in a fresh checkout compiles.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

N_JOINTS = 6


@njit(cache=True, nogil=True)
def fill_tracking(W: np.ndarray, w: np.ndarray, J_ee: np.ndarray, pose_error: np.ndarray, two_q_ts2: float,
                  two_q_ts: float, two_r: float, H: np.ndarray, g: np.ndarray) -> None:
    """H[:6N, :6N] = two_q_ts2 W (x) J^T J + two_r I and g[:6N] = two_q_ts w (x) J^T e (costs.PoseTracking)."""
    N = W.shape[0]
    K = np.empty((N_JOINTS, N_JOINTS))
    Je = np.empty(N_JOINTS)
    for j in range(N_JOINTS):
        acc_e = 0.0
        for r in range(J_ee.shape[0]):
            acc_e += J_ee[r, j] * pose_error[r]
        Je[j] = acc_e
        for k in range(N_JOINTS):
            acc = 0.0
            for r in range(J_ee.shape[0]):
                acc += J_ee[r, j] * J_ee[r, k]
            K[j, k] = acc
    for a in range(N):
        for j in range(N_JOINTS):
            row = a * N_JOINTS + j
            for b in range(N):
                for k in range(N_JOINTS):
                    H[row, b * N_JOINTS + k] = two_q_ts2 * (W[a, b] * K[j, k])
            H[row, row] += two_r
            g[row] = two_q_ts * (w[a] * Je[j])


@njit(cache=True, nogil=True)
def _across(direction: np.ndarray, length2: float, out: np.ndarray) -> None:
    """A unit vector perpendicular to `direction` (squared length `length2` > 0): +z with its part along `direction`
    removed, or +x where `direction` is (nearly) vertical."""
    for axis in (2, 0):
        along = direction[axis] / length2
        n2 = 0.0
        for k in range(3):
            out[k] = (1.0 if k == axis else 0.0) - along * direction[k]
            n2 += out[k] * out[k]
        if n2 > 1e-6:
            break
    norm = math.sqrt(n2)
    for k in range(3):
        out[k] /= norm


@njit(cache=True, nogil=True)
def fill_cbf_rows(ts: float, points_W: np.ndarray, J_points: np.ndarray, u_reference: np.ndarray,
                  centres: np.ndarray, sweep: np.ndarray, r_safe: np.ndarray, n_u: int, gamma_column0: int,
                  C: np.ndarray, lower: np.ndarray, H_now: np.ndarray, path_row: np.ndarray,
                  sphere_inside: bool = True, segment_row: float = 1.0) -> None:
    """The flexible CBFSC rows of M obstacles (barriers.cbf_rows) into rows 0 .. M P N - 1 of C and lower, and
    H(x_p, o) now into H_now[:M]. Row (m, p, i): C[row, :n_u] @ u + C[row, gamma] * gamma[m, p] >= lower[row].
    Each row keeps its point clear of the segment from centres[m, i] to centres[m, i] + sweep[m] (the nearest
    point of it to the reference prediction in place of the centre; a zero sweep is the sphere's own row). With
    `sphere_inside`, a point already inside the margin of the sphere at the segment's start (||x_p - o_0|| <
    r_safe) keeps the sphere's rows. H_now is the barrier the rows use, now. path_row[row] is `segment_row` for a
    row of a segment, 0.0 for a row of a sphere."""
    M, P, N = centres.shape[0], points_W.shape[0], u_reference.shape[0]
    cum_u = np.zeros((N + 1, N_JOINTS))
    for i in range(N):
        for j in range(N_JOINTS):
            cum_u[i + 1, j] = cum_u[i, j] + u_reference[i, j]
    x_ref = np.empty((N + 1, 3))
    nearest = np.empty((N + 1, 3))
    diff = np.empty((N + 1, 3))
    dist = np.empty(N + 1)
    normal = np.empty(3)
    a = np.empty(N_JOINTS)
    for m in range(M):
        sweep2 = sweep[m, 0] * sweep[m, 0] + sweep[m, 1] * sweep[m, 1] + sweep[m, 2] * sweep[m, 2]
        for p in range(P):
            use_sweep = sweep2 > 1e-12
            if use_sweep and sphere_inside:  # a point inside the margin of the sphere itself has the sphere as its barrier
                d2 = 0.0
                for k in range(3):
                    d2 += (points_W[p, k] - centres[m, 0, k]) * (points_W[p, k] - centres[m, 0, k])
                use_sweep = math.sqrt(d2) >= r_safe[m]
            # x_ref = x_p + ts J_p S_i u_reference: the reference prediction of the point at every stage
            for s in range(N + 1):
                for k in range(3):
                    acc = 0.0
                    for j in range(N_JOINTS):
                        acc += cum_u[s, j] * J_points[p, k, j]
                    x_ref[s, k] = points_W[p, k] + ts * acc
                along = 0.0  # where on the segment the nearest point lies, 0 (the centre) to 1
                if use_sweep:
                    for k in range(3):
                        along += (x_ref[s, k] - centres[m, s, k]) * sweep[m, k]
                    along = min(max(along / sweep2, 0.0), 1.0)
                d2 = 0.0
                for k in range(3):
                    nearest[s, k] = centres[m, s, k] + along * sweep[m, k]
                    diff[s, k] = x_ref[s, k] - nearest[s, k]
                    d2 += diff[s, k] * diff[s, k]
                dist[s] = math.sqrt(d2)
            H_now[m, p] = dist[0] - r_safe[m]
            for i in range(N):
                row = (m * P + p) * N + i
                path_row[row] = segment_row if use_sweep else 0.0
                d_next = dist[i + 1]
                if d_next <= 1e-9 and use_sweep:
                    # A point on the segment itself: any normal across the segment bounds the distance to it from
                    # below; +z made perpendicular to the segment (or +x, for a vertical one).
                    _across(sweep[m], sweep2, normal)
                elif d_next <= 1e-9:  # a point at the centre itself takes the normal +z
                    normal[0], normal[1], normal[2] = 0.0, 0.0, 1.0
                else:
                    for k in range(3):
                        normal[k] = diff[i + 1, k] / d_next
                for j in range(N_JOINTS):
                    acc = 0.0
                    for k in range(3):
                        acc += normal[k] * J_points[p, k, j]
                    a[j] = ts * acc
                for l in range(N):  # x_{i+1} sees u_0 .. u_i
                    for j in range(N_JOINTS):
                        C[row, l * N_JOINTS + j] = a[j] if l <= i else 0.0
                H_prev = dist[i] - r_safe[m]
                C[row, gamma_column0 + m * P + p] = H_prev
                offset = 0.0
                for k in range(3):
                    offset += normal[k] * (points_W[p, k] - nearest[i + 1, k])
                lower[row] = (r_safe[m] + H_prev) - offset


@njit(cache=True, nogil=True)
def joint_box(joint_min: np.ndarray, joint_max: np.ndarray, q: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray) -> None:
    """Bounds on theta_{i+1} - theta_k [rad] (limits.joint_box_step): a bound already broken only forbids moving further out."""
    for j in range(N_JOINTS):
        box_lo[j] = min(joint_min[j], q[j]) - q[j]
        box_hi[j] = max(joint_max[j], q[j]) - q[j]


@njit(cache=True, nogil=True)
def hold_command(u0: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray, box_time_s: float, u_max: float, u_prev: np.ndarray,
                 accel_step: float, u: np.ndarray) -> None:
    """The command u = u0 held inside U, the joint box (box_lo <= box_time_s u <= box_hi: ts, plus the stop time when the box
    bounds the rest position) and, unless accel_step is inf, |u - u_prev| <= accel_step."""
    for j in range(N_JOINTS):
        lo = max(max(box_lo[j] / box_time_s, -u_max), u_prev[j] - accel_step)
        hi = min(min(box_hi[j] / box_time_s, u_max), u_prev[j] + accel_step)
        u[j] = min(max(u0[j], lo), hi)


@njit(cache=True, nogil=True)
def fill_joint_box_rows(q: np.ndarray, joint_min: np.ndarray, joint_max: np.ndarray, row0: int, N: int,
                        lower: np.ndarray, upper: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray) -> None:
    """The joint-box rows' bounds (joint_box, the same for every stage) from row0; box_lo, box_hi receive the
    step's joint-box bounds [rad]."""
    joint_box(joint_min, joint_max, q, box_lo, box_hi)
    for i in range(N):
        for j in range(N_JOINTS):
            lower[row0 + i * N_JOINTS + j] = box_lo[j]
            upper[row0 + i * N_JOINTS + j] = box_hi[j]


@njit(cache=True, nogil=True)
def fill_first_accel_rows(u_prev: np.ndarray, accel_step: float, row0: int, lower: np.ndarray, upper: np.ndarray) -> None:
    """The bounds of the first acceleration rows from row0: |u_0 - u_prev| <= accel_step."""
    for j in range(N_JOINTS):
        lower[row0 + j] = -accel_step + u_prev[j]
        upper[row0 + j] = accel_step + u_prev[j]


@njit(cache=True, nogil=True)
def all_finite(x: np.ndarray) -> bool:
    """No NaN and no infinity in x."""
    for v in x.flat:
        if not math.isfinite(v):
            return False
    return True


@njit(cache=True, nogil=True)
def any_nan(x: np.ndarray) -> bool:
    """A NaN somewhere in x."""
    for v in x.flat:
        if math.isnan(v):
            return True
    return False


@njit(cache=True, nogil=True)
def normalised_objective(H: np.ndarray, g: np.ndarray, H_out: np.ndarray, g_out: np.ndarray) -> bool:
    """H_out, g_out = H / d, g / d with d the smallest diagonal entry of H, when d > 1; False (nothing written) else
    (qp.SolverSettings.normalise_objective). One call: the numpy calls it replaces took ~12 us at N = 1."""
    d = H[0, 0]
    for i in range(1, H.shape[0]):
        d = min(d, H[i, i])
    if not d > 1.0:
        return False
    inv = 1.0 / d
    for i in range(H.shape[0]):
        for j in range(H.shape[1]):
            H_out[i, j] = H[i, j] * inv
        g_out[i] = g[i] * inv
    return True


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})  # sums in any order: vectorised; NaN and inf kept
def rows_left_to_the_box(C: np.ndarray, l: np.ndarray, u: np.ndarray, l_box: np.ndarray, u_box: np.ndarray,
                         l_out: np.ndarray, u_out: np.ndarray) -> int:
    """l_out, u_out = l, u with every row bound that the box alone implies replaced by -inf / +inf; returns how
    many row sides were dropped (qp.SolverSettings.drop_rows_implied_by_the_box). Over the box, C[r] z ranges over
    C[r] mid -+ |C[r]| rad (the box's centre and half-widths); a side is implied when that whole range meets it.
    An unbounded variable makes its centre NaN, and a NaN range drops nothing."""
    n = C.shape[1]
    mid = np.empty(n)
    rad = np.empty(n)
    for c in range(n):
        mid[c] = 0.5 * (l_box[c] + u_box[c])
        rad[c] = 0.5 * (u_box[c] - l_box[c])
    dropped = 0
    for r in range(C.shape[0]):
        centre = 0.0
        spread = 0.0
        for c in range(n):
            a = C[r, c]
            centre += a * mid[c]
            spread += abs(a) * rad[c]
        l_out[r] = l[r]
        u_out[r] = u[r]
        if centre - spread >= l[r] and l[r] > -math.inf:
            l_out[r] = -math.inf
            dropped += 1
        if centre + spread <= u[r] and u[r] < math.inf:
            u_out[r] = math.inf
            dropped += 1
    return dropped


@njit(cache=True, nogil=True)
def qp_max_violation(C: np.ndarray, l: np.ndarray, u: np.ndarray, l_box: np.ndarray, u_box: np.ndarray,
                     z: np.ndarray) -> float:
    """Largest amount by which z breaks a row or a bound (0 when feasible, inf when z is not finite)."""
    worst = 0.0
    for v in z:
        if not math.isfinite(v):
            return math.inf
    for r in range(C.shape[0]):
        acc = 0.0
        for c in range(C.shape[1]):
            acc += C[r, c] * z[c]
        worst = max(worst, l[r] - acc, acc - u[r])
    for c in range(z.shape[0]):
        worst = max(worst, l_box[c] - z[c], z[c] - u_box[c])
    return worst


@njit(cache=True, nogil=True)
def accept_solution(z: np.ndarray, N: int, box_lo: np.ndarray, box_hi: np.ndarray, box_time_s: float, u_max: float,
                    u_prev: np.ndarray, accel_step: float, gamma_lo: float, gamma_hi: float, u: np.ndarray,
                    u_reference: np.ndarray, gamma: np.ndarray) -> None:
    """From a solution z: the command u (hold_command of u_0), the next linearisation reference (z's plan shifted by
    one stage, its last stage repeated) and the decay rates held inside their bounds (gamma is the flat (M P) array)."""
    hold_command(z, box_lo, box_hi, box_time_s, u_max, u_prev, accel_step, u)
    for i in range(N):
        src = min(i + 1, N - 1)
        for j in range(N_JOINTS):
            u_reference[i, j] = z[src * N_JOINTS + j]
    n_u = N * N_JOINTS
    for k in range(gamma.shape[0]):
        gamma[k] = min(max(z[n_u + k], gamma_lo), gamma_hi)


@njit(cache=True, nogil=True)
def closest_on_segments(p0: np.ndarray, d0: np.ndarray, p1: np.ndarray, d1: np.ndarray) -> tuple[float, float]:
    """Parameters (s, t) in [0, 1]^2 of a pair of closest points p0 + s d0 and p1 + t d1 of two segments (either may
    be a point: d = 0), by the clamped minimisation of Ericson's "Real-Time Collision Detection", 5.1.9; for parallel
    segments the pair with s at its clamped projection of p1."""
    a = d0[0] * d0[0] + d0[1] * d0[1] + d0[2] * d0[2]
    e = d1[0] * d1[0] + d1[1] * d1[1] + d1[2] * d1[2]
    rx, ry, rz = p0[0] - p1[0], p0[1] - p1[1], p0[2] - p1[2]
    f = d1[0] * rx + d1[1] * ry + d1[2] * rz
    eps = 1e-18
    if a <= eps and e <= eps:
        return 0.0, 0.0
    if a <= eps:
        return 0.0, min(max(f / e, 0.0), 1.0)
    c = d0[0] * rx + d0[1] * ry + d0[2] * rz
    if e <= eps:
        return min(max(-c / a, 0.0), 1.0), 0.0
    b = d0[0] * d1[0] + d0[1] * d1[1] + d0[2] * d1[2]
    denom = a * e - b * b
    s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > 1e-12 * a * e else 0.0
    t = (b * s + f) / e
    if t < 0.0:
        t = 0.0
        s = min(max(-c / a, 0.0), 1.0)
    elif t > 1.0:
        t = 1.0
        s = min(max((b - c) / a, 0.0), 1.0)
    return s, t


@njit(cache=True, nogil=True)
def fill_body_rows(ts: float, segments_W: np.ndarray, J_segments: np.ndarray, radii: np.ndarray,
                   u_reference: np.ndarray, centres: np.ndarray, sweep: np.ndarray, r_safe: np.ndarray, n_u: int,
                   gamma_column0: int, C: np.ndarray, lower: np.ndarray, H_now: np.ndarray, path_row: np.ndarray,
                   sphere_inside: bool = True, segment_row: float = 1.0) -> None:
    """The flexible CBFSC rows of M obstacles for P link capsules (barriers.BodyBarrier) into rows 0 .. M P N - 1:
    capsule p is the segment segments_W[p, 0] -> segments_W[p, 1] (ends fixed on one link, Jacobians J_segments[p, e])
    of radius radii[p]. Row (m, p, i) keeps the capsule clear of the obstacle's segment centres[m, i] ->
    centres[m, i] + sweep[m] at stage i + 1, linearised at the pair of closest points of the two segments on the
    reference prediction: the link's point x = (1 - t) a + t b moves with J = (1 - t) J_a + t J_b (exact for a point
    fixed on a rigid link). H = dist - (r_safe[m] + radii[p]); the rest is fill_cbf_rows' arithmetic."""
    M, P, N = centres.shape[0], segments_W.shape[0], u_reference.shape[0]
    cum_u = np.zeros((N + 1, N_JOINTS))
    for i in range(N):
        for j in range(N_JOINTS):
            cum_u[i + 1, j] = cum_u[i, j] + u_reference[i, j]
    link_t = np.empty(N + 1)
    nearest = np.empty((N + 1, 3))
    diff = np.empty((N + 1, 3))
    dist = np.empty(N + 1)
    normal = np.empty(3)
    a = np.empty(N_JOINTS)
    no_sweep = np.zeros(3)
    for m in range(M):
        sweep2 = sweep[m, 0] * sweep[m, 0] + sweep[m, 1] * sweep[m, 1] + sweep[m, 2] * sweep[m, 2]
        for p in range(P):
            r_total = r_safe[m] + radii[p]
            use_sweep = sweep2 > 1e-12
            if use_sweep and sphere_inside:  # a capsule inside the margin of the sphere itself keeps the sphere's rows
                use_sweep = _segment_to_point(segments_W[p, 0], segments_W[p, 1], centres[m, 0]) >= r_total
            _closest_on_reference(ts, segments_W[p], J_segments[p], cum_u, centres[m], sweep[m] if use_sweep else no_sweep,
                                  link_t, nearest, diff, dist)
            H_now[m, p] = dist[0] - r_total
            for i in range(N):
                row = (m * P + p) * N + i
                path_row[row] = segment_row if use_sweep else 0.0
                d_next = dist[i + 1]
                t_link = link_t[i + 1]
                if d_next <= 1e-9 and use_sweep:
                    _across(sweep[m], sweep2, normal)
                elif d_next <= 1e-9:
                    normal[0], normal[1], normal[2] = 0.0, 0.0, 1.0
                else:
                    for k in range(3):
                        normal[k] = diff[i + 1, k] / d_next
                for j in range(N_JOINTS):
                    acc = 0.0
                    for k in range(3):
                        acc += normal[k] * ((1.0 - t_link) * J_segments[p, 0, k, j] + t_link * J_segments[p, 1, k, j])
                    a[j] = ts * acc
                for l in range(N):
                    for j in range(N_JOINTS):
                        C[row, l * N_JOINTS + j] = a[j] if l <= i else 0.0
                H_prev = dist[i] - r_total
                C[row, gamma_column0 + m * P + p] = H_prev
                offset = 0.0
                for k in range(3):
                    x_now = (1.0 - t_link) * segments_W[p, 0, k] + t_link * segments_W[p, 1, k]
                    offset += normal[k] * (x_now - nearest[i + 1, k])
                lower[row] = (r_total + H_prev) - offset


@njit(cache=True, nogil=True)
def _segment_to_point(a: np.ndarray, b: np.ndarray, x: np.ndarray) -> float:
    """The distance [m] of point x to the segment [a, b]."""
    d, r = b - a, a - x
    s, _ = closest_on_segments(a, d, x, np.zeros(3))
    return math.sqrt((r[0] + s * d[0]) ** 2 + (r[1] + s * d[1]) ** 2 + (r[2] + s * d[2]) ** 2)


@njit(cache=True, nogil=True)
def _closest_on_reference(ts: float, segment_W: np.ndarray, J_segment: np.ndarray, cum_u: np.ndarray,
                          centres: np.ndarray, sweep: np.ndarray, link_t: np.ndarray, nearest: np.ndarray,
                          diff: np.ndarray, dist: np.ndarray) -> None:
    """At every stage s of the reference prediction (the capsule's ends moved by ts J cum_u[s]), the closest pair
    of the capsule's axis and the obstacle's segment [centres[s], centres[s] + sweep]: the link's parameter
    link_t[s], the obstacle's point nearest[s], the vector between them diff[s] (link minus obstacle), its length."""
    ends = np.empty((2, 3))
    d_link = np.empty(3)
    for s in range(cum_u.shape[0]):
        for e in range(2):
            for k in range(3):
                acc = 0.0
                for j in range(N_JOINTS):
                    acc += cum_u[s, j] * J_segment[e, k, j]
                ends[e, k] = segment_W[e, k] + ts * acc
        for k in range(3):
            d_link[k] = ends[1, k] - ends[0, k]
        t_link, along = closest_on_segments(ends[0], d_link, centres[s], sweep)
        link_t[s] = t_link
        d2 = 0.0
        for k in range(3):
            nearest[s, k] = centres[s, k] + along * sweep[k]
            diff[s, k] = ends[0, k] + t_link * d_link[k] - nearest[s, k]
            d2 += diff[s, k] * diff[s, k]
        dist[s] = math.sqrt(d2)
