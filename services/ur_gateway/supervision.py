"""What keeps a link alive around its real-time calls: its event log, the supervisor thread that runs one round of
checks at a fixed period, and blocking calls run in a helper thread under a timeout."""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

CORE_LOGGER = "fasm.ur_gateway"  # every module of the gateway logs here
log = logging.getLogger(CORE_LOGGER)

INFO_EVENTS = ("connected", "reconnected", "fresh", "rearmed", "closed")  # logged at INFO, the others at WARNING


@dataclass(frozen=True)
class LinkEvent:
    """One event of a link, for the log and the gateway's output."""

    at_s: float  # local monotonic time
    kind: str  # connected, connect_failed, connect_timeout, lost, reconnected, stale, fresh, rearmed, ...
    message: str


class EventLog:
    """A link's events: the last `maxlen` kept in `events`, each logged and handed to the `on_event` listener."""

    def __init__(self, host: str, clock: Callable[[], float],
                 on_event: Callable[[LinkEvent], None] | None = None, maxlen: int = 500) -> None:
        self.host = host
        self.clock = clock
        self.on_event = on_event
        self.events: deque[LinkEvent] = deque(maxlen=maxlen)

    def emit(self, kind: str, message: str) -> LinkEvent:
        """Record, log and pass on one event; a failing listener is logged, never raised."""
        ev = LinkEvent(self.clock(), kind, message)
        self.events.append(ev)
        level = logging.INFO if kind in INFO_EVENTS else logging.WARNING
        log.log(level, "RTDE link %s: %s: %s", self.host, kind, message)
        if self.on_event is not None:
            try:
                self.on_event(ev)
            except Exception:  # noqa: BLE001 - a listener must not break the link
                log.exception("on_event listener failed")
        return ev

    def kinds(self) -> list[str]:
        """The kinds of the kept events, oldest first."""
        return [e.kind for e in self.events]


class Supervisor:
    """A daemon thread that calls `round_fn` every `period_s` until stopped; a failing round is logged and the
    thread goes on (the supervisor must keep running)."""

    def __init__(self, round_fn: Callable[[], None], name: str, what: str) -> None:
        self.round_fn, self.name, self.what = round_fn, name, what
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def start(self, period_s: float) -> None:
        """Start the thread (once: a running supervisor is left as it is)."""
        if self._thread is not None:
            return
        self._stop.clear()

        def loop() -> None:
            while not self._stop.is_set():
                try:
                    self.round_fn()
                except Exception:  # noqa: BLE001 - the supervisor must keep running
                    log.exception("%s round failed", self.what)
                self._stop.wait(period_s)

        self._thread = threading.Thread(target=loop, name=self.name, daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float) -> None:
        """Ask the thread to end and wait up to `timeout_s` for it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None


@dataclass
class Call:
    """The outcome of a blocking call run in a helper thread."""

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
