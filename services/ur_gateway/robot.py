"""The robot as the gateway sees it: one state snapshot, the UR5's joint count and hard limits, the check every
sender of speedJ applies last, and the core's logger."""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from fasm.command_policy import speed_refusal
from fasm.ur_gateway.protocol import (
    ROBOT_MODE_NAMES, ROBOT_MODE_RUNNING, RUNTIME_PLAYING, RUNTIME_STATE_NAMES, SAFETY_MODE_NAMES,
    SAFETY_MODE_NORMAL, describe,
)

N_JOINTS = 6
HARD_SPEED_LIMIT_RAD_S = 3.15  # no link ever sends more than this, whatever the filter is configured to
MAX_ACCELERATION_RAD_S2 = 40.0  # the largest speedJ acceleration a link sends
DEFAULT_STOP_DECELERATION_RAD_S2 = 10.0  # ur_rtde's speedStop default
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
    speed_scaling: float = 1.0
    connected: bool = True
    received_at_s: float = 0.0  # local monotonic time of the read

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
        return None

    def describe(self) -> str:
        return (f"safety mode {self.safety_mode} ({describe(SAFETY_MODE_NAMES, self.safety_mode)}), robot mode "
                f"{self.robot_mode} ({describe(ROBOT_MODE_NAMES, self.robot_mode)}), runtime state "
                f"{self.runtime_state} ({describe(RUNTIME_STATE_NAMES, self.runtime_state)})"
                f"{'' if self.connected else ', link down'}")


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
