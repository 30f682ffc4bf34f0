"""The gateway's latency from a command's arrival to the return of speedJ, against the emulator.

    python -m fasm.evaluation.gateway_bench --duration-s 10 --robot-ip 127.0.0.2 [--out DIR]

Starts a UR emulator on `robot_ip` (a loopback address), a router, `fasm ur-gateway` (as user "gateway") and a client
(as user "controller") that puts joint-velocity commands at 500 Hz, a slow sine of 0.1 rad/s on every joint, for as
long as the gateway runs (`seconds`). The gateway measures, for every command that reaches speedJ, the time from the
sample's arrival in its Zenoh callback to the return of ``speedJ`` (decode, filter, ur_rtde), and reports it in its
last log line; :func:`bench_gateway` returns that report with the client's side. Each process logs to `out_dir`.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

REPORT_PREFIX = "fasm ur-gateway: report "


def _check_loopback(ip: str) -> None:
    from fasm.errors import ConfigError

    try:
        addr = ipaddress.ip_address(ip)
    except ValueError as e:
        raise ConfigError(f"robot_ip {ip!r}: {e}") from e
    if not (addr.version == 4 and addr in ipaddress.ip_network("127.0.0.0/8")):
        raise ConfigError(f"robot_ip {ip!r}: the benchmark runs its own emulator, on a loopback address "
                          "(127.0.0.0/8), never against a real robot")


def bench_gateway(seconds: float = 10.0, robot_ip: str = "127.0.0.2", out_dir: Path | str | None = None,
                  rate_hz: float = 500.0) -> dict:
    """Run emulator, router, gateway and a 500 Hz command client for `seconds`; the gateway's latency report."""
    import numpy as np

    from fasm.errors import FasmError
    from fasm.keys import Keys
    from fasm.messages import JointVelocityCommand, ServiceStatus
    from fasm.evaluation.launcher import FASM, ProcessGroup, credentials, start_router
    from fasm.transport import Connection, open_session
    from fasm.ur_emulator.process import EmulatorProcess

    _check_loopback(robot_ip)
    if not (math.isfinite(seconds) and seconds > 0):
        raise FasmError(f"seconds {seconds!r}: expected a positive time [s]")
    out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="fasm-bench-gateway-"))
    out.mkdir(parents=True, exist_ok=True)
    keys = Keys("ur5")
    group = ProcessGroup(out)
    emu = EmulatorProcess(robot_ip)
    session = None
    client = {"sent": 0, "late": 0}
    try:
        emu.start()
        endpoint = start_router(group)
        gateway = group.start("ur-gateway", FASM + ["ur-gateway", "--robot-ip", robot_ip, "--connect", endpoint,
                                                    "--duration-s", str(seconds)], "gateway")
        session = open_session(Connection(connect=(endpoint,), user="controller", password=credentials()["controller"]))
        first_state, done = threading.Event(), threading.Event()
        session.declare_subscriber(keys.joint_state, lambda sample: first_state.set())

        def on_status(sample) -> None:
            try:
                if ServiceStatus.decode(sample.payload.to_bytes()).state == "done":
                    done.set()
            except ValueError:
                pass

        session.declare_subscriber(keys.status("ur-gateway"), on_status)
        pub = session.declare_publisher(keys.command)
        deadline = time.monotonic() + 30.0
        while not first_state.wait(0.05):
            if gateway.poll() is not None or time.monotonic() > deadline:
                raise FasmError(f"the gateway published no joint state; see {out / 'ur-gateway.log'}")
        period = 1.0 / rate_hz
        t0 = next_t = time.perf_counter()
        seq = 0
        while not done.is_set() and gateway.poll() is None and time.perf_counter() - t0 < seconds + 30.0:
            seq += 1
            t = time.perf_counter() - t0
            u = 0.1 * np.sin(2 * math.pi * 0.25 * t + np.arange(6))
            pub.put(JointVelocityCommand(seq, t, 0, u).encode())
            client["sent"] += 1
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                client["late"] += 1
                next_t = time.perf_counter()
        gateway.wait(timeout=30.0)
    finally:
        if session is not None:
            session.close()
        group.close()
        emu.stop()
    lines = [ln for ln in (out / "ur-gateway.log").read_text().splitlines() if ln.startswith(REPORT_PREFIX)]
    if not lines:
        raise FasmError(f"the gateway wrote no report; see {out / 'ur-gateway.log'}")
    report = json.loads(lines[-1][len(REPORT_PREFIX):])
    report.update({"client_rate_hz": rate_hz, "client_sent": client["sent"], "client_late": client["late"],
                   "cpus": os.cpu_count(), "out": str(out)})
    return report


def build_parser() -> argparse.ArgumentParser:
    """The command line of `python -m fasm.evaluation.gateway_bench`."""
    from fasm.command_line import Parser, deprecated

    p = Parser(prog="python -m fasm.evaluation.gateway_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--duration-s", type=float, default=10.0, metavar="S", help="how long the gateway runs [s]")
    deprecated(p, "--seconds", "--duration-s", "duration_s", type=float)
    p.add_argument("--robot-ip", default="127.0.0.2", metavar="IP",
                   help="the emulated robot's address (loopback only, 127.0.0.0/8)")
    p.add_argument("--out", metavar="DIR", help="folder for the processes' logs (default: a temporary folder)")
    return p


def main(argv: list[str] | None = None) -> int:
    """`python -m fasm.evaluation.gateway_bench`: run the benchmark, print its report as JSON."""
    args = build_parser().parse_args(argv)
    print(json.dumps(bench_gateway(args.duration_s, args.robot_ip, args.out), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
