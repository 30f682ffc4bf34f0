"""A kinematic joint-velocity plant: the command acts after a delay, the joints follow it with a first-order lag
and an acceleration cap, and the angles integrate the joint velocities (docs/DECISIONS.md, "A plant with delay and lag")."""

from __future__ import annotations

from collections import deque

import numpy as np

from fasm.scenario import PlantSettings


class KinematicPlant:
    """theta' = qd,  qd' = clip((u(t - delay) - qd) / lag, +-a_max); lag = 0 and no cap give qd = u(t - delay)."""

    def __init__(self, settings: PlantSettings, q0_rad: np.ndarray) -> None:
        self.settings = settings
        self.q = np.asarray(q0_rad, dtype=float).copy()
        self.qd = np.zeros_like(self.q)
        self._n_substeps = 0  # time is counted in whole substeps, so it does not drift over long runs
        self._pending: deque[tuple[float, np.ndarray]] = deque()
        self._active = np.zeros_like(self.q)

    def command(self, t_s: float, u_rad_s: np.ndarray) -> None:
        """A joint-velocity command [rad/s] issued at t_s; it takes effect at t_s + delay."""
        self._pending.append((t_s + self.settings.delay_s, np.asarray(u_rad_s, dtype=float).copy()))

    @property
    def t_s(self) -> float:
        return self._n_substeps * self.settings.substep_s

    def substep(self) -> None:
        """Advance by one substep. Without lag or cap the velocity steps to the command and the angles integrate it
        exactly (the ideal plant theta_{k+1} = theta_k + ts u_k); otherwise the velocity is continuous and the
        trapezoid rule integrates its ramps exactly."""
        s = self.settings
        dt = s.substep_s
        while self._pending and self._pending[0][0] <= self.t_s + 0.5 * dt:
            self._active = self._pending.popleft()[1]
        if s.lag_s == 0 and s.accel_limit_rad_s2 is None:
            self.qd = self._active.copy()
            self.q = self.q + dt * self.qd
        else:
            qdd = (self._active - self.qd) / max(s.lag_s, dt)
            if s.accel_limit_rad_s2 is not None:
                qdd = np.clip(qdd, -s.accel_limit_rad_s2, s.accel_limit_rad_s2)
            qd_next = self.qd + dt * qdd
            self.q = self.q + 0.5 * dt * (self.qd + qd_next)
            self.qd = qd_next
        self._n_substeps += 1
