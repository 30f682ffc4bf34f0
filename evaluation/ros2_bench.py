"""The ROS 2 bridge's round trip: a joint state in on /joint_states to the velocity command out on
/forward_velocity_controller/commands, the controller's step excluded (`fasm bench ros2`).

Starts a `fasm router`, `fasm ros2 ur5-cell --no-wait` (identity ros2) and an echoing controller (identity
controller, a process of its own as the controller is in a stack: it answers every FASM joint state at once with a
command whose first velocity is the state's wrist_3 angle) as processes, and in this process a driver (identity ros:
rmw_zenoh keys, tokens and attachments, /joint_states at 500 Hz): the driver numbers its samples in that angle
(1e-6 rad a sample) and times each from its put to the command that carries its number. The path is driver ->
router -> bridge -> router -> controller -> router -> bridge -> router -> driver: four router hops, two in each of
the bridge's directions. The bridge reports its own share (a command's arrival to the return of its ROS put) in its
last log line.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPORT_PREFIX = "fasm ros2: report "
PERIOD_S = 0.002
STEP_RAD = 1e-6  # the wrist_3 angle of sample k is k * STEP_RAD


def bench_ros2(duration_s: float = 10.0, out_dir: Path | str | None = None) -> dict:
    """Run the bridge for `duration_s` of joint states at 500 Hz; the round-trip times [ms] and the bridge's report."""
    import tempfile

    import zenoh

    from fasm.cell import load_cell
    from fasm.errors import FasmError
    from fasm.evaluation.launcher import FASM, ProcessGroup, credentials, free_port, wait_for_port
    from fasm.machine import cpu_ticks, machine_report
    from fasm.robot import JOINT_NAMES
    from fasm.ros2.contract import Attachment, EntityKind, Node, Qos, encode_attachment, entity_gid, entity_token, \
        node_token, topic_key
    from fasm.ros2.messages import FLOAT64_MULTI_ARRAY, JOINT_STATE, Codec
    from fasm.statistics import median_p99_max
    from fasm.transport import Connection, open_session

    out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="fasm-bench-ros2-"))
    out.mkdir(parents=True, exist_ok=True)
    ros = load_cell("ur5-cell").ros2
    creds, codec = credentials(), Codec()
    since = cpu_ticks()
    group = ProcessGroup(out)
    sent: dict[int, float] = {}
    rtt_ms: list[float] = []
    lock = threading.Lock()
    try:
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        wait_for_port(port, 20.0, group.start("router", FASM + ["router", "--listen", endpoint], None))
        bridge = group.start("ros2", FASM + ["ros2", "ur5-cell", "--no-wait", "--connect", endpoint], "ros2")
        echo = group.start("controller", [sys.executable, "-m", "fasm.evaluation.ros2_bench", endpoint], "controller")

        driver = open_session(Connection(connect=(endpoint,), user="ros", password=creds["ros"]))
        node = Node(ros.domain_id, str(driver.zid()), 0, "bench_driver")
        token = entity_token(node, 1, EntityKind.PUBLISHER, ros.joint_states_topic, JOINT_STATE, Qos(depth=10))
        tokens = [driver.liveliness().declare_token(t) for t in (node_token(node), token)]
        gid = entity_gid(token)
        state_pub = driver.declare_publisher(topic_key(ros.domain_id, ros.joint_states_topic, JOINT_STATE),
                                             congestion_control=zenoh.CongestionControl.DROP,
                                             priority=zenoh.Priority.REAL_TIME)

        def on_command(sample) -> None:
            t = time.perf_counter()
            data = codec.decode(FLOAT64_MULTI_ARRAY, sample.payload.to_bytes()).data
            k = int(round(float(data[0]) / STEP_RAD))
            with lock:
                t0 = sent.pop(k, None)
            if t0 is not None and k > 0:
                rtt_ms.append(1e3 * (t - t0))

        driver.declare_subscriber(topic_key(ros.domain_id, ros.command_topic, FLOAT64_MULTI_ARRAY), on_command)
        names, zeros = list(JOINT_NAMES), np.zeros(6)

        def put_state(k: int) -> None:
            q = np.zeros(6)
            q[5] = k * STEP_RAD
            payload = codec.encode(JOINT_STATE, codec.joint_state(time.time_ns(), names, q, zeros, zeros))
            with lock:
                sent[k] = time.perf_counter()
            state_pub.put(payload, attachment=encode_attachment(Attachment(k + 1, time.time_ns(), gid)))

        # warm-up: until the bridge passes commands (it waits for the first joint state and the controller)
        k, deadline = 0, time.monotonic() + 60.0
        while not rtt_ms:
            if bridge.poll() is not None or echo.poll() is not None or time.monotonic() > deadline:
                raise FasmError(f"the bridge passed no command (see {out / 'ros2.log'} and {out / 'controller.log'})")
            k += 1
            put_state(k)
            time.sleep(PERIOD_S)
        with lock:
            rtt_ms.clear()
            sent.clear()
        first = k + 1
        cpu_before, t_before = _cpu_s(bridge.pid), time.perf_counter()
        next_t = time.perf_counter()
        for k in range(first, first + max(1, round(duration_s / PERIOD_S))):
            put_state(k)
            next_t += PERIOD_S
            time.sleep(max(0.0, next_t - time.perf_counter()))
        time.sleep(0.2)
        bridge_cpu = (_cpu_s(bridge.pid) - cpu_before) / (time.perf_counter() - t_before)
        count = k - first + 1
        for t in tokens:
            t.undeclare()
        driver.close()
    finally:
        group.close()
    log = (out / "ros2.log").read_text()
    reports = [line[len(REPORT_PREFIX):] for line in log.splitlines() if line.startswith(REPORT_PREFIX)]
    bridge_report = json.loads(reports[-1]) if reports else {}
    lat = np.asarray(rtt_ms)
    return {"samples": count, "answered": int(lat.size), "period_s": PERIOD_S,
            "round_trip_ms": median_p99_max(lat) if lat.size else None,
            "bridge_command_to_put_ms": bridge_report.get("command_latency_ms"),
            "bridge_cpu_share": round(bridge_cpu, 3), "joint_states_passed_over":
            bridge_report.get("joint_states_passed_over"), "out": str(out),
            "machine": machine_report(since)}


def echo_controller(endpoint: str) -> None:
    """The bench's controller (identity from FASM_ZENOH_USER / _PASSWORD): every FASM joint state answered at once
    with a command carrying the state's wrist_3 angle, its liveliness token declared, until SIGINT."""
    import signal

    import zenoh

    from fasm.keys import Keys
    from fasm.messages import JointState, JointVelocityCommand
    from fasm.transport import Connection, open_session

    keys = Keys("ur5")
    session = open_session(Connection(connect=(endpoint,), user=os.environ["FASM_ZENOH_USER"],
                                      password=os.environ["FASM_ZENOH_PASSWORD"]))
    command_pub = session.declare_publisher(keys.command, congestion_control=zenoh.CongestionControl.DROP,
                                            priority=zenoh.Priority.REAL_TIME)
    u = np.zeros(6)

    def on_state(sample) -> None:
        state = JointState.decode(sample.payload.to_bytes())
        u[0] = state.q_rad[5]
        command_pub.put(JointVelocityCommand(state.seq, state.t_s, state.seq, u).encode())

    session.declare_subscriber(keys.joint_state, on_state)
    token = session.liveliness().declare_token(keys.alive("controller"))
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    stop.wait()
    token.undeclare()
    session.close()


def _cpu_s(pid: int) -> float:
    """The CPU time [s] process `pid` has used (user and system, from /proc)."""
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


if __name__ == "__main__":
    echo_controller(sys.argv[1])
