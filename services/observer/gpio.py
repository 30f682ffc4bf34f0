"""Generalised proportional-integral observer (GPIO) of order m (paper, eq. `gpio2`); its error bound is
:mod:`fasm.gpio_bound`.

    xi_{i,k+1} = xi_{i,k} + ts (xi_{i+1,k} + alpha_i (o_k - xi_{1,k})),   xi_{m+1} := 0
"""

from __future__ import annotations

import numpy as np

from fasm.errors import ObserverError
from fasm.gpio_bound import GpioGains, gpio_bound
from fasm.obstacle import ObstacleEstimate

RESTART_STEPS = 25  # a gap (or a step back in time) of more than this many samples restarts the observer


def gpio_step(xi: np.ndarray, o_meas: np.ndarray, alpha: np.ndarray, ts_s: float) -> np.ndarray:
    """One observer update: xi_k (m x 3) and the measurement o_k [m] give xi_{k+1}, the estimate of D_{k+1}."""
    innovation = o_meas - xi[0]
    nxt = np.zeros_like(xi)
    nxt[:-1] = xi[1:]
    return xi + ts_s * (nxt + alpha[:, None] * innovation[None, :])


class GpioObserver:
    """Estimates one obstacle's position, velocity and higher differences from position measurements.

    The GPIO estimates the centre. A capsule's half-axis (`half_axis_W`, constant: the capsule translates) is
    carried to the estimates as it was measured.

    Started from the first two measurements (position and their difference as velocity): an observer started at
    zero velocity breaks the bound's assumption ||E_0|| <= delta for a moving obstacle (docs/DECISIONS.md, "The observer's start").
    `start_at_rest` starts from the first measurement alone at zero velocity instead: with sensor noise sigma per axis
    the two-sample velocity errs by about sqrt(2) sigma / ts (0.23 m/s for 4 mm at 40 Hz), more than a slow obstacle's
    speed, and the GPIO carries that into centimetres of position error for the first half second (docs/SAFETY.md).
    """

    def __init__(self, obstacle_id: int, radius_m: float, gains: GpioGains, use_margin: bool = True,
                 start_at_rest: bool = False, half_axis_W: np.ndarray | None = None) -> None:
        self.start_at_rest = bool(start_at_rest)
        self.half_axis_W = None if half_axis_W is None else np.array(half_axis_W, dtype=float)
        self.obstacle_id = obstacle_id
        self.radius_m = radius_m
        self.gains = gains
        self.bound = gpio_bound(gains)
        self.r_d_m = self.bound.r_d_m if use_margin else 0.0
        self._alpha = np.asarray(gains.alpha, dtype=float)
        self._xi: np.ndarray | None = None
        self._first: tuple[float, np.ndarray] | None = None
        self._t_last: float | None = None
        self.t_valid_s: float | None = None

    def update(self, t_meas_s: float, o_meas_W: np.ndarray) -> ObstacleEstimate | None:
        """Consume the measurement taken at `t_meas_s`; return the estimate for t_meas + ts (None until started).

        A measurement that is not a finite 3-vector, or not newer than the last one, raises ObserverError and
        leaves the observer as it was."""
        o = np.asarray(o_meas_W, dtype=float)
        if o.shape != (3,) or not np.isfinite(o).all() or not np.isfinite(t_meas_s):
            raise ObserverError(f"obstacle {self.obstacle_id}: measurement {o_meas_W!r} at t={t_meas_s} s is not a finite 3-vector [m]")
        ts = self.gains.ts_s
        if self._t_last is not None and t_meas_s < self._t_last - RESTART_STEPS * ts:
            self.reset()  # the source's clock went back far: a new run, not a late sample
        if self._t_last is not None and t_meas_s <= self._t_last:
            raise ObserverError(
                f"obstacle {self.obstacle_id}: measurement at t={t_meas_s} s is not newer than the last one at t={self._t_last} s"
            )
        if self._xi is not None and self._t_last is not None:
            missing = int(round((t_meas_s - self._t_last) / ts)) - 1
            if missing > RESTART_STEPS:
                self.reset()  # silent too long to bridge: start again from this measurement
            else:
                for _ in range(max(missing, 0)):  # lost samples: advance the model without a correction
                    self._xi = self._xi + ts * np.vstack([self._xi[1:], np.zeros((1, 3))])
        self._t_last = t_meas_s
        if self._xi is None:
            if self._first is None and not self.start_at_rest:
                self._first = (t_meas_s, o)
                return None
            xi = np.zeros((self.gains.order, 3))
            xi[0] = o
            if self.gains.order > 1 and self._first is not None:
                t0, o0 = self._first
                xi[1] = (o - o0) / (t_meas_s - t0)
            self._xi = xi
        self._xi = gpio_step(self._xi, o, self._alpha, ts)
        self.t_valid_s = t_meas_s + ts
        return self.estimate()

    def reset(self) -> None:
        """Forget the obstacle: the next two measurements (one when starting at rest) start the observer again."""
        self._xi = None
        self._first = None
        self._t_last = None
        self.t_valid_s = None

    def estimate(self) -> ObstacleEstimate | None:
        if self._xi is None or self.t_valid_s is None:
            return None
        return ObstacleEstimate(self.obstacle_id, self.t_valid_s, self._xi.copy(), self.gains.ts_s, self.radius_m, self.r_d_m,
                                self.half_axis_W)
