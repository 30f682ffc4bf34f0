"""The whole stack as real processes: the compose file's own commands, access control, a killed controller."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from fasm.keys import Keys
from fasm.messages import JointState, JointVelocityCommand
from fasm.scenario import load_scenario
from fasm.evaluation.experiment import run_experiment
from stack_helpers import FASM, client, router, spawn, stop, wait_until

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`

ROOT = Path(__file__).resolve().parent.parent
KEYS = Keys("ur5")


def compose_services() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]


def test_compose_router_uses_the_shipped_configuration():
    router_service = compose_services()["router"]
    assert router_service["image"].startswith("eclipse/zenoh")
    assert "./services/router:/etc/zenoh:ro" in router_service["volumes"]
    assert router_service["command"][:2] == ["-c", "/etc/zenoh/router.json5"]


@pytest.fixture(scope="module")
def compose_run(tmp_path_factory):
    """Every fasm service of docker-compose.yml's sim profile, its exact command and environment (variables at
    their defaults), as a local process."""
    tmp = tmp_path_factory.mktemp("compose")
    services = {name: s for name, s in compose_services().items() if name != "router" and s.get("profiles") == ["sim"]}
    assert set(services) == {"recorder", "observer", "controller", "sim"}, sorted(services)
    default = lambda v: re.sub(r"\$\{[A-Z0-9_]+:-([^}]*)\}", r"\1", v)  # noqa: E731
    with router(tmp) as endpoint:
        procs = {}
        for name, s in services.items():
            env = {k: default(v) for k, v in s["environment"].items()}
            env["FASM_ZENOH_CONNECT"] = endpoint
            argv = [default(a).replace("out/compose", str(tmp / "out")) for a in s["command"]]
            procs[name] = spawn(FASM + argv, None, tmp / f"{name}.log", env)
        deadline = time.monotonic() + 240
        while procs["sim"].poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        sim_code = procs["sim"].poll()
        try:
            procs["recorder"].wait(timeout=120)
        except Exception:
            pass
        codes = dict(zip(procs, stop(list(procs.values()))))
    logs = {name: (tmp / f"{name}.log").read_text() for name in procs}
    return {"codes": codes, "sim_code": sim_code, "out": tmp / "out", "logs": logs}


def test_compose_stack_runs_to_the_end_and_stops_cleanly(compose_run):
    assert compose_run["sim_code"] == 0, compose_run["logs"]["sim"]
    assert all(code == 0 for code in compose_run["codes"].values()), compose_run["codes"]
    for name in ("observer", "controller", "recorder", "sim"):
        assert "stopped; dropped nothing" in compose_run["logs"][name], (name, compose_run["logs"][name])


def test_lockstep_distributed_run_matches_the_simulator_run(compose_run):
    distributed = json.loads((compose_run["out"] / "metrics.json").read_text())
    core = run_experiment(load_scenario("exp1-large-fast"), with_baseline=False).metrics
    assert not distributed["collided"] and not core["collided"]
    assert distributed["min_h_m"] == pytest.approx(core["min_h_m"], abs=0.005)
    assert distributed["min_body_clearance_m"] > 0.0  # the real link shapes keep clear too
    assert distributed["infeasible_steps"] == 0
    assert distributed["final_position_error_m"] <= 0.005
    assert distributed["max_abs_joint_velocity"] <= 0.6 + 1e-9


def test_recording_holds_the_scene_and_the_series(compose_run):
    from rerun.chunk import RrdReader

    reader = RrdReader(str(compose_run["out"] / "recording.rrd"))
    entities = set()
    rows: dict[str, int] = {}
    for store in reader.recordings():
        for chunk in reader.stream(store=store):
            entities.add(str(chunk.entity_path))
            rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    expected = {"/world/robot/wrist_3_link", "/world/robot/critical_points", "/world/obstacles/0", "/world/ee_path",
                "/plots/H/ee", "/plots/gamma/ee", "/plots/u/shoulder_pan_joint", "/plots/timing/solve_ms",
                "/plots/latency/state_to_command", "/plots/errors/position_m"}
    missing = {e for e in expected if e not in entities and e.lstrip("/") not in entities}
    assert not missing, sorted(entities)
    metrics = json.loads((compose_run["out"] / "metrics.json").read_text())
    solve_rows = rows.get("/plots/timing/solve_ms", rows.get("plots/timing/solve_ms"))
    assert solve_rows == metrics["steps"]
    # The recording names the build and the configuration as metrics.json does.
    (store,) = reader.recordings()
    batches = [chunk.to_record_batch() for chunk in reader.stream(store=store).to_chunks()
               if chunk.entity_path.lstrip("/") == "__properties/provenance"]
    assert batches, sorted(entities)
    assert {key: batches[-1].column(key).to_pylist()[0][0] for key in metrics["provenance"]} == metrics["provenance"]


def test_a_client_without_the_controller_identity_cannot_move_the_arm(tmp_path):
    with router(tmp_path) as endpoint:
        sim = spawn(FASM + ["sim", "exp1-small-fast", "--realtime", "--wait-for", "", "--connect", endpoint], "sim", tmp_path / "sim.log")
        watcher = client(endpoint, "operator")
        states: list[JointState] = []
        watcher.declare_subscriber(KEYS.joint_state, lambda s: states.append(JointState.decode(s.payload.to_bytes())))
        wait_until(lambda: len(states) > 50, 30, "joint states from the sim")
        intruder = client(endpoint, "operator")
        q0 = states[-1].q_rad
        for _ in range(150):  # 0.3 s of 0.5 rad/s commands at 500 Hz
            intruder.put(KEYS.command, JointVelocityCommand(1, states[-1].t_s, states[-1].seq, np.full(6, 0.5)).encode())
            time.sleep(0.002)
        assert np.max(np.abs(states[-1].q_rad - q0)) < 1e-9, "an operator's command moved the arm"
        controller = client(endpoint, "controller")
        for _ in range(150):
            controller.put(KEYS.command, JointVelocityCommand(1, states[-1].t_s, states[-1].seq, np.full(6, 0.2)).encode())
            time.sleep(0.002)
        assert np.max(np.abs(states[-1].q_rad - q0)) > 0.01, "the controller's command did not move the arm"
        for s in (watcher, intruder, controller):
            s.close()
        assert stop([sim]) == [0]


@pytest.mark.flaky(reruns=2)  # wall-clock rates and latencies on a shared 2-core machine: rerun, never loosened
def test_killing_the_controller_brings_the_arm_to_rest_within_100_ms_and_a_new_one_resumes(tmp_path):
    with router(tmp_path) as endpoint:
        common = ["--connect", endpoint]
        observer = spawn(FASM + ["observer", "exp1-large-fast"] + common, "observer", tmp_path / "observer.log")
        controller = spawn(FASM + ["controller", "exp1-large-fast", "--realtime"] + common, "controller", tmp_path / "controller.log")
        sim = spawn(FASM + ["sim", "exp1-large-fast", "--realtime", "--wait-for", "controller,observer"] + common, "sim", tmp_path / "sim.log")
        watcher = client(endpoint, "operator")
        states: list[tuple[float, JointState]] = []
        lock = threading.Lock()

        def on_state(sample) -> None:
            with lock:
                states.append((time.monotonic(), JointState.decode(sample.payload.to_bytes())))

        watcher.declare_subscriber(KEYS.joint_state, on_state)
        wait_until(lambda: states and np.max(np.abs(states[-1][1].qd_rad_s)) > 0.2, 60, "the arm moving under the controller")
        controller.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        controller.wait(timeout=10)
        wait_until(lambda: states[-1][0] > killed_at + 0.3, 5, "joint states after the kill")
        with lock:
            after = [(t - killed_at, s) for t, s in states if t >= killed_at]
        at_rest = [dt for dt, s in after if np.max(np.abs(s.qd_rad_s)) < 1e-6]
        assert at_rest, "the arm never came to rest"
        assert at_rest[0] <= 0.100, f"at rest {at_rest[0] * 1e3:.0f} ms after the kill"
        assert all(np.max(np.abs(s.qd_rad_s)) < 1e-6 for dt, s in after if dt >= at_rest[0])
        restarted = spawn(FASM + ["controller", "exp1-large-fast", "--realtime"] + common, "controller", tmp_path / "controller2.log")
        resumed_from = time.monotonic()
        wait_until(lambda: states[-1][0] > resumed_from and np.max(np.abs(states[-1][1].qd_rad_s)) > 0.01, 30, "motion under the restarted controller")
        watcher.close()
        assert stop([sim, restarted, observer]) == [0, 0, 0]


def children_of(pid: int) -> list[int]:
    """The processes whose parent is `pid` (Linux /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_sigterm_stops_fasm_up_and_every_service_it_started(tmp_path):
    """`kill` (SIGTERM, as systemd or a CI's time limit sends) stops the stack as Ctrl-C does: each service runs
    in its own session, so nothing but `fasm up`'s own stop reaches them, and none may outlive it."""
    proc = subprocess.Popen(FASM + ["up", "exp1-large-fast", "--out", str(tmp_path)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        wait_until(lambda: len(children_of(proc.pid)) >= 5, 60.0, "fasm up's five processes")
        services = children_of(proc.pid)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    try:
        wait_until(lambda: not any(alive(p) for p in services), 10.0, "every service to stop with fasm up")
    finally:  # a failure leaves none running into the next test
        for pid in filter(alive, services):
            os.kill(pid, signal.SIGKILL)
    assert proc.returncode != 0  # interrupted, not a finished run
