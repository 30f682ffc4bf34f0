"""The link process's own side: an :class:`~fasm.ur_gateway.rtde_link.RtdeLink` that streams the robot's state to
the gateway and executes its commands, over the socket of :mod:`fasm.ur_gateway.link_process` (which documents the
messages). The process exits when its link is lost, when the gateway is gone, and on ``close``."""

from __future__ import annotations

import math
import os
import pickle
import signal
import socket
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from fasm.ur_gateway.robot import DEFAULT_STOP_DECELERATION_RAD_S2
from fasm.ur_gateway.supervision import LinkEvent, quiet_core_logging

if TYPE_CHECKING:
    from fasm.ur_gateway.rtde_link import RtdeLink

HOUSEKEEPING_S = 0.01  # the child sends a full state at least this often (the parent's heartbeat)
CHILD_POLL_S = 0.0005
COUNTERS_PERIOD_S = 0.2
MIN_KICK_GAP_S = 0.009  # more than a CB3's 8 ms period between a command and a kick
MAX_MESSAGE = 65536
PARENT_OWNED = ("lost", "reconnected", "connect_failed", "connect_timeout")  # counted by the parent, not the child
PARENT_SAYS = ("connected", "reconnected", "lost", "closed")  # events the parent reports in its own words


@dataclass(frozen=True)
class LinkOptions:
    """What the child needs to build its RtdeLink (picklable)."""

    host: str
    frequency_hz: float = -1.0
    dry_run: bool = False
    connect_timeout_s: float = 5.0
    watchdog_min_frequency_hz: float | None = 10.0
    stop_deceleration_rad_s2: float = DEFAULT_STOP_DECELERATION_RAD_S2
    state_timeout_s: float = 0.05


def send_message(sock: socket.socket, lock: threading.Lock, msg: tuple) -> bool:
    """Send one whole message (pickled); False when the socket is gone."""
    try:
        with lock:
            sock.send(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))
        return True
    except OSError:
        return False


class _LinkServer:
    """The child's link between its socket and its RtdeLink: the state stream (a thread) and the command loop."""

    def __init__(self, sock: socket.socket, link: RtdeLink, lock: threading.Lock) -> None:
        self.sock, self.link, self.lock = sock, link, lock  # the lock serialises every send of this process
        self.done = threading.Event()
        self.latencies: list[float] = []  # command arrival in the parent -> speedJ return here, sent in batches
        self.last_control = -math.inf

    def send(self, msg: tuple) -> bool:
        return send_message(self.sock, self.lock, msg)

    def flush_latencies(self) -> None:
        if self.latencies:
            batch = self.latencies[:]
            del self.latencies[:len(batch)]
            self.send(("lat", batch))

    def counters(self) -> dict:
        return {k: v for k, v in self.link.counters.items() if k not in PARENT_OWNED}

    def stream(self) -> None:
        """Send every new robot sample, a full state at least every HOUSEKEEPING_S, the counters and latencies
        every COUNTERS_PERIOD_S; report a lost link and exit."""
        link = self.link
        last_ts = None
        last_full = last_counters = -math.inf
        while not self.done.is_set():
            now = time.monotonic()
            ts = link.read_timestamp()
            if (ts is not None and ts != last_ts) or now - last_full >= HOUSEKEEPING_S:
                s = link.read_state()
                last_full = now
                if s is not None:
                    last_ts = s.timestamp_s
                    if not self.send(("s", s.timestamp_s, tuple(s.q_rad), tuple(s.qd_rad_s), s.safety_mode,
                                      s.robot_mode, s.runtime_state, s.speed_scaling, s.connected, time.time())):
                        break
                if not link.is_connected() and not self.done.is_set():
                    kinds = link.event_kinds()
                    self.send(("counters", self.counters()))
                    self.send(("lost", link.events[-1].message if kinds and kinds[-1] == "lost"
                               else "ur_rtde reports the link disconnected"))
                    os._exit(3)  # no destructors: they hold the GIL and touch the dead sockets
            if now - last_counters >= COUNTERS_PERIOD_S:
                last_counters = now
                self.send(("counters", self.counters()))
                self.flush_latencies()
            time.sleep(CHILD_POLL_S)

    def handle(self, msg: tuple) -> None:
        """Execute one message of the parent."""
        link, op = self.link, msg[0]
        if op == "j":
            _, _seq, t_arrival, qd, acc = msg
            ok = link.speed_j(qd, acc)
            self.last_control = time.monotonic()
            if ok and t_arrival is not None:
                self.latencies.append(time.perf_counter() - t_arrival)  # one clock (CLOCK_MONOTONIC) for both
        elif op == "stop":
            link.stop(msg[1])
            self.last_control = time.monotonic()
        elif op == "kick":
            # The robot reads its registers once a period and the last package wins: a kick arriving right behind a
            # command (both delayed, then read here back to back) would overwrite it. Skip it: the command fed the
            # watchdog anyway.
            if time.monotonic() - self.last_control >= MIN_KICK_GAP_S:
                link.kick_watchdog()
                self.last_control = time.monotonic()
            else:
                link.counters["kick_skipped"] += 1
        elif op == "speed_stop":
            ok = link.speed_stop(msg[1])
            self.flush_latencies()  # before the reply: the parent reports once it has it
            self.send(("speed_stop_done", ok))
        elif op == "close":
            self.done.set()
            link.close(msg[1])
            self.flush_latencies()
            self.send(("closed", self.counters()))
            os._exit(0)

    def serve(self) -> None:
        """The command loop: until the parent is gone (then brake and exit) or says ``close``."""
        while True:
            try:
                data = self.sock.recv(MAX_MESSAGE)
            except OSError:
                data = b""
            if not data:  # the parent is gone: brake now; the robot-side watchdog covers the rest
                self.link.stop()
                os._exit(4)
            self.handle(pickle.loads(data))


def child_main(sock: socket.socket, options: LinkOptions) -> None:
    """The child process: connect, stream the state, execute the parent's commands; exit when the link is lost."""
    from fasm.ur_gateway.rtde_link import RtdeLink

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop (it sends "close")
    quiet_core_logging(f"fasm ur-gateway (link process {os.getpid()})")
    sock.setblocking(True)
    lock = threading.Lock()

    def on_event(ev: LinkEvent) -> None:
        if ev.kind not in PARENT_SAYS:
            send_message(sock, lock, ("ev", ev.kind, ev.message))

    link = RtdeLink(options.host, frequency_hz=options.frequency_hz, dry_run=options.dry_run,
                    connect_timeout_s=options.connect_timeout_s,
                    watchdog_min_frequency_hz=options.watchdog_min_frequency_hz,
                    stop_deceleration_rad_s2=options.stop_deceleration_rad_s2, state_timeout_s=options.state_timeout_s,
                    hang_guard_s=options.connect_timeout_s + 5.0, reconnect=False, on_event=on_event)
    if not link.connect():
        last = link.events[-1] if link.events else None
        send_message(sock, lock, ("fail", last.kind if last else "connect_failed", last.message if last else
                                  "no answer"))
        os._exit(2)
    server = _LinkServer(sock, link, lock)
    server.send(("up", {"pid": os.getpid(), "dry_run": options.dry_run}))
    link.start(period_s=0.05)
    threading.Thread(target=server.stream, name="link-stream", daemon=True).start()
    server.serve()
