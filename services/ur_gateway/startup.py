"""The gateway's settings and its start-up checks, without Zenoh: which services it waits for, whether the arm
stands at the scenario's start pose, and whether the controller plans with the caps speedJ drives the arm at."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from fasm.errors import ConfigError, FasmError
from fasm.ur_gateway.resume import POSE_TOLERANCE_RAD
from fasm.ur_gateway.robot import HARD_SPEED_LIMIT_RAD_S, RobotState

if TYPE_CHECKING:
    from fasm.cell import Cell
    from fasm.scenario import Scenario

START_POSE_TOLERANCE_RAD = POSE_TOLERANCE_RAD


@dataclass(frozen=True)
class GatewaySettings:
    """What `fasm ur-gateway` is run with: the robot, the speedJ caps [rad/s^2, rad/s], the timeouts [s], the
    RTDE rate [Hz] (-1: the robot's), the run's duration [s] and the cell or scenario it serves."""

    robot_ip: str
    dry_run: bool = False
    acceleration_rad_s2: float = 1.4
    max_speed_rad_s: float = 0.6
    command_timeout_s: float = 0.1
    state_timeout_s: float = 0.05
    frequency_hz: float = -1.0
    duration_s: float | None = None
    scenario: str | None = None

    def __post_init__(self) -> None:
        if not self.robot_ip:
            raise ConfigError("robot_ip is empty: expected the UR controller's address")
        if not (math.isfinite(self.acceleration_rad_s2) and 0 < self.acceleration_rad_s2 <= 40.0):
            raise ConfigError(f"acceleration_rad_s2 {self.acceleration_rad_s2!r}: expected (0, 40] rad/s^2")
        if not (math.isfinite(self.max_speed_rad_s) and 0 < self.max_speed_rad_s <= HARD_SPEED_LIMIT_RAD_S):
            raise ConfigError(f"max_speed_rad_s {self.max_speed_rad_s!r}: expected (0, {HARD_SPEED_LIMIT_RAD_S}] rad/s")
        for name in ("command_timeout_s", "state_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 5.0):
                raise ConfigError(f"{name} {v!r}: expected a time in (0, 5] s")
        if not (self.frequency_hz == -1.0 or 0 < self.frequency_hz <= 500.0):
            raise ConfigError(f"frequency_hz {self.frequency_hz!r}: expected -1 (the robot's rate) or (0, 500] Hz")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(f"duration_s {self.duration_s!r}: expected a positive time [s] or none")


def needed_services(scenario: Scenario | None, cell: Cell) -> list[str]:
    """The services the gateway waits for before its first state: the controller, and the observer when the
    scenario has obstacles (or, without a scenario, the cell has perception sources)."""
    has_obstacles = scenario.obstacles if scenario is not None else cell.perception
    return ["controller"] + (["observer"] if has_obstacles else [])


def check_start_pose(q_start_rad: np.ndarray, state: RobotState, dry_run: bool) -> str:
    """The line to say about the arm's pose against the scenario's start pose; raises FasmError when the arm stands
    elsewhere (by more than START_POSE_TOLERANCE_RAD on a joint), except in a dry run, where it is a warning."""
    err = np.abs(np.asarray(state.q_rad) - q_start_rad)
    j = int(np.argmax(err))
    if err[j] <= START_POSE_TOLERANCE_RAD:
        return f"the arm stands at the scenario's start pose (largest difference {err[j]:.4f} rad)"
    text = (f"the arm is at q={np.round(state.q_rad, 4).tolist()} rad, the scenario starts at "
            f"q={np.round(q_start_rad, 4).tolist()} rad (joint {j} differs by {err[j]:.3f} rad > "
            f"{START_POSE_TOLERANCE_RAD} rad)")
    if dry_run:
        return f"warning: {text} (dry run: nothing moves, going on)"
    raise FasmError(f"{text}: move the arm to the start pose first (e.g. moveJ from the teach pendant); the gateway "
                    "never moves it there by itself")


def caps_refusal(announced: dict, settings: GatewaySettings, accel_source: str, speed_source: str) -> str | None:
    """Why the gateway must not drive the arm for a controller that announced `announced` (its status's
    config_json), or None: the controller's QP must plan with the acceleration and the speed speedJ drives the arm
    at, or its barrier rows count on motion the arm does not make."""
    for key, unit, mine, source in (("accel_limit_rad_s2", "rad/s^2", settings.acceleration_rad_s2, accel_source),
                                    ("max_speed_rad_s", "rad/s", settings.max_speed_rad_s, speed_source)):
        value = announced.get(key)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isclose(value, mine, rel_tol=1e-9):
            what = "acceleration" if key.startswith("accel") else "speed"
            plans = f"with no {what} cap" if value is None else f"with {value} {unit}"
            where = announced.get(key.replace("_rad_s2", "_source").replace("_rad_s", "_source"), "no source announced")
            flag = "--acceleration-rad-s2 A" if what == "acceleration" else "--max-speed-rad-s V"
            return (f"the controller plans {plans} ({where}) but the gateway drives speedJ at {mine} {unit} ({source}): "
                    f"give both one {what} cap (the cell's [limits], or `fasm up --plant ur {flag}`, which passes it to both)")
    return None
