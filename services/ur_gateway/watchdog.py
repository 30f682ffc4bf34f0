"""The gateway's watchdog (stop when commands stop coming or the robot's own clock, ``getTimestamp()``, stops
advancing; ``isConnected()`` is not trusted: a frozen controller keeps it True for 2.5 s) and the spacing of the
robot-side watchdog's kicks."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from fasm.errors import ConfigError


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

    Feed it every command (`feed_command`) and every robot state read (`feed_state(state.timestamp_s)`); `check()`
    tells whether motion may continue. Times are local monotonic seconds (injectable `clock` for tests).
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


class KickSpacing:
    """When the robot-side watchdog may be kicked: only after `gap_s` without any other input to the robot.

    The control script reads its input registers once a robot period and the last package wins, so a kick right
    behind a speedJ (or a stop) would overwrite it before the robot saw it; the command fed the watchdog anyway.
    """

    def __init__(self, gap_s: float) -> None:
        self.gap_s = gap_s
        self.last_input_s = -math.inf  # local monotonic time of the last input (speedJ, stop, kick)

    def fed(self, now_s: float) -> None:
        self.last_input_s = now_s

    def kick_due(self, now_s: float) -> bool:
        return now_s - self.last_input_s >= self.gap_s
