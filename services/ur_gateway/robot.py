"""The robot as the gateway sees it: one state snapshot, the UR5's joint count and hard limits, and the arguments
speedJ accepts (the check every sender of speedJ applies last)."""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from fasm.ur_gateway.protocol import (
    ROBOT_MODE_NAMES, ROBOT_MODE_RUNNING, RUNTIME_PLAYING, RUNTIME_STATE_NAMES, SAFETY_MODE_NAMES,
    SAFETY_MODE_NORMAL, describe,
)

N_JOINTS = 6
HARD_SPEED_LIMIT_RAD_S = 3.15  # no link ever sends more than this, whatever the filter is configured to
MAX_ACCELERATION_RAD_S2 = 40.0  # the largest speedJ acceleration a link sends
DEFAULT_ACCELERATION_RAD_S2 = 1.4
DEFAULT_STOP_DECELERATION_RAD_S2 = 10.0  # ur_rtde's speedStop default
HOUSEKEEPING_S = 0.01  # a full state read (and the link process's heartbeat) at least this often without a sample

log = logging.getLogger("fasm.ur_gateway")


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

    def motion_refusal(self) -> str | None:
        """Why the robot must not be commanded to move now (a reason key), or None when it may."""
        if not self.connected:
            return "disconnected"
        if self.safety_mode != SAFETY_MODE_NORMAL:
            return "safety_mode"
        if self.robot_mode != ROBOT_MODE_RUNNING:
            return "robot_mode"
        if self.runtime_state != RUNTIME_PLAYING:
            return "runtime_state"
        return None

    def describe(self) -> str:
        return (f"safety mode {self.safety_mode} ({describe(SAFETY_MODE_NAMES, self.safety_mode)}), robot mode "
                f"{self.robot_mode} ({describe(ROBOT_MODE_NAMES, self.robot_mode)}), runtime state "
                f"{self.runtime_state} ({describe(RUNTIME_STATE_NAMES, self.runtime_state)})"
                f"{'' if self.connected else ', link down'}")


def speedj_arguments(qd_rad_s, acceleration_rad_s2: float) -> tuple[float, ...] | None:
    """The joint velocities [rad/s] of a speedJ as plain floats, or None when the call must not go out: not
    N_JOINTS finite numbers within HARD_SPEED_LIMIT_RAD_S, or an acceleration outside (0, 40] rad/s^2."""
    try:
        v = tuple(float(x) for x in qd_rad_s)
    except (TypeError, ValueError):
        return None
    if len(v) != N_JOINTS or not all(math.isfinite(x) and abs(x) <= HARD_SPEED_LIMIT_RAD_S for x in v):
        return None
    if not (math.isfinite(acceleration_rad_s2) and 0 < acceleration_rad_s2 <= MAX_ACCELERATION_RAD_S2):
        return None
    return v


def checked_speedj(qd_rad_s, acceleration_rad_s2: float, counters: Counter[str]) -> tuple[float, ...] | None:
    """`speedj_arguments`, a refusal counted (``speed_j_refused``) and logged: what every link does first."""
    v = speedj_arguments(qd_rad_s, acceleration_rad_s2)
    if v is None:
        counters["speed_j_refused"] += 1
        log.error("speed_j refused %r (acceleration %r): expected %d finite joint velocities within %.2f rad/s",
                  qd_rad_s, acceleration_rad_s2, N_JOINTS, HARD_SPEED_LIMIT_RAD_S)
    return v
