"""The gateway's hardware interface, in the manner of ros2_control's: one protocol (:class:`RobotLink`) with two
implementations, the ur_rtde adapter (:class:`~fasm.ur_gateway.rtde_link.RtdeLink`) and :class:`DryRunLink`; the
options a link is built with, its event log, and the spacing of the robot-side watchdog's kicks."""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from fasm.errors import ConfigError
from fasm.ur_gateway.robot import DEFAULT_STOP_DECELERATION_RAD_S2, N_JOINTS, RobotState, log, speedj_arguments


@dataclass(frozen=True)
class LinkOptions:
    """How a link to one UR is built (picklable: the link process gets it): the robot, the RTDE rate [Hz] (-1: the
    robot's), whether it is a dry run, the timeouts [s], the robot-side watchdog's minimum input rate [Hz] (None:
    not armed) and the stop deceleration [rad/s^2]."""

    host: str
    frequency_hz: float = -1.0
    dry_run: bool = False
    connect_timeout_s: float = 5.0  # the link process must be up within this (and 2 s for its own start)
    probe_timeout_s: float = 0.5
    watchdog_min_frequency_hz: float | None = 10.0
    stop_deceleration_rad_s2: float = DEFAULT_STOP_DECELERATION_RAD_S2
    state_timeout_s: float = 0.05
    script_start_timeout_s: float = 5.0  # the control script (uploaded at connect, or again) must play within this

    def __post_init__(self) -> None:
        hz, dec = self.watchdog_min_frequency_hz, self.stop_deceleration_rad_s2
        if hz is not None and not (math.isfinite(hz) and hz > 0):
            raise ConfigError(f"watchdog_min_frequency_hz {hz!r}: expected > 0 Hz or None")
        if not (math.isfinite(dec) and dec > 0):
            raise ConfigError(f"stop_deceleration_rad_s2 {dec!r}: expected > 0 rad/s^2")


@dataclass(frozen=True)
class LinkEvent:
    """One event of a link (connected, connect_failed, lost, reconnected, rearmed, ...), for the gateway's output."""

    at_s: float  # local monotonic time
    kind: str
    message: str


class EventLog(deque[LinkEvent]):
    """A link's last `maxlen` events, each handed to the `on_event` listener (whose failure is logged, never
    raised): the gateway says them, in its own words."""

    def __init__(self, clock: Callable[[], float], on_event: Callable[[LinkEvent], None] | None = None,
                 maxlen: int = 500) -> None:
        super().__init__(maxlen=maxlen)
        self.clock, self.on_event = clock, on_event

    def emit(self, kind: str, message: str) -> LinkEvent:
        ev = LinkEvent(self.clock(), kind, message)
        self.append(ev)
        if self.on_event is not None:
            try:
                self.on_event(ev)
            except Exception:  # noqa: BLE001 - a listener must not break the link
                log.exception("on_event listener failed")
        return ev

    def kinds(self) -> list[str]:
        return [e.kind for e in self]


class RobotLink(Protocol):
    """One robot's hardware interface: read the state, speedJ, stop (speedJ(0), never blocks), kick the robot-side
    watchdog, re-arm. Real-time calls return at once and never raise (False: not sent; True is no acknowledgement);
    `connect` (which the link process's supervisor times out), `rearm` (its script start under a timeout) and
    `close` (speedStop, waiting for the arm to stand still, then disconnect, under timeouts: True when it stood
    still) block."""

    counters: Counter[str]
    events: EventLog

    def connect(self) -> bool: ...
    def is_connected(self) -> bool: ...
    def lost_interfaces(self) -> str: ...
    def read_state(self) -> RobotState | None: ...
    def read_timestamp(self) -> float | None: ...
    def speed_j(self, qd_rad_s, acceleration_rad_s2: float) -> bool: ...
    def stop(self, deceleration_rad_s2: float | None = None) -> bool: ...
    def kick_watchdog(self) -> bool: ...
    def rearm(self) -> bool: ...
    def close(self, timeout_s: float = 3.0) -> bool: ...


class DryRunLink:
    """The dry run: the robot read through `reader` (a link built without its control interface), every command
    logged and counted (``dry_run_commands``, `log`), none sent; nothing feeds the robot-side watchdog, nothing
    needs re-arming."""

    def __init__(self, reader: RobotLink, stop_deceleration_rad_s2: float = DEFAULT_STOP_DECELERATION_RAD_S2) -> None:
        self.reader, self.stop_deceleration_rad_s2 = reader, stop_deceleration_rad_s2
        self.counters, self.events = reader.counters, reader.events
        self.connect, self.is_connected = reader.connect, reader.is_connected
        self.read_state, self.read_timestamp = reader.read_state, reader.read_timestamp
        self.lost_interfaces = reader.lost_interfaces
        self.log: deque[tuple[float, tuple[float, ...], float]] = deque(maxlen=1000)  # (time, speedJ's arguments)

    def speed_j(self, qd_rad_s, acceleration_rad_s2: float) -> bool:
        v = speedj_arguments(qd_rad_s, acceleration_rad_s2, self.counters)
        if v is None:
            return False
        self.log.append((time.monotonic(), v, float(acceleration_rad_s2)))
        self.counters["dry_run_commands"] += 1
        return True

    def stop(self, deceleration_rad_s2: float | None = None) -> bool:
        dec = self.stop_deceleration_rad_s2 if deceleration_rad_s2 is None else deceleration_rad_s2
        self.counters["stop"] += 1
        self.log.append((time.monotonic(), (0.0,) * N_JOINTS, float(dec)))
        return True

    def kick_watchdog(self) -> bool:
        return True

    def rearm(self) -> bool:
        return True

    def close(self, timeout_s: float = 3.0) -> bool:
        self.stop()
        self.reader.close(timeout_s)
        return True  # nothing moved the arm


def wait_until(predicate: Callable[[], object], timeout_s: float, poll_s: float) -> bool:
    """Poll `predicate` every `poll_s` until it holds (True) or `timeout_s` passed (False)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(poll_s)
    return False


class KickSpacing:
    """When the robot-side watchdog may be kicked: only `gap_s` after any other input to the robot (the control
    script reads its input registers once a robot period and the last package wins, so a kick right behind a speedJ
    or a stop would overwrite it before the robot saw it; the command fed the watchdog anyway)."""

    def __init__(self, gap_s: float) -> None:
        self.gap_s, self.last_input_s = gap_s, -math.inf  # local monotonic time of the last input

    def fed(self, now_s: float) -> None:
        self.last_input_s = now_s

    def kick_due(self, now_s: float) -> bool:
        return now_s - self.last_input_s >= self.gap_s
