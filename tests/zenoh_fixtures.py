"""Real Zenoh on loopback for the service tests: an in-process router, client sessions, services as processes.

Every wait here has a deadline. On top of them, `hard_timeout` (autouse wherever these fixtures are imported)
bounds each test: SIGALRM raises `HardTimeout` in the test after its module's `TEST_TIMEOUT_S` (default 45 s), so
the teardown still stops the processes; if the test is stuck where the signal cannot reach it (a Rust call that
never returns), a timer thread kills the service processes and ends the run 15 s later, and faulthandler 30 s later.
"""

from __future__ import annotations

import faulthandler
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

import zenoh

from fasm.keys import Keys  # noqa: E402
from fasm.messages import Message, MessageError, ServiceStatus  # noqa: E402
from fasm.evaluation.launcher import credentials, free_port  # noqa: E402
from fasm.transport import Connection, open_session, router_config_path  # noqa: E402

DEFAULT_TEST_TIMEOUT_S = 45.0
SERVICE_START_S = 20.0  # import, model loading and the session, on a loaded 2-core machine
SERVICE_STOP_S = 15.0


class HardTimeout(Exception):
    """A test ran past its hard bound."""


_CHILDREN: set[subprocess.Popen] = set()  # every service process still running, for the last-resort stop


def _abort_run(nodeid: str) -> None:
    """Last resort when a test is stuck where SIGALRM cannot reach (a Rust call holding on): kill the services,
    dump every thread's stack, end the run."""
    print(f"\n{nodeid}: stuck past its hard bound; killing {len(_CHILDREN)} service process(es)", file=sys.stderr)
    for proc in list(_CHILDREN):
        proc.kill()
    faulthandler.dump_traceback(all_threads=True)
    os._exit(1)


@pytest.fixture(autouse=True)
def hard_timeout(request) -> Iterator[None]:
    limit = float(getattr(request.module, "TEST_TIMEOUT_S", DEFAULT_TEST_TIMEOUT_S))
    in_main = threading.current_thread() is threading.main_thread()

    def on_alarm(*_):
        raise HardTimeout(f"{request.node.nodeid} ran longer than its hard bound of {limit:.0f} s")

    old = signal.signal(signal.SIGALRM, on_alarm) if in_main else None
    if in_main:
        signal.setitimer(signal.ITIMER_REAL, limit)
    backstop = threading.Timer(limit + 15.0, _abort_run, args=(request.node.nodeid,))
    backstop.daemon = True
    backstop.start()
    faulthandler.dump_traceback_later(limit + 30.0, exit=True)  # if even that thread never runs
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()
        backstop.cancel()
        if in_main:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)


# --- router ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Router:
    endpoint: str
    thread: threading.Thread


@pytest.fixture(scope="session")
def router() -> Iterator[Router]:
    """`fasm.router.node.main` with the shipped configuration (access control, passwords) in a thread."""
    from fasm.router.node import main

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ready, stop = threading.Event(), threading.Event()
    result: dict = {}

    def run() -> None:
        try:
            result["rc"] = main(router_config_path(), listen=[endpoint], ready=ready, stop=stop)
        except BaseException as e:  # reported below, the thread must not die silently
            result["error"] = e
            ready.set()

    thread = threading.Thread(target=run, name="fasm-router", daemon=True)
    thread.start()
    if not ready.wait(15.0) or "error" in result:
        stop.set()
        raise RuntimeError(f"the router did not start on {endpoint}: {result.get('error')!r}")
    yield Router(endpoint, thread)
    stop.set()
    thread.join(10.0)
    assert not thread.is_alive(), "the router thread did not stop within 10 s"
    assert result.get("rc") == 0, result


@pytest.fixture
def keys() -> Keys:
    """A robot name of its own per test: tests share the router, never a key."""
    return Keys(f"t{uuid.uuid4().hex[:10]}")


# --- client sessions ------------------------------------------------------------------------------------------
def connection(endpoint: str, user: str) -> Connection:
    return Connection(connect=(endpoint,), user=user, password=credentials()[user])


@pytest.fixture
def client(router: Router) -> Iterator[Callable[[str], object]]:
    """client(user) -> an open zenoh client session logged in as `user`; all closed at teardown."""
    sessions = []

    def open_client(user: str):
        s = open_session(connection(router.endpoint, user))
        sessions.append(s)
        return s

    yield open_client
    for s in reversed(sessions):
        s.close()


def reliable_publisher(session, key: str):
    """A publisher that blocks rather than drops under congestion: what the test sends all arrives."""
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


def put_reliably(session, key: str, payload: bytes) -> None:
    """One put that blocks rather than drops under congestion."""
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


@dataclass(frozen=True)
class Received:
    t_wall: float  # time.perf_counter() at the callback
    key: str
    msg: object


class Inbox:
    """Every sample on a key expression, decoded as `cls`; a payload that does not decode fails the test."""

    def __init__(self, session, key: str, cls: type[Message]) -> None:
        self.cls = cls
        self.items: list[Received] = []
        self.errors: list[str] = []
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        t = time.perf_counter()
        try:
            msg = self.cls.decode(sample.payload.to_bytes())
        except MessageError as e:
            with self._cond:
                self.errors.append(f"{sample.key_expr}: {e}")
            return
        with self._cond:
            self.items.append(Received(t, str(sample.key_expr), msg))
            self._cond.notify_all()

    @property
    def messages(self) -> list:
        with self._cond:
            return [r.msg for r in self.items]

    def snapshot(self) -> list[Received]:
        with self._cond:
            return list(self.items)

    def wait_for(self, predicate: Callable[[list], bool], timeout_s: float) -> bool:
        """Wait until predicate(messages) holds; False at the deadline."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate([r.msg for r in self.items]):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
            return True

    def wait_count(self, n: int, timeout_s: float) -> bool:
        return self.wait_for(lambda ms: len(ms) >= n, timeout_s)

    def close(self) -> None:
        self._sub.undeclare()


def dropped(status: ServiceStatus) -> dict[str, int]:
    import json

    return json.loads(status.dropped_json)["dropped"]


def status_extra(status: ServiceStatus) -> dict:
    import json

    return json.loads(status.dropped_json)


def wait_alive(session, keys: Keys, name: str, timeout_s: float) -> bool:
    """Whether the service's liveliness token shows up within timeout_s."""
    seen = threading.Event()

    def on_token(sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            seen.set()

    sub = session.liveliness().declare_subscriber(keys.alive(name), on_token, history=True)
    try:
        return seen.wait(timeout_s)
    finally:
        sub.undeclare()


def is_alive(session, keys: Keys, name: str, timeout_s: float = 2.0) -> bool:
    """A liveliness query for the token now (not a cached subscription)."""
    replies = session.liveliness().get(keys.alive(name), timeout=timeout_s)
    return any(r.ok is not None for r in replies)


# --- services as processes ------------------------------------------------------------------------------------
class ServiceProcess:
    """`python -m fasm.cli <service> ...` logged in as `user`; stop() sends SIGINT and returns the exit code."""

    def __init__(self, name: str, argv: list[str], user: str, log_path: Path) -> None:
        self.name = name
        self.log_path = log_path
        env = dict(os.environ)
        env["FASM_ZENOH_USER"], env["FASM_ZENOH_PASSWORD"] = user, credentials()[user]
        env["PYTHONUNBUFFERED"] = "1"
        self._log = open(log_path, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "fasm.cli", *argv], env=env, stdout=self._log,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        _CHILDREN.add(self.proc)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")  # the child writes to the file itself

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = SERVICE_STOP_S) -> int:
        """SIGINT, then the exit code; a process that ignores it is killed and the test fails."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5.0)
            raise AssertionError(f"{self.name} did not stop within {timeout_s} s of SIGINT; log:\n{self.log()[-3000:]}")
        finally:
            _CHILDREN.discard(self.proc)
            self._log.close()
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                pass
        _CHILDREN.discard(self.proc)
        if not self._log.closed:
            self._log.close()


@pytest.fixture
def service(router: Router, client, tmp_path: Path) -> Iterator[Callable[..., ServiceProcess]]:
    """service(kind, *args, keys=, user=, name=) starts `fasm <kind> *args` on the router and waits for its token."""
    started: list[ServiceProcess] = []
    watcher = None

    def start(kind: str, *args: str, keys: Keys, user: str, name: str | None = None,
              wait: bool = True) -> ServiceProcess:
        nonlocal watcher
        name = name or kind
        argv = [kind, *args, "--robot", keys.robot, "--connect", router.endpoint]
        p = ServiceProcess(name, argv, user, tmp_path / f"{name}.log")
        started.append(p)
        if wait:
            if watcher is None:
                watcher = client("operator")
            deadline = time.monotonic() + SERVICE_START_S
            while time.monotonic() < deadline and p.alive():
                if wait_alive(watcher, keys, name, 0.25):
                    return p
            raise AssertionError(f"{name} did not announce itself within {SERVICE_START_S} s "
                                 f"(exit code {p.proc.poll()}); log:\n{p.log()[-3000:]}")
        return p

    yield start
    for p in started:
        p.kill()
