"""The ur_rtde adapter: one UR's ``RTDEReceiveInterface`` / ``RTDEControlInterface`` behind the calls of
:class:`~fasm.ur_gateway.link.RobotLink`, built once (a lost link ends the link process).

What ur_rtde 1.6.5 does under faults, measured against the UR emulator, and why RtdeLink is built so:

- a constructor talking to a peer that accepts and never answers hangs for ever **holding the GIL** (not even
  ``Thread.join(timeout)`` elsewhere returns): the robot is first probed with plain sockets under a timeout
  (:func:`probe_robot`); a robot that freezes after the probe leaves the constructor hung, and the supervisor
  kills the link process that did not come up in time (:mod:`fasm.ur_gateway.link_process`);
- ``speedStop()`` on a frozen link blocks until it recovers and ``disconnect()`` sleeps 0.5 s: both run in a helper
  thread with a timeout, and speedStop only while the robot's clock advances (else only ``speedJ(0)``, which never
  blocks);
- a speedJ that meets a broken socket makes ur_rtde reconnect inside the call, racing its own receive thread, and
  any other call meanwhile can crash the process: every control call holds one lock, and none goes out once either
  interface reports the link down;
- ``speedJ`` returns True on a frozen link: no acknowledgement; the robot-side watchdog stops the arm then.
"""

from __future__ import annotations

import importlib
import socket
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from fasm.ur_gateway.link import EventLog, LinkEvent, LinkOptions, wait_until
from fasm.ur_protocol import DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORT
from fasm.ur_gateway.robot import N_JOINTS, RobotState, log, speedj_arguments

# What the receive interface subscribes to (every getter read_state uses, and the status bits).
RECEIVE_VARIABLES = ("timestamp", "actual_q", "actual_qd", "robot_mode", "safety_mode", "runtime_state",
                     "speed_scaling", "target_speed_fraction", "robot_status_bits", "safety_status_bits")
SHORT_LOCK_WAIT_S = 0.002  # a real-time call waits this long at most for another call into the control interface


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


def _rtde_version(s: socket.socket, deadline: float) -> str | None:
    s.sendall(struct.pack(">HBH", 5, ord("V"), 2))  # a protocol-version request
    size, ptype = struct.unpack(">HB", _recv_exact(s, 3, deadline))
    if ptype != ord("V") or size < 4:
        return f"answered package type {ptype} size {size}: expected 'V'"
    _recv_exact(s, size - 3, deadline)
    return None


def _greeting(s: socket.socket, deadline: float) -> str | None:
    while _recv_exact(s, 1, deadline) != b"\n":
        pass
    return None


def probe_robot(host: str, timeout_s: float = 0.5, control: bool = True) -> str | None:
    """Check with plain sockets (interruptible, under `timeout_s` each) that the robot answers on its ports: RTDE
    30004 answers a protocol-version request; with `control`, the dashboard 29999 greets and the script port 30003
    accepts. None when it does, else what failed. Harmless for a real robot."""
    ports: list[tuple[str, int, Callable[[socket.socket, float], str | None]]] = [("RTDE", RTDE_PORT, _rtde_version)]
    if control:
        ports += [("dashboard", DASHBOARD_PORT, _greeting), ("script port", SCRIPT_PORT, lambda s, d: None)]
    for name, port, exchange in ports:
        try:
            with socket.create_connection((host, port), timeout=timeout_s) as s:
                problem = exchange(s, time.monotonic() + timeout_s)
        except OSError as e:  # refused, timed out, closed
            return f"{name} {host}:{port}: {type(e).__name__}: {e}"
        if problem is not None:
            return f"{name} {host}:{port} {problem}"
    return None


@dataclass
class Call:
    """The outcome of a call run in a helper thread."""

    done: threading.Event = field(default_factory=threading.Event)
    value: object = None
    error: BaseException | None = None


def run_with_timeout(fn: Callable[[], object], timeout_s: float, name: str) -> Call:
    """Run `fn` in a daemon thread named `name` and wait up to `timeout_s`; a call still running is left to run."""
    call = Call()

    def target() -> None:
        try:
            call.value = fn()
        except BaseException as e:  # noqa: BLE001 - reported to the caller
            call.error = e
        finally:
            call.done.set()

    threading.Thread(target=target, name=name, daemon=True).start()
    call.done.wait(timeout_s)
    return call


def _ur_rtde(module: str, interface: str) -> Callable:
    """A ur_rtde interface's constructor, imported at the first call."""
    return lambda *args: getattr(importlib.import_module(module), interface)(*args)


class RtdeLink:
    """The ur_rtde adapter, a :class:`~fasm.ur_gateway.link.RobotLink` on one UR. With `control` False only the
    receive interface is built (read, never commanded: what DryRunLink wraps). `receive_factory`,
    `control_factory` and `probe` replace ur_rtde and the socket probe in tests."""

    def __init__(self, options: LinkOptions, *, control: bool = True, receive_factory: Callable | None = None,
                 control_factory: Callable | None = None,
                 probe: Callable[[str, float, bool], str | None] | None = probe_robot,
                 on_event: Callable[[LinkEvent], None] | None = None) -> None:
        self.options, self.host, self.has_control, self._probe = options, options.host, control, probe
        self._receive_factory = receive_factory or _ur_rtde("rtde_receive", "RTDEReceiveInterface")
        self._control_factory = control_factory or _ur_rtde("rtde_control", "RTDEControlInterface")
        self.receive = self.control = None
        self._control_lock = threading.Lock()  # held by every call into the control interface
        self._control_was_connected = self._closed = False
        self.events = EventLog(time.monotonic, on_event)
        self.counters: Counter[str] = Counter()

    def connect(self) -> bool:
        """Probe the robot, then build the ur_rtde interfaces; True when up. Once per link, in a link process whose
        supervisor kills it if this hangs."""
        if self._probe is not None:
            problem = self._probe(self.host, self.options.probe_timeout_s, self.has_control)
            if problem is not None:
                return self._fail("connect_failed", f"robot does not answer ({problem}); ur_rtde not called")
        try:
            self._build()
        except Exception as e:  # noqa: BLE001 - any failure of ur_rtde's constructors or of the arming
            return self._fail("connect_failed", f"{type(e).__name__}: {e}")
        self.events.emit("connected", "RTDE link up" + ("" if self.has_control else " (receive interface only)"))
        return True

    def _fail(self, kind: str, message: str) -> bool:
        self.counters[kind] += 1
        self.events.emit(kind, message)
        return False

    def _build(self) -> None:
        """Receive first (so state streams even when control fails), then control."""
        self.receive = self._receive_factory(self.host, self.options.frequency_hz, list(RECEIVE_VARIABLES))
        if not self.has_control:
            return
        with self._control_lock:
            self.control = c = self._control_factory(self.host, self.options.frequency_hz)
            wait_until(c.isProgramRunning, self.options.script_start_timeout_s, 0.005)
            hz = self.options.watchdog_min_frequency_hz
            if hz is not None and not c.setWatchdog(hz):
                raise ConnectionError(f"setWatchdog({hz}) failed")

    def _down(self) -> list[str]:
        """The interfaces that do not report a connection (no freshness test; without control only the receive one)."""
        r, down = self.receive, []
        try:
            if r is None or not r.isConnected():
                down.append("receive")
        except Exception:  # noqa: BLE001
            down.append("receive")
        if self.has_control and not self._control_connected():
            down.append("control")
        return down

    def is_connected(self) -> bool:
        return not self._down()

    def _control_connected(self) -> bool:
        """The control interface's isConnected(), asked under the control lock (while another call holds it: the
        last answer)."""
        c = self.control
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

    def lost_interfaces(self) -> str:
        return f"{' and '.join(self._down()) or 'link'} interface disconnected"

    def read_state(self) -> RobotState | None:
        r = self.receive
        if r is None:
            return None
        try:
            return RobotState(
                timestamp_s=float(r.getTimestamp()), q_rad=np.array(r.getActualQ(), dtype=float),
                qd_rad_s=np.array(r.getActualQd(), dtype=float), safety_mode=int(r.getSafetyMode()),
                robot_mode=int(r.getRobotMode()), runtime_state=int(r.getRuntimeState()),
                # the speed slider times the trajectory limiter's scaling: how fast the arm follows speedJ
                speed_scaling=float(r.getSpeedScalingCombined()), connected=bool(r.isConnected()))
        except Exception as e:  # noqa: BLE001
            self.counters["read_error"] += 1
            log.debug("read_state failed: %s", e)
            return None

    def read_timestamp(self) -> float | None:
        """Only the robot's clock (about 1 us against read_state's 17 us), for a loop polling for the next sample."""
        r = self.receive
        if r is None:
            return None
        try:
            return float(r.getTimestamp())
        except Exception:  # noqa: BLE001
            self.counters["read_error"] += 1
            return None

    def speed_j(self, qd_rad_s, acceleration_rad_s2: float) -> bool:
        v = speedj_arguments(qd_rad_s, acceleration_rad_s2, self.counters)
        if v is None:
            return False
        return self._control_call("speed_j", lambda c: c.speedJ(list(v), float(acceleration_rad_s2), 0.0))

    def stop(self, deceleration_rad_s2: float | None = None) -> bool:
        """Brake with speedJ(0, deceleration): unlike speedStop it never blocks."""
        dec = self.options.stop_deceleration_rad_s2 if deceleration_rad_s2 is None else deceleration_rad_s2
        self.counters["stop"] += 1
        return self._control_call("stop", lambda c: c.speedJ([0.0] * N_JOINTS, float(dec), 0.0))

    def kick_watchdog(self) -> bool:
        if self.options.watchdog_min_frequency_hz is None:
            return True
        return self._control_call("kick_watchdog", lambda c: c.kickWatchdog())

    def _control_call(self, what: str, fn, wait_s: float = SHORT_LOCK_WAIT_S) -> bool:
        c = self.control
        if c is None:
            self.counters[f"{what}_no_link"] += 1
            return False
        if not self._control_lock.acquire(timeout=wait_s):  # a short holder, never a speedStop or a re-arm
            self.counters[f"{what}_busy"] += 1
            return False
        try:
            r = self.receive  # no send into a link either interface reports down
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

    def speed_stop(self, timeout_s: float = 2.0) -> bool:
        """speedJ(0) at once, then speedStop, waiting up to `timeout_s` for the arm to stand still (it blocks for
        ever on a frozen link: only while the robot's clock advances, in a helper thread)."""
        sent = self.stop()
        c = self.control
        if c is None:
            return False
        t0 = self.read_timestamp()  # speedStop only while the robot's clock advances
        if t0 is None or not wait_until(lambda: self.read_timestamp() != t0, self.options.state_timeout_s, 0.001):
            self.events.emit("speed_stop_skipped", "robot state stale: sent speedJ(0) only; the robot-side watchdog "
                              "stops the arm if the link is gone")
            return False

        def do():
            with self._control_lock:
                return c.speedStop(self.options.stop_deceleration_rad_s2)

        call = run_with_timeout(do, timeout_s, f"rtde-speedstop-{self.host}")
        if not call.done.is_set():
            self.events.emit("speed_stop_timeout", f"speedStop did not return within {timeout_s:.1f} s")
            return False
        if call.error is not None:
            self.events.emit("speed_stop_failed", f"{type(call.error).__name__}: {call.error}")
            return False
        return bool(call.value) and sent

    def rearm(self) -> bool:
        """Re-upload the control script the robot ended (a protective stop, the robot-side watchdog) and re-arm the
        robot-side watchdog; True when the script runs. Blocking: the link process calls it beside its command loop."""
        c, hz = self.control, self.options.watchdog_min_frequency_hz
        if c is None:
            return False
        try:
            with self._control_lock:
                if c.isProgramRunning():
                    return True
                c.reuploadScript()
                if not wait_until(c.isProgramRunning, self.options.script_start_timeout_s, 0.005):
                    raise TimeoutError("the control script did not start")
                if hz is not None and not c.setWatchdog(hz):
                    raise ConnectionError("setWatchdog failed")
        except Exception as e:  # noqa: BLE001 - said; the command path asks again
            self.events.emit("rearm_failed", f"{type(e).__name__}: {e}")
            return False
        self.counters["rearmed"] += 1
        self.events.emit("rearmed", "control script re-uploaded" + (f", robot-side watchdog at {hz} Hz" if hz else ""))
        return True

    def close(self, timeout_s: float = 3.0) -> bool:
        """Stop the arm (speedStop when the robot's clock advances), disconnect; True when the arm stood still."""
        if self._closed:
            return False
        stopped = self.control is not None and self.speed_stop(timeout_s)
        self._closed = True
        objs = [o for o in (self.control, self.receive) if o is not None]

        def do():
            for o in objs:
                try:
                    o.disconnect()
                except Exception:  # noqa: BLE001
                    pass

        call = run_with_timeout(do, timeout_s, f"rtde-close-{self.host}")
        if not call.done.is_set():
            log.warning("RTDE link %s: disconnect did not finish within %.1f s", self.host, timeout_s)
        self.events.emit("closed", "link closed")
        return stopped
        # the objects die with this RtdeLink: 0.5 s of GIL each (their destructors sleep), off the real-time path
