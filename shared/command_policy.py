"""The command policy every adapter of a real arm applies (the UR gateway's command path, the ROS 2 bridge's gate).

Its state is the set of what holds the arm (:class:`Hold`), changed only by :func:`transition` on an :class:`Event`,
which also says when to stop it; the empty set is the one state in which the controller's commands move the arm.
What refuses a command, and the hold cause a status names, follow from the state. :class:`Watchdog` judges
freshness; :func:`speed_refusal` is the one check (and message) of a joint-velocity command's size;
:func:`check_start_pose` refuses to start an arm that does not stand at the start pose (no adapter moves it there).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum, Flag, auto
from typing import NamedTuple

import numpy as np

from fasm.cell import SCENARIO_SENSORS
from fasm.errors import ConfigError, FasmError
from fasm.holds import HoldCause


POSE_TOLERANCE_RAD = 0.05  # the arm must stand within this of the expected pose (start pose, or where a link left it)


class Hold(Flag):
    """What holds the arm, the first the most important (the one a status names)."""

    RUN_ENDED = auto()
    LINK_DOWN = auto()
    STATE_STALE = auto()
    NOT_READY = auto()  # the robot not in normal / running / playing (a fault)
    LINK_RECHECK = auto()  # a new link: the robot is checked again before motion resumes
    CONTROLLER_GONE = auto()
    NOT_STARTED = auto()
    NO_COMMAND = auto()  # no command went out since the last stop


MOVING = Hold(0)


class Event(Enum):
    """What an adapter observes or is told; each changes its state by one entry of EFFECTS."""

    RUN_STARTED = auto()
    SHUTDOWN = auto()
    LINK_LOST = auto()
    LINK_UP = auto()
    NEW_LINK = auto()
    CHECKS_PASSED = auto()
    STATE_STALE = auto()
    STATE_FRESH = auto()
    FAULT = auto()
    READY = auto()
    CONTROLLER_GONE = auto()
    CONTROLLER_BACK = auto()
    COMMAND_SENT = auto()
    COMMAND_STALE = auto()


class Effect(NamedTuple):
    """The holds an event adds and clears, and whether it stops the arm (`stops`: "always", or "moving": only when
    no hold kept it at rest)."""

    adds: Hold
    clears: Hold
    stops: str | None


EFFECTS: dict[Event, Effect] = {
    Event.RUN_STARTED: Effect(Hold(0), Hold.NOT_STARTED, None),
    Event.SHUTDOWN: Effect(Hold.RUN_ENDED | Hold.NO_COMMAND, Hold(0), "always"),
    Event.LINK_LOST: Effect(Hold.LINK_DOWN, Hold(0), None),  # nothing crosses it: the new link's first input stops
    Event.LINK_UP: Effect(Hold(0), Hold.LINK_DOWN, None),
    Event.NEW_LINK: Effect(Hold.LINK_RECHECK | Hold.NO_COMMAND, Hold(0), "always"),
    Event.CHECKS_PASSED: Effect(Hold(0), Hold.LINK_RECHECK, None),
    Event.STATE_STALE: Effect(Hold.STATE_STALE | Hold.NO_COMMAND, Hold(0), "always"),
    Event.STATE_FRESH: Effect(Hold(0), Hold.STATE_STALE, None),
    Event.FAULT: Effect(Hold.NOT_READY | Hold.NO_COMMAND, Hold(0), "always"),
    Event.READY: Effect(Hold(0), Hold.NOT_READY, None),
    Event.CONTROLLER_GONE: Effect(Hold.CONTROLLER_GONE | Hold.NO_COMMAND, Hold(0), "always"),
    Event.CONTROLLER_BACK: Effect(Hold(0), Hold.CONTROLLER_GONE, None),
    Event.COMMAND_SENT: Effect(Hold(0), Hold.NO_COMMAND, None),  # only when nothing else holds the arm
    Event.COMMAND_STALE: Effect(Hold.NO_COMMAND, Hold(0), "moving"),
}


def transition(state: Hold, event: Event) -> tuple[Hold, bool]:
    """The state after `event`, and whether the arm must be stopped now. A command moves the arm only from a state
    in which nothing but the lack of a command holds it."""
    if event is Event.COMMAND_SENT and state & ~Hold.NO_COMMAND:
        return state, False
    effect = EFFECTS[event]
    stop = effect.stops == "always" or (effect.stops == "moving" and not state & Hold.NO_COMMAND)
    return (state | effect.adds) & ~effect.clears, stop


def first(state: Hold) -> Hold | None:
    """The most important hold of `state` (None when nothing holds the arm)."""
    return next((h for h in Hold if h & state), None)


# the refusal of a command (a reason key) by the first of these holds; the others are the robot's to refuse
REFUSALS = ((Hold.RUN_ENDED, "shutdown"), (Hold.NOT_STARTED, "not_started"), (Hold.STATE_STALE, "state_stale"),
            (Hold.CONTROLLER_GONE, "controller_gone"), (Hold.LINK_RECHECK, "link_recheck"))


def refusing(state: Hold) -> Hold | None:
    """The hold that refuses a command in `state`, or None."""
    return next((hold for hold, _ in REFUSALS if hold & state), None)


def refusal(state: Hold) -> str | None:
    """Why no command may pass in `state` (a reason key), or None."""
    return next((reason for hold, reason in REFUSALS if hold & state), None)


CAUSES = {Hold.RUN_ENDED: HoldCause.RUN_ENDED, Hold.LINK_DOWN: HoldCause.LINK_DOWN,
          Hold.STATE_STALE: HoldCause.STATE_STALE, Hold.LINK_RECHECK: HoldCause.LINK_RECHECK,
          Hold.CONTROLLER_GONE: HoldCause.CONTROLLER_GONE, Hold.NOT_STARTED: HoldCause.NOT_STARTED,
          Hold.NO_COMMAND: HoldCause.NO_COMMAND}
# the robot's motion refusal (a reason key of the UR gateway's RobotState.motion_refusal) as a NOT_READY hold's cause
FAULT_CAUSES = {"disconnected": HoldCause.LINK_DOWN, "safety_mode": HoldCause.SAFETY_STOP,
                "robot_mode": HoldCause.ROBOT_MODE, "runtime_state": HoldCause.PROGRAM_STOPPED,
                "speed_scaling": HoldCause.SPEED_SCALED}


def cause(state: Hold, moves_arm: bool = True, fault: str | None = None) -> HoldCause | None:
    """The hold cause a status reports for `state`'s first hold (None when the controller's commands move the arm,
    or in a dry run are logged); `fault` names a NOT_READY hold's cause."""
    h = first(state)
    if h is None or (h is Hold.NO_COMMAND and not moves_arm):
        return None
    if h is Hold.NOT_READY:
        return FAULT_CAUSES.get(fault or "", HoldCause.ROBOT_MODE)
    return CAUSES[h]


class Refusal(NamedTuple):
    """Why a joint-velocity command must not go to the arm: a reason key ("shape", "non_finite", "too_fast") and
    the message."""

    reason: str
    message: str


def speed_refusal(u_rad_s, cap_rad_s: float, n_joints: int, cap_name: str) -> Refusal | None:
    """Why `u_rad_s` must not go to the arm (not `n_joints` finite numbers, or a joint faster than `cap_rad_s`, the
    `cap_name`), or None."""
    try:
        u = np.asarray(u_rad_s, dtype=float)
    except (TypeError, ValueError):
        u = np.zeros(0)
    if u.shape != (n_joints,) or not np.isfinite(u).all():
        text = u.tolist() if u.shape == (n_joints,) else repr(u_rad_s)
        return Refusal("shape" if u.shape != (n_joints,) else "non_finite",
                       f"command {text} is not {n_joints} finite joint velocities [rad/s]")
    j = int(np.argmax(np.abs(u)))
    if abs(u[j]) > cap_rad_s:
        return Refusal("too_fast", f"command {np.round(u, 4).tolist()} rad/s: joint {j} at {abs(u[j]):.4f} rad/s is "
                       f"above {cap_name} {cap_rad_s} rad/s")
    return None


def pose_error(q_rad, expected_q_rad, tolerance_rad, expected: str = "expected") -> str | None:
    """Why the arm at `q_rad` does not stand within `tolerance_rad` (per joint, or one value) of `expected_q_rad`
    (the joint furthest beyond it named), or None."""
    err = np.abs(np.asarray(q_rad, dtype=float) - np.asarray(expected_q_rad, dtype=float))
    tol = np.broadcast_to(np.asarray(tolerance_rad, dtype=float), err.shape)
    bad = np.flatnonzero(~(err <= tol))
    if not bad.size:
        return None
    j = int(bad[np.argmax(err[bad] - tol[bad])])
    return (f"the arm is at q={np.round(q_rad, 4).tolist()} rad, {expected} "
            f"q={np.round(np.asarray(expected_q_rad, dtype=float), 4).tolist()} rad (joint {j} differs by "
            f"{err[j]:.3f} rad > {tol[j]:.3f} rad)")


def services_to_wait_for(scenario, cell) -> list[str]:
    """The services a real arm's adapter waits for before it lets a command move the arm: the controller, and the
    observer when there is anything to observe: the scenario's obstacles, or a sensor of the cell's beyond the
    scenario's own (the simulator's and the phantom player's); without a scenario, any sensor of the cell's. An
    obstacle a cell's tracker reports while no observer runs would go unseen."""
    own = {p.sensor_id for p in SCENARIO_SENSORS} if scenario is not None else set()
    sensors = any(p.sensor_id not in own for p in cell.perception)
    return ["controller"] + (["observer"] if (scenario is not None and scenario.obstacles) or sensors else [])


def check_start_pose(q_start_rad, q_rad, dry_run: bool = False) -> str:
    """The line to say about the arm's pose against the scenario's start pose; raises FasmError when the arm stands
    elsewhere (by more than POSE_TOLERANCE_RAD on a joint), except in a dry run, where it is a warning."""
    text = pose_error(q_rad, q_start_rad, POSE_TOLERANCE_RAD, "the scenario starts at")
    if text is None:
        largest = float(np.max(np.abs(np.asarray(q_rad, dtype=float) - np.asarray(q_start_rad, dtype=float))))
        return f"the arm stands at the scenario's start pose (largest difference {largest:.4f} rad)"
    if dry_run:
        return f"warning: {text} (dry run: nothing moves, going on)"
    raise FasmError(f"{text}: move the arm to the start pose first (e.g. moveJ from the teach pendant); FASM never "
                    "moves it there by itself")


@dataclass(frozen=True)
class WatchdogVerdict:
    """The watchdog's answer: may motion continue, and if not, why."""

    ok: bool
    reasons: tuple[str, ...]  # "no_command", "command_stale", "no_state", "state_stale"
    command_age_s: float | None  # local time since the last command
    state_age_s: float | None  # local time since the robot's timestamp last advanced

    def describe(self) -> str:
        words = {"command_stale": f"no command for {self.command_age_s or 0.0:.3f} s", "no_command": "no command yet",
                 "state_stale": f"robot timestamp not advancing for {self.state_age_s or 0.0:.3f} s",
                 "no_state": "no robot state yet"}
        return ", ".join(words[r] for r in self.reasons) if not self.ok else "fresh"


class Watchdog:
    """Stop when commands stop coming or the robot's clock stops advancing.

    Feed it every command (`feed_command`) and every robot state (`feed_state` with the robot's timestamp: a state
    is fresh while that advances, whatever the link says); `check()` tells whether motion may continue. Times are
    local monotonic seconds (an injectable `clock`), or given.
    """

    def __init__(self, command_timeout_s: float = 0.1, state_timeout_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic) -> None:
        for name, v in (("command_timeout_s", command_timeout_s), ("state_timeout_s", state_timeout_s)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} {v!r}: expected a positive time [s]")
        self.command_timeout_s = command_timeout_s
        self.state_timeout_s = state_timeout_s
        self.clock = clock
        self.last_command_at: float | None = None
        self.last_robot_timestamp: float | None = None
        self.last_advance_at: float | None = None
        self.trips = 0  # transitions from fresh to stale
        self._was_ok = False

    def feed_command(self, now: float | None = None) -> None:
        self.last_command_at = self.clock() if now is None else now

    def feed_state(self, robot_timestamp_s: float, now: float | None = None) -> bool:
        """Record a state read; True when the robot's timestamp advanced (or restarted) since the last one."""
        now = self.clock() if now is None else now
        if not math.isfinite(robot_timestamp_s):
            return False
        advanced = self.last_robot_timestamp is None or robot_timestamp_s != self.last_robot_timestamp
        if advanced:  # a smaller timestamp is a restarted controller: also fresh
            self.last_robot_timestamp = robot_timestamp_s
            self.last_advance_at = now
        return advanced

    def check(self, now: float | None = None) -> WatchdogVerdict:
        now = self.clock() if now is None else now
        reasons = []
        command_age = None if self.last_command_at is None else now - self.last_command_at
        state_age = None if self.last_advance_at is None else now - self.last_advance_at
        if command_age is None:
            reasons.append("no_command")
        elif command_age > self.command_timeout_s:
            reasons.append("command_stale")
        if state_age is None:
            reasons.append("no_state")
        elif state_age > self.state_timeout_s:
            reasons.append("state_stale")
        ok = not reasons
        if self._was_ok and not ok:
            self.trips += 1
        self._was_ok = ok
        return WatchdogVerdict(ok, tuple(reasons), command_age, state_age)

    def state_fresh(self, now: float | None = None) -> bool:
        now = self.clock() if now is None else now
        return self.last_advance_at is not None and now - self.last_advance_at <= self.state_timeout_s
