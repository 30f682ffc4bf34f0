"""The gateway's settings and its checks, without Zenoh: whether the controller plans
with the caps speedJ drives the arm at, and whether motion may resume on a new link (every condition of a first
start again, and how far the arm may have drifted meanwhile)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from fasm.cell import Caps, gateway_caps
from fasm.command_policy import pose_error
from fasm.errors import ConfigError
from fasm.ur_gateway.robot import HARD_SPEED_LIMIT_RAD_S, MAX_ACCELERATION_RAD_S2, RobotState


@dataclass(frozen=True)
class GatewaySettings:
    """What `fasm ur-gateway` is run with: the robot, the speedJ caps with their sources, the timeouts [s], the
    RTDE rate [Hz] (-1: the robot's) and the run's duration [s] (None: the task's, or until stopped)."""

    robot_ip: str
    dry_run: bool = False
    caps: Caps = field(default_factory=lambda: gateway_caps(None))
    command_timeout_s: float = 0.1
    state_timeout_s: float = 0.05
    frequency_hz: float = -1.0
    duration_s: float | None = None

    def __post_init__(self) -> None:
        if not self.robot_ip:
            raise ConfigError("robot_ip is empty: expected the UR controller's address")
        for cap, unit, top in ((self.caps.accel, "rad/s^2", MAX_ACCELERATION_RAD_S2),
                               (self.caps.max_speed, "rad/s", HARD_SPEED_LIMIT_RAD_S)):
            v = cap.value
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and 0 < v <= top):
                raise ConfigError(f"{cap.source}: the gateway's cap {v!r}: expected (0, {top:g}] {unit}")
        for name in ("command_timeout_s", "state_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 5.0):
                raise ConfigError(f"{name} {v!r}: expected a time in (0, 5] s")
        if not (self.frequency_hz == -1.0 or 0 < self.frequency_hz <= 500.0):
            raise ConfigError(f"frequency_hz {self.frequency_hz!r}: expected -1 (the robot's rate) or (0, 500] Hz")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(f"duration_s {self.duration_s!r}: expected a positive time [s] or none")

    @property
    def acceleration_rad_s2(self) -> float:
        return cast(float, self.caps.accel.value)

    @property
    def max_speed_rad_s(self) -> float:
        return cast(float, self.caps.max_speed.value)


def caps_refusal(announced: dict, caps: Caps) -> str | None:
    """Why the gateway must not drive the arm for a controller that announced `announced` (its status's
    config_json), or None: the controller's QP must plan with the acceleration and the speed speedJ drives the arm
    at, or its barrier rows count on motion the arm does not make."""
    for what, unit, key, source_key, flag, cap in (
            ("acceleration", "rad/s^2", "accel_limit_rad_s2", "accel_limit_source", "--accel-limit-rad-s2 A",
             caps.accel),
            ("speed", "rad/s", "max_speed_rad_s", "max_speed_source", "--max-speed-rad-s V", caps.max_speed)):
        value = announced.get(key)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isclose(value, cap.value or 0):
            plans = f"with no {what} cap" if value is None else f"with {value} {unit}"
            return (f"the controller plans {plans} ({announced.get(source_key, 'no source announced')}) but the "
                    f"gateway drives speedJ at {cap.value} {unit} ({cap.source}): give both one {what} cap (the "
                    f"cell's [limits], or `fasm up --plant ur {flag}`, which passes it to both)")
    return None


def drift_allowance_rad(qd_rad_s, robot_watchdog_s: float, deceleration_rad_s2: float) -> np.ndarray:
    """How far each joint may have moved on its own after the link went down while it moved at `qd_rad_s`: it
    coasts until the robot-side watchdog fires (`robot_watchdog_s` after the last input), then brakes at no less
    than `deceleration_rad_s2` [rad]."""
    qd = np.abs(np.asarray(qd_rad_s, dtype=float))
    return qd * robot_watchdog_s + qd ** 2 / (2.0 * deceleration_rad_s2)


@dataclass(frozen=True)
class ResumeCheck:
    """The verdict on resuming motion after the link came back: `reason` None when every check passed."""

    reason: str | None  # no_state, state_stale, disconnected, safety_mode, robot_mode, runtime_state, pose_moved,
    #                     controller_gone
    message: str

    @property
    def ok(self) -> bool:
        return self.reason is None


def resume_check(state: RobotState | None, *, state_fresh: bool, expected_q_rad, tolerance_rad,
                 require_playing: bool = True, controller_alive: bool = True) -> ResumeCheck:
    """May motion resume after a (re)connection? Every condition of a first start, checked again on a new link:
    the robot's clock advancing, safety mode normal, robot mode running, the control program playing (not in a dry
    run), the arm within `tolerance_rad` (per joint, or one value) of `expected_q_rad` (where the link left it, or
    the start pose), and the controller alive."""
    if state is None:
        return ResumeCheck("no_state", "no robot state on the new link yet")
    if not state.connected:
        return ResumeCheck("disconnected", "the new link is down again")
    if not state_fresh:
        return ResumeCheck("state_stale", f"the robot's clock does not advance (stuck at {state.timestamp_s:.3f} s)")
    reason = state.motion_refusal(require_playing)
    if reason is not None:
        return ResumeCheck(reason, f"robot not ready for motion ({state.describe()})")
    moved = None if expected_q_rad is None else pose_error(state.q_rad, expected_q_rad, tolerance_rad)
    if moved is not None:
        return ResumeCheck("pose_moved", f"{moved}: was it moved while the link was down? Check the cell, move it "
                           "back or restart the gateway")
    if not controller_alive:
        return ResumeCheck("controller_gone", "the controller's liveliness token is gone")
    return ResumeCheck(None, "robot state fresh, safety mode normal, robot mode running"
                       + (", program running" if require_playing else "") + ", pose as expected, controller alive")
