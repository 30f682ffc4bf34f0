"""ur_rtde in a supervised child process: what can crash or hang stays out of the gateway's own process.

ur_rtde 1.6.5 can take its process down with the link (a speedJ that meets a broken socket makes it reconnect inside
the call, racing its own receive thread: SIGSEGV) and its constructors can hang holding the GIL. So the gateway
(:mod:`fasm.ur_gateway.node`: Zenoh, the command policy, the stop path) never loads it: a child process
(:mod:`fasm.ur_gateway.link_child`) owns the :class:`~fasm.ur_gateway.rtde_link.RtdeLink` and talks to the parent
over one Unix ``SOCK_SEQPACKET`` socket pair (whole messages, so a non-blocking send either goes out entire or not at
all):

- parent -> child: ``("j", seq, t_arrival, qd, acceleration)`` speedJ; ``("stop", deceleration)`` speedJ(0);
  ``("kick",)`` the robot-side watchdog; ``("speed_stop", timeout_s)``; ``("close", timeout_s)``.
- child -> parent: ``("up", info)`` once connected, or ``("fail", kind, message)`` and exit; ``("s", ...)`` every
  new robot sample and at least every ``HOUSEKEEPING_S`` (the heartbeat); ``("lat", [...])`` command-to-speedJ
  latencies and ``("counters", {...})`` every ``COUNTERS_PERIOD_S``; ``("ev", kind, message)`` link events;
  ``("lost", message)`` and exit when the link drops; replies ``("speed_stop_done", ok)``, ``("closed", counters)``.

A lost link is never reconnected inside the child (``RtdeLink(reconnect=False)``): the child reports it and exits,
and the parent's :class:`SupervisedLink` starts a fresh one with backoff. The parent also replaces a child that
crashed (exit code or signal) or went silent for ``heartbeat_timeout_s`` (killed by its pid). Children start from a
forkserver that has numpy and ur_rtde loaded, so a restart costs a fork, not an interpreter start (a whole
drop-to-motion cycle against the emulator, 0.15 s of drop included, takes about 0.6 s).
When the parent disappears (EOF on the socket) the child sends speedJ(0) and exits; when both are gone the
robot-side watchdog stops the arm.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import multiprocessing
import os
import pickle
import select
import signal
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fasm.errors import ConfigError
from fasm.ur_gateway.link_child import MAX_MESSAGE, PARENT_OWNED, LinkOptions, child_main
from fasm.ur_gateway.robot import (
    DEFAULT_ACCELERATION_RAD_S2, HARD_SPEED_LIMIT_RAD_S, N_JOINTS, RobotState, speedj_arguments,
)
from fasm.ur_gateway.supervision import EventLog, LinkEvent, Supervisor
from fasm.ur_gateway.watchdog import Watchdog

log = logging.getLogger("fasm.ur_gateway")

PRELOAD = ["numpy", "rtde_receive", "rtde_control", "fasm.ur_gateway.rtde_link", "fasm.ur_gateway.link_child"]


# ----------------------------------------------------------------------------------------------- the parent
_CONTEXT: multiprocessing.context.BaseContext | None = None


def _context():
    """The forkserver context, its server preloaded with numpy and ur_rtde (made once per process)."""
    global _CONTEXT
    if _CONTEXT is None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        _CONTEXT = ctx
    return _CONTEXT


@dataclass
class _Child:
    proc: multiprocessing.process.BaseProcess
    sock: socket.socket
    number: int
    started_at: float
    up: bool = False
    failed: tuple[str, str] | None = None
    lost: str | None = None
    last_message_at: float = 0.0
    closed_counters: dict | None = None
    speed_stop_result: bool | None = None


class SupervisedLink:
    """The gateway's side of the link process: the real-time interface of :class:`RtdeLink`, none of its risks.

    Real-time calls (never block, never raise): :meth:`read_state`, :meth:`read_timestamp`, :meth:`speed_j`,
    :meth:`stop`, :meth:`kick_watchdog`, :meth:`is_connected`. Blocking: :meth:`connect` (start a child and wait
    for its link), :meth:`speed_stop`, :meth:`close`. :meth:`start` runs the supervisor thread that replaces a
    child that crashed, hung or lost its link, with backoff (``backoff_s`` doubling to ``max_backoff_s`` while the
    new ones fail). `epoch` counts the children that came up: a new epoch is a new link, on which the gateway
    checks the robot again before it lets motion resume.
    """

    def __init__(self, options: LinkOptions, *, heartbeat_timeout_s: float = 1.0, backoff_s: float = 0.1,
                 max_backoff_s: float = 5.0, on_event: Callable[[LinkEvent], None] | None = None,
                 child_target: Callable = child_main, clock: Callable[[], float] = time.monotonic) -> None:
        for name, v in (("heartbeat_timeout_s", heartbeat_timeout_s), ("backoff_s", backoff_s),
                        ("max_backoff_s", max_backoff_s)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} {v!r}: expected a positive time [s]")
        self.options = options
        self.host = options.host
        self.dry_run = options.dry_run
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self._target = child_target
        self.clock = clock
        self._own: Counter[str] = Counter()  # the parent's counters
        self._past_child: Counter[str] = Counter()  # the counters of children that ended
        self._child_counters: dict = {}
        self._child: _Child | None = None
        self._children = 0
        self.epoch = 0  # children that came up
        self._lock = threading.Lock()
        self._proc_lock = threading.Lock()
        self._new_state = threading.Event()
        self._samples: deque[tuple[RobotState, float, int]] = deque(maxlen=1000)  # not yet taken, oldest first
        self._state: RobotState | None = None
        self._state_epoch = 0
        self.host_arrival_s: float | None = None  # host clock (time.time()) at the child's read of the last sample
        self.last_state: RobotState | None = None  # as of the last read_state, with:
        self.last_host_arrival_s: float | None = None  # the host clock at the child's read of that sample
        self.last_state_epoch = 0  # the link (child) that sent it
        self._freshness = Watchdog(command_timeout_s=1.0, state_timeout_s=options.state_timeout_s, clock=clock)
        self._events = EventLog(options.host, clock, on_event)
        self.events = self._events.events
        self.dry_run_log: deque[tuple[float, tuple[float, ...], float]] = deque(maxlen=1000)
        self.latencies_s: deque[float] = deque(maxlen=500_000)  # command arrival -> speedJ return in the child
        self._seq = 0
        self._lost_at: float | None = None
        self._failures = 0
        self._last_failure: tuple[str, str] | None = None
        self._next_start_at = -math.inf
        self._supervisor = Supervisor(self.supervise_once, f"ur-link-supervisor-{options.host}", "link supervisor")
        self._closed = False
        self.connected_once = False

    # -------------------------------------------------------------------------------------------- events
    def _event(self, kind: str, message: str) -> None:
        self._events.emit(kind, message)

    def event_kinds(self) -> list[str]:
        return self._events.kinds()

    @property
    def counters(self) -> Counter:
        c = Counter(self._own)
        c.update(self._past_child)
        c.update({k: v for k, v in self._child_counters.items() if k not in PARENT_OWNED})
        return c

    @property
    def control(self):
        """Truthy while a child with a control interface is up (None in a dry run or without a link)."""
        ch = self._child
        return ch if ch is not None and ch.up and not self.dry_run else None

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
        self._children += 1
        self._own["children_started"] += 1
        ch = _Child(proc, parent_sock, self._children, self.clock(), last_message_at=self.clock())
        threading.Thread(target=self._reader, args=(ch,), name=f"ur-link-reader-{ch.number}", daemon=True).start()
        return ch

    def _reader(self, ch: _Child) -> None:
        """Receive the child's messages until its socket closes."""
        poller = select.poll()
        poller.register(ch.sock, select.POLLIN)
        while True:
            try:
                if not poller.poll(100):
                    continue
                data = ch.sock.recv(MAX_MESSAGE)
            except BlockingIOError:
                continue
            except OSError:
                break
            if not data:
                break
            try:
                self._dispatch(ch, pickle.loads(data))
            except Exception:  # noqa: BLE001 - a bad message must not end the reader
                log.exception("bad message from the link process")

    def _dispatch(self, ch: _Child, msg: tuple) -> None:
        ch.last_message_at = self.clock()
        op = msg[0]
        if op == "s":
            if ch is not self._child or not ch.up:
                return
            _, ts, q, qd, safety, robot, runtime, scaling, connected, host_s = msg
            state = RobotState(ts, np.array(q, dtype=float), np.array(qd, dtype=float), int(safety), int(robot),
                               int(runtime), float(scaling), bool(connected), self.clock())
            with self._lock:
                new = self._state is None or ts != self._state.timestamp_s or self._state_epoch != self.epoch
                self._state, self.host_arrival_s, self._state_epoch = state, float(host_s), self.epoch
                if new:
                    self._samples.append((state, float(host_s), self.epoch))
            if new:
                self._new_state.set()
        elif op == "lat":
            self.latencies_s.extend(msg[1])
        elif op == "up":
            with self._lock:
                ch.up = True
                self.epoch += 1
            self._failures = 0
            self._last_failure = None
            if self._lost_at is not None:
                self._own["reconnected"] += 1
                self._event("reconnected", f"link back after {self.clock() - self._lost_at:.2f} s (link process "
                            f"{ch.number}, pid {ch.proc.pid}){' (dry run)' if self.dry_run else ''}; motion waits for "
                            "the robot to be checked again")
                self._lost_at = None
            else:
                self._event("connected", f"RTDE link up in link process pid {ch.proc.pid}"
                            f"{' (dry run: speedJ is never called)' if self.dry_run else ''}")
            self.connected_once = True
        elif op == "fail":
            ch.failed = (msg[1], msg[2])
        elif op == "lost":
            ch.lost = msg[1]
        elif op == "ev":
            self._event(msg[1], msg[2])
        elif op == "counters":
            if ch is self._child:
                self._child_counters = dict(msg[1])
        elif op == "speed_stop_done":
            ch.speed_stop_result = bool(msg[1])
        elif op == "closed":
            ch.closed_counters = dict(msg[1])

    def _alive(self, ch: _Child) -> bool:
        with self._proc_lock:
            return ch.proc.is_alive()

    def _retire(self, ch: _Child, kill: bool) -> None:
        """Forget a child: kill it (by its pid) if asked, reap it, keep its counters."""
        if kill and self._alive(ch) and ch.proc.pid is not None:
            try:
                os.kill(ch.proc.pid, signal.SIGKILL)
            except OSError:
                pass
        with self._proc_lock:
            ch.proc.join(1.0)
        try:
            ch.sock.close()
        except OSError:
            pass
        with self._lock:
            if self._child is ch:
                self._child = None
                self._past_child.update({k: v for k, v in (ch.closed_counters or self._child_counters).items()
                                         if k not in PARENT_OWNED})
                self._child_counters = {}
                if self._state is not None:  # the last state stays known, but not as connected
                    self._state = dataclasses.replace(self._state, connected=False)

    def _child_problem(self, ch: _Child) -> tuple[str, str] | None:
        """Why this child must be replaced, or None while it is healthy (or still connecting)."""
        now = self.clock()
        if ch.lost is not None:
            return "lost", ch.lost
        if not self._alive(ch):
            code = ch.proc.exitcode
            if ch.failed is not None:
                return ch.failed
            how = f"signal {-code} ({signal.Signals(-code).name})" if code is not None and code < 0 else f"exit code {code}"
            return "child_crashed", f"the link process died ({how})"
        if ch.up and now - ch.last_message_at > self.heartbeat_timeout_s:
            return "child_hung", f"the link process sent nothing for {now - ch.last_message_at:.2f} s"
        if not ch.up and now - ch.started_at > self.options.connect_timeout_s + 2.0:
            return "connect_timeout", (f"the link process did not connect within "
                                       f"{self.options.connect_timeout_s + 2.0:.1f} s (killed)")
        return None

    def _handle_problem(self, ch: _Child, kind: str, message: str) -> None:
        was_up = ch.up
        self._retire(ch, kill=True)
        if was_up:
            self._own["lost"] += 1
            if kind != "lost":
                self._own[kind] += 1
            self._lost_at = self.clock() if self._lost_at is None else self._lost_at
            self._event("lost", f"{message}; a new link process follows")
            self._failures = 0
        else:
            self._own[kind if kind in ("connect_failed", "connect_timeout", "child_crashed") else "connect_failed"] += 1
            self._failures += 1
            if (kind, message) != self._last_failure:  # no event storm while the robot stays away
                self._event(kind, message)
            self._last_failure = (kind, message)
        delay = min(self.max_backoff_s, self.backoff_s * 2 ** max(0, self._failures - 1)) if not was_up else 0.0
        self._next_start_at = self.clock() + delay

    # ------------------------------------------------------------------------------------------ building
    def connect(self, timeout_s: float | None = None) -> bool:
        """Start a link process (when none runs) and wait until its link is up; False when it failed or timed out.

        Blocking: for the start sequence (the supervisor thread replaces children afterwards)."""
        timeout_s = self.options.connect_timeout_s + 2.5 if timeout_s is None else timeout_s
        if self._child is None:
            self._child = self._spawn()
        ch = self._child
        deadline = self.clock() + timeout_s
        while self.clock() < deadline:
            if ch.up:
                return True
            problem = self._child_problem(ch)
            if problem is not None:
                self._handle_problem(ch, *problem)
                return False
            time.sleep(0.005)
        self._handle_problem(ch, "connect_timeout", f"the link process did not connect within {timeout_s:.1f} s")
        return False

    def supervise_once(self) -> None:
        """One round of the supervisor: replace a failed child, start a new one when its backoff has passed."""
        if self._closed:
            return
        ch = self._child
        if ch is not None:
            problem = self._child_problem(ch)
            if problem is not None:
                self._handle_problem(ch, *problem)
            return
        if self.clock() >= self._next_start_at:
            self._own["restarts"] += 1
            self._child = self._spawn()

    def start(self, period_s: float = 0.01) -> None:
        """Run the supervisor in a daemon thread."""
        self._supervisor.start(period_s)

    # ------------------------------------------------------------------------------------------ real time
    def is_connected(self) -> bool:
        ch = self._child
        s = self._state
        return ch is not None and ch.up and s is not None and s.connected and self._state_epoch == self.epoch

    def read_state(self) -> RobotState | None:
        """The latest robot state the link process sent (None before the first); feeds the freshness check."""
        with self._lock:
            s, host_s, epoch = self._state, self.host_arrival_s, self._state_epoch
        if s is None:
            return None
        self._freshness.feed_state(s.timestamp_s)
        self.last_state, self.last_host_arrival_s, self.last_state_epoch = s, host_s, epoch
        return s

    def take_samples(self) -> list[tuple[RobotState, float, int]]:
        """Every new robot sample since the last call, oldest first: (state, host clock at the child's read of it,
        link epoch). A loop that ran late still gets each of them (the link process reads every one)."""
        with self._lock:
            out = list(self._samples)
            self._samples.clear()
        return out

    def read_timestamp(self) -> float | None:
        s = self._state
        return None if s is None else s.timestamp_s

    def state_fresh(self) -> bool:
        return self._freshness.state_fresh()

    def wait_state(self, timeout_s: float) -> bool:
        """Block until a sample arrived since the last call (True) or `timeout_s` passed (False)."""
        got = self._new_state.wait(timeout_s)
        self._new_state.clear()
        return got

    def _post(self, msg: tuple, what: str) -> bool:
        ch = self._child
        if ch is None or not ch.up:
            self._own[f"{what}_no_link"] += 1
            return False
        try:
            ch.sock.send(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))
            return True
        except BlockingIOError:  # the child does not read: it hangs (the supervisor will see it)
            self._own[f"{what}_busy"] += 1
        except OSError:
            self._own[f"{what}_no_link"] += 1
        return False

    def speed_j(self, qd_rad_s, acceleration_rad_s2: float = DEFAULT_ACCELERATION_RAD_S2,
                t_arrival: float | None = None) -> bool:
        """Hand one speedJ to the link process. False when refused or not handed over; True is no acknowledgement.
        With `t_arrival` (``time.perf_counter()`` at the command's arrival) the link process measures the latency to
        its speedJ's return and sends it back in batches (`latencies_s`)."""
        v = speedj_arguments(qd_rad_s, acceleration_rad_s2)
        if v is None:
            self._own["speed_j_refused"] += 1
            log.error("speed_j refused %r (acceleration %r): expected %d finite joint velocities within %.2f rad/s",
                      qd_rad_s, acceleration_rad_s2, N_JOINTS, HARD_SPEED_LIMIT_RAD_S)
            return False
        if self.dry_run:
            self.dry_run_log.append((self.clock(), v, float(acceleration_rad_s2)))
            self._own["dry_run_commands"] += 1
            return True
        self._seq += 1
        return self._post(("j", self._seq, t_arrival, v, float(acceleration_rad_s2)), "speed_j")

    def stop(self, deceleration_rad_s2: float | None = None) -> bool:
        """speedJ(0) now, at the link's stop deceleration (never blocks)."""
        self._own["stop"] += 1
        dec = self.options.stop_deceleration_rad_s2 if deceleration_rad_s2 is None else deceleration_rad_s2
        if self.dry_run:
            self.dry_run_log.append((self.clock(), (0.0,) * N_JOINTS, float(dec)))
            return True
        return self._post(("stop", float(dec)), "stop")

    def kick_watchdog(self) -> bool:
        if self.dry_run or self.options.watchdog_min_frequency_hz is None:
            return True
        return self._post(("kick",), "kick_watchdog")

    # ------------------------------------------------------------------------------------------ blocking
    def speed_stop(self, timeout_s: float = 2.0) -> bool:
        """speedJ(0) at once, then speedStop in the link process (which waits for the arm to stand still)."""
        if self.dry_run:
            self.stop()
            return True
        ch = self._child
        if ch is None or not ch.up:
            return False
        ch.speed_stop_result = None
        if not self._post(("speed_stop", float(timeout_s)), "speed_stop"):
            return False
        deadline = self.clock() + timeout_s + 0.5
        while self.clock() < deadline and ch.speed_stop_result is None and self._alive(ch):
            time.sleep(0.005)
        return bool(ch.speed_stop_result)

    def close(self, timeout_s: float = 3.0) -> None:
        """Stop the supervisor, ask the link process to stop the arm and disconnect, then reap it (killed if late)."""
        if self._closed:
            return
        self._closed = True
        self._supervisor.stop(timeout_s)
        ch = self._child
        if ch is not None:
            if ch.up:
                try:
                    ch.sock.send(pickle.dumps(("close", float(timeout_s))))
                except OSError:
                    pass
                with self._proc_lock:
                    ch.proc.join(timeout_s + 1.0)
            self._retire(ch, kill=True)
        self._event("closed", "link closed")
