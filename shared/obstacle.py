"""Obstacle estimates, their prediction with the GPIO's internal model D_{k+1} = A D_k (paper, eq. `gpio2`), and
the distance to an obstacle's shape.

An estimate holds D = [o, l_1, ..., l_{m-1}] (m x 3): position [m] and its higher-order differences, where l_1 is
the velocity [m/s] and each l_i advances l_{i-1} by ts * l_i per observer step of `ts_s` seconds.

Shapes: a sphere of radius R_o around o, or a capsule, the points within R_o of the segment [o - a, o + a] (a the
half-axis in W, constant: the capsule translates and does not turn).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ObstacleEstimate:
    """The observer's estimate of one obstacle, valid at time `t_s` [s]: a sphere, or with `half_axis_W` a capsule."""

    obstacle_id: int
    t_s: float
    D: np.ndarray  # (m, 3), world frame W
    ts_s: float  # the observer's sampling period [s]
    radius_m: float  # R_o
    r_d_m: float  # tolerance distance for the estimation error (paper, eq. `r_safe`)
    half_axis_W: np.ndarray | None = None  # (3,) [m]: a capsule's half-axis a; None for a sphere

    @property
    def shape(self) -> str:
        """"sphere" or "capsule"."""
        return "sphere" if self.half_axis_W is None else "capsule"

    @property
    def position_W(self) -> np.ndarray:
        return self.D[0]

    @property
    def velocity_W(self) -> np.ndarray:
        return self.D[1] if len(self.D) > 1 else np.zeros(3)


def predict_positions(estimate: ObstacleEstimate, times_s: np.ndarray) -> np.ndarray:
    """Predicted obstacle centres (len(times_s), 3) [m] at absolute times, o(t) = C A^n D with n = (t - t_est) / ts.

    A^n = sum_j binom(n, j) ts^j S^j (S the shift), extended to real n by the generalised binomial coefficient,
    which equals the paper's matrix power at whole steps.
    """
    m = len(estimate.D)
    n = (np.asarray(times_s, dtype=float) - estimate.t_s) / estimate.ts_s
    B = np.empty((len(n), m))
    B[:, 0] = 1.0
    for j in range(1, m):  # binom(n, j) ts^j = binom(n, j-1) ts^(j-1) * (n - j + 1) ts / j
        B[:, j] = B[:, j - 1] * (n - (j - 1)) * (estimate.ts_s / j)
    return B @ estimate.D


def segment_distance(points_W: np.ndarray, start_W: np.ndarray, end_W: np.ndarray) -> np.ndarray:
    """Distances (...) [m] of points (..., 3) to the segments [start, end] (..., 3), broadcast against each other
    (a point where start == end)."""
    p = np.asarray(points_W, dtype=float)
    a = np.asarray(start_W, dtype=float)
    axis = np.asarray(end_W, dtype=float) - a
    length2 = np.sum(axis * axis, axis=-1)
    long = length2 > 1e-12
    along = np.where(long, np.clip(np.sum((p - a) * axis, axis=-1) / np.where(long, length2, 1.0), 0.0, 1.0), 0.0)
    return np.linalg.norm(p - (a + along[..., None] * axis), axis=-1)


def segment_distance_gradient(point_W: np.ndarray, start_W: np.ndarray, end_W: np.ndarray) -> np.ndarray:
    """The gradient (3,) of segment_distance with respect to the point: the unit vector from the segment's nearest
    point to it. On the segment itself, where the distance has no gradient, a unit vector across the segment (+z
    with its part along the segment removed, or +x for a vertical segment; +z for a zero-length one)."""
    p = np.asarray(point_W, dtype=float)
    a = np.asarray(start_W, dtype=float)
    axis = np.asarray(end_W, dtype=float) - a
    length2 = float(axis @ axis)
    along = 0.0 if length2 <= 1e-12 else float(np.clip((p - a) @ axis / length2, 0.0, 1.0))
    diff = p - (a + along * axis)
    d = float(np.linalg.norm(diff))
    if d > 1e-9:
        return diff / d
    if length2 <= 1e-12:
        return np.array([0.0, 0.0, 1.0])
    across = np.array([0.0, 0.0, 1.0]) - (axis[2] / length2) * axis
    if across @ across <= 1e-6:  # a vertical segment: +x, which is then across it
        across = np.array([1.0, 0.0, 0.0]) - (axis[0] / length2) * axis
    return across / np.linalg.norm(across)


def obstacle_distance(points_W: np.ndarray, centre_W: np.ndarray, half_axis_W: np.ndarray | None) -> np.ndarray:
    """Distances (...) [m] of points (..., 3) to an obstacle's axis: its centre (a sphere, `half_axis_W` None) or
    the segment [centre - a, centre + a] (a capsule); the surface lies the radius further in."""
    centre = np.asarray(centre_W, dtype=float)
    if half_axis_W is None:
        return np.linalg.norm(np.asarray(points_W, dtype=float) - centre, axis=-1)
    a = np.asarray(half_axis_W, dtype=float)
    return segment_distance(points_W, centre - a, centre + a)
