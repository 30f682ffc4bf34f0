"""Holds of a real arm: the intervals in which it could not move, each with its cause and its times on the stack clock,
and the run time that stands still through them (the phantom obstacles' clock).

The UR gateway names the cause of a hold in its status (``"hold"``: a :class:`HoldCause` key, or null when its
commands move the arm). The phantom player's obstacles move only on the time the arm was free to move, so their
timing relative to the arm is the scenario's whatever the robot does at start-up; the recorder reports every hold.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from enum import Enum
from typing import NamedTuple

from fasm.errors import InputError, WireError


class HoldCause(Enum):
    """Why the gateway's commands do not move the arm now; each with its message."""

    NOT_STARTED = ("not_started", "the run has not started (the gateway waits for the stack)")
    LINK_DOWN = ("link_down", "the link to the robot is down")
    STATE_STALE = ("state_stale", "the robot's clock does not advance (state stale)")
    SAFETY_STOP = ("safety_stop", "the robot is not in normal safety mode (a protective or emergency stop)")
    ROBOT_MODE = ("robot_mode", "the robot is not running (robot mode)")
    PROGRAM_STOPPED = ("program_stopped", "the control program is not running (the gateway re-uploads it)")
    SPEED_SCALED = ("speed_scaled", "the robot scales its speed below 100 % (the pendant's speed slider, or a safety "
                    "limit): it would move slower than the controller plans; set the slider to 100 %")
    LINK_RECHECK = ("link_recheck", "a new link: the robot is being checked again")
    CONTROLLER_GONE = ("controller_gone", "the controller is gone")
    NO_COMMAND = ("no_command", "no command of the controller has moved the arm since the last stop")
    RUN_ENDED = ("run_ended", "the run is over: the arm stopped")

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message

    @classmethod
    def from_key(cls, key: str) -> HoldCause:
        """The cause named `key`; ValueError naming the valid keys otherwise."""
        for cause in cls:
            if cause.key == key:
                return cause
        raise InputError(f"hold cause {key!r}: expected one of {', '.join(c.key for c in cls)}")


STOPPED = "stopped"  # the last status of every service (fasm.node.ServiceNode.close), which carries no fields


def hold_of_status(payload_json: str, state: str = "") -> HoldCause | None:
    """The hold a gateway status names (its ``dropped_json`` payload's ``"hold"``), None when the arm is ready;
    RUN_ENDED for the gateway's last status (`state` "stopped"). ValueError when the payload is not a JSON object
    with a known ``"hold"`` (a gateway that does not say)."""
    try:
        payload = json.loads(payload_json)
    except ValueError as e:
        raise WireError(f"a gateway status whose payload is not JSON: {payload_json[:80]!r}") from e
    if state == STOPPED and isinstance(payload, dict) and "hold" not in payload:
        return HoldCause.RUN_ENDED
    if not isinstance(payload, dict) or "hold" not in payload:
        raise WireError("a gateway status without \"hold\" (the cause that holds the arm, or null): a gateway of "
                         "another version")
    key = payload["hold"]
    return None if key is None else HoldCause.from_key(str(key))


class Step(NamedTuple):
    """A cause within a hold, from `start_s` [s, stack clock]."""

    cause: HoldCause
    start_s: float


@dataclass(frozen=True)
class Hold:
    """One interval in which the arm was held [s, stack clock], and its causes in turn (a stopped program: the
    program, then the first command after its re-upload). Its `cause` is the one that held it longest, waiting for
    a command only when nothing else held it."""

    steps: tuple[Step, ...]
    end_s: float | None = None  # None: held to the end of the record

    @property
    def start_s(self) -> float:
        return self.steps[0].start_s

    @property
    def cause(self) -> HoldCause:
        """The cause that held the arm longest in this interval (the first of equals), NO_COMMAND only when nothing
        else held it: every stop ends waiting for the controller's next command, however short the stop was."""
        ends = [s.start_s for s in self.steps[1:]] + [self.end_s]
        spans = [(math.inf if end is None else end) - s.start_s for s, end in zip(self.steps, ends)]
        if any(s.cause is not HoldCause.NO_COMMAND for s in self.steps):
            spans = [-math.inf if s.cause is HoldCause.NO_COMMAND else span for s, span in zip(self.steps, spans)]
        return self.steps[spans.index(max(spans))].cause

    def held_s(self, until_s: float) -> float:
        """How long it held before `until_s` [s]."""
        end = until_s if self.end_s is None else min(self.end_s, until_s)
        return max(0.0, end - self.start_s)

    def to_dict(self, t0_s: float = 0.0) -> dict:
        """For metrics.json and a status: times relative to `t0_s` [s], the main cause by key and in words, and
        every cause in turn with its start."""
        return {"cause": self.cause.key, "message": self.cause.message, "start_s": round(self.start_s - t0_s, 4),
                "end_s": None if self.end_s is None else round(self.end_s - t0_s, 4),
                "duration_s": None if self.end_s is None else round(self.end_s - self.start_s, 4),
                "causes": [[s.cause.key, round(s.start_s - t0_s, 4)] for s in self.steps]}

    @classmethod
    def from_dict(cls, d: dict, t0_s: float = 0.0) -> Hold:
        """The inverse of :meth:`to_dict` (ValueError, KeyError or TypeError on a malformed one)."""
        end = d["end_s"]
        return cls(tuple(Step(HoldCause.from_key(k), float(t) + t0_s) for k, t in d["causes"]),
                   None if end is None else float(end) + t0_s)


@dataclass
class HoldLog:
    """The holds of a run, from causes given in time order: a hold opens at the first cause after a ready (None) and
    closes at the next ready; a cause that changes within it is a further step of it."""

    holds: list[Hold] = field(default_factory=list)

    @property
    def held(self) -> HoldCause | None:
        """The cause holding the arm now, None when it is free."""
        last = self.holds[-1] if self.holds else None
        return None if last is None or last.end_s is not None else last.steps[-1].cause

    def update(self, t_s: float, cause: HoldCause | None) -> bool:
        """The cause at `t_s` (None: ready); True when it changed. Times never go back: an earlier `t_s` than the
        hold's last step (or the last hold's end) counts from there."""
        current = self.held
        if cause == current:
            return False
        if cause is not None and current is None:  # a new hold, from the end of the last
            start = max(t_s, self.holds[-1].end_s or t_s) if self.holds else t_s
            self.holds.append(Hold((Step(cause, start),)))
            return True
        last = self.holds[-1]
        t_s = max(t_s, last.steps[-1].start_s)
        self.holds[-1] = Hold(last.steps, t_s) if cause is None else Hold(last.steps + (Step(cause, t_s),))
        return True

    def held_s(self, until_s: float) -> float:
        """The time held before `until_s` [s]."""
        return sum(h.held_s(until_s) for h in self.holds)

    def free_time_s(self, t0_s: float, t_s: float) -> float:
        """The time from `t0_s` to `t_s` during which the arm was not held [s]: the phantom obstacles' clock."""
        return (t_s - t0_s) - (self.held_s(t_s) - self.held_s(t0_s))
