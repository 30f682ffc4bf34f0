"""Holds of a real arm: the intervals in which it could not move, each with its cause and its times on the stack clock,
and the run time that stands still through them (the phantom obstacles' clock).

The UR gateway names the cause of a hold in its status (``"hold"``: a :class:`HoldCause` key, or null when its
commands move the arm). The phantom player's obstacles move only on the time the arm was free to move, so their
timing relative to the arm is the scenario's whatever the robot does at start-up; the recorder reports every hold.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from enum import Enum


class HoldCause(Enum):
    """Why the gateway's commands do not move the arm now; each with its message."""

    NOT_STARTED = ("not_started", "the run has not started (the gateway waits for the stack)")
    LINK_DOWN = ("link_down", "the link to the robot is down")
    STATE_STALE = ("state_stale", "the robot's clock does not advance (state stale)")
    SAFETY_STOP = ("safety_stop", "the robot is not in normal safety mode (a protective or emergency stop)")
    ROBOT_MODE = ("robot_mode", "the robot is not running (robot mode)")
    PROGRAM_STOPPED = ("program_stopped", "the control program is not running (the gateway re-uploads it)")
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
        raise ValueError(f"hold cause {key!r}: expected one of {', '.join(c.key for c in cls)}")


def hold_of_status(payload_json: str) -> HoldCause | None:
    """The hold a gateway status names (its ``dropped_json`` payload's ``"hold"``), None when the arm is ready.
    ValueError when the payload is not a JSON object with a known ``"hold"`` (a gateway that does not say)."""
    try:
        payload = json.loads(payload_json)
    except ValueError as e:
        raise ValueError(f"a gateway status whose payload is not JSON: {payload_json[:80]!r}") from e
    if not isinstance(payload, dict) or "hold" not in payload:
        raise ValueError("a gateway status without \"hold\" (the cause that holds the arm, or null): a gateway of "
                         "another version")
    key = payload["hold"]
    return None if key is None else HoldCause.from_key(str(key))


@dataclass(frozen=True)
class Hold:
    """One interval in which the arm was held [s, stack clock]: the cause that held it first, and the causes that
    followed within the same interval (a stopped program re-uploaded: a link check, then the first command)."""

    cause: HoldCause
    start_s: float
    end_s: float | None = None  # None: held to the end of the record
    then: tuple[HoldCause, ...] = ()

    def held_s(self, until_s: float) -> float:
        """How long it held before `until_s` [s]."""
        end = until_s if self.end_s is None else min(self.end_s, until_s)
        return max(0.0, end - self.start_s)

    def to_dict(self, t0_s: float = 0.0) -> dict:
        """For metrics.json and a status: times relative to `t0_s` [s], the causes by key and the first in words."""
        return {"cause": self.cause.key, "message": self.cause.message, "start_s": round(self.start_s - t0_s, 4),
                "end_s": None if self.end_s is None else round(self.end_s - t0_s, 4),
                "duration_s": None if self.end_s is None else round(self.end_s - self.start_s, 4),
                "then": [c.key for c in self.then]}

    @classmethod
    def from_dict(cls, d: dict, t0_s: float = 0.0) -> Hold:
        """The inverse of :meth:`to_dict` (ValueError or KeyError on a malformed one)."""
        end = d["end_s"]
        return cls(HoldCause.from_key(d["cause"]), float(d["start_s"]) + t0_s,
                   None if end is None else float(end) + t0_s, tuple(HoldCause.from_key(k) for k in d["then"]))


@dataclass
class HoldLog:
    """The holds of a run, from causes given in time order: a hold opens at the first cause after a ready (None) and
    closes at the next ready; a cause that changes within it is kept in its `then`."""

    holds: list[Hold] = field(default_factory=list)

    @property
    def held(self) -> HoldCause | None:
        """The cause of the open hold, None when the arm is free."""
        last = self.holds[-1] if self.holds else None
        return None if last is None or last.end_s is not None else (last.then[-1] if last.then else last.cause)

    def update(self, t_s: float, cause: HoldCause | None) -> bool:
        """The cause at `t_s` (None: ready); True when it changed. Times never go back: an earlier `t_s` than the
        open hold's start counts from that start."""
        current = self.held
        if cause == current:
            return False
        if cause is not None and current is None:  # a new hold, from the end of the last
            start = max(t_s, self.holds[-1].end_s or t_s) if self.holds else t_s
            self.holds.append(Hold(cause, start))
            return True
        last = self.holds[-1]
        if cause is None:
            self.holds[-1] = Hold(last.cause, last.start_s, max(t_s, last.start_s), last.then)
        else:
            self.holds[-1] = Hold(last.cause, last.start_s, None, last.then + (cause,))
        return True

    def held_s(self, until_s: float) -> float:
        """The time held before `until_s` [s]."""
        return sum(h.held_s(until_s) for h in self.holds)

    def free_time_s(self, t0_s: float, t_s: float) -> float:
        """The time from `t0_s` to `t_s` during which the arm was not held [s]: the phantom obstacles' clock."""
        return (t_s - t0_s) - (self.held_s(t_s) - self.held_s(t0_s))
