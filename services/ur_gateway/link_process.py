"""The robot link in a supervised child process, both sides.

ur_rtde 1.6.5 can take its process down with the link (a speedJ that meets a broken socket makes it reconnect inside
the call, racing its own receive thread: SIGSEGV) and its constructors can hang holding the GIL, so the gateway never
loads it: a child (:func:`child_main`) serves the :class:`~fasm.ur_gateway.link.RobotLink` over the messages of
:mod:`fasm.ur_gateway.wire`. :class:`SupervisedLink` is the one supervisor: it starts every child, replaces one that
lost its link (it says so and exits: no reconnect inside a child), crashed, went silent for ``heartbeat_timeout_s``
or did not come up in time (killed by its pid), with backoff while new ones fail. Children fork from a forkserver
with numpy and ur_rtde loaded (a drop-to-motion cycle against the emulator, 0.15 s of drop included, takes about
0.6 s). A child whose gateway is gone (EOF) sends speedJ(0) and exits; when both are gone the robot-side watchdog
stops the arm."""

from __future__ import annotations

import dataclasses
import functools
import math
import multiprocessing
import os
import select
import signal
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

from fasm import logs
from fasm.ur_gateway import wire
from fasm.ur_gateway.link import DryRunLink, EventLog, KickSpacing, LinkEvent, LinkOptions, RobotLink
from fasm.ur_gateway.robot import CORE_LOGGER, HOUSEKEEPING_S, RobotState, log, speedj_arguments

PRELOAD = ["numpy", "rtde_receive", "rtde_control", "fasm.ur_gateway.rtde_link", "fasm.ur_gateway.link_process"]
CHILD_POLL_S = 0.0005
COUNTERS_PERIOD_S = 0.2
MIN_KICK_GAP_S = 0.009  # more than a CB3's 8 ms period between a command and a kick (they may arrive bunched)
GATEWAY_SAYS = ("connected", "connect_failed", "closed")  # the gateway says these itself


# ----------------------------------------------------------------------------------------------- the child
class _LinkServer:
    """In the child, between the socket and the link: the state stream (a thread) and the command loop."""

    def __init__(self, sock: socket.socket, link: RobotLink, rearm_hung_s: float) -> None:
        self.sock, self.link, self.rearm_hung_s = sock, link, rearm_hung_s  # a re-arm running this long hangs
        self.lock = threading.Lock()  # serialises every send of this process
        self.done = threading.Event()
        self.latencies: list[float] = []  # command arrival in the gateway -> speedJ return here, sent in reports
        self.spacing = KickSpacing(MIN_KICK_GAP_S)
        self.rearming: threading.Thread | None = None
        self.rearm_started = 0.0

    def send(self, msg: object) -> bool:
        try:
            with self.lock:
                self.sock.send(wire.encode(msg))
            return True
        except OSError:  # the socket is gone
            return False

    def report(self) -> None:
        batch = self.latencies[:]
        del self.latencies[:len(batch)]
        self.send(wire.Report(dict(self.link.counters), tuple(batch)))

    def stream(self) -> None:
        """Every new sample, a state at least every HOUSEKEEPING_S, a report every COUNTERS_PERIOD_S; a lost link
        reported, and the process ends."""
        link = self.link
        last_ts = None
        last_full = last_report = -math.inf
        while not self.done.is_set():
            now = time.monotonic()
            ts = link.read_timestamp()
            if (ts is not None and ts != last_ts) or now - last_full >= HOUSEKEEPING_S:
                s = link.read_state()
                last_full = now
                if s is not None:
                    last_ts = s.timestamp_s
                    if not self.send(wire.Sample.of(s, time.time())):
                        break
                if not link.is_connected() and not self.done.is_set():
                    self.report()
                    self.send(wire.Ended("lost", link.lost_interfaces()))
                    os._exit(3)  # no destructors: they hold the GIL and touch the dead sockets
            if now - last_report >= COUNTERS_PERIOD_S:
                last_report = now
                self.report()
            time.sleep(CHILD_POLL_S)

    def handle(self, msg: object) -> None:
        link = self.link
        if isinstance(msg, wire.SpeedJ):
            if link.speed_j(msg.qd_rad_s, msg.acceleration_rad_s2) and msg.t_arrival is not None:
                self.latencies.append(time.perf_counter() - msg.t_arrival)  # one clock (CLOCK_MONOTONIC) for both
            self.spacing.fed(time.monotonic())
        elif isinstance(msg, wire.Stop):
            link.stop(msg.deceleration_rad_s2)
            self.spacing.fed(time.monotonic())
        elif isinstance(msg, wire.Kick):  # a kick right behind a command (both delayed) would overwrite it
            if self.spacing.kick_due(time.monotonic()):
                link.kick_watchdog()
                self.spacing.fed(time.monotonic())
            else:
                link.counters["kick_skipped"] += 1
        elif isinstance(msg, wire.Rearm):  # blocking (seconds): beside the command loop, one at a time
            if self.rearming is None or not self.rearming.is_alive():
                self.rearming, self.rearm_started = threading.Thread(target=link.rearm, name="link-rearm",
                                                                     daemon=True), time.monotonic()
                self.rearming.start()
            elif time.monotonic() - self.rearm_started > self.rearm_hung_s:  # it holds the control lock: end here
                self.report()
                self.send(wire.Ended("child_hung", f"the re-arm did not return within {self.rearm_hung_s:.1f} s"))
                os._exit(3)
        elif isinstance(msg, wire.Close):
            self.done.set()
            stopped = link.close(msg.timeout_s)
            self.report()  # before the reply: the gateway reports once it has it
            self.send(wire.Closed(stopped))
            os._exit(0)

    def serve(self) -> None:
        """The command loop: until the gateway is gone (then brake and exit) or says Close."""
        while True:
            try:
                data = self.sock.recv(wire.MAX_MESSAGE)
            except OSError:
                data = b""
            if not data:  # the gateway is gone: brake now; the robot-side watchdog covers the rest
                self.link.stop()
                os._exit(4)
            self.handle(wire.decode(data, wire.TO_CHILD))


def make_link(options: LinkOptions, on_event: Callable[[LinkEvent], None]) -> RobotLink:
    """The link a process serves: the ur_rtde adapter, or in a dry run its receive interface under a DryRunLink."""
    from fasm.ur_gateway.rtde_link import RtdeLink

    rtde = RtdeLink(options, control=not options.dry_run, on_event=on_event)
    return DryRunLink(rtde, options.stop_deceleration_rad_s2) if options.dry_run else rtde


def child_main(sock: socket.socket, options: LinkOptions,
               make: Callable[[LinkOptions, Callable[[LinkEvent], None]], RobotLink] = make_link) -> None:
    """The link process: connect, stream the state, serve the gateway's messages; exit when the link is lost."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the gateway decides when to stop (it sends Close)
    logs.configure(f"ur-gateway (link process {os.getpid()})", quiet=(CORE_LOGGER,))
    sock.setblocking(True)
    server: _LinkServer | None = None

    def on_event(ev: LinkEvent) -> None:
        if ev.kind not in GATEWAY_SAYS and server is not None:
            server.send(ev)

    server = _LinkServer(sock, make(options, on_event), options.script_start_timeout_s + 1.0)
    if not server.link.connect():
        last = server.link.events[-1] if server.link.events else None
        server.send(wire.Ended(last.kind if last else "connect_failed", last.message if last else "no answer"))
        os._exit(2)
    server.send(wire.Up())
    threading.Thread(target=server.stream, name="link-stream", daemon=True).start()
    server.serve()


# ----------------------------------------------------------------------------------------------- the gateway's side
@functools.cache
def _context() -> multiprocessing.context.ForkServerContext:
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)
    return ctx


@dataclass
class _Child:
    proc: multiprocessing.process.BaseProcess
    sock: socket.socket
    number: int
    started_at: float
    up: bool = False
    ended: tuple[str, str] | None = None  # why the child said it ends (a failed connect, a lost link)
    last_message_at: float = 0.0
    stopped: bool | None = None  # the answer to Close
    reader: threading.Thread | None = None


class SupervisedLink:
    """The gateway's side of the link process: the RobotLink's calls (real-time ones never block nor raise;
    :meth:`close` blocks), none of its risks. :meth:`start` runs the supervisor thread. `epoch` counts the children
    that came up: on a new one the robot is checked again."""

    def __init__(self, options: LinkOptions, *, heartbeat_timeout_s: float = 1.0, backoff_s: float = 0.1,
                 max_backoff_s: float = 5.0, on_event: Callable[[LinkEvent], None] | None = None,
                 child_target: Callable = child_main) -> None:
        self.options, self.host, self._target, self.clock = options, options.host, child_target, time.monotonic
        self.heartbeat_timeout_s, self.backoff_s, self.max_backoff_s = heartbeat_timeout_s, backoff_s, max_backoff_s
        self._own: Counter[str] = Counter()  # the parent's counters, and those of the children that ended
        self._child_counters: dict = {}  # the running child's, as of its last report
        self._child: _Child | None = None
        self.epoch = 0  # children that came up
        self._lock, self._proc_lock = threading.Lock(), threading.Lock()
        self._new_state, self._closing = threading.Event(), threading.Event()
        self._samples: deque[tuple[RobotState, float, int]] = deque(maxlen=1000)  # not yet taken, oldest first
        self._state: RobotState | None = None
        self._state_epoch = 0
        self.last_state: RobotState | None = None  # as of the last read_state, and the link (child) that sent it:
        self.last_state_epoch = 0
        self.events = EventLog(time.monotonic, on_event)
        self.latencies_s: deque[float] = deque(maxlen=500_000)  # command arrival -> speedJ return in the child
        self._lost_at: float | None = None
        self._failures = 0
        self._last_failure: tuple[str, str] | None = None
        self._next_start_at = -math.inf
        self._supervisor: threading.Thread | None = None
        self._stopped = False  # the answer to Close

    @property
    def counters(self) -> Counter:
        c = Counter(self._own)
        c.update(self._child_counters)
        return c

    @property
    def child_pid(self) -> int | None:
        ch = self._child
        return ch.proc.pid if ch is not None else None

    # ------------------------------------------------------------------------------------------ children
    def _spawn(self) -> _Child:
        parent_sock, child_sock = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        proc = _context().Process(target=self._target, args=(child_sock, self.options),
                                  name=f"ur-link-{self.host}", daemon=True)
        proc.start()
        child_sock.close()
        parent_sock.setblocking(False)
        self._own["children_started"] += 1
        ch = _Child(proc, parent_sock, self._own["children_started"], self.clock(), last_message_at=self.clock())
        ch.reader = threading.Thread(target=self._reader, args=(ch,), name=f"ur-link-reader-{ch.number}", daemon=True)
        ch.reader.start()
        return ch

    def _reader(self, ch: _Child) -> None:
        poller = select.poll()
        poller.register(ch.sock, select.POLLIN)
        while True:
            try:
                if not poller.poll(100):
                    continue
                data = ch.sock.recv(wire.MAX_MESSAGE)
            except BlockingIOError:
                continue
            except OSError:
                break
            if not data:
                break
            try:
                self._dispatch(ch, wire.decode(data, wire.TO_GATEWAY))
            except Exception:  # noqa: BLE001 - a bad message must not end the reader
                log.exception("bad message from the link process")

    def _dispatch(self, ch: _Child, msg: object) -> None:
        ch.last_message_at = self.clock()
        if isinstance(msg, wire.Sample):
            if ch is not self._child or not ch.up:
                return
            state = msg.state()
            with self._lock:
                new = self._state is None or state.timestamp_s != self._state.timestamp_s or \
                    self._state_epoch != self.epoch
                self._state, self._state_epoch = state, self.epoch
                if new:
                    self._samples.append((state, float(msg.host_s), self.epoch))
            if new:
                self._new_state.set()
        elif isinstance(msg, wire.Report):
            self.latencies_s.extend(msg.latencies_s)
            if ch is self._child:
                self._child_counters = dict(msg.counters)
        elif isinstance(msg, wire.Up):
            self._up(ch)
        elif isinstance(msg, wire.Ended):
            ch.ended = (msg.kind, msg.message)
        elif isinstance(msg, LinkEvent):
            self.events.emit(msg.kind, msg.message)
        elif isinstance(msg, wire.Closed):
            ch.stopped = msg.stopped

    def _up(self, ch: _Child) -> None:
        with self._lock:
            ch.up = True
            self.epoch += 1
        self._failures = 0
        self._last_failure = None
        if self._lost_at is not None:
            self._own["reconnected"] += 1
            self.events.emit("reconnected", f"link back after {self.clock() - self._lost_at:.2f} s (link process "
                              f"{ch.number}, pid {ch.proc.pid}); motion waits for the robot to be checked again")
            self._lost_at = None
        else:
            self.events.emit("connected", f"RTDE link up in link process pid {ch.proc.pid}")

    def _alive(self, ch: _Child) -> bool:
        with self._proc_lock:
            return ch.proc.is_alive()

    def _retire(self, ch: _Child) -> None:
        """Forget a child: kill it (by its pid), reap it, keep its counters."""
        if self._alive(ch) and ch.proc.pid is not None:
            try:
                os.kill(ch.proc.pid, signal.SIGKILL)
            except OSError:
                pass
        with self._proc_lock:
            ch.proc.join(1.0)
        if ch.reader is not None and ch.reader is not threading.current_thread():
            ch.reader.join(0.5)  # the child's last messages (its last report) before its socket's end
        try:
            ch.sock.close()
        except OSError:
            pass
        with self._lock:
            if self._child is ch:
                self._child = None
                self._own.update(self._child_counters)
                self._child_counters = {}
                if self._state is not None:  # the last state stays known, but not as connected
                    self._state = dataclasses.replace(self._state, connected=False)

    def _child_problem(self, ch: _Child) -> tuple[str, str] | None:
        """Why this child must be replaced, or None while it is healthy (or still connecting)."""
        now = self.clock()
        if ch.ended is not None:
            return ch.ended
        if not self._alive(ch):
            code = ch.proc.exitcode
            how = (f"signal {-code} ({signal.Signals(-code).name})" if code is not None and code < 0
                   else f"exit code {code}")
            return "child_crashed", f"the link process died ({how})"
        if ch.up and now - ch.last_message_at > self.heartbeat_timeout_s:
            return "child_hung", f"the link process sent nothing for {now - ch.last_message_at:.2f} s"
        limit_s = self.options.connect_timeout_s + 2.0  # the process's own start on top
        if not ch.up and now - ch.started_at > limit_s:
            return "connect_timeout", f"the link process did not connect within {limit_s:.1f} s (killed)"
        return None

    def _handle_problem(self, ch: _Child, kind: str, message: str) -> None:
        was_up = ch.up
        self._retire(ch)
        if was_up:
            self._own["lost"] += 1
            if kind != "lost":
                self._own[kind] += 1
            self._lost_at = self.clock() if self._lost_at is None else self._lost_at
            self.events.emit("lost", f"{message}; a new link process follows")
            self._failures = 0
        else:
            self._own[kind if kind in ("connect_failed", "connect_timeout", "child_crashed") else "connect_failed"] += 1
            self._failures += 1
            if (kind, message) != self._last_failure:  # no event storm while the robot stays away
                self.events.emit(kind, message)
            self._last_failure = (kind, message)
        delay = min(self.max_backoff_s, self.backoff_s * 2 ** max(0, self._failures - 1)) if not was_up else 0.0
        self._next_start_at = self.clock() + delay

    # ------------------------------------------------------------------------------------------ supervision
    def supervise_once(self) -> None:
        """One round of the supervisor: replace a failed child, start a new one when its backoff has passed."""
        if self._closing.is_set():
            return
        ch = self._child
        if ch is None:
            if self.clock() >= self._next_start_at:
                if self._own["children_started"]:
                    self._own["restarts"] += 1
                self._child = self._spawn()
                if self._closing.is_set():  # close() came while the child started (the forkserver's first start)
                    self._retire(self._child)
            return
        problem = self._child_problem(ch)
        if problem is not None:
            self._handle_problem(ch, *problem)

    def start(self, period_s: float = 0.01) -> None:
        """Run :meth:`supervise_once` every `period_s` in a daemon thread (once) until :meth:`close`; a failing round
        is logged and the thread goes on: the supervisor must keep running."""
        if self._supervisor is not None or self._closing.is_set():
            return

        def loop() -> None:
            while not self._closing.is_set():
                try:
                    self.supervise_once()
                except Exception:  # noqa: BLE001 - the supervisor must keep running
                    log.exception("link supervisor round failed")
                self._closing.wait(period_s)

        self._supervisor = threading.Thread(target=loop, name=f"ur-link-supervisor-{self.host}", daemon=True)
        self._supervisor.start()

    # ------------------------------------------------------------------------------------------ real time
    def is_connected(self) -> bool:
        ch = self._child
        s = self._state
        return ch is not None and ch.up and s is not None and s.connected and self._state_epoch == self.epoch

    def read_state(self) -> RobotState | None:
        with self._lock:
            s, epoch = self._state, self._state_epoch
        if s is not None:
            self.last_state, self.last_state_epoch = s, epoch
        return s

    def take_samples(self) -> list[tuple[RobotState, float, int]]:
        """Every new sample since the last call, oldest first (a late loop gets each): (state, host clock at the
        child's read of it, link epoch)."""
        with self._lock:
            out = list(self._samples)
            self._samples.clear()
        return out

    def wait_state(self, timeout_s: float) -> bool:
        """Block until a sample arrived since the last call (True) or for `timeout_s`."""
        got = self._new_state.wait(timeout_s)
        self._new_state.clear()
        return got

    def _post(self, msg: object, what: str) -> bool:
        ch = self._child
        if ch is None or not ch.up:
            self._own[f"{what}_no_link"] += 1
            return False
        try:
            ch.sock.send(wire.encode(msg))
            return True
        except BlockingIOError:  # the child does not read: it hangs (the supervisor will see it)
            self._own[f"{what}_busy"] += 1
        except OSError:
            self._own[f"{what}_no_link"] += 1
        return False

    def speed_j(self, qd_rad_s, acceleration_rad_s2: float, t_arrival: float | None = None) -> bool:
        """Hand one speedJ to the link process (True is no acknowledgement). With `t_arrival` (``perf_counter()`` at
        the command's arrival) it measures the latency to speedJ's return, sent back in batches (`latencies_s`)."""
        v = speedj_arguments(qd_rad_s, acceleration_rad_s2, self._own)
        return v is not None and self._post(wire.SpeedJ(v, float(acceleration_rad_s2), t_arrival), "speed_j")

    def stop(self, deceleration_rad_s2: float | None = None) -> bool:
        """speedJ(0) in the link process; its link counts it (a stop with no link to take it: stop_no_link)."""
        return self._post(wire.Stop(deceleration_rad_s2), "stop")

    def kick_watchdog(self) -> bool:
        return self._post(wire.Kick(), "kick_watchdog")

    def rearm(self) -> bool:
        """Ask the link process to re-arm (it does, beside its command loop); True is no acknowledgement."""
        return self._post(wire.Rearm(), "rearm")

    # ------------------------------------------------------------------------------------------ blocking
    def close(self, timeout_s: float = 3.0) -> bool:
        """Stop the supervisor, ask the child to stop the arm (speedStop) and disconnect, then reap it (killed if
        late); True when the arm stood still."""
        if self._closing.is_set():
            return self._stopped
        self._closing.set()
        if self._supervisor is not None:
            self._supervisor.join(timeout_s)
        ch = self._child
        if ch is not None:
            if ch.up and self._post(wire.Close(float(timeout_s)), "close"):
                with self._proc_lock:  # a wait for the robot's clock, then speedStop and the disconnect
                    ch.proc.join(self.options.state_timeout_s + 2 * timeout_s + 1.0)
                if ch.reader is not None:
                    ch.reader.join(2.0)  # its last messages (the report, Closed) read before the socket's end
            self._retire(ch)
            self._stopped = bool(ch.stopped)
        self.events.emit("closed", "link closed")
        return self._stopped
