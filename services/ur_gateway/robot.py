"""The robot as the gateway sees it: one state snapshot, the UR5's joint count and hard limits, the command filter
every command passes first, the check every sender of speedJ applies last, and the core's logger."""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fasm.command_policy import speed_refusal
from fasm.errors import ConfigError
from fasm.ur_protocol import (
    ROBOT_MODE_NAMES, ROBOT_MODE_RUNNING, RUNTIME_PLAYING, RUNTIME_STATE_NAMES, SAFETY_MODE_NAMES,
    SAFETY_MODE_NORMAL, describe,
)

N_JOINTS = 6
HARD_SPEED_LIMIT_RAD_S = 3.15  # no link ever sends more than this, whatever the filter is configured to
MAX_ACCELERATION_RAD_S2 = 40.0  # the largest speedJ acceleration a link sends
DEFAULT_STOP_DECELERATION_RAD_S2 = 10.0  # ur_rtde's speedStop default
DEFAULT_MAX_SPEED_RAD_S = 1.0  # the filter's cap; the MPC's own |u| <= 0.6 rad/s passes untouched
# Below this the robot moves slower than speedJ asks (the pendant's speed slider, or a safety limit scaling the
# motion): the controller's plan, an evasion included, assumes the commanded velocity.
SPEED_SCALING_MIN = 0.99
HOUSEKEEPING_S = 0.01  # a full state read (and the link process's heartbeat) at least this often without a sample

CORE_LOGGER = "fasm.ur_gateway"  # every module of the gateway logs here; the gateway quiets it to errors
log = logging.getLogger(CORE_LOGGER)


@dataclass(frozen=True)
class RobotState:
    """One snapshot of the robot, as RTDEReceive reports it (SI units, joint order of the UR5)."""

    timestamp_s: float  # the controller's clock: seconds since it started
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    safety_mode: int
    robot_mode: int
    runtime_state: int
    speed_scaling: float = 1.0  # the speed slider times the trajectory limiter's scaling (ur_rtde's combined one)
    connected: bool = True

    def motion_refusal(self, require_playing: bool = True) -> str | None:
        """Why the robot must not be commanded to move now (a reason key), or None when it may; without
        `require_playing` (a dry run: no control script plays) the runtime state does not matter."""
        if not self.connected:
            return "disconnected"
        if self.safety_mode != SAFETY_MODE_NORMAL:
            return "safety_mode"
        if self.robot_mode != ROBOT_MODE_RUNNING:
            return "robot_mode"
        if require_playing and self.runtime_state != RUNTIME_PLAYING:
            return "runtime_state"
        if require_playing and self.speed_scaling < SPEED_SCALING_MIN:
            return "speed_scaling"
        return None

    def describe(self) -> str:
        return (f"safety mode {self.safety_mode} ({describe(SAFETY_MODE_NAMES, self.safety_mode)}), robot mode "
                f"{self.robot_mode} ({describe(ROBOT_MODE_NAMES, self.robot_mode)}), runtime state "
                f"{self.runtime_state} ({describe(RUNTIME_STATE_NAMES, self.runtime_state)})"
                + (f", speed scaling {100 * self.speed_scaling:.0f} %" if self.speed_scaling < SPEED_SCALING_MIN
                   else "")
                + ("" if self.connected else ", link down"))


class SafeCommandFilter:
    """Joint-velocity commands in, commands fit for ``speedJ`` (or None) out; every refusal is counted by reason.

    Refused: not N_JOINTS finite numbers, no robot state, the link down, the robot not in safety mode 1 (normal),
    robot mode 7 (running), runtime state 2 (playing) and speed scaling at 100 % (the last two not in a dry run,
    ``require_playing=False``, where no control script runs). A fast command is divided by its largest ratio
    |qd_i| / limit_i, so it keeps its direction: a command that satisfies the controller's CBF constraints (affine in
    qd, satisfied by qd = 0 while the barrier is non-negative) still satisfies them after scaling."""

    REASONS = ("shape", "non_finite", "no_state", "disconnected", "safety_mode", "robot_mode", "runtime_state",
               "speed_scaling")

    def __init__(self, max_speed_rad_s: float | Sequence[float] = DEFAULT_MAX_SPEED_RAD_S,
                 require_playing: bool = True) -> None:
        limits = np.array(max_speed_rad_s, dtype=float) * np.ones(N_JOINTS if np.ndim(max_speed_rad_s) == 0 else 1)
        if limits.shape != (N_JOINTS,) or not np.all(np.isfinite(limits)) or np.any(limits <= 0):
            raise ConfigError(f"max_speed_rad_s {max_speed_rad_s!r}: expected a positive finite number or "
                              f"{N_JOINTS} of them [rad/s]")
        if np.any(limits > HARD_SPEED_LIMIT_RAD_S):
            raise ConfigError(f"max_speed_rad_s {max_speed_rad_s!r}: above the UR5's {HARD_SPEED_LIMIT_RAD_S} rad/s")
        self.limits_rad_s, self.require_playing = limits, require_playing
        self.limits_rad_s.setflags(write=False)
        self.rejected: Counter[str] = Counter()
        self.passed = self.limited = 0
        self.last_reason: str | None = None
        self.last_message = ""

    def _refuse(self, reason: str, message: str) -> None:
        self.rejected[reason] += 1
        self.last_reason, self.last_message = reason, message

    def filter(self, qd_rad_s, state: RobotState | None) -> np.ndarray | None:
        """The command to send, limited, or None (refused: see ``last_reason`` / ``rejected``)."""
        refused = speed_refusal(qd_rad_s, math.inf, N_JOINTS, "no cap")
        if refused is not None:
            self._refuse(refused.reason, refused.message)
            return None
        if state is None:
            self._refuse("no_state", "no robot state yet: motion needs a known safety and robot mode")
            return None
        reason = state.motion_refusal(self.require_playing)
        if reason is not None:
            self._refuse(reason, f"robot not ready for motion ({state.describe()}); expected safety mode 1 "
                         "(normal), robot mode 7 (running), runtime state 2 (playing)")
            return None
        qd = np.asarray(qd_rad_s, dtype=float)
        ratio = float(np.max(np.abs(qd) / self.limits_rad_s))
        if ratio > 1.0:
            self.limited += 1
            qd = qd / ratio
        self.passed += 1
        self.last_reason = None
        return qd

    def counts(self) -> dict[str, int]:
        return {"passed": self.passed, "limited": self.limited, **{r: self.rejected.get(r, 0) for r in self.REASONS}}


def speedj_arguments(qd_rad_s, acceleration_rad_s2: float, counters: Counter[str]) -> tuple[float, ...] | None:
    """The joint velocities [rad/s] of a speedJ as plain floats, or None when the call must not go out (counted as
    ``speed_j_refused`` and logged): not N_JOINTS finite numbers within HARD_SPEED_LIMIT_RAD_S, or an acceleration
    outside (0, MAX_ACCELERATION_RAD_S2] rad/s^2. What every link does first."""
    refused = speed_refusal(qd_rad_s, HARD_SPEED_LIMIT_RAD_S, N_JOINTS, "the UR5's hard limit")
    try:
        acceleration_ok = math.isfinite(acceleration_rad_s2) and 0 < acceleration_rad_s2 <= MAX_ACCELERATION_RAD_S2
    except TypeError:
        acceleration_ok = False
    if refused is None and acceleration_ok:
        return tuple(float(x) for x in qd_rad_s)
    counters["speed_j_refused"] += 1
    log.error("speed_j refused: %s", refused.message if refused else
              f"acceleration {acceleration_rad_s2!r}: expected (0, {MAX_ACCELERATION_RAD_S2:g}] rad/s^2")
    return None
