"""The joint-velocity plant every simulation drives: a command acts after a delay, the joints follow it with a
first-order lag under a speedj-like acceleration cap, and a watchdog brakes when commands stop (numpy; the substep
compiled by numba).

The closed loop of the evaluation (`fasm.evaluation.experiment`), the escape oracle's replay and the MuJoCo sim
(`fasm.sim.mujoco_plant`, which adds only geometry and distances) all move the joints with this one model, so a
scenario's [plant] means the same everywhere. Per substep dt, with the target v* the command that has reached the
robot (u issued at t acts from the substep starting within dt/2 of t + delay), each |v*_i| clamped to the joint
speed limit:

    a  = (v* - qd) / max(lag, dt)                   the first-order lag (lag = 0: reach v* within one substep)
    a *= min(1, a_max / max_i |a_i|)                the cap on the leading axis: qd moves along a straight line
    qd' = qd + dt a,   q' = q + dt (qd + qd') / 2   the trapezoid rule, exact for these ramps

With no lag and no cap the velocity steps to v* and q' = q + dt v* (the ideal plant q_{k+1} = q_k + ts u_k). The
watchdog: with no command yet, or `command_timeout_s` past the active command's due time t + delay, or after `hold()`,
the target is zero, approached at `brake_decel_rad_s2` on the leading axis without the lag (the robot's own
speedStop ramp, not the tracking of a streamed command); a fresh command lifts it. A command stamped further back
than the timeout is already stale: it does not release the arm.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numba import njit

from fasm.errors import ConfigError
from fasm.scenario import PlantSettings

VELOCITY_LIMIT_RAD_S = 3.15  # |u| cap of a UR5 joint (the URDF's limit of the three big joints)
# Braking when commands go stale: 10 rad/s^2 is ur_rtde's speedStop default; it stops 0.6 rad/s in 60 ms and the
# velocity limit 3.15 rad/s in 315 ms.
DEFAULT_BRAKE_DECEL_RAD_S2 = 10.0


def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0.0:
        raise ConfigError(f"{name} must be a positive finite number, got {value!r}")
    return value


@njit(cache=True, nogil=True)
def _capped_substep(q: np.ndarray, qd: np.ndarray, target: np.ndarray, lag_s: float, accel_rad_s2: float,
                    dt_s: float) -> None:
    """One substep of the module docstring's equations, in place: the lag's acceleration towards `target`, scaled
    down as a whole so that its leading axis stays within `accel_rad_s2` (negative: no cap), then the trapezoid rule."""
    tau = max(lag_s, dt_s)
    accel = (target - qd) / tau
    if accel_rad_s2 >= 0.0 and accel.size:
        lead = np.max(np.abs(accel))
        if lead > accel_rad_s2:
            accel = accel * (accel_rad_s2 / lead)
    qd_next = qd + dt_s * accel
    q += 0.5 * dt_s * (qd + qd_next)
    qd[:] = qd_next


class JointVelocityPlant:
    """The arm's joints under joint-velocity commands (the module docstring gives the model); time counts whole
    substeps, so it does not drift over long runs."""

    def __init__(self, settings: PlantSettings, q0_rad: np.ndarray, *, command_timeout_s: float | None = None,
                 brake_decel_rad_s2: float = DEFAULT_BRAKE_DECEL_RAD_S2,
                 velocity_limit_rad_s: float | None = VELOCITY_LIMIT_RAD_S) -> None:
        q0 = np.asarray(q0_rad, dtype=float)
        if q0.ndim != 1 or not np.all(np.isfinite(q0)):
            raise ConfigError(f"q0_rad must be finite joint angles [rad], got {q0_rad!r}")
        self.settings = settings
        self.command_timeout_s = None if command_timeout_s is None else _check_positive("command_timeout_s", command_timeout_s)
        self.brake_decel_rad_s2 = _check_positive("brake_decel_rad_s2", brake_decel_rad_s2)
        self.velocity_limit_rad_s = (None if velocity_limit_rad_s is None
                                     else _check_positive("velocity_limit_rad_s", velocity_limit_rad_s))
        self._n_substeps = 0
        self._q = q0.copy()
        self._qd = np.zeros_like(q0)
        self._pending: deque[tuple[float, np.ndarray]] = deque()  # (plant time it acts, target) in issue order
        self._target = np.zeros_like(q0)
        self._t_issued_s: float | None = None  # the newest accepted command's issue time
        self._t_active_s: float | None = None  # when the active command was due (t + delay); None: none (braking)
        # The compiled substep is loaded (or compiled) here, not in a realtime loop's first substep.
        _capped_substep(np.zeros_like(q0), np.zeros_like(q0), np.zeros_like(q0), 0.0, -1.0, self.settings.substep_s)

    @property
    def t_s(self) -> float:
        """Plant time [s]."""
        return self._n_substeps * self.settings.substep_s

    @property
    def q(self) -> np.ndarray:
        """Joint angles [rad] (a copy)."""
        return self._q.copy()

    @property
    def qd(self) -> np.ndarray:
        """Joint velocities [rad/s] (a copy)."""
        return self._qd.copy()

    @property
    def braking(self) -> bool:
        """True while the watchdog holds the arm: no command active yet, the active one due longer ago than the timeout,
        or `hold()` since the last command."""
        if self._t_active_s is None:
            return True
        return self.command_timeout_s is not None and self.t_s - self._t_active_s > self.command_timeout_s + 1e-9

    def command(self, t_s: float, u_rad_s: np.ndarray) -> bool:
        """A target joint velocity [rad/s] issued at plant time t_s [s]: it acts from t_s + delay, each |u_i|
        clamped to the speed limit (None: none). A command issued before the newest accepted one is ignored (False)."""
        u = np.asarray(u_rad_s, dtype=float)
        if u.shape != self._q.shape or not np.all(np.isfinite(u)):
            raise ConfigError(f"u_rad_s must be {len(self._q)} finite joint velocities [rad/s], got {u_rad_s!r}")
        t = float(t_s)
        if not np.isfinite(t):
            raise ConfigError(f"t_s must be a finite time [s], got {t_s!r}")
        if self._t_issued_s is not None and t < self._t_issued_s:
            return False
        self._t_issued_s = t
        v_max = self.velocity_limit_rad_s
        self._pending.append((t + self.settings.delay_s, u.copy() if v_max is None else np.clip(u, -v_max, v_max)))
        return True

    def hold(self) -> None:
        """Brake to rest now and drop the commands still on their way (the controller is gone); a fresh command
        lifts it."""
        self._pending.clear()
        self._t_active_s = None

    def reset(self, q_rad: np.ndarray) -> None:
        """Place the arm at rest at q_rad [rad] and forget every command (the watchdog holds it); time goes on."""
        q = np.asarray(q_rad, dtype=float)
        if q.shape != self._q.shape or not np.all(np.isfinite(q)):
            raise ConfigError(f"q_rad must be {len(self._q)} finite joint angles [rad], got {q_rad!r}")
        self._q, self._qd, self._target = q.copy(), np.zeros_like(q), np.zeros_like(q)
        self._pending.clear()
        self._t_issued_s = self._t_active_s = None

    def substep(self) -> None:
        """Advance by one substep (the module docstring's equations)."""
        s = self.settings
        dt = s.substep_s
        while self._pending and self._pending[0][0] <= self.t_s + 0.5 * dt:
            self._t_active_s, self._target = self._pending.popleft()
        if self.braking:
            _capped_substep(self._q, self._qd, np.zeros_like(self._qd), 0.0, self.brake_decel_rad_s2, dt)
        elif s.lag_s == 0 and s.accel_limit_rad_s2 is None:
            self._qd = self._target.copy()
            self._q = self._q + dt * self._qd
        else:
            cap = -1.0 if s.accel_limit_rad_s2 is None else s.accel_limit_rad_s2
            _capped_substep(self._q, self._qd, self._target, s.lag_s, cap, dt)
        self._n_substeps += 1
