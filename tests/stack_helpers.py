"""Processes and sessions for the whole-stack tests: a router on a free loopback port and services as processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from fasm.evaluation.launcher import credentials, free_port, wait_for_port
from fasm.transport import Connection, open_session

FASM = [sys.executable, "-m", "fasm.cli"]


@contextmanager
def time_limit(seconds: int):
    """Raise TimeoutError in the test if its body runs longer than `seconds` (SIGALRM; the main thread only)."""

    def on_alarm(signum, frame):
        raise TimeoutError(f"test exceeded its hard timeout of {seconds} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def spawn(argv: list[str], user: str | None, log: Path, extra_env: dict | None = None) -> subprocess.Popen:
    env = dict(os.environ)
    if user is not None:
        env["FASM_ZENOH_USER"], env["FASM_ZENOH_PASSWORD"] = user, credentials()[user]
    env.update(extra_env or {})
    return subprocess.Popen(argv, env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True)


def stop(procs: list[subprocess.Popen], timeout_s: float = 15.0) -> list[int]:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=timeout_s))
        except subprocess.TimeoutExpired:
            p.kill()
            codes.append(p.wait())
    return codes


@contextmanager
def router(tmp_path: Path):
    """A `fasm router` process on a free port; yields its endpoint."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = spawn(FASM + ["router", "--listen", endpoint], None, tmp_path / "router.log")
    try:
        wait_for_port(port, 20.0, proc)
        yield endpoint
    finally:
        assert stop([proc]) == [0]


def client(endpoint: str, user: str):
    return open_session(Connection(connect=(endpoint,), user=user, password=credentials()[user]))


def wait_until(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def start_emulator(extra_args: tuple[str, ...] = (), preferred: tuple[str, ...] = (), first_octet: int = 40):
    """A UR emulator (fasm.ur_emulator.process.EmulatorProcess) on a free loopback address: the `preferred` ones
    first, then 127.0.0.N from about `first_octet` on. Its ports are fixed, so test files that may run at once start
    from different octets."""
    from fasm.ur_emulator.process import EmulatorProcess

    candidates = list(preferred) + [f"127.0.0.{n}" for n in range(first_octet + os.getpid() % 20, 256, 11)]
    last = None
    for ip in candidates:
        try:
            return EmulatorProcess(ip, extra_args=extra_args, keep_log=True).start(timeout_s=10.0)
        except RuntimeError as e:
            last = e
    raise RuntimeError(f"no loopback address to run the emulator on: {last}")
