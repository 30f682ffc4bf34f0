"""Obstacle estimates and their prediction with the GPIO's internal model D_{k+1} = A D_k (paper, eq. `gpio2`).

An estimate holds D = [o, l_1, ..., l_{m-1}] (m x 3): position [m] and its higher-order differences, where l_1 is
the velocity [m/s] and each l_i advances l_{i-1} by ts * l_i per observer step of `ts_s` seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ObstacleEstimate:
    """The observer's estimate of one spherical obstacle, valid at time `t_s` [s]."""

    obstacle_id: int
    t_s: float
    D: np.ndarray  # (m, 3), world frame W
    ts_s: float  # the observer's sampling period [s]
    radius_m: float  # R_o
    r_d_m: float  # tolerance distance for the estimation error (paper, eq. `r_safe`)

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
