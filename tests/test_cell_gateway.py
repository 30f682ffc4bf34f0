"""The caps a cell's controller plans with against the UR gateway's: announced in the controller's status, checked
by the gateway before any motion; `fasm up --plant ur` resolves them once for both.

Processes: a router, the UR emulator, `fasm controller` and `fasm ur-gateway` (stack_helpers, loopback only)."""

from __future__ import annotations

import json
import re
import time

import pytest

from fasm.cell import Cap, Caps
from fasm.keys import Keys
from fasm.messages import ServiceStatus
from stack_helpers import FASM, client, router, spawn, start_emulator, stop, time_limit, wait_until

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`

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
    e = start_emulator(preferred=("127.0.0.5",), first_octet=160)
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
    # the run file `fasm up` hands it: its [caps], with the sources up resolved them from
    from fasm.evaluation.launcher import UpSettings, resolve, write_run_file

    s = UpSettings("exp1-large-fast-remedies", plant="ur", robot_ip="127.0.0.7", max_speed_rad_s=0.4, out=tmp_path / "up")
    run_file = write_run_file(s, resolve(s))
    proc, config = controller_status(endpoint, [str(run_file)], tmp_path / "c3.log")
    assert stop([proc]) == [0]
    assert config == {"accel_limit_rad_s2": 1.4, "accel_limit_source": "the UR gateway's default",
                      "max_speed_rad_s": 0.4, "max_speed_source": "fasm up --max-speed-rad-s"}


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
    gw = spawn(FASM + ["ur-gateway", cell_file, "--robot-ip", emu.ip, "--connect", endpoint], "gateway", log)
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
                       "--accel-limit-rad-s2", "1.4"], "gateway", log)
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
    assert st["counters"]["speedj_received"] >= 40  # at the controller's rate, 1 / ts_s = 25 Hz, for 2 s
    assert max(abs(a - b) for a, b in zip(st["q"], q0)) < 1e-3


def handed_over(s):
    """`fasm up`'s commands for `s`, after checking that every service is given the one run file up writes and no
    cap of its own; the file as `fasm.cell.load_run` reads it back."""
    from fasm.cell import load_run
    from fasm.evaluation.launcher import resolve, service_commands, write_run_file

    resolved = resolve(s)
    cmds = service_commands(s, "tcp/127.0.0.1:1", resolved)
    path = write_run_file(s, resolved)
    for name, (argv, _) in cmds.items():
        assert argv[argv.index(name) + 1] == str(path), argv
        assert not {"--accel-limit-rad-s2", "--max-speed-rad-s", "--accel-source", "--max-speed-source"} & set(argv)
    return cmds, load_run(str(path))


def test_up_with_a_ur_gives_every_service_one_run_file_that_holds_the_caps_and_their_sources(tmp_path):
    from fasm.cell import load_cell
    from fasm.evaluation.launcher import UpSettings
    from fasm.scenario import load_scenario

    s = UpSettings("exp1-large-fast-remedies", plant="ur", robot_ip="127.0.0.7", dry_run=True,
                   accel_limit_rad_s2=1.2, max_speed_rad_s=0.3, out=tmp_path / "flags")
    cmds, run = handed_over(s)
    assert set(cmds) == {"recorder", "observer", "controller", "ur-gateway", "obstacles"}
    gw = cmds["ur-gateway"][0]
    assert gw[gw.index("ur-gateway"):gw.index("--connect")] == [
        "ur-gateway", str(tmp_path / "flags" / "scenario.toml"), "--robot-ip", "127.0.0.7", "--dry-run"]
    assert run.caps == Caps(Cap(1.2, "fasm up --accel-limit-rad-s2"), Cap(0.3, "fasm up --max-speed-rad-s"))
    assert run.scenario == load_scenario("exp1-large-fast-remedies")  # every other key as the scenario's own
    # without flags: the gateway's defaults for a scenario, the cell's [limits] for a cell
    plain, run = handed_over(UpSettings("exp1-large-fast", plant="ur", robot_ip="127.0.0.7", out=tmp_path / "plain"))
    assert "--dry-run" not in plain["ur-gateway"][0]
    assert run.caps == Caps(Cap(1.4, "the UR gateway's default"), Cap(0.6, "the UR gateway's default"))
    cell, run = handed_over(UpSettings("ur5-cell", plant="ur", robot_ip="127.0.0.7", max_speed_rad_s=0.5,
                                       out=tmp_path / "cell"))
    assert "recorder" not in cell and "sim" not in cell  # a cell alone: no task to record or judge
    assert cell["controller"][0][cell["controller"][0].index("controller") + 1] == str(tmp_path / "cell" / "cell.toml")
    assert run.scenario is None and run.cell == load_cell("ur5-cell")
    assert run.caps == Caps(Cap(1.4, "ur5-cell.toml [limits]"), Cap(0.5, "fasm up --max-speed-rad-s"))
    # the sim: the scenario's own caps, named by the files they came from
    _, run = handed_over(UpSettings("exp1-large-fast-remedies", out=tmp_path / "sim"))
    assert run.caps == load_scenario("exp1-large-fast-remedies").controller_caps()
    assert run.caps.accel == Cap(4.0, "exp1-large-fast-remedies.toml [plant] via accel_limit_from_plant")


def test_a_run_files_caps_are_refused_when_they_are_not_caps(tmp_path):
    from fasm.cell import load_run
    from fasm.errors import ConfigError

    path = tmp_path / "run.toml"
    for caps, message in (('max_speed_rad_s = 0.6\nmax_speed_source = "x"', "accel_limit_source = None: expected where"),
                          ('accel_limit_source = "a"\nmax_speed_rad_s = -1.0\nmax_speed_source = "b"',
                           "max_speed_rad_s = -1.0: expected a positive finite cap [rad/s]"),
                          ('accel_limit_source = "a"\nmax_speed_source = "b"', "max_speed_rad_s = None"),
                          ('accel_limit_source = "a"\nmax_speed_rad_s = 0.6\nmax_speed_source = "b"\nspeed = 1',
                           "unknown key(s) speed; valid keys are: accel_limit_rad_s2, accel_limit_source")):
        path.write_text(CELL_TEXT + "\n[caps]\n" + caps + "\n")
        with pytest.raises(ConfigError, match=re.escape(f"{path}: [caps] ") + ".*" + re.escape(message)):
            load_run(str(path))


def test_the_gateways_flags_are_refused_with_the_sim_and_a_cell_needs_a_robot():
    from fasm.errors import ConfigError
    from fasm.evaluation.launcher import UpSettings, service_commands

    with pytest.raises(ConfigError, match="--dry-run, --accel-limit-rad-s2: the UR gateway's; with --plant sim"):
        service_commands(UpSettings("exp1-large-fast", dry_run=True, accel_limit_rad_s2=1.0), "tcp/127.0.0.1:1")
    with pytest.raises(ConfigError, match="ur5-cell is a cell: the simulator needs a scenario"):
        service_commands(UpSettings("ur5-cell"), "tcp/127.0.0.1:1")


def test_up_prints_the_caps_in_force_and_their_sources_before_it_starts(monkeypatch, capsys, tmp_path):
    import fasm.evaluation.launcher
    from fasm.cli import main

    printed_before: list[str] = []

    def fake_up(settings, progress=None, on_router=None, resolved=None):
        printed_before.append(capsys.readouterr().out)
        assert (settings.dry_run, settings.accel_limit_rad_s2, settings.robot_ip) == (True, None, "127.0.0.7")
        return {}

    monkeypatch.setattr(fasm.evaluation.launcher, "up", fake_up)
    assert main(["up", "exp1-large-fast-remedies", "--plant", "ur", "--robot-ip", "127.0.0.7", "--dry-run",
                 "--max-speed-rad-s", "0.4", "--out", str(tmp_path)]) == 0
    (out,) = printed_before
    assert ("fasm up: caps in force (the controller's QP and the gateway's speedJ): acceleration 1.4 rad/s^2 "
            "(the UR gateway's default), speed 0.4 rad/s (fasm up --max-speed-rad-s)") in out
    assert ("the UR's cap wins on the real arm: the scenario alone plans with 4.0 rad/s^2 "
            "(exp1-large-fast-remedies.toml [plant] via accel_limit_from_plant); with --plant ur the controller "
            "plans with the gateway's 1.4 rad/s^2") in out
    assert "dry run: the gateway streams the arm's state" in out


def test_the_gateway_settings_refuse_a_cap_it_cannot_drive_speedj_with_naming_its_source():
    from fasm.errors import ConfigError
    from fasm.ur_gateway.startup import GatewaySettings

    for caps, words in ((Caps(Cap(None, "run.toml [caps]"), Cap(0.6, "x")), "run.toml [caps]: the gateway's cap None"),
                        (Caps(Cap(50.0, "--accel-limit-rad-s2"), Cap(0.6, "x")), "expected (0, 40] rad/s^2"),
                        (Caps(Cap(1.4, "x"), Cap(4.0, "cell.toml [limits]")), "cell.toml [limits]: the gateway's cap 4.0")):
        with pytest.raises(ConfigError, match=re.escape(words)):
            GatewaySettings("127.0.0.1", caps=caps)


def test_the_gateway_refuses_a_controller_planning_another_acceleration_or_speed_cap():
    """caps_refusal, which the gateway applies at start and to every controller status while it runs (a
    controller that comes back must plan with the same caps)."""
    from fasm.ur_gateway.startup import caps_refusal

    caps = Caps(Cap(1.4, "gw accel"), Cap(0.6, "gw speed"))
    same = {"accel_limit_rad_s2": 1.4, "accel_limit_source": "cell.toml [limits]", "max_speed_rad_s": 0.6,
            "max_speed_source": "cell.toml [limits]"}
    assert caps_refusal(same, caps) is None
    faster = dict(same, max_speed_rad_s=1.0, max_speed_source="exp.toml [controller]")
    assert caps_refusal(faster, caps) == (
        "the controller plans with 1.0 rad/s (exp.toml [controller]) but the gateway drives speedJ at 0.6 rad/s "
        "(gw speed): give both one speed cap (the cell's [limits], or `fasm up --plant ur --max-speed-rad-s V`, "
        "which passes it to both)")
    for bad in ({**same, "accel_limit_rad_s2": None}, {**same, "accel_limit_rad_s2": "1.4"}, {}):
        assert "acceleration" in caps_refusal(bad, caps)
    assert "--accel-limit-rad-s2 A" in caps_refusal({**same, "accel_limit_rad_s2": 2.0}, caps)
