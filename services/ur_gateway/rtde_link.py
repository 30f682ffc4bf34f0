"""The gateway's RTDE link to one UR: the ur_rtde ``RTDEReceiveInterface`` / ``RTDEControlInterface``, built and
rebuilt away from the real-time path, behind real-time calls (``read_state``, ``read_timestamp``, ``speed_j``,
``stop``, ``kick_watchdog``) that all return at once.

What ur_rtde 1.6.5 does under faults, measured against the UR emulator (:mod:`fasm.ur_emulator`), and why RtdeLink
is built so:

- a constructor (or ``reconnect()``) talking to a peer that accepts and never answers hangs for ever **holding the
  GIL**: not even ``Thread.join(timeout)`` in another thread returns. RtdeLink therefore first probes the robot with
  plain Python sockets under a timeout (:func:`~fasm.ur_gateway.probe.probe_robot`) and calls ur_rtde only when the
  robot answered. Against the remaining race (the robot freezes between the probe and the constructor)
  ``hang_guard_s`` arms :func:`faulthandler.dump_traceback_later`: a hung process prints where it hangs and exits,
  for its supervisor to restart it, instead of hanging silently;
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
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence

import numpy as np

from fasm.errors import ConfigError
from fasm.ur_gateway.probe import probe_robot
from fasm.ur_gateway.protocol import ROBOT_MODE_RUNNING, RUNTIME_PLAYING, SAFETY_MODE_NORMAL
from fasm.ur_gateway.robot import (
    DEFAULT_ACCELERATION_RAD_S2, DEFAULT_STOP_DECELERATION_RAD_S2, HARD_SPEED_LIMIT_RAD_S, N_JOINTS, RobotState,
    speedj_arguments,
)
from fasm.ur_gateway.supervision import Call, EventLog, LinkEvent, Supervisor, run_with_timeout
from fasm.ur_gateway.watchdog import Watchdog

log = logging.getLogger("fasm.ur_gateway")

# What the receive interface subscribes to (every getter read_state uses, and the status bits).
RECEIVE_VARIABLES = ("timestamp", "actual_q", "actual_qd", "robot_mode", "safety_mode", "runtime_state",
                     "speed_scaling", "robot_status_bits", "safety_status_bits")
SHORT_LOCK_WAIT_S = 0.002  # a real-time call waits this long at most for another call into the control interface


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
                 on_event: Callable[[LinkEvent], None] | None = None, clock: Callable[[], float] = time.monotonic) -> None:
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
        self.clock = clock
        self._receive = None
        self._control = None
        self._graveyard: list = []  # replaced ur_rtde objects: destroying one holds the GIL 0.5 s
        self._receive_lock = threading.Lock()
        self._control_lock = threading.Lock()  # held by every call into the control interface (see is_connected)
        self._control_was_connected = False
        self._connect_lock = threading.Lock()
        self._freshness = Watchdog(command_timeout_s=1.0, state_timeout_s=state_timeout_s, clock=clock)
        self._events = EventLog(host, clock, on_event)
        self.events = self._events.events
        self.counters: Counter[str] = Counter()
        self.dry_run_log: deque[tuple[float, tuple[float, ...], float]] = deque(maxlen=1000)
        self.last_state: RobotState | None = None
        self.connected_once = False
        self._lost_at: float | None = None
        self._builder: Call | None = None
        self._last_failure: tuple[str, str] | None = None
        self._last_connect_at = -math.inf
        self.reconnect_interval_s = 0.5
        self._stale_reported = False
        self._last_rearm_at = -math.inf
        self._supervisor = Supervisor(self.supervise_once, f"rtde-supervisor-{host}", "RTDE link supervisor")
        self._closed = False

    # -------------------------------------------------------------------------------------------- events
    def _event(self, kind: str, message: str) -> LinkEvent:
        return self._events.emit(kind, message)

    def event_kinds(self) -> list[str]:
        return self._events.kinds()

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
            lost_at = self._lost_at  # None on a first connect
            if self._builder is not None and not self._builder.done.is_set():
                return self._fail("connect_timeout", "the previous ur_rtde connect is still running")
            if self._probe is not None:
                problem = self._probe(self.host, self.probe_timeout_s, not self.dry_run)
                if problem is not None:
                    return self._fail("connect_failed", f"robot does not answer ({problem}); ur_rtde not called")
            self._builder = call = run_with_timeout(self._build, timeout_s, f"rtde-connect-{self.host}")
            if not call.done.is_set():
                return self._fail("connect_timeout", f"ur_rtde did not connect within {timeout_s:.1f} s (left "
                                  "running in its thread)")
            if call.error is not None:
                return self._fail("connect_failed", f"{type(call.error).__name__}: {call.error}")
            self._last_failure = None
            if lost_at is not None:
                down = self.clock() - lost_at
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

    def speed_j(self, qd_rad_s, acceleration_rad_s2: float = DEFAULT_ACCELERATION_RAD_S2) -> bool:
        """Send one joint-velocity command (speedJ). False when refused or not sent; True is no acknowledgement.

        The last line of defence: a non-finite, wrong-length or faster-than-the-UR5 command is refused here too.
        """
        v = speedj_arguments(qd_rad_s, acceleration_rad_s2)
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
        return self._control_call("speed_j", lambda c: c.speedJ(list(v), float(acceleration_rad_s2), 0.0))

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

        call = run_with_timeout(do, timeout_s, f"rtde-speedstop-{self.host}")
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

        call = run_with_timeout(do, timeout_s, f"rtde-setwatchdog-{self.host}")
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
        call = run_with_timeout(do, timeout_s + 1.0, f"rtde-rearm-{self.host}")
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
        self._supervisor.start(period_s)

    def close(self, timeout_s: float = 3.0) -> None:
        """Stop the arm (speedStop when the link is fresh), stop the supervisor, disconnect. Blocking."""
        if self._closed:
            return
        self._supervisor.stop(timeout_s)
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

        call = run_with_timeout(do, timeout_s, f"rtde-close-{self.host}")
        if not call.done.is_set():
            log.warning("RTDE link %s: disconnect did not finish within %.1f s", self.host, timeout_s)
        self._event("closed", "link closed")
        # the objects (and the graveyard) die with this RtdeLink: 0.5 s of GIL each, off the real-time path
