"""What the machine was doing while a benchmark ran, so that runs on a shared machine can be compared: the share of
CPU time the hypervisor gave to other guests (steal), the load average, and the time of a fixed Python loop."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

PROC_STAT = Path("/proc/stat")


def cpu_ticks() -> tuple[int, int] | None:
    """(steal, total) jiffies over all CPUs since boot, or None where /proc/stat does not exist (not Linux)."""
    try:
        fields = PROC_STAT.read_text().split("\n", 1)[0].split()
    except OSError:
        return None
    values = [int(v) for v in fields[1:9]]  # user nice system idle iowait irq softirq steal
    return values[7], sum(values)


def steal_share(since: tuple[int, int] | None) -> float | None:
    """The fraction of CPU time stolen by the hypervisor since the `cpu_ticks()` sample `since` (None if unknown)."""
    now = cpu_ticks()
    if since is None or now is None or now[1] <= since[1]:
        return None
    return (now[0] - since[0]) / (now[1] - since[1])


def reference_loop_ms() -> float:
    """The time of a fixed pure-Python loop (1e6 additions), best of three: the machine's speed at the time of a run."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        total = 0
        for i in range(1_000_000):
            total += i
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def machine_report(since: tuple[int, int] | None) -> dict:
    """The machine section of a benchmark's JSON; `since` is the cpu_ticks() sample taken when the run began."""
    steal = steal_share(since)
    return {"cpus": os.cpu_count(), "python": platform.python_version(), "reference_loop_ms": round(reference_loop_ms(), 1),
            "load_average_1min": os.getloadavg()[0], "cpu_steal_percent": None if steal is None else round(100 * steal, 1)}
