"""A wire-level emulator of a UR e-Series controller, enough for the unmodified ur_rtde 1.6.5 interfaces.

Run it as its own process (the ur_rtde constructors hold the GIL, so never in the process that uses ur_rtde)::

    python -m fasm.ur_emulator --robot-ip 127.0.0.2 [--rate-hz 500] [--control-port 29990]

It listens on the fixed UR ports of ``--robot-ip`` (only loopback addresses, 127.0.0.0/8, are accepted), so several
emulators run at once on 127.0.0.2, 127.0.0.3, ...: RTDE on 30004 (:mod:`fasm.ur_emulator.rtde`), the dashboard on
29999 (:mod:`fasm.ur_emulator.dashboard`), URScript on 30003 (:mod:`fasm.ur_emulator.script`), and a fault-injection
control port, 29990 by default (:mod:`fasm.ur_emulator.faults`). :class:`Emulator` is the one object behind them:
the controller's state, its sockets and its loop, with one mixin per port.

When every port listens, the emulator prints one line ``READY <ip> <control-port>`` on stdout (then flushes).
Everything runs in one thread: a select loop that also steps the arm at the robot rate; when it falls behind (a
starved CPU) it steps the missed periods and sends only the latest package, as a loaded controller does.
:class:`~fasm.ur_emulator.process.EmulatorProcess` and :func:`~fasm.ur_emulator.process.send_control` start
and drive it from tests.

Emulated: the joints (qd follows the speedJ target under the commanded acceleration, joint limits +-2 pi, speed
scaling), speedJ, speedStop, stopJ/stopL, servoJ (approximately), moveJ (synchronous and asynchronous),
setWatchdog (the robot-side RTDE input watchdog) and kickWatchdog, stopScript, triggerProtectiveStop, isSteady;
other script commands are acknowledged and do nothing. Not emulated: Cartesian kinematics (TCP pose and speed read
zero, speedL holds the arm still), forces, I/O, IN_USE conflicts between clients' input recipes, the primary and
secondary interfaces' state streams, PolyScope programs (``load`` only records a name).
"""

from __future__ import annotations

from __future__ import annotations

import ipaddress
import select
import socket
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from fasm.errors import ConfigError
from fasm.ur_emulator.dashboard import DashboardServer
from fasm.ur_emulator.faults import FaultInjection
from fasm.ur_emulator.robot import DEFAULT_Q, Arm
from fasm.ur_emulator.rtde import INPUT_VARIABLES, Recipe, RtdeServer, zero_value
from fasm.ur_emulator.script import ControlProgram, ScriptServer
from fasm.ur_protocol import (
    DASHBOARD_PORT, ROBOT_MODE_RUNNING, RTDE_PORT, RUNTIME_PLAYING, RUNTIME_STOPPED, SAFETY_MODE_NORMAL, SCRIPT_PORT,
)

DEFAULT_CONTROL_PORT = 29990
CONTROLLER_START_S = 1234.5  # getTimestamp() is seconds since controller start; do not start at zero


@dataclass
class Conn:
    """One client connection and what the emulator knows of it."""

    sock: socket.socket
    kind: str  # "rtde", "dashboard", "script", "control"
    peer: str
    rbuf: bytearray = field(default_factory=bytearray)
    wbuf: bytearray = field(default_factory=bytearray)
    closed: bool = False
    # RTDE
    protocol_version: int = 1
    outputs: list[Recipe] = field(default_factory=list)
    inputs: dict[int, Recipe] = field(default_factory=dict)
    next_input_id: int = 1
    started: bool = False
    # script server
    script_text: str = ""


class Emulator(RtdeServer, DashboardServer, ScriptServer, FaultInjection):
    """One emulated UR controller on `ip`: the arm, the modes, the registers, the sockets and the select loop."""

    def __init__(self, ip: str, frequency: float = 500.0, control_port: int = DEFAULT_CONTROL_PORT,
                 q0=DEFAULT_Q, dump_dir: Path | None = None, use_stdin: bool = False, verbose: bool = False) -> None:
        addr = ipaddress.ip_address(ip)
        if not (addr.version == 4 and addr in ipaddress.ip_network("127.0.0.0/8")):
            raise ConfigError(f"--robot-ip {ip!r}: expected a loopback address in 127.0.0.0/8 (the emulator never serves "
                             "other networks)")
        if not (1.0 <= frequency <= 2000.0):
            raise ConfigError(f"--rate-hz {frequency}: expected 1..2000 Hz (an e-Series runs at 500 Hz)")
        self.ip = ip
        self.frequency = float(frequency)
        self.dt = 1.0 / self.frequency
        self.control_port = control_port
        self.dump_dir = dump_dir
        self.use_stdin = use_stdin
        self.verbose = verbose
        self.arm = Arm(q0)
        self.tick = 0
        self.robot_mode = ROBOT_MODE_RUNNING
        self.safety_mode = SAFETY_MODE_NORMAL
        self.runtime_state = RUNTIME_STOPPED
        self.program: ControlProgram | None = None
        self.other_program_until: float | None = None
        self.loaded_program = "<unnamed>"
        self.inputs: dict[str, object] = {name: zero_value(t) for name, t in INPUT_VARIABLES.items()}
        self.outputs_regs: dict[str, object] = {}
        for i in range(48):
            self.outputs_regs[f"output_int_register_{i}"] = 0
            self.outputs_regs[f"output_double_register_{i}"] = 0.0
        for i in range(64, 128):
            self.outputs_regs[f"output_bit_register_{i}"] = False
        # faults
        self.frozen = False
        self.dropped = False
        self.drop_until: float | None = None  # drop-link: the robot time its listeners open again
        self.link_drops: deque = deque(maxlen=200)  # drop-link measurements, the last one open
        self.slow_divisor = 1
        self._slow_slot = -1
        self.skip_until_tick = -1
        # bookkeeping
        self.counters = {"rtde_connections": 0, "dashboard_connections": 0, "script_connections": 0,
                         "scripts_received": 0, "input_recipes": 0, "packages_sent": 0, "packages_skipped": 0, "inputs_received": 0,
                         "commands": 0, "watchdog_trips": 0, "speedj_received": 0, "speedj_motion_received": 0,
                         "link_drops": 0}
        self.inputs_by_recipe: dict[int, int] = {}
        self.last_input_time: float | None = None
        self.command_log: deque = deque(maxlen=200)
        self.dashboard_log: deque = deque(maxlen=200)
        self.conns: list[Conn] = []
        self.listeners: dict[str, socket.socket] = {}
        self.control_listener: socket.socket | None = None
        self.running = True
        self.next_tick: float | None = None  # wall (monotonic) time of the next period, while serving

    # ------------------------------------------------------------------------------------------ sockets
    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.ip, port))
        s.listen(16)
        s.setblocking(False)
        return s

    def open_listeners(self) -> None:
        for kind, port in (("rtde", RTDE_PORT), ("dashboard", DASHBOARD_PORT), ("script", SCRIPT_PORT)):
            if kind not in self.listeners:
                self.listeners[kind] = self._listen(port)

    def close_listeners(self) -> None:
        for s in self.listeners.values():
            s.close()
        self.listeners.clear()

    def close_clients(self) -> None:
        for c in list(self.conns):
            if c.kind != "control":
                self._close(c)

    def _close(self, c: Conn) -> None:
        if not c.closed:
            c.closed = True
            try:
                c.sock.close()
            except OSError:
                pass
        if c in self.conns:
            self.conns.remove(c)

    def _accept(self, kind: str, listener: socket.socket) -> None:
        try:
            sock, peer = listener.accept()
        except (BlockingIOError, OSError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c = Conn(sock=sock, kind=kind, peer=f"{peer[0]}:{peer[1]}")
        self.conns.append(c)
        if kind != "control":
            self.counters[f"{kind}_connections"] += 1
            if kind == "rtde":
                self.note_motion("t_reconnect")
        self._log(f"{kind} connection from {c.peer}")
        if kind == "dashboard":
            self._send(c, b"Connected: Universal Robots Dashboard Server\n")

    def _send(self, c: Conn, data: bytes) -> None:
        if c.closed:
            return
        c.wbuf += data
        self._flush(c)

    def _flush(self, c: Conn) -> None:
        if not c.wbuf or c.closed:
            return
        try:
            n = c.sock.send(c.wbuf)
            del c.wbuf[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._close(c)

    def _read(self, c: Conn) -> None:
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._log(f"{c.kind} connection {c.peer} closed by peer")
            self._close(c)
            return
        c.rbuf += data
        if c.kind == "rtde":
            self._rtde_process(c)
        elif c.kind == "dashboard":
            self._dashboard_process(c)
        elif c.kind == "script":
            self._script_process(c)
        elif c.kind == "control":
            self._control_process(c)

    def _log(self, msg: str) -> None:
        if self.verbose:
            print(f"[emulator {self.ip} t={self.timestamp:.3f}] {msg}", file=sys.stderr, flush=True)

    @property
    def timestamp(self) -> float:
        return CONTROLLER_START_S + self.tick * self.dt

    def wall_timestamp(self) -> float:
        """The controller time now by the wall clock: `timestamp` plus the periods due but not stepped yet (at most
        the 50 the loop catches up), for inputs read before a catch-up."""
        due = int((time.monotonic() - self.next_tick) / self.dt) + 1 if self.next_tick is not None else 0
        return self.timestamp + min(max(due, 0), 50) * self.dt

    def status(self) -> dict:
        return {
            "ip": self.ip, "timestamp": self.timestamp, "tick": self.tick, "q": self.arm.q, "qd": self.arm.qd,
            "qd_target": self.arm.qd_target, "acceleration": self.arm.acceleration,
            "speed_scaling": self.arm.speed_scaling, "robot_mode": self.robot_mode, "safety_mode": self.safety_mode,
            "runtime_state": self.runtime_state, "program": self.loaded_program if self.program else None,
            "program_state": self.program.describe() if self.program else None,
            "frozen": self.frozen, "dropped": self.dropped, "slow_divisor": self.slow_divisor,
            "link_drops": list(self.link_drops),
            "skip_remaining": max(0, self.skip_until_tick - self.tick),
            "clients": [{"kind": c.kind, "peer": c.peer, "started": c.started} for c in self.conns],
            "counters": dict(self.counters), "inputs_by_recipe": dict(self.inputs_by_recipe),
            "input_int_register_0": self.inputs["input_int_register_0"], "commands": list(self.command_log)[-20:],
            "dashboard": list(self.dashboard_log)[-20:],
        }

    # -------------------------------------------------------------------------------------------- loop
    def step(self) -> None:
        """One robot period: the program, the arm, then the output packages."""
        self.tick += 1
        if self.program is not None and self.runtime_state == RUNTIME_PLAYING:
            self.program.step(self.dt)
        if self.other_program_until is not None and time.monotonic() > self.other_program_until:
            self.other_program_until = None
            if self.program is None:
                self.runtime_state = RUNTIME_STOPPED
        may_move = (self.robot_mode == ROBOT_MODE_RUNNING and self.safety_mode in (1, 2)
                    and self.runtime_state == RUNTIME_PLAYING)
        self.arm.step(self.dt, may_move)
        self._end_drop()

    def publish(self) -> None:
        if self.frozen:
            return
        if self.tick <= self.skip_until_tick:
            self.counters["packages_skipped"] += 1
            return
        slot = self.tick // self.slow_divisor
        if slot == self._slow_slot:
            return
        self._slow_slot = slot
        for c in list(self.conns):
            if c.kind == "rtde" and c.started:
                self._rtde_send_outputs(c)

    def serve_forever(self) -> None:
        self.open_listeners()
        self.control_listener = self._listen(self.control_port)
        print(f"READY {self.ip} {self.control_port}", flush=True)
        stdin_buf = b""
        next_tick = self.next_tick = time.monotonic() + self.dt
        while self.running:
            rlist: list = [self.control_listener]
            wlist: list = []
            if self.use_stdin:
                rlist.append(sys.stdin)
            if not self.frozen:
                rlist.extend(self.listeners.values())
            for c in self.conns:
                if c.kind == "control" or not self.frozen:
                    rlist.append(c.sock)
                    if c.wbuf:
                        wlist.append(c.sock)
            timeout = max(0.0, next_tick - time.monotonic())
            try:
                readable, writable, _ = select.select(rlist, wlist, [], timeout)
            except (OSError, ValueError):  # a socket closed under us: rebuild the lists
                self.conns = [c for c in self.conns if not c.closed and c.sock.fileno() >= 0]
                continue
            by_sock = {c.sock: c for c in self.conns}
            for s in writable:
                c = by_sock.get(s)
                if c is not None:
                    self._flush(c)
            for s in readable:
                if s is self.control_listener:
                    self._accept("control", s)
                elif s is sys.stdin:
                    chunk = sys.stdin.buffer.read1(4096) if hasattr(sys.stdin, "buffer") else b""
                    if not chunk:
                        self.use_stdin = False
                        continue
                    stdin_buf += chunk
                    while b"\n" in stdin_buf:
                        line, _, stdin_buf = stdin_buf.partition(b"\n")
                        if line.strip():
                            print(self.control(line.decode().strip()), flush=True)
                else:
                    kind = next((k for k, ls in self.listeners.items() if ls is s), None)
                    if kind is not None:
                        self._accept(kind, s)
                    else:
                        c = by_sock.get(s)
                        if c is not None and not c.closed:
                            self._read(c)
            now = time.monotonic()
            if now >= next_tick:
                due = int((now - next_tick) / self.dt) + 1
                if due > 50:  # far behind (suspended?): do not try to catch up a long gap
                    next_tick = now
                    due = 1
                for _ in range(due):
                    self.step()
                next_tick += due * self.dt
                self.next_tick = next_tick
                self.publish()
        for c in list(self.conns):
            self._close(c)
        self.close_listeners()
        if self.control_listener is not None:
            self.control_listener.close()
