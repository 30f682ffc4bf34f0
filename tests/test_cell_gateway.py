"""The caps a cell's controller plans with against the UR gateway's: announced in the controller's status, checked
by the gateway before any motion; `fasm up --plant ur` resolves them once for both.

Processes: a router, the UR emulator, `fasm controller` and `fasm ur-gateway` (stack_helpers, loopback only)."""

from __future__ import annotations

import json
import os
import time

import pytest

from fasm.keys import Keys
from fasm.messages import ServiceStatus
from stack_helpers import FASM, client, router, spawn, stop, time_limit, wait_until

KEYS = Keys("ur5")
CELL_TEXT = """name = "test-cell"
obstacle_slots = 2

[limits]
accel_limit_rad_s2 = 1.4
max_speed_rad_s = 0.6

[controller]
horizon = 1
"""


@pytest.fixture(autouse=True)
def hard_timeout():
    with time_limit(60):
        yield


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory):
    with router(tmp_path_factory.mktemp("router")) as ep:
        yield ep


@pytest.fixture
def emu():
    pytest.importorskip("rtde_receive")
    from fasm.ur_gateway.emulator import EmulatorProcess

    last = None
    for ip in ["127.0.0.5"] + [f"127.0.0.{n}" for n in range(160 + os.getpid() % 40, 256, 11)]:
        try:
            e = EmulatorProcess(ip, keep_log=True).start(timeout_s=10.0)
            break
        except RuntimeError as err:
            last = err
    else:
        raise RuntimeError(f"no loopback address for the emulator: {last}")
    yield e
    e.stop()


@pytest.fixture
def cell_file(tmp_path):
    path = tmp_path / "test-cell.toml"
    path.write_text(CELL_TEXT)
    return str(path)


def controller_status(ep: str, argv: list[str], log) -> tuple[object, dict]:
    """Start `fasm controller ARGV`; its process and the config_json of its first status."""
    got: list[ServiceStatus] = []
    session = client(ep, "operator")
    session.declare_subscriber(KEYS.status("controller"), lambda s: got.append(ServiceStatus.decode(s.payload.to_bytes())))
    proc = spawn(FASM + ["controller"] + argv + ["--realtime", "--connect", ep], "controller", log)
    try:
        wait_until(lambda: bool(got) or proc.poll() is not None, 40.0, "the controller's status")
    finally:
        session.close()
    assert got, log.read_text()
    return proc, json.loads(got[-1].config_json)


def test_the_controller_announces_the_caps_it_plans_with_and_their_sources(endpoint, cell_file, tmp_path):
    proc, config = controller_status(endpoint, [cell_file], tmp_path / "c1.log")
    assert stop([proc]) == [0]
    assert config == {"accel_limit_rad_s2": 1.4, "accel_limit_source": "test-cell.toml [limits]",
                      "max_speed_rad_s": 0.6, "max_speed_source": "test-cell.toml [limits]"}
    assert "test-cell, fasm N=1, 2 obstacle slot(s)" in (tmp_path / "c1.log").read_text()
    proc, config = controller_status(endpoint, ["exp1-large-fast-remedies", "--accel-limit-rad-s2", "2.0"], tmp_path / "c2.log")
    assert stop([proc]) == [0]
    assert config["accel_limit_rad_s2"] == 2.0 and config["accel_limit_source"] == "--accel-limit-rad-s2"
    assert config["max_speed_source"] == "exp1-large-fast-remedies.toml [controller] u_max_rad_s"


def test_a_cell_whose_controller_and_limits_disagree_is_refused(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(CELL_TEXT.replace("horizon = 1", "horizon = 1\naccel_limit_rad_s2 = 4.0"))
    proc = spawn(FASM + ["controller", str(path), "--connect", "tcp/127.0.0.1:9"], "controller", tmp_path / "bad.log")
    assert proc.wait(timeout=30) == 2
    assert ("[controller] accel_limit_rad_s2 = 4.0 and [limits] accel_limit_rad_s2 = 1.4 disagree"
            in (tmp_path / "bad.log").read_text())


def test_the_gateway_refuses_a_controller_that_plans_with_another_acceleration_cap(endpoint, emu, cell_file, tmp_path):
    ctl = spawn(FASM + ["controller", "exp1-large-fast-remedies", "--realtime", "--connect", endpoint], "controller",
                tmp_path / "controller.log")
    log = tmp_path / "ur-gateway.log"
    gw = spawn(FASM + ["ur-gateway", cell_file, "--robot-ip", emu.ip, "--connect", endpoint], "plant", log)
    try:
        assert gw.wait(timeout=45) == 1, log.read_text()
    finally:
        stop([gw, ctl])
    text = log.read_text()
    assert ("the controller plans with 4.0 rad/s^2 (exp1-large-fast-remedies.toml [plant] via accel_limit_from_plant) "
            "but the gateway drives speedJ at 1.4 rad/s^2 (test-cell.toml [limits])") in text
    assert emu.status()["counters"]["speedj_motion_received"] == 0


def test_the_gateway_runs_with_a_controller_of_its_cell_that_holds_the_arms_pose(endpoint, emu, cell_file, tmp_path):
    """Same caps: the gateway starts; with a cell alone (no task, no reference) the controller holds the pose."""
    ctl = spawn(FASM + ["controller", cell_file, "--realtime", "--connect", endpoint], "controller",
                tmp_path / "controller.log")
    log = tmp_path / "ur-gateway.log"
    gw = spawn(FASM + ["ur-gateway", cell_file, "--robot-ip", emu.ip, "--connect", endpoint,
                       "--acceleration-rad-s2", "1.4"], "plant", log)
    try:
        wait_until(lambda: "running: joint state out" in log.read_text() or gw.poll() is not None, 45.0, "the run")
        q0 = emu.status()["q"]
        time.sleep(2.0)
        st = emu.status()
        assert gw.poll() is None, log.read_text()
    finally:
        codes = stop([gw, ctl])
    text = log.read_text()
    assert "the controller plans with the gateway's acceleration cap, 1.4 rad/s^2 (test-cell.toml [limits])" in text
    assert codes == [0, 0]
    # holding its pose: commands go out and the arm stays where it was
    assert st["counters"]["speedj_received"] > 100
    assert max(abs(a - b) for a, b in zip(st["q"], q0)) < 1e-3
