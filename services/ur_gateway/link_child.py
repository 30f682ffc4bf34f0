"""The link process's own side: a :class:`~fasm.ur_gateway.link.RobotLink` (the ur_rtde adapter, or a dry run over
its receive interface) served over the socket of :mod:`fasm.ur_gateway.link_process`: the robot's state streamed to
the gateway, the gateway's messages (:mod:`fasm.ur_gateway.wire`) executed. The process exits when its link is lost,
when the gateway is gone, and on :class:`~fasm.ur_gateway.wire.Close`."""

from __future__ import annotations

import math
import os
import signal
import socket
import threading
import time
from collections.abc import Callable

from fasm import logs
from fasm.ur_gateway import wire
from fasm.ur_gateway.link import DryRunLink, LinkOptions, RobotLink
from fasm.ur_gateway.robot import HOUSEKEEPING_S
from fasm.ur_gateway.supervision import CORE_LOGGER, LinkEvent
from fasm.ur_gateway.watchdog import KickSpacing

CHILD_POLL_S = 0.0005
COUNTERS_PERIOD_S = 0.2
MIN_KICK_GAP_S = 0.009  # more than a CB3's 8 ms period between a command and a kick (they may arrive bunched)
GATEWAY_SAYS = ("connected", "connect_failed", "connect_timeout", "closed")  # the gateway says these itself


def send_message(sock: socket.socket, lock: threading.Lock, msg: object) -> bool:
    """Send one whole message; False when the socket is gone."""
    try:
        with lock:
            sock.send(wire.encode(msg))
        return True
    except OSError:
        return False


class _LinkServer:
    """Between the socket and the link: the state stream (a thread) and the command loop."""

    def __init__(self, sock: socket.socket, link: RobotLink, lock: threading.Lock) -> None:
        self.sock, self.link, self.lock = sock, link, lock  # the lock serialises every send of this process
        self.done = threading.Event()
        self.latencies: list[float] = []  # command arrival in the gateway -> speedJ return here, sent in batches
        self.spacing = KickSpacing(MIN_KICK_GAP_S)
        self.rearming: threading.Thread | None = None

    def send(self, msg: object) -> bool:
        return send_message(self.sock, self.lock, msg)

    def flush_latencies(self) -> None:
        if self.latencies:
            batch = self.latencies[:]
            del self.latencies[:len(batch)]
            self.send(wire.Latencies(tuple(batch)))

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
                    if not self.send(wire.Sample.of(s, time.time())):
                        break
                if not link.is_connected() and not self.done.is_set():
                    self.send(wire.Counters(dict(link.counters)))
                    self.send(wire.Lost(link.lost_interfaces()))
                    os._exit(3)  # no destructors: they hold the GIL and touch the dead sockets
            if now - last_counters >= COUNTERS_PERIOD_S:
                last_counters = now
                self.send(wire.Counters(dict(link.counters)))
                self.flush_latencies()
            time.sleep(CHILD_POLL_S)

    def handle(self, msg: object) -> None:
        """Execute one message of the gateway."""
        link = self.link
        if isinstance(msg, wire.SpeedJ):
            ok = link.speed_j(msg.qd_rad_s, msg.acceleration_rad_s2)
            self.spacing.fed(time.monotonic())
            if ok and msg.t_arrival is not None:
                self.latencies.append(time.perf_counter() - msg.t_arrival)  # one clock (CLOCK_MONOTONIC) for both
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
                self.rearming = threading.Thread(target=link.rearm, name="link-rearm", daemon=True)
                self.rearming.start()
        elif isinstance(msg, wire.SpeedStop):
            ok = link.speed_stop(msg.timeout_s)
            self.flush_latencies()  # before the reply: the gateway reports once it has it
            self.send(wire.Counters(dict(link.counters)))
            self.send(wire.SpeedStopDone(ok))
        elif isinstance(msg, wire.Close):
            self.done.set()
            link.close(msg.timeout_s)
            self.flush_latencies()
            self.send(wire.Closed(dict(link.counters)))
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
    """The link process: connect, stream the state, execute the gateway's messages; exit when the link is lost."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the gateway decides when to stop (it sends Close)
    logs.configure(f"ur-gateway (link process {os.getpid()})", quiet=(CORE_LOGGER,))
    sock.setblocking(True)
    lock = threading.Lock()

    def on_event(ev: LinkEvent) -> None:
        if ev.kind not in GATEWAY_SAYS:
            send_message(sock, lock, wire.Event(ev.kind, ev.message))

    link = make(options, on_event)
    if not link.connect():
        last = link.events[-1] if link.events else None
        send_message(sock, lock, wire.Failed(last.kind if last else "connect_failed",
                                             last.message if last else "no answer"))
        os._exit(2)
    server = _LinkServer(sock, link, lock)
    server.send(wire.Up(os.getpid()))
    threading.Thread(target=server.stream, name="link-stream", daemon=True).start()
    server.serve()
