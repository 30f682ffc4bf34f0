"""`fasm bench stack` and `fasm bench transport`: the realtime stack's deadlines and latency, and the router's
round trip under them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from fasm.errors import FasmError
from fasm.evaluation.launcher import UpSettings, credentials, free_port, stack_reports, up, wait_for_port
from fasm.machine import cpu_ticks, machine_report
from fasm.statistics import median_p99_max


def bench_stack(scenario: str, seconds: float | None, out: Path, rate_hz: float | None = None, rt_priority: int = 0,
                recorder: bool = True, runs: int = 1, progress=None) -> dict:
    """`runs` realtime runs of the stack `fasm up SCENARIO --realtime` starts (router, observer, controller, sim and,
    unless `recorder` is False, the recorder), each `seconds` long (None: the task's duration), one folder each;
    per run the sim's deadlines and latency, the controller's counts and the load average before and after.
    With `rt_priority` the router, observer, controller and sim run under SCHED_FIFO at that priority."""
    rows = []
    for k in range(1, runs + 1):
        run_out = out / f"run-{k}" if runs > 1 else out
        load_before = os.getloadavg()
        since = cpu_ticks()
        t0 = time.time()
        settings = UpSettings(scenario, lockstep=False, out=run_out, rt_priority=rt_priority, duration_s=seconds,
                              rate_hz=rate_hz, recorder=recorder)
        metrics = up(settings)
        reports = stack_reports(run_out)
        sim, controller = reports.get("sim") or {}, reports.get("controller") or {}
        if not sim:
            raise FasmError(f"the sim wrote no report; see {run_out / 'sim.log'}")
        row = {"run": k, "start_utc": time.strftime("%H:%M:%S", time.gmtime(t0)), "out": str(run_out), **sim,
               # the controller's own share of the round trip: from taking the state to the command's put
               "controller_arrival_to_command_ms": controller.get("arrival_to_command_ms"),
               "controller": {key: controller.get(key) for key in ("steps", "braking", "stale_state", "stale_estimate",
                                                                   "states_superseded", "periods_overrun",
                                                                   "periods_without_state")},
               "collided": metrics.get("collided"), "min_body_clearance_m": metrics.get("min_body_clearance_m"),
               "collided_points": metrics.get("collided_points"), "min_h_m": metrics.get("min_h_m"),
               "load_average_before": [round(v, 2) for v in load_before], "machine": machine_report(since)}
        rows.append(row)
        if progress is not None:
            progress(row)
    return {"scenario": scenario, "seconds": seconds, "rate_hz": rows[0].get("control_rate_hz"), "state_rate_hz": 500,
            "recorder": recorder, "rt_priority": rt_priority, "runs": rows, "table": runs_table(rows)}


def runs_table(rows: list[dict]) -> str:
    """The runs of `bench_stack` as a Markdown table, the load average beside each."""
    lines = ["| run | start (UTC) | control periods | missed deadlines | state-to-command median | p99 | max | "
             "stale-state brakes in the run | periods overrun | load average before (1, 5, 15 min) | after (1 min) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lat = r.get("state_to_command_ms") or {}
        c = r.get("controller") or {}
        missed, periods = r.get("missed_deadlines", 0), r.get("control_periods", 0)
        share = 100.0 * missed / periods if periods else float("nan")
        lines.append(f"| {r['run']} | {r['start_utc']} | {periods} | {missed} ({share:.2f} %) | "
                     f"{lat.get('median', float('nan')):.2f} ms | {lat.get('p99', float('nan')):.2f} ms | "
                     f"{lat.get('max', float('nan')):.1f} ms | {r.get('repeat_answers')} | {c.get('periods_overrun')} | "
                     f"{', '.join(f'{v:.2f}' for v in r['load_average_before'])} | "
                     f"{r['machine']['load_average_1min']:.2f} |")
    return "\n".join(lines)


def bench_transport(count: int = 2000, period_s: float = 0.002) -> dict:
    """The floor under `bench_stack`: joint-state-sized samples to an echoing client and back through a `fasm
    router` process, no computation in between (the same keys, identities and QoS as the stack)."""
    import threading

    import numpy as np

    from fasm.keys import Keys
    from fasm.transport import Connection, open_session

    import zenoh

    keys = Keys("bench")
    since = cpu_ticks()
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    creds = credentials()
    router = subprocess.Popen([sys.executable, "-m", "fasm.cli", "router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        wait_for_port(port, 20.0, router)
        plant = open_session(Connection(connect=(endpoint,), user="sim", password=creds["sim"]))
        controller = open_session(Connection(connect=(endpoint,), user="controller", password=creds["controller"]))
        qos = dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME)
        state_pub = plant.declare_publisher(keys.joint_state, **qos)
        cmd_pub = controller.declare_publisher(keys.command, **qos)
        controller.declare_subscriber(keys.joint_state, lambda s: cmd_pub.put(s.payload))
        sent: dict[int, float] = {}
        latencies: list[float] = []
        lock = threading.Lock()

        def on_echo(sample) -> None:
            k = int.from_bytes(sample.payload.to_bytes()[:8], "little")
            with lock:
                t = sent.pop(k, None)
            if t is not None:
                latencies.append(1e3 * (time.perf_counter() - t))

        plant.declare_subscriber(keys.command, on_echo)
        time.sleep(0.5)
        filler = bytes(108)  # the size of an encoded JointState
        for k in range(count):
            with lock:
                sent[k] = time.perf_counter()
            state_pub.put(k.to_bytes(8, "little") + filler)
            time.sleep(period_s)
        time.sleep(0.2)
        plant.close()
        controller.close()
    finally:
        router.send_signal(signal.SIGINT)
        router.wait(timeout=15)
    lat = np.array(latencies)
    return {"samples": count, "echoed": int(lat.size), "period_s": period_s, "round_trip_ms": median_p99_max(lat),
        "machine": machine_report(since)}
