"""What every service shell shares: its session, liveliness token, status, signal handling and drop counters."""

from __future__ import annotations

import gc
import json
import logging
import signal
import threading
import time
from collections import Counter
from typing import Any, TypeVar

from fasm.keys import Keys
from fasm.messages import Message, MessageError, ServiceStatus
from fasm.transport import Connection, open_session

M = TypeVar("M", bound=Message)


class ServiceNode:
    """A service's Zenoh side. Use as a context manager; `stop` is set by SIGINT or SIGTERM."""

    STATUS_PERIOD_S = 0.5

    def __init__(self, name: str, conn: Connection, keys: Keys) -> None:
        import zenoh

        self.zenoh = zenoh
        self.name = name
        self.log = logging.getLogger(f"fasm.{name}")  # fasm.logs.configure(name) gives it the one format
        self.keys = keys
        self.stop = threading.Event()
        self.dropped: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._status_seq = 0
        self.session = open_session(conn)
        self._token = None
        self._status_pub = self.session.declare_publisher(keys.status(name))
        self._last_status = 0.0
        self.config_json = ""  # sent in every status: the configuration others check (ServiceStatus.config_json)
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: self.stop.set())

    def announce(self) -> None:
        """Declare the liveliness token: call it once the subscriptions are in place, as others wait for it."""
        if self._token is None:
            # Everything built so far lives for the whole run: keep it out of the garbage collector's scans, which
            # otherwise grow with the heap and pause the loop.
            gc.collect()
            gc.freeze()
            self._token = self.session.liveliness().declare_token(self.keys.alive(self.name))

    def publisher(self, key: str, realtime: bool = False):
        """Latest-value traffic: dropped, not queued, under congestion; real-time priority for the control path.

        Not `express`: measured here, express samples each take a batch of the small real-time queue and bursts of
        them were lost under CPU load, while batching lost none at the same latency."""
        z = self.zenoh
        return self.session.declare_publisher(
            key,
            congestion_control=z.CongestionControl.DROP,
            priority=z.Priority.REAL_TIME if realtime else z.Priority.DATA,
        )

    def decode(self, cls: type[M], sample) -> M | None:
        """The message in the sample, or None with the drop counted and the first of each reason logged."""
        try:
            return cls.decode(sample.payload.to_bytes())
        except MessageError as e:
            self.count_drop(f"bad {cls.__name__}", f"on {sample.key_expr}: {e}")
            return None

    def count_drop(self, reason: str, detail: str = "", n: int = 1) -> None:
        """Count `n` messages dropped for `reason`; the first of each reason is logged."""
        with self._lock:
            first = self.dropped[reason] == 0
            self.dropped[reason] += n
        if first:
            self.log.warning("dropped %s%s (counted in its status)", reason, ": " + detail if detail else "")

    def publish_status(self, state: str, t_s: float = 0.0, force: bool = False, **extra: Any) -> None:
        now = time.monotonic()
        if not force and now - self._last_status < self.STATUS_PERIOD_S:
            return
        self._last_status = now
        self._status_seq += 1
        with self._lock:
            dropped = dict(self.dropped)
        payload = json.dumps({"dropped": dropped, **extra})
        self._status_pub.put(ServiceStatus(self._status_seq, t_s, self.name, state, payload, self.config_json).encode())

    def close(self) -> None:
        with self._lock:
            dropped = dict(self.dropped)
        summary = ", ".join(f"{n} {r}" for r, n in sorted(dropped.items())) or "nothing"
        self.log.info("stopped; dropped %s", summary)
        try:
            self.publish_status("stopped", force=True)
            if self._token is not None:
                self._token.undeclare()
        finally:
            self.session.close()

    def __enter__(self) -> "ServiceNode":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def wait_for_services(session, keys: Keys, names: list[str], timeout_s: float, stop: threading.Event | None = None) -> list[str]:
    """Wait until every named service's liveliness token is seen; return the ones still missing."""
    if not names:
        return []
    seen: set[str] = set()
    event = threading.Event()

    import zenoh

    def on_token(sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.PUT:
            seen.add(name)
            if set(names) <= seen:
                event.set()
        else:  # the token went: that service is gone again
            seen.discard(name)

    sub = session.liveliness().declare_subscriber(keys.alive("*"), on_token, history=True)
    deadline = time.monotonic() + timeout_s
    while not event.is_set() and time.monotonic() < deadline and not (stop and stop.is_set()):
        event.wait(0.05)
    sub.undeclare()
    return [n for n in names if n not in seen]
