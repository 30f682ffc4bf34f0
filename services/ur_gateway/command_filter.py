"""The command filter: a requested joint-velocity command in, one that may reach ``speedJ`` (or a counted refusal)
out. Refused: the wrong shape, not finite, no robot state, the link down, or the robot not in safety mode 1
(normal), robot mode 7 (running) and runtime state 2 (playing). Fast commands are scaled down to the limits."""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence

import numpy as np

from fasm.command_policy import speed_refusal
from fasm.errors import ConfigError
from fasm.ur_gateway.robot import HARD_SPEED_LIMIT_RAD_S, N_JOINTS, RobotState

log = logging.getLogger("fasm.ur_gateway")

DEFAULT_MAX_SPEED_RAD_S = 1.0  # the filter's cap; the MPC's own |u| <= 0.6 rad/s passes untouched


class SafeCommandFilter:
    """Joint-velocity commands in, commands fit for ``speedJ`` (or None) out; every refusal is counted by reason.

    ``require_playing=False`` drops the runtime-state condition (for a dry run, where no control script runs).
    ``mode="scale"`` (the default) divides the whole vector by the largest ratio |qd_i| / limit_i, so the command
    keeps its direction: a command that satisfies the controller's CBF constraints (affine in qd, satisfied by
    qd = 0 while the barrier is non-negative) still satisfies them after scaling. ``mode="clip"`` clips each joint.
    """

    REASONS = ("shape", "non_finite", "no_state", "disconnected", "safety_mode", "robot_mode", "runtime_state")

    def __init__(self, max_speed_rad_s: float | Sequence[float] = DEFAULT_MAX_SPEED_RAD_S, mode: str = "scale",
                 n_joints: int = N_JOINTS, require_playing: bool = True) -> None:
        limits = np.broadcast_to(np.asarray(max_speed_rad_s, dtype=float), (n_joints,)).copy() \
            if np.ndim(max_speed_rad_s) == 0 else np.asarray(max_speed_rad_s, dtype=float)
        if limits.shape != (n_joints,) or not np.all(np.isfinite(limits)) or np.any(limits <= 0):
            raise ConfigError(f"max_speed_rad_s {max_speed_rad_s!r}: expected a positive finite number or "
                              f"{n_joints} of them [rad/s]")
        if np.any(limits > HARD_SPEED_LIMIT_RAD_S):
            raise ConfigError(f"max_speed_rad_s {max_speed_rad_s!r}: above the UR5's {HARD_SPEED_LIMIT_RAD_S} rad/s")
        if mode not in ("scale", "clip"):
            raise ConfigError(f"mode {mode!r}: expected 'scale' or 'clip'")
        self.limits_rad_s = limits
        self.limits_rad_s.setflags(write=False)
        self.mode = mode
        self.n_joints = n_joints
        self.require_playing = require_playing  # False for a dry run: no control script plays then
        self.rejected: Counter[str] = Counter()
        self.passed = 0
        self.limited = 0
        self.last_reason: str | None = None
        self.last_message = ""

    def _refuse(self, reason: str, message: str) -> None:
        self.rejected[reason] += 1
        if reason != self.last_reason:  # log each change of reason once, not every cycle
            log.warning("command refused: %s", message)
        self.last_reason = reason
        self.last_message = message

    def filter(self, qd_rad_s, state: RobotState | None) -> np.ndarray | None:
        """The command to send, limited, or None (refused: see ``last_reason`` / ``rejected``)."""
        refused = speed_refusal(qd_rad_s, math.inf, self.n_joints, "no cap")
        if refused is not None:
            self._refuse(refused.reason, refused.message)
            return None
        qd = np.asarray(qd_rad_s, dtype=float)
        if state is None:
            self._refuse("no_state", "no robot state yet: motion needs a known safety and robot mode")
            return None
        reason = state.motion_refusal(self.require_playing)
        if reason is not None:
            self._refuse(reason, f"robot not ready for motion ({state.describe()}); expected safety mode 1 "
                         "(normal), robot mode 7 (running), runtime state 2 (playing)")
            return None
        ratio = float(np.max(np.abs(qd) / self.limits_rad_s))
        if ratio > 1.0:
            self.limited += 1
            qd = qd / ratio if self.mode == "scale" else np.clip(qd, -self.limits_rad_s, self.limits_rad_s)
        self.passed += 1
        if self.last_reason is not None:
            log.info("commands accepted again (after %s)", self.last_reason)
        self.last_reason = None
        return qd

    def counts(self) -> dict[str, int]:
        return {"passed": self.passed, "limited": self.limited, **{r: self.rejected.get(r, 0) for r in self.REASONS}}
