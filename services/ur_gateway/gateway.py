"""The UR gateway's core, without Zenoh: the command filter, the watchdog, the RTDE link and the base frames.

- :class:`SafeCommandFilter` turns a requested joint-velocity command into one that may reach ``speedJ``, or refuses
  it (``None``) and counts why: wrong shape, not finite, no robot state, link down, or the robot not in safety mode
  1 (normal), robot mode 7 (running) and runtime state 2 (playing). Fast commands are scaled down to the limits.
- :class:`Watchdog` says "stop" when no fresh command came within ``command_timeout_s`` or when the robot's own
  clock (``getTimestamp()``) has not advanced within ``state_timeout_s``. ``isConnected()`` is not trusted: a frozen
  controller keeps it True for 2.5 s (docs: shared/notes/ur_rtde.md).
- :class:`RtdeLink` owns the ur_rtde ``RTDEReceiveInterface`` / ``RTDEControlInterface``, builds and rebuilds them
  away from the real-time path, and offers the real-time calls (``read_state``, ``read_timestamp``, ``speed_j``,
  ``stop``, ``kick_watchdog``), all of which return at once.
- :func:`base_link_from_ur_base` / :func:`ur_base_from_base_link`: UR's Cartesian ``base`` frame is the URDF
  ``base_link`` rotated by pi about z (joint angles are frame-free).

What ur_rtde 1.6.5 does under faults, measured against ``fasm.ur_emulator.emulator`` (and why RtdeLink is built so):

- a constructor (or ``reconnect()``) talking to a peer that accepts and never answers hangs for ever **holding the
  GIL**: not even ``Thread.join(timeout)`` in another thread returns. RtdeLink therefore first probes the robot with
  plain Python sockets under a timeout (RTDE protocol-version request on 30004, the dashboard's greeting on 29999,
  a TCP connect to 30003) and calls ur_rtde only when the robot answered. Against the remaining race (the robot
  freezes between the probe and the constructor) ``hang_guard_s`` arms :func:`faulthandler.dump_traceback_later`:
  a hung process prints where it hangs and exits, for its supervisor to restart it, instead of hanging silently;
- the other calls release the GIL, but ``speedStop()`` on a frozen link blocks until the link recovers (it waits
  for the script's "done" that never comes) and the ``disconnect()`` calls sleep 0.5 s: RtdeLink runs them in a
  helper thread with a timeout and, when the state is stale, only sends ``speedJ(0)`` (which never blocks);
- destroying an RTDEReceive/ControlInterface holds the GIL for 0.5 s (its destructor sleeps): RtdeLink reuses its
  objects through ``reconnect()`` and keeps any object it must replace until ``close()``;
- ``speedJ`` returns True while the link is frozen: its return value is no acknowledgement; the robot-side
  watchdog (``setWatchdog``) is what stops the arm when the gateway or the network stops.
"""

from __future__ import annotations

import faulthandler
import logging
import math
import socket
import struct
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from fasm.errors import ConfigError
from fasm.ur_gateway.protocol import (
    ROBOT_MODE_NAMES, ROBOT_MODE_RUNNING, RUNTIME_PLAYING, RUNTIME_STATE_NAMES, SAFETY_MODE_NAMES,
    SAFETY_MODE_NORMAL, describe,
)

log = logging.getLogger("fasm.ur_gateway")

N_JOINTS = 6

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003
# What the receive interface subscribes to (every getter read_state uses, and the status bits).
RECEIVE_VARIABLES = ("timestamp", "actual_q", "actual_qd", "robot_mode", "safety_mode", "runtime_state",
                     "speed_scaling", "robot_status_bits", "safety_status_bits")
DEFAULT_MAX_SPEED_RAD_S = 1.0  # the filter's cap; the MPC's own |u| <= 0.6 rad/s passes untouched
HARD_SPEED_LIMIT_RAD_S = 3.15  # RtdeLink never sends more than this, whatever the filter is configured to
DEFAULT_ACCELERATION_RAD_S2 = 1.4
DEFAULT_STOP_DECELERATION_RAD_S2 = 10.0  # ur_rtde's speedStop default
SHORT_LOCK_WAIT_S = 0.002  # a real-time call waits this long at most for another call into the control interface


def _now() -> float:
    return time.monotonic()


# ----------------------------------------------------------------------------------------------- robot state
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


# ----------------------------------------------------------------------------------------------- the filter
class SafeCommandFilter:
    """Joint-velocity commands in, commands fit for ``speedJ`` (or None) out; every refusal is counted by reason.

    ``require_playing=False`` drops the runtime-state condition (for a dry run, where no control script runs).
    ``mode="scale"`` (the default) divides the whole vector by the largest ratio |qd_i| / limit_i, so the command
    keeps its direction: a command that satisfies the controller's CBF constraints (affine in qd, satisfied by
    qd = 0 while the barrier is non-negative) still satisfies them after scaling. ``mode="clip"`` clips each joint.
    """

    REASONS = ("shape", "non_finite", "no_state", "disconnected", "safety_mode", "robot_mode", "runtime_state")

    def __init__(self, max_speed_rad_s: float | Sequence[float] = DEFAULT_MAX_SPEED_RAD_S, mode: str = "scale",
                 n_joints: int = N_JOINTS, require_playing: bool = True) -> None:
        limits = np.broadcast_to(np.asarray(max_speed_rad_s, dtype=float), (n_joints,)).copy() \
            if np.ndim(max_speed_rad_s) == 0 else np.asarray(max_speed_rad_s, dtype=float)
        if limits.shape != (n_joints,) or not np.all(np.isfinite(limits)) or np.any(limits <= 0):
            raise ConfigError(f"max_speed_rad_s {max_speed_rad_s!r}: expected a positive finite number or "
                              f"{n_joints} of them [rad/s]")
        if np.any(limits > HARD_SPEED_LIMIT_RAD_S):
            raise ConfigError(f"max_speed_rad_s {max_speed_rad_s!r}: above the UR5's {HARD_SPEED_LIMIT_RAD_S} rad/s")
        if mode not in ("scale", "clip"):
            raise ConfigError(f"mode {mode!r}: expected 'scale' or 'clip'")
        self.limits_rad_s = limits
        self.limits_rad_s.setflags(write=False)
        self.mode = mode
        self.n_joints = n_joints
        self.require_playing = require_playing  # False for a dry run: no control script plays then
        self.rejected: Counter[str] = Counter()
        self.passed = 0
        self.limited = 0
        self.last_reason: str | None = None
        self.last_message = ""

    def _refuse(self, reason: str, message: str) -> None:
        self.rejected[reason] += 1
        if reason != self.last_reason:  # log each change of reason once, not every cycle
            log.warning("command refused: %s", message)
        self.last_reason = reason
        self.last_message = message
        return None

    def filter(self, qd_rad_s, state: RobotState | None) -> np.ndarray | None:
        """The command to send, limited, or None (refused: see ``last_reason`` / ``rejected``)."""
        try:
            qd = np.asarray(qd_rad_s, dtype=float)
        except (TypeError, ValueError):
            return self._refuse("shape", f"command {qd_rad_s!r} is not numeric: expected {self.n_joints} joint "
                                "velocities [rad/s]")
        if qd.shape != (self.n_joints,):
            return self._refuse("shape", f"command of shape {qd.shape}: expected ({self.n_joints},) joint "
                                "velocities [rad/s]")
        if not np.all(np.isfinite(qd)):
            return self._refuse("non_finite", f"command {qd.tolist()} is not finite: expected finite joint "
                                "velocities [rad/s]")
        if state is None:
            return self._refuse("no_state", "no robot state yet: motion needs a known safety and robot mode")
        reason = state.motion_refusal()
        if reason == "runtime_state" and not self.require_playing:
            reason = None
        if reason is not None:
            return self._refuse(reason, f"robot not ready for motion ({state.describe()}); expected safety mode 1 "
                                "(normal), robot mode 7 (running), runtime state 2 (playing)")
        ratio = float(np.max(np.abs(qd) / self.limits_rad_s))
        if ratio > 1.0:
            self.limited += 1
            qd = qd / ratio if self.mode == "scale" else np.clip(qd, -self.limits_rad_s, self.limits_rad_s)
        self.passed += 1
        if self.last_reason is not None:
            log.info("commands accepted again (after %s)", self.last_reason)
        self.last_reason = None
        return qd

    def counts(self) -> dict[str, int]:
        return {"passed": self.passed, "limited": self.limited, **{r: self.rejected.get(r, 0) for r in self.REASONS}}


# ----------------------------------------------------------------------------------------------- the watchdog
@dataclass(frozen=True)
class WatchdogVerdict:
    ok: bool
    reasons: tuple[str, ...]  # "no_command", "command_stale", "no_state", "state_stale"
    command_age_s: float | None  # local time since the last command
    state_age_s: float | None  # local time since the robot's timestamp last advanced

    def describe(self) -> str:
        if self.ok:
            return "fresh"
        parts = []
        for r in self.reasons:
            if r == "command_stale":
                parts.append(f"no command for {self.command_age_s:.3f} s")
            elif r == "state_stale":
                parts.append(f"robot timestamp not advancing for {self.state_age_s:.3f} s")
            elif r == "no_command":
                parts.append("no command yet")
            elif r == "no_state":
                parts.append("no robot state yet")
        return ", ".join(parts)


class Watchdog:
    """Stop when commands stop coming or the robot's clock stops advancing.

    Feed it every command (`feed_command`) and every robot state read (`feed_state(state.timestamp_s)`); `check()`
    tells whether motion may continue. Times are local monotonic seconds (injectable `clock` for tests).
    """

    def __init__(self, command_timeout_s: float = 0.1, state_timeout_s: float = 0.05,
                 clock: Callable[[], float] = _now) -> None:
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


# ----------------------------------------------------------------------------------------------- resuming
POSE_TOLERANCE_RAD = 0.05  # the arm must stand within this of the expected pose (start pose, or where the link left it)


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
    reason = state.motion_refusal()
    if reason == "runtime_state" and not require_playing:
        reason = None
    if reason is not None:
        return ResumeCheck(reason, f"robot not ready for motion ({state.describe()})")
    if expected_q_rad is not None:
        err = np.abs(np.asarray(state.q_rad, dtype=float) - np.asarray(expected_q_rad, dtype=float))
        tol = np.broadcast_to(np.asarray(tolerance_rad, dtype=float), err.shape)
        bad = np.flatnonzero(~(err <= tol))
        if bad.size:
            j = int(bad[np.argmax(err[bad] - tol[bad])])
            return ResumeCheck("pose_moved", f"the arm is at q={np.round(state.q_rad, 4).tolist()} rad, expected "
                               f"q={np.round(np.asarray(expected_q_rad, dtype=float), 4).tolist()} rad (joint {j} "
                               f"differs by {err[j]:.3f} rad > {tol[j]:.3f} rad): was it moved while the link was "
                               "down? Check the cell, move it back or restart the gateway")
    if not controller_alive:
        return ResumeCheck("controller_gone", "the controller's liveliness token is gone")
    return ResumeCheck(None, "robot state fresh, safety mode normal, robot mode running"
                       + (", program running" if require_playing else "") + ", pose as expected, controller alive")


# ----------------------------------------------------------------------------------------------- the clock
class HostClockMap:
    """The robot's clock (``getTimestamp()``: seconds since its controller started) mapped onto the host clock.

    ``t_host = t_robot + offset_s``, the offset fixed at the first sample of every link (a new `link_epoch`) and
    when the robot's clock goes back (a restarted controller): ``offset_s = host time of that sample's arrival -
    t_robot``. It then stays fixed for the link's life, so the published times advance exactly as the robot's
    (freshness is judged on the robot's own timestamp, never on the mapped one). The mapped time never goes back:
    a new offset that would put a sample at or before the last one published is raised to just after it.
    """

    MIN_STEP_S = 1e-6

    def __init__(self) -> None:
        self.offset_s: float | None = None
        self.link_epoch: object = None
        self.estimates = 0  # how often the offset was (re)estimated
        self.last_robot_s: float | None = None
        self.last_host_s: float | None = None

    def map(self, t_robot_s: float, t_host_arrival_s: float, link_epoch: object = 0) -> float:
        """The host time [s] of a robot sample taken at `t_robot_s`, which arrived at host time `t_host_arrival_s`."""
        restarted = self.last_robot_s is not None and t_robot_s < self.last_robot_s
        if self.offset_s is None or link_epoch != self.link_epoch or restarted:
            offset = t_host_arrival_s - t_robot_s
            if self.last_host_s is not None and t_robot_s + offset <= self.last_host_s:
                offset = self.last_host_s + self.MIN_STEP_S - t_robot_s
            self.offset_s = offset
            self.link_epoch = link_epoch
            self.estimates += 1
        self.last_robot_s = t_robot_s
        t = t_robot_s + self.offset_s
        self.last_host_s = t
        return t


# ----------------------------------------------------------------------------------------------- probing
def _recv_exact(sock: socket.socket, n: int, deadline: float) -> bytes:
    data = b""
    while len(data) < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError("timed out")
        sock.settimeout(remaining)
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("closed by the robot")
        data += chunk
    return data


def probe_robot(host: str, timeout_s: float = 0.5, control: bool = True) -> str | None:
    """Check with plain sockets (interruptible, under `timeout_s` each) that the robot answers on its ports.

    Returns None when it does, else what failed. RTDE 30004: a protocol-version request must be answered; with
    `control`, also the dashboard 29999 must greet and the script port 30003 accept. Harmless for a real robot.
    """
    deadline = time.monotonic() + timeout_s
    try:
        with socket.create_connection((host, RTDE_PORT), timeout=timeout_s) as s:
            s.sendall(struct.pack(">HBH", 5, ord("V"), 2))
            size, ptype = struct.unpack(">HB", _recv_exact(s, 3, deadline))
            if ptype != ord("V") or size < 4:
                return f"RTDE {host}:{RTDE_PORT} answered package type {ptype} size {size}: expected 'V'"
            _recv_exact(s, size - 3, deadline)
    except (OSError, TimeoutError, ConnectionError) as e:
        return f"RTDE {host}:{RTDE_PORT}: {type(e).__name__}: {e}"
    if not control:
        return None
    deadline = time.monotonic() + timeout_s
    try:
        with socket.create_connection((host, DASHBOARD_PORT), timeout=timeout_s) as s:
            greeting = b""
            while b"\n" not in greeting:
                greeting += _recv_exact(s, 1, deadline)
    except (OSError, TimeoutError, ConnectionError) as e:
        return f"dashboard {host}:{DASHBOARD_PORT}: {type(e).__name__}: {e}"
    try:
        with socket.create_connection((host, SCRIPT_PORT), timeout=timeout_s):
            pass
    except OSError as e:
        return f"script port {host}:{SCRIPT_PORT}: {type(e).__name__}: {e}"
    return None


# ----------------------------------------------------------------------------------------------- the link
@dataclass(frozen=True)
class LinkEvent:
    at_s: float  # local monotonic time
    kind: str  # connected, connect_failed, connect_timeout, lost, reconnected, stale, fresh, rearmed, ...
    message: str


def _default_receive_factory(host: str, frequency_hz: float, variables: Sequence[str]):
    import rtde_receive

    return rtde_receive.RTDEReceiveInterface(host, frequency_hz, list(variables))


def _default_control_factory(host: str, frequency_hz: float):
    import rtde_control

    return rtde_control.RTDEControlInterface(host, frequency_hz)


class _HangGuard:
    """Exit with a traceback if the guarded block (a ur_rtde connect) hangs holding the GIL for `seconds`.

    faulthandler's timer runs in a C thread that needs no GIL, so it fires even when every Python thread is stuck.
    It is process-wide: concurrent guarded connects (several links in one process) share it.
    """

    def __init__(self, seconds: float | None, what: str) -> None:
        self.seconds, self.what = seconds, what

    def __enter__(self):
        if self.seconds:
            faulthandler.dump_traceback_later(self.seconds, exit=True)
        return self

    def __exit__(self, *exc):
        if self.seconds:
            faulthandler.cancel_dump_traceback_later()
        return False


@dataclass
class _Call:
    """The outcome of a blocking call run in a helper thread."""

    done: threading.Event = field(default_factory=threading.Event)
    value: object = None
    error: BaseException | None = None


def _run_with_timeout(fn: Callable[[], object], timeout_s: float, name: str) -> _Call:
    call = _Call()

    def target():
        try:
            call.value = fn()
        except BaseException as e:  # noqa: BLE001 - reported to the caller
            call.error = e
        finally:
            call.done.set()

    threading.Thread(target=target, name=name, daemon=True).start()
    call.done.wait(timeout_s)
    return call


class RtdeLink:
    """The gateway's RTDE link to one UR: ur_rtde objects built and kept alive off the real-time path.

    Real-time calls (return at once, never raise): :meth:`read_state`, :meth:`read_timestamp`, :meth:`speed_j`,
    :meth:`stop`, :meth:`kick_watchdog`. Blocking calls (run with timeouts): :meth:`connect`, :meth:`speed_stop`,
    :meth:`set_watchdog`, :meth:`close`. :meth:`start` runs a supervisor thread that reconnects a lost link (and
    says so, in `events` and the log), warns when the robot's clock stops advancing, and re-uploads the control
    script after the robot ended it (a protective stop, the robot-side watchdog) once the robot is normal again.

    With `reconnect=False` a lost link is reported and left down (the gateway's link process exits then and is
    replaced by a fresh one: ur_rtde's own ``reconnect()`` is what races its receive thread, see
    :mod:`fasm.ur_gateway.link_process`).

    With `dry_run` only the receive interface is built: the state streams, commands are logged and counted, no
    speedJ is ever called. `receive_factory` / `control_factory` / `probe` replace ur_rtde and the socket probe in
    tests.
    """

    def __init__(self, host: str, *, frequency_hz: float = -1.0, dry_run: bool = False,
                 connect_timeout_s: float = 5.0, probe_timeout_s: float = 0.5,
                 watchdog_min_frequency_hz: float | None = 10.0,
                 stop_deceleration_rad_s2: float = DEFAULT_STOP_DECELERATION_RAD_S2,
                 state_timeout_s: float = 0.05, auto_rearm: bool = True, hang_guard_s: float | None = 30.0,
                 reconnect: bool = True, receive_variables: Sequence[str] = RECEIVE_VARIABLES,
                 receive_factory: Callable | None = None, control_factory: Callable | None = None,
                 probe: Callable[[str, float, bool], str | None] | None = probe_robot,
                 on_event: Callable[[LinkEvent], None] | None = None, clock: Callable[[], float] = _now) -> None:
        if watchdog_min_frequency_hz is not None and not watchdog_min_frequency_hz > 0:
            raise ConfigError(f"watchdog_min_frequency_hz {watchdog_min_frequency_hz!r}: expected > 0 Hz or None")
        if not stop_deceleration_rad_s2 > 0:
            raise ConfigError(f"stop_deceleration_rad_s2 {stop_deceleration_rad_s2!r}: expected > 0 rad/s^2")
        self.host = host
        self.frequency_hz = frequency_hz
        self.dry_run = dry_run
        self.connect_timeout_s = connect_timeout_s
        self.probe_timeout_s = probe_timeout_s
        self.watchdog_min_frequency_hz = watchdog_min_frequency_hz
        self.stop_deceleration_rad_s2 = stop_deceleration_rad_s2
        self.auto_rearm = auto_rearm
        self.hang_guard_s = hang_guard_s
        self.reconnect = reconnect  # False: a lost link stays lost (its process is replaced instead)
        self.receive_variables = tuple(receive_variables)
        self._receive_factory = receive_factory or _default_receive_factory
        self._control_factory = control_factory or _default_control_factory
        self._probe = probe
        self._on_event = on_event
        self.clock = clock
        self._receive = None
        self._control = None
        self._graveyard: list = []  # replaced ur_rtde objects: destroying one holds the GIL 0.5 s
        self._receive_lock = threading.Lock()
        self._control_lock = threading.Lock()  # held by every call into the control interface (see is_connected)
        self._control_was_connected = False
        self._connect_lock = threading.Lock()
        self._freshness = Watchdog(command_timeout_s=1.0, state_timeout_s=state_timeout_s, clock=clock)
        self.events: deque[LinkEvent] = deque(maxlen=500)
        self.counters: Counter[str] = Counter()
        self.dry_run_log: deque[tuple[float, tuple[float, ...], float]] = deque(maxlen=1000)
        self.last_state: RobotState | None = None
        self.connected_once = False
        self._lost_at: float | None = None
        self._builder: _Call | None = None
        self._last_failure: tuple[str, str] | None = None
        self._last_connect_at = -math.inf
        self.reconnect_interval_s = 0.5
        self._stale_reported = False
        self._last_rearm_at = -math.inf
        self._supervisor: threading.Thread | None = None
        self._stop_supervisor = threading.Event()
        self._closed = False

    # -------------------------------------------------------------------------------------------- events
    def _event(self, kind: str, message: str) -> LinkEvent:
        ev = LinkEvent(self.clock(), kind, message)
        self.events.append(ev)
        level = logging.INFO if kind in ("connected", "reconnected", "fresh", "rearmed", "closed") else logging.WARNING
        log.log(level, "RTDE link %s: %s: %s", self.host, kind, message)
        if self._on_event is not None:
            try:
                self._on_event(ev)
            except Exception:  # noqa: BLE001 - a listener must not break the link
                log.exception("on_event listener failed")
        return ev

    def event_kinds(self) -> list[str]:
        return [e.kind for e in self.events]

    # ------------------------------------------------------------------------------------------ building
    @property
    def receive(self):
        return self._receive

    @property
    def control(self):
        return self._control

    def is_connected(self) -> bool:
        """Both interfaces (the receive one only, in dry-run) report a connection. Not a freshness test."""
        r = self._receive
        try:
            return r is not None and bool(r.isConnected()) and (self.dry_run or self._control_connected())
        except Exception:  # noqa: BLE001
            return False

    def _control_connected(self) -> bool:
        """The control interface's isConnected(), asked only under the control lock.

        ur_rtde is not thread-safe across its error paths: a speedJ that hits a broken socket disconnects and
        reconnects the interface in the calling thread (RTDEControlInterface::sendCommand), and any other call into
        the object meanwhile (even isConnected()) can crash the process (seen as SIGSEGV against the emulator's
        `drop`). So every call goes through the lock; while another call holds it, the last answer is given.
        """
        c = self._control
        if c is None:
            return False
        if not self._control_lock.acquire(blocking=False):
            return self._control_was_connected
        try:
            self._control_was_connected = bool(c.isConnected())
        except Exception:  # noqa: BLE001
            self._control_was_connected = False
        finally:
            self._control_lock.release()
        return self._control_was_connected

    def connect(self, timeout_s: float | None = None) -> bool:
        """Probe the robot, then build or reconnect the ur_rtde interfaces in a helper thread; True when up.

        Blocking (up to `timeout_s`, default `connect_timeout_s`): never call it from the real-time loop.
        """
        timeout_s = self.connect_timeout_s if timeout_s is None else timeout_s
        if not self._connect_lock.acquire(timeout=timeout_s):
            self._event("connect_timeout", "another connect is still running")
            return False
        try:
            self._last_connect_at = self.clock()
            was_lost = self._lost_at is not None
            if self._builder is not None and not self._builder.done.is_set():
                return self._fail("connect_timeout", "the previous ur_rtde connect is still running")
            if self._probe is not None:
                problem = self._probe(self.host, self.probe_timeout_s, not self.dry_run)
                if problem is not None:
                    return self._fail("connect_failed", f"robot does not answer ({problem}); ur_rtde not called")
            self._builder = call = _run_with_timeout(self._build, timeout_s, f"rtde-connect-{self.host}")
            if not call.done.is_set():
                return self._fail("connect_timeout", f"ur_rtde did not connect within {timeout_s:.1f} s (left "
                                  "running in its thread)")
            if call.error is not None:
                return self._fail("connect_failed", f"{type(call.error).__name__}: {call.error}")
            self._last_failure = None
            if was_lost:
                down = self.clock() - self._lost_at
                self.counters["reconnected"] += 1
                self._event("reconnected", f"link back after {down:.2f} s"
                            f"{' (dry run)' if self.dry_run else ''}")
            else:
                self._event("connected", f"RTDE link up{' (dry run: speedJ is never called)' if self.dry_run else ''}")
            self._lost_at = None
            self.connected_once = True
            self._stale_reported = False
            return True
        finally:
            self._connect_lock.release()

    def _fail(self, kind: str, message: str) -> bool:
        """Count a failed connect; report it when it differs from the previous one (no event storm while down)."""
        self.counters[kind] += 1
        if (kind, message) != self._last_failure:
            self._last_failure = (kind, message)
            self._event(kind, message)
        return False

    def _build(self) -> None:
        """In the helper thread: receive first (so state streams even when control fails), then control."""
        with self._receive_lock:
            r = self._receive
            if r is None:
                with _HangGuard(self.hang_guard_s, "RTDEReceiveInterface()"):
                    self._receive = self._receive_factory(self.host, self.frequency_hz, self.receive_variables)
            elif not r.isConnected():
                with _HangGuard(self.hang_guard_s, "RTDEReceiveInterface.reconnect()"):
                    r.reconnect()
                if not r.isConnected():
                    raise ConnectionError("RTDEReceiveInterface.reconnect() left it disconnected")
        if self.dry_run:
            return
        with self._control_lock:
            c = self._control
            if c is None:
                with _HangGuard(self.hang_guard_s, "RTDEControlInterface()"):
                    self._control = c = self._control_factory(self.host, self.frequency_hz)
            elif not c.isConnected():
                try:
                    with _HangGuard(self.hang_guard_s, "RTDEControlInterface.reconnect()"):
                        c.reconnect()
                except Exception as e:  # noqa: BLE001 - rebuild instead
                    log.warning("RTDEControlInterface.reconnect() failed (%s): building a new one", e)
                    self._retire(c)
                    self._control = None
                    with _HangGuard(self.hang_guard_s, "RTDEControlInterface()"):
                        self._control = c = self._control_factory(self.host, self.frequency_hz)
            self._wait_program_running(c, 5.0)
            if self.watchdog_min_frequency_hz is not None:
                if not c.setWatchdog(self.watchdog_min_frequency_hz):
                    raise ConnectionError(f"setWatchdog({self.watchdog_min_frequency_hz}) failed")

    @staticmethod
    def _wait_program_running(c, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if c.isProgramRunning():
                return True
            time.sleep(0.005)
        return False

    def _retire(self, obj) -> None:
        """Disconnect a replaced ur_rtde object (GIL released) and keep it: its destructor would hold the GIL."""
        try:
            obj.disconnect()
        except Exception:  # noqa: BLE001
            pass
        self._graveyard.append(obj)

    # ------------------------------------------------------------------------------------------ real time
    def read_state(self) -> RobotState | None:
        """The latest robot state (None before the first connection); never blocks, never raises."""
        r = self._receive
        if r is None or not self._receive_lock.acquire(blocking=False):
            return None
        try:
            now = self.clock()
            state = RobotState(
                timestamp_s=float(r.getTimestamp()),
                q_rad=np.array(r.getActualQ(), dtype=float),
                qd_rad_s=np.array(r.getActualQd(), dtype=float),
                safety_mode=int(r.getSafetyMode()),
                robot_mode=int(r.getRobotMode()),
                runtime_state=int(r.getRuntimeState()),
                speed_scaling=float(r.getSpeedScaling()),
                connected=bool(r.isConnected()),
                received_at_s=now,
            )
        except Exception as e:  # noqa: BLE001
            self.counters["read_error"] += 1
            log.debug("read_state failed: %s", e)
            return None
        finally:
            self._receive_lock.release()
        self._freshness.feed_state(state.timestamp_s, now)
        self.last_state = state
        return state

    def read_timestamp(self) -> float | None:
        """Only the robot's clock (``getTimestamp()``, about 1 us against 17 us for :meth:`read_state`), for a loop
        that polls for the next sample; None before the first connection or while a reconnect holds the interface.
        Never blocks, never raises; feeds nothing (call :meth:`read_state` when it advanced)."""
        r = self._receive
        if r is None or not self._receive_lock.acquire(blocking=False):
            return None
        try:
            return float(r.getTimestamp())
        except Exception:  # noqa: BLE001
            self.counters["read_error"] += 1
            return None
        finally:
            self._receive_lock.release()

    def state_fresh(self) -> bool:
        """The robot's timestamp advanced within `state_timeout_s` (judged at the last read_state)."""
        return self._freshness.state_fresh()

    def _valid(self, qd, acceleration: float) -> list[float] | None:
        try:
            v = [float(x) for x in qd]
        except (TypeError, ValueError):
            return None
        if len(v) != N_JOINTS or not all(math.isfinite(x) and abs(x) <= HARD_SPEED_LIMIT_RAD_S for x in v):
            return None
        if not (math.isfinite(acceleration) and 0 < acceleration <= 40.0):
            return None
        return v

    def speed_j(self, qd_rad_s, acceleration_rad_s2: float = DEFAULT_ACCELERATION_RAD_S2) -> bool:
        """Send one joint-velocity command (speedJ). False when refused or not sent; True is no acknowledgement.

        The last line of defence: a non-finite, wrong-length or faster-than-the-UR5 command is refused here too.
        """
        v = self._valid(qd_rad_s, acceleration_rad_s2)
        if v is None:
            self.counters["speed_j_refused"] += 1
            log.error("speed_j refused %r (acceleration %r): expected %d finite joint velocities within %.2f rad/s",
                      qd_rad_s, acceleration_rad_s2, N_JOINTS, HARD_SPEED_LIMIT_RAD_S)
            return False
        if self.dry_run:
            self.dry_run_log.append((self.clock(), tuple(v), float(acceleration_rad_s2)))
            self.counters["dry_run_commands"] += 1
            log.debug("dry run: speedJ(%s, %.3f) not sent", v, acceleration_rad_s2)
            return True
        return self._control_call("speed_j", lambda c: c.speedJ(v, float(acceleration_rad_s2), 0.0))

    def stop(self, deceleration_rad_s2: float | None = None) -> bool:
        """Brake now with speedJ(0, deceleration): never blocks (unlike speedStop) so it suits the real-time path."""
        dec = self.stop_deceleration_rad_s2 if deceleration_rad_s2 is None else deceleration_rad_s2
        self.counters["stop"] += 1
        if self.dry_run:
            self.dry_run_log.append((self.clock(), (0.0,) * N_JOINTS, float(dec)))
            return True
        return self._control_call("stop", lambda c: c.speedJ([0.0] * N_JOINTS, float(dec), 0.0))

    def kick_watchdog(self) -> bool:
        """Keep the robot-side watchdog fed while not commanding (speedJ feeds it too)."""
        if self.dry_run or self.watchdog_min_frequency_hz is None:
            return True
        return self._control_call("kick_watchdog", lambda c: c.kickWatchdog())

    def _control_call(self, what: str, fn, wait_s: float = SHORT_LOCK_WAIT_S) -> bool:
        c = self._control
        if c is None:
            self.counters[f"{what}_no_link"] += 1
            return False
        # wait out a short holder (an isConnected() of the supervisor, a kick), never a reconnect or a speedStop
        if not self._control_lock.acquire(timeout=wait_s):
            self.counters[f"{what}_busy"] += 1
            return False
        try:
            # the receive interface sees a dropped link as soon as the control one: no send then (a send into a
            # broken socket makes ur_rtde reconnect inside the call, racing its own receive thread)
            r = self._receive
            if not c.isConnected() or (r is not None and not r.isConnected()):
                self.counters[f"{what}_no_link"] += 1
                return False
            return bool(fn(c))
        except Exception as e:  # noqa: BLE001
            self.counters[f"{what}_error"] += 1
            log.warning("%s failed: %s", what, e)
            return False
        finally:
            self._control_lock.release()

    # ------------------------------------------------------------------------------------------ blocking
    def speed_stop(self, timeout_s: float = 2.0) -> bool:
        """speedStop(deceleration) and wait (up to `timeout_s`) for the arm to stand still; for shutdown and faults.

        speedJ(0) goes first, at once. ur_rtde's speedStop blocks until the robot reports it done, and for ever on a
        frozen link, so it is only called while the robot's clock advances, in a helper thread with a timeout.
        """
        sent = self.stop()
        if self.dry_run:
            return True
        c = self._control
        if c is None:
            return False
        self.read_state()
        if not self.state_fresh():
            self._event("speed_stop_skipped", "robot state stale: sent speedJ(0) only; the robot-side watchdog "
                        "stops the arm if the link is gone")
            return False

        def do():
            with self._control_lock:
                return c.speedStop(self.stop_deceleration_rad_s2)

        call = _run_with_timeout(do, timeout_s, f"rtde-speedstop-{self.host}")
        if not call.done.is_set():
            self._event("speed_stop_timeout", f"speedStop did not return within {timeout_s:.1f} s")
            return False
        if call.error is not None:
            self._event("speed_stop_failed", f"{type(call.error).__name__}: {call.error}")
            return False
        return bool(call.value) and sent

    def set_watchdog(self, min_frequency_hz: float, timeout_s: float = 2.0) -> bool:
        """Arm the robot-side watchdog: the control script stops when inputs stop for 1/min_frequency_hz."""
        if not min_frequency_hz > 0:
            raise ConfigError(f"min_frequency_hz {min_frequency_hz!r}: expected > 0 Hz")
        self.watchdog_min_frequency_hz = min_frequency_hz
        if self.dry_run or self._control is None:
            return self.dry_run
        c = self._control

        def do():
            with self._control_lock:
                return c.setWatchdog(min_frequency_hz)

        call = _run_with_timeout(do, timeout_s, f"rtde-setwatchdog-{self.host}")
        return call.done.is_set() and call.error is None and bool(call.value)

    def rearm(self, timeout_s: float = 5.0) -> bool:
        """Re-upload the control script (the robot ended it) and re-arm the robot-side watchdog."""
        c = self._control
        if c is None or self.dry_run:
            return False

        def do():
            with self._control_lock:
                c.reuploadScript()
                if not self._wait_program_running(c, timeout_s):
                    raise TimeoutError("the control script did not start")
                if self.watchdog_min_frequency_hz is not None and not c.setWatchdog(self.watchdog_min_frequency_hz):
                    raise ConnectionError("setWatchdog failed")
                return True

        self._last_rearm_at = self.clock()
        call = _run_with_timeout(do, timeout_s + 1.0, f"rtde-rearm-{self.host}")
        if call.done.is_set() and call.error is None:
            self.counters["rearmed"] += 1
            self._event("rearmed", "control script re-uploaded" + (
                f", robot-side watchdog at {self.watchdog_min_frequency_hz} Hz" if self.watchdog_min_frequency_hz
                else ""))
            return True
        self._event("rearm_failed", f"{call.error or 'timed out'}")
        return False

    # ----------------------------------------------------------------------------------------- supervisor
    def supervise_once(self) -> None:
        """One supervisor round (the thread of :meth:`start` calls it; tests may call it directly)."""
        if self._closed:
            return
        if self._receive is None or not self.is_connected():
            if self._receive is not None and self._lost_at is None:
                self._lost_at = self.clock()
                self._last_connect_at = -math.inf  # the first reconnect attempt goes at once
                self.counters["lost"] += 1
                what = []
                try:
                    if not self._receive.isConnected():
                        what.append("receive")
                    if not self.dry_run and not self._control_connected():
                        what.append("control")
                except Exception:  # noqa: BLE001
                    pass
                self._event("lost", f"{' and '.join(what) or 'link'} interface disconnected"
                            + ("; reconnecting" if self.reconnect else ""))
            if self.reconnect and self.clock() - self._last_connect_at >= self.reconnect_interval_s:
                self.connect()
            return
        state = self.read_state()
        if state is None:
            return
        if not self.state_fresh():
            if not self._stale_reported:
                self._stale_reported = True
                self.counters["stale"] += 1
                self._event("stale", f"robot timestamp stuck at {state.timestamp_s:.3f} s although ur_rtde reports "
                            "connected (frozen controller or network?)")
            return
        if self._stale_reported:
            self._stale_reported = False
            self._event("fresh", f"robot timestamp advancing again ({state.timestamp_s:.3f} s)")
        if (self.auto_rearm and not self.dry_run and self._control is not None
                and state.safety_mode == SAFETY_MODE_NORMAL and state.robot_mode == ROBOT_MODE_RUNNING
                and state.runtime_state != RUNTIME_PLAYING and self.clock() - self._last_rearm_at > 2.0):
            running = True
            if self._control_lock.acquire(blocking=False):  # see _control_connected
                try:
                    running = bool(self._control.isProgramRunning())
                except Exception:  # noqa: BLE001
                    running = True
                finally:
                    self._control_lock.release()
            if not running:
                self.rearm()

    def start(self, period_s: float = 0.1) -> None:
        """Run the supervisor in a daemon thread (connecting first if need be)."""
        if self._supervisor is not None:
            return
        self._stop_supervisor.clear()

        def loop():
            while not self._stop_supervisor.is_set():
                try:
                    self.supervise_once()
                except Exception:  # noqa: BLE001 - the supervisor must keep running
                    log.exception("RTDE link supervisor round failed")
                self._stop_supervisor.wait(period_s)

        self._supervisor = threading.Thread(target=loop, name=f"rtde-supervisor-{self.host}", daemon=True)
        self._supervisor.start()

    def close(self, timeout_s: float = 3.0) -> None:
        """Stop the arm (speedStop when the link is fresh), stop the supervisor, disconnect. Blocking."""
        if self._closed:
            return
        self._stop_supervisor.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout_s)
            self._supervisor = None
        if self._control is not None and not self.dry_run:
            self.speed_stop(timeout_s)
        self._closed = True
        objs = [o for o in (self._control, self._receive) if o is not None]

        def do():
            for o in objs:
                try:
                    o.disconnect()
                except Exception:  # noqa: BLE001
                    pass

        call = _run_with_timeout(do, timeout_s, f"rtde-close-{self.host}")
        if not call.done.is_set():
            log.warning("RTDE link %s: disconnect did not finish within %.1f s", self.host, timeout_s)
        self._event("closed", "link closed")
        # the objects (and the graveyard) die with this RtdeLink: 0.5 s of GIL each, off the real-time path


# ----------------------------------------------------------------------------------------------- frames
def rotation_matrix_from_rotvec(rotvec) -> np.ndarray:
    """Rodrigues: the rotation by |rotvec| [rad] about rotvec / |rotvec| (UR's pose convention)."""
    r = np.asarray(rotvec, dtype=float)
    if r.shape != (3,) or not np.all(np.isfinite(r)):
        raise ValueError(f"rotation vector {rotvec!r}: expected 3 finite numbers [rad]")
    theta = float(np.linalg.norm(r))
    k = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    if theta < 1e-12:
        return np.eye(3) + k
    k /= theta
    return np.eye(3) + math.sin(theta) * k + (1.0 - math.cos(theta)) * (k @ k)


def rotvec_from_rotation_matrix(rotation) -> np.ndarray:
    """The rotation vector (angle in [0, pi] times the unit axis) of a rotation matrix; stable near 0 and pi."""
    m = np.asarray(rotation, dtype=float)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise ValueError(f"rotation {rotation!r}: expected a finite 3 x 3 matrix")
    w = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])  # 2 sin(theta) axis
    cos = (float(np.trace(m)) - 1.0) / 2.0
    theta = math.atan2(0.5 * float(np.linalg.norm(w)), cos)  # accurate over all of [0, pi], unlike acos
    if theta < 1e-6:
        return 0.5 * w
    if math.pi - theta > 1e-4:
        return theta / (2.0 * math.sin(theta)) * w
    # near pi: the axis from the symmetric part (k k^T = (sym(R) - cos I) / (1 - cos)), its sign from w
    kk = ((m + m.T) / 2.0 - cos * np.eye(3)) / (1.0 - cos)
    i = int(np.argmax(np.diag(kk)))
    axis = kk[:, i] / math.sqrt(max(kk[i, i], 1e-300))
    if float(np.dot(axis, w)) < 0:
        axis = -axis
    return theta * axis / np.linalg.norm(axis)


R_BASE_LINK_BASE = np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])  # Rz(pi)
R_BASE_LINK_BASE.setflags(write=False)


def T_base_link_base() -> np.ndarray:
    """The 4 x 4 pose of UR's `base` frame in the URDF `base_link` frame: a rotation by pi about z."""
    T = np.eye(4)
    T[:3, :3] = R_BASE_LINK_BASE
    return T


def base_link_from_ur_base(position_base_m, rotvec_base_rad) -> tuple[np.ndarray, np.ndarray]:
    """A Cartesian pose (position [m], rotation vector [rad]) in UR `base` -> the same pose in URDF `base_link`."""
    p = np.asarray(position_base_m, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"position {position_base_m!r}: expected 3 finite numbers [m]")
    R = R_BASE_LINK_BASE @ rotation_matrix_from_rotvec(rotvec_base_rad)
    return R_BASE_LINK_BASE @ p, rotvec_from_rotation_matrix(R)


def ur_base_from_base_link(position_base_link_m, rotvec_base_link_rad) -> tuple[np.ndarray, np.ndarray]:
    """A Cartesian pose in URDF `base_link` -> the same pose in UR `base` (what RTDE's TCP pose and speedL use)."""
    p = np.asarray(position_base_link_m, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"position {position_base_link_m!r}: expected 3 finite numbers [m]")
    R = R_BASE_LINK_BASE.T @ rotation_matrix_from_rotvec(rotvec_base_link_rad)
    return R_BASE_LINK_BASE.T @ p, rotvec_from_rotation_matrix(R)
