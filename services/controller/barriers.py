"""Barriers: the flexible CBFSC rows that keep every barrier point clear of an obstacle (paper, eqs. `CBF`, `CBF2`).

The condition, written once for every barrier, for each barrier point p, obstacle m and stage i < N:

    H(x_{p,i+1}, O_{m,i+1}) >= (1 - gamma[m, p]) H(x_{p,i}, O_{m,i}),   H(x, O) = dist(x, O) - r_safe,
    r_safe = d_min + R_o + r_d,   x_{p,i+1} = x_p + ts J_p(theta_k) (u_0 + ... + u_i),

where O_{m,i} is a convex set the obstacle occupies at stage i (its centre, or a segment). H(x_{i+1}) is replaced by
its tangent at the reference prediction x_ref (the previous plan shifted, `Linearisation.u_reference`),
    H(x_{i+1}) >= n^T (x_{i+1} - y_{i+1}) - r_safe,   y the point of O nearest to x_ref,i+1, n the unit vector
    from y to x_ref,i+1 (the gradient of the distance),
a lower bound of the convex distance, so the rows stay conservative; H(x_i) for i >= 1 is evaluated on the
reference (docs/DECISIONS.md, "The bilinear term: one linearised QP a step"). A point on O itself takes a normal
across the segment (+z, or +x for a vertical one), any of which bounds the distance from below.

A barrier supplies only O: the segment [start_i, start_i + axis] at every stage, for the predicted centres o_i
(`predict_positions`). On the body (MPCConfig.robot_model = "body") the barrier "points" are the link capsules
(fasm.body): H = dist(axis segment of the capsule, O) - r_safe - r_capsule, linearised at the pair of closest points of
the two segments on the reference prediction, the link's point moving with the Jacobian of that point
(kernels.fill_body_rows). The distance between a segment moving with the joints and O is not convex in u, so this
tangent is a first-order model, exact at the reference, and the rows are written anew from the new closest points
at every step. The rows are written by one compiled kernel (kernels.fill_cbf_rows):
    C[row, :6N] @ u + C[row, gamma[m, p]] * gamma[m, p] >= lower[row],   row = (m P + p) N + i,
    C[row, gamma] = H(x_i),  lower = r_safe + H(x_i) - n^T (x_p - y_{i+1}).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np

from fasm.controller import kernels
from fasm.controller.layout import ProblemLayout
from fasm.controller_config import N_JOINTS, MPCConfig
from fasm.obstacle import ObstacleEstimate, segment_distance
from fasm.robot import Kinematics

_NO_AXIS = np.zeros(3)


class BarrierRows(NamedTuple):
    """Where a barrier writes one obstacle slot's rows: views into the QP's arrays."""

    C: np.ndarray  # (P N, n): the slot's rows of C
    lower: np.ndarray  # (P N,): their lower bounds
    H_now: np.ndarray  # (1, P): H of every point now [m]
    path_rows: np.ndarray  # (P N,): the least-violation fallback's slack of each row, 1.0 a path's, 0.0 else
    gamma_column0: int  # the column of gamma[m, 0]


class Barrier(Protocol):
    """One obstacle shape's barrier: the segment it keeps every barrier point clear of, at every stage."""

    def segment(self, estimate: ObstacleEstimate, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(start (N+1, 3), axis (3,)) [m]: O_i = [start_i, start_i + axis] for the predicted centres (N+1, 3)."""
        ...

    def write(self, ts_s: float, kin: Kinematics, u_reference: np.ndarray, estimate: ObstacleEstimate,
              centres: np.ndarray, r_safe_m: float, n_u: int, rows: BarrierRows) -> None:
        """The slot's rows (the module's condition) into `rows`."""
        ...


@dataclass(frozen=True)
class SegmentBarrier:
    """The base of the barriers: the module's rows for the segment that `segment` gives.

    `sphere_inside`: a point already inside the margin of the sphere at the segment's start keeps the sphere's
    rows. `path_slack`: the fallback's slack of a segment row (1.0 the cheaper one of an obstacle's path, 0.0 the
    obstacle's own)."""

    sphere_inside = True
    path_slack = 0.0
    on_body: bool = field(default=False, kw_only=True)  # the link capsules' rows, not the points'

    def segment(self, estimate: ObstacleEstimate, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The sphere's centres and no axis."""
        return centres, _NO_AXIS

    def write(self, ts_s: float, kin: Kinematics, u_reference: np.ndarray, estimate: ObstacleEstimate,
              centres: np.ndarray, r_safe_m: float, n_u: int, rows: BarrierRows) -> None:
        """The slot's rows into `rows` (kernels.fill_cbf_rows for one obstacle)."""
        start, axis = self.segment(estimate, centres)
        if self.on_body:
            kernels.fill_body_rows(ts_s, kin.segments_W, kin.J_segments, kin.capsule_radii_m, u_reference, start[None],
                                   axis[None], np.array([r_safe_m]), n_u, rows.gamma_column0, rows.C, rows.lower,
                                   rows.H_now, rows.path_rows, self.sphere_inside, self.path_slack)
            return
        kernels.fill_cbf_rows(ts_s, kin.points_W, kin.J_points, u_reference, start[None], axis[None],
                              np.array([r_safe_m]), n_u, rows.gamma_column0, rows.C, rows.lower, rows.H_now,
                              rows.path_rows, self.sphere_inside, self.path_slack)

    def h(self, points_W: np.ndarray, estimate: ObstacleEstimate, centre_W: np.ndarray, r_safe_m: float) -> np.ndarray:
        """H (...) [m] of points (..., 3) with the obstacle's centre at `centre_W` (no sphere kept inside)."""
        start, axis = self.segment(estimate, np.asarray(centre_W, dtype=float)[None])
        return segment_distance(points_W, start[0], start[0] + axis) - r_safe_m


@dataclass(frozen=True)
class SphereBarrier(SegmentBarrier):
    """The paper's barrier: H = ||x - o_i|| - r_safe, the distance to the predicted centre."""


@dataclass(frozen=True)
class PathBarrier(SegmentBarrier):
    """The obstacle's path (MPCConfig.obstacle_lookahead_s = T > 0): H is the distance to the segment
    [o_i, o_i + T v] the centre covers in T at its estimated velocity v, so a point in its way moves out of its path
    rather than back along it. A point already inside the sphere's margin keeps the sphere's rows: it gets away from
    the obstacle first. Its rows take the fallback's cheaper slack."""

    lookahead_s: float
    path_slack = 1.0

    def segment(self, estimate: ObstacleEstimate, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The predicted centres and the velocity times the lookahead."""
        return centres, self.lookahead_s * estimate.velocity_W


@dataclass(frozen=True)
class CapsuleBarrier(SegmentBarrier):
    """A capsule obstacle: the segment [o_i - a, o_i + a] of constant half-axis a (ObstacleEstimate.half_axis_W)
    with radius R_o, H = dist(x, segment) - (d_min + R_o + r_d). A point on the axis takes a normal across it; a
    zero half-axis is a sphere.

    With obstacle_lookahead_s the capsule keeps this barrier: the set it sweeps is the Minkowski sum of two
    segments (a parallelogram), not a segment, and the capsule's own rows already bound its whole length."""

    sphere_inside = False

    def segment(self, estimate: ObstacleEstimate, centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The centres less the half-axis, and twice the half-axis."""
        a = np.asarray(estimate.half_axis_W, dtype=float)
        return centres - a, 2.0 * a


def cbf_rows(
    config: MPCConfig,
    kin: Kinematics,
    u_reference: np.ndarray,
    obstacle_centres: np.ndarray,
    r_safe_m: np.ndarray,
    sweep_m: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rows of spheres (or, with `sweep_m` (M, 3), of their paths: PathBarrier) as new arrays.

    Returns (C_u (M P N, 6N), c_gamma (M, P, N), lower (M, P, N), H_now (M, P)) such that the row of (m, p, i) reads
        C_u[row] @ u + c_gamma[m, p, i] * gamma[m, p] >= lower[m, p, i],
    for `u_reference` (N, 6) and the predicted centres `obstacle_centres` (M, N+1, 3).
    """
    N = config.horizon
    M, P = obstacle_centres.shape[0], kin.points_W.shape[0]
    n_u = N_JOINTS * N
    C = np.zeros((M * P * N, n_u + M * P))
    lower = np.empty(M * P * N)
    H_now = np.empty((M, P))
    sweep = np.zeros((M, 3)) if sweep_m is None else np.ascontiguousarray(sweep_m, dtype=float)
    kernels.fill_cbf_rows(config.ts_s, kin.points_W, kin.J_points, np.ascontiguousarray(u_reference, dtype=float),
                          np.ascontiguousarray(obstacle_centres, dtype=float), sweep, np.asarray(r_safe_m, dtype=float),
                          n_u, n_u, C, lower, H_now, np.empty(M * P * N), True, 1.0)
    rows = np.arange(M * P * N)
    c_gamma = C[rows, n_u + rows // N].reshape(M, P, N)
    return C[:, :n_u], c_gamma, lower.reshape(M, P, N), H_now


def slot_rows(layout: ProblemLayout, slot: int, C: np.ndarray, lower: np.ndarray, H_now: np.ndarray,
              path_rows: np.ndarray) -> BarrierRows:
    """The views of obstacle slot `slot`'s rows."""
    r0 = slot * layout.rows_per_slot
    r1 = r0 + layout.rows_per_slot
    return BarrierRows(C[r0:r1], lower[r0:r1], H_now[slot : slot + 1], path_rows[r0:r1],
                       layout.n_u + slot * layout.n_points)
