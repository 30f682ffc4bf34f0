"""Real-time scheduling for the processes on the 500 Hz path (router, controller, plant), and a lower priority for
the work beside it (the recorder).

Under the default time-sharing scheduler a state waits behind whatever else the two cores run (the sim's MuJoCo
work, the recorder, a build); with SCHED_FIFO the path's threads preempt them. Zenoh's runtime threads inherit
the policy from the thread that opens the session, so this is applied first, to every thread the process has.
"""

from __future__ import annotations

import os

from fasm.errors import ConfigError

ENV = "FASM_RT_PRIORITY"


def priority_from_env() -> int:
    """FASM_RT_PRIORITY as an int (unset or empty: 0, the normal scheduler)."""
    raw = os.environ.get(ENV, "").strip()
    try:
        return int(raw) if raw else 0
    except ValueError:
        raise ConfigError(f"{ENV}={raw!r}: expected a SCHED_FIFO priority 1-99, or 0 for the normal scheduler") from None


def use_realtime_priority(priority: int | None) -> None:
    """Put every thread of this process, and the threads it starts later, under SCHED_FIFO at `priority`
    (None: $FASM_RT_PRIORITY; 0: leave the normal scheduler)."""
    if priority is None:
        priority = priority_from_env()
    if priority == 0:
        return
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        raise ConfigError(f"real-time priority {priority}: expected {lo}-{hi} (SCHED_FIFO), or 0 for the normal scheduler")
    param = os.sched_param(priority)
    try:
        for tid in sorted(int(t) for t in os.listdir("/proc/self/task")):
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            except ProcessLookupError:  # a thread that ended meanwhile
                pass
    except PermissionError:
        raise ConfigError(
            f"SCHED_FIFO priority {priority} is not permitted for this user: run as root, give the interpreter "
            "CAP_SYS_NICE (`setcap cap_sys_nice+ep`), raise the rtprio limit (`ulimit -r`, limits.conf), or in "
            "docker compose add `cap_add: [SYS_NICE]`; or leave the priority at 0"
        ) from None


def lower_priority(nice: int) -> None:
    """Raise the nice value of every thread of this process, and of the threads it starts later, by `nice` (Linux
    keeps a nice value per thread; a new thread takes its creator's). Best effort: a platform without per-thread
    priorities keeps the process-wide one."""
    if nice <= 0:
        return
    try:
        tids = sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        os.nice(nice)
        return
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
        except ProcessLookupError:  # a thread that ended meanwhile
            pass
