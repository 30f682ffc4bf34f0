"""SCHED_FIFO for the processes on the 500 Hz path: every thread, Zenoh's included; clear errors when not allowed."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from fasm.errors import ConfigError
from fasm.realtime import priority_from_env, use_realtime_priority
from fasm.evaluation.launcher import UpSettings, free_port, service_commands, wait_for_port
from stack_helpers import FASM, spawn, stop

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`

MAY_USE_FIFO = os.geteuid() == 0  # root, as on the project's machines and in CI


def fifo_threads(pid: int) -> tuple[int, int]:
    """(threads under SCHED_FIFO, all threads) of a process."""
    tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    return sum(os.sched_getscheduler(t) == os.SCHED_FIFO for t in tids), len(tids)


def test_priority_zero_leaves_the_scheduler_alone_and_bad_values_say_what_is_allowed(monkeypatch):
    before = os.sched_getscheduler(0)
    use_realtime_priority(0)
    assert os.sched_getscheduler(0) == before
    with pytest.raises(ConfigError, match="expected 1-99"):
        use_realtime_priority(200)
    monkeypatch.setenv("FASM_RT_PRIORITY", "high")
    with pytest.raises(ConfigError, match="FASM_RT_PRIORITY='high'"):
        priority_from_env()
    monkeypatch.setenv("FASM_RT_PRIORITY", "")
    assert priority_from_env() == 0


@pytest.mark.skipif(not MAY_USE_FIFO, reason="SCHED_FIFO needs root or CAP_SYS_NICE")
def test_threads_started_before_and_after_get_the_policy():
    script = """
import os, threading, time
from fasm.realtime import use_realtime_priority
stop = threading.Event()
before = threading.Thread(target=stop.wait); before.start()
use_realtime_priority(7)
after = threading.Thread(target=stop.wait); after.start()
time.sleep(0.1)
tids = [int(t) for t in os.listdir('/proc/self/task')]
print(len(tids), sum(os.sched_getscheduler(t) == os.SCHED_FIFO and os.sched_getparam(t).sched_priority == 7 for t in tids))
stop.set()
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=True).stdout
    n_threads, n_fifo = map(int, out.split())
    assert n_threads >= 3 and n_fifo == n_threads


def test_a_user_without_the_privilege_is_told_how_to_fix_it(monkeypatch):
    def refused(*args):
        raise PermissionError(1, "Operation not permitted")  # what the kernel says without CAP_SYS_NICE or rtprio

    monkeypatch.setattr(os, "sched_setscheduler", refused)
    with pytest.raises(ConfigError, match="CAP_SYS_NICE") as e:
        use_realtime_priority(10)
    assert "cap_add" in str(e.value) and "priority at 0" in str(e.value)


@pytest.mark.skipif(not MAY_USE_FIFO, reason="SCHED_FIFO needs root or CAP_SYS_NICE")
def test_a_router_started_with_a_priority_runs_every_thread_under_fifo(tmp_path):
    port = free_port()
    proc = spawn(FASM + ["router", "--listen", f"tcp/127.0.0.1:{port}", "--rt-priority", "5"], None, tmp_path / "router.log")
    try:
        wait_for_port(port, 30, proc)
        time.sleep(0.3)
        n_fifo, n_threads = fifo_threads(proc.pid)
        assert n_threads > 2 and n_fifo == n_threads, (n_fifo, n_threads)  # Zenoh's runtime threads included
    finally:
        assert stop([proc]) == [0]


def test_up_puts_only_the_control_path_under_fifo():
    commands = service_commands(UpSettings("exp1-large-fast", lockstep=False, rt_priority=40), "tcp/127.0.0.1:7447")
    with_flag = {name for name, (argv, _) in commands.items() if "--rt-priority" in argv}
    assert with_flag == {"observer", "controller", "sim"}  # the router gets it in start_router; the recorder never
    plain = service_commands(UpSettings("exp1-large-fast"), "tcp/127.0.0.1:7447")
    assert not any("--rt-priority" in argv for argv, _ in plain.values())


def test_lower_priority_nices_the_threads_started_before_and_after():
    script = """
import os, threading, time
from fasm.realtime import lower_priority
stop = threading.Event()
before = threading.Thread(target=stop.wait); before.start()
base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
lower_priority(10)
after = threading.Thread(target=stop.wait); after.start()
time.sleep(0.1)
tids = [int(t) for t in os.listdir('/proc/self/task')]
print(len(tids), sum(os.getpriority(os.PRIO_PROCESS, t) == min(19, base + 10) for t in tids))
stop.set()
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=True).stdout
    n_threads, n_niced = map(int, out.split())
    assert n_threads >= 3 and n_niced == n_threads

