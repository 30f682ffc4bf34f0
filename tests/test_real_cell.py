"""A real cell, through the project's UR emulator: `fasm up SCENARIO --plant ur` with the phantom player as its
perception keeps the arm clear of the scenario's obstacle while the controller plans with the gateway's
acceleration cap; a sensor clock offset that the cell states is corrected, and one it does not is refused with
a message naming both clocks; a control program stopped at start-up and mid-run holds the arm, the phantoms wait,
and the summary names both holds."""

from __future__ import annotations

import os
import re
import threading
import time
from pathlib import Path

import pytest

from fasm.cli.common import summary_text
from fasm.errors import FasmError
from fasm.robot import ur5
from fasm.scenario import load_scenario, read_toml
from fasm.scenario import initial_configuration
from fasm.evaluation.launcher import UpSettings, up
from fasm.ur_emulator.process import EmulatorProcess
from stack_helpers import start_emulator, time_limit

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`

TEST_TIMEOUT_S = 150
OFFSET_S = 2.0  # the phantom player's clock runs this far ahead of the host's


@pytest.fixture(autouse=True)
def hard_timeout():
    with time_limit(TEST_TIMEOUT_S):
        yield


def emulator_at_start_pose(scenario: str) -> EmulatorProcess:
    q0 = initial_configuration(load_scenario(scenario), ur5())
    emu = start_emulator(("--q0-rad", *map(repr, q0.tolist())), first_octet=120)
    try:  # it stands in for a robot's real-time controller: let it win the CPU against the stack's processes
        os.setpriority(os.PRIO_PROCESS, emu.proc.pid, -10)
    except OSError:
        pass
    return emu


def run(scenario: str, out: Path, final: dict | None = None, **settings) -> tuple[dict, dict[str, str], dict]:
    """The stack's metrics, the services' logs, and the emulator's last status (also in `final`, when given, if
    the run raises)."""
    final = {} if final is None else final
    emu = emulator_at_start_pose(str(scenario))
    try:
        metrics = up(UpSettings(str(scenario), plant="ur", figures=False, out=out, robot_ip=emu.ip, timeout_s=120.0, **settings))
    finally:
        final.update(emu.status())
        emu.stop()
    return metrics, {p.stem: p.read_text() for p in out.glob("*.log")}, final


def assert_clear_and_on_target(metrics: dict, logs: dict[str, str], final: dict) -> None:
    summary = {k: metrics[k] for k in ("collided", "min_h_m", "final_position_error_m", "duration_s")}
    assert not metrics["collided"] and metrics["min_h_m"] >= 0.02, summary
    assert metrics["final_position_error_m"] <= 0.005, summary
    assert 40.0 < metrics["duration_s"] < 50.0, summary  # the run's own time base: a 45 s task
    assert final["qd"] == [0.0] * 6  # the arm at rest at the end
    assert "the controller plans with the gateway's acceleration cap, 1.4 rad/s^2" in logs["ur-gateway"]
    assert "playing 1 phantom obstacle(s)" in logs["obstacles"]
    observer = next(ln for ln in reversed(logs["observer"].splitlines()) if "stopped; dropped" in ln)
    # Every phantom measurement was used; the one track may end at the stop, when the player stops first.
    assert observer.split("dropped ", 1)[1] in ("nothing", "1 track ended: no measurement for track_timeout_s"), observer


def offset_scenario(name: str, folder: Path) -> Path:
    """The built-in scenario with its phantom sensor's clock offset stated in its cell's [[perception]]."""
    from fasm.scenario import scenario_from_dict, scenario_to_toml

    data, _ = read_toml(name)
    data["perception"] = [{"sensor_id": "phantom", "clock_offset_s": OFFSET_S}]
    path = folder / f"{name}-offset.toml"
    path.write_text(scenario_to_toml(scenario_from_dict(data, path.name)))
    return path


# The demo's obstacle with the phantom player's clock OFFSET_S ahead of the host's and the offset stated in the cell,
# which the observer corrects (one full 45 s run keeps the suite's time; the offset-free path is the default one).
@pytest.mark.flaky(reruns=2)  # wall-clock rates and latencies on a shared 2-core machine: rerun, never loosened
@pytest.mark.parametrize("scenario, offset_s", [("exp1-large-fast", OFFSET_S)])
def test_the_real_arm_avoids_the_phantom_obstacle_with_the_gateways_cap(scenario, offset_s, tmp_path):
    path = offset_scenario(scenario, tmp_path) if offset_s else scenario
    metrics, logs, final = run(path, tmp_path / "up", phantom_clock_offset_s=offset_s)
    print(f"{scenario}, phantom clock {offset_s:+} s: min h {metrics['min_h_m'] * 100:.2f} cm, final error "
          f"{metrics['final_position_error_m'] * 1e3:.2f} mm, {metrics['duration_s']:.1f} s")
    assert f"clock offset {offset_s} s" in logs["obstacles"]
    assert_clear_and_on_target(metrics, logs, final)
    assert (tmp_path / "up" / "recording.rrd").stat().st_size > 0


def test_a_sensor_clock_beyond_the_tolerance_stops_the_stack_naming_both_clocks(tmp_path):
    final: dict = {}
    with pytest.raises(FasmError) as e:
        run("exp1-large-fast", tmp_path / "up", final, phantom_clock_offset_s=OFFSET_S)
    message = str(e.value)
    assert "the observer service exited with code 2" in message, message
    assert "sensor 'phantom'" in message and "sensor's clock" in message and "host" in message, message
    apart = float(re.search(r"([+-][0-9.]+) s apart", message).group(1))
    # ahead by the offset less the measurement's transit (up to half a second on a loaded machine), never more
    assert OFFSET_S - 0.5 < apart <= OFFSET_S, message
    assert final["qd"] == [0.0] * 6  # the stack stopped the arm
    controller = (tmp_path / "up" / "controller.log").read_text()
    assert "braking: the observer's liveliness token is gone" in controller  # and braked it while it went down


def test_a_dry_run_of_the_stack_sends_no_speedj_and_no_script_to_the_robot(tmp_path):
    """`fasm up exp1-large-fast --plant ur --dry-run`: the controller plans and the gateway logs its commands, and
    the robot receives neither a control script nor a speedJ, nor any other RTDE input."""
    emu = emulator_at_start_pose("exp1-large-fast")
    try:
        q_before = emu.status()["q"]
        up(UpSettings("exp1-large-fast", plant="ur", figures=False, out=tmp_path / "up", robot_ip=emu.ip, timeout_s=60.0,
                      dry_run=True, duration_s=6.0))
        st = emu.status()
    finally:
        emu.stop()
    c = st["counters"]
    assert c["scripts_received"] == 0 and c["script_connections"] == 0 and st["program"] is None, c
    assert c["speedj_received"] == 0 and c["input_recipes"] == 0 and c["inputs_received"] == 0, c
    assert st["q"] == q_before and c["packages_sent"] > 1000  # the state streamed, nothing moved
    gateway = (tmp_path / "up" / "ur-gateway.log").read_text()
    report = next(ln for ln in gateway.splitlines() if ln.startswith("fasm ur-gateway: report "))
    assert '"dry_run": true' in report and "DRY RUN" in gateway
    assert int(re.search(r'"dry_run_commands": (\d+)', report).group(1)) > 100  # the controller did command


HELD_RUN_S = 20.0  # two holds of a few seconds each and the obstacle's pass of the arm (PASS_S) between them
PASS_S = 7.0  # the phantom's centre crosses the arm's start (y 0.368 m) less its radius from y -0.40 m at 0.145 m/s
MID_RUN_S = 2.5  # the second stop comes when the phantoms have moved this long: 0.2 m from the arm, nearing it


def phantom_clock_s(log: str) -> float | None:
    """The phantoms' clock now, from the player's log (its start on the host clock and its holds); None before."""
    start = re.search(r"from t0 = ([0-9.]+) s", log)
    if start is None:
        return None
    clock, since = 0.0, None
    for t, ready, at in re.findall(r"t = ([0-9.]+) s: the arm is (ready|held)(?:: the phantoms move \(their clock at "
                                   r"([0-9.]+) s\))?", log):
        clock, since = (float(at), float(start.group(1)) + float(t)) if ready == "ready" else (clock, None)
    return clock if since is None else clock + time.time() - since


def stop_program_at_start_up_and_mid_run(emu: EmulatorProcess, out: Path, done: threading.Event) -> list[float]:
    """The fault port's stop_program as the gateway starts its run, and again when the phantoms have moved MID_RUN_S;
    the host times at which each was sent."""
    sent: list[float] = []

    def log(name: str) -> str:
        path = out / f"{name}.log"
        return path.read_text() if path.is_file() else ""

    while "running: joint state out" not in log("ur-gateway"):
        if done.wait(0.01):
            return sent
    sent.append(time.time())
    assert emu.control("stop_program") == "ok stop_program"
    while (phantom_clock_s(log("obstacles")) or 0.0) < MID_RUN_S:
        if done.wait(0.01):
            return sent
    sent.append(time.time())
    assert emu.control("stop_program") == "ok stop_program"
    return sent


@pytest.mark.flaky(reruns=2)  # wall-clock rates and latencies on a shared 2-core machine: rerun, never loosened
def test_the_phantoms_wait_while_a_stopped_program_holds_the_arm_at_start_up_and_mid_run(tmp_path):
    """The issue's run: the control program stops as the run starts and again as the phantom nears the arm; the
    gateway re-uploads it each time, refusing commands meanwhile. The phantom waits both times, so the arm stays
    clear of it, and the summary and metrics.json name both holds and their cause."""
    out = tmp_path / "up"
    emu = emulator_at_start_pose("exp1-large-fast")
    done = threading.Event()
    sent: list[float] = []
    injector = threading.Thread(target=lambda: sent.extend(stop_program_at_start_up_and_mid_run(emu, out, done)))
    injector.start()
    try:
        metrics = up(UpSettings("exp1-large-fast", plant="ur", figures=False, out=out, robot_ip=emu.ip, timeout_s=120.0,
                                duration_s=HELD_RUN_S))
    finally:
        done.set()
        injector.join()
        emu.stop()
    summary = summary_text(metrics)
    print(summary, f"stop_program sent at {[round(t - metrics['t_start_s'], 3) for t in sent]} s", sep="\n")
    assert len(sent) == 2, sent
    lines = summary.splitlines()
    for t_sent in sent:  # each stop is a hold of the program's, from when the gateway saw it, named in the summary
        hold = next((h for h in metrics["holds"] if h["cause"] == "program_stopped" and h["end_s"] is not None
                     and any(c == "program_stopped" and -0.05 < metrics["t_start_s"] + t - t_sent < 1.0
                             for c, t in h["causes"])), None)
        assert hold is not None, (t_sent - metrics["t_start_s"], metrics["holds"])
        assert any(ln.startswith(f"    {hold['start_s']:.2f} s to {hold['end_s']:.2f} s: ") and "program_stopped" in ln
                   and "the control program is not running" in ln for ln in lines), summary
    # the phantoms waited through the holds, crossed the arm's path in the time it was free, and never reached it
    assert metrics["phantoms_waited_s"] == pytest.approx(metrics["held_s"], abs=0.5), metrics
    assert metrics["phantom_time_s"] > PASS_S, metrics
    assert not metrics["collided_points"] and metrics["min_h_m"] > 0.0, summary
    obstacles = (out / "obstacles.log").read_text()
    assert obstacles.count("the phantoms wait") >= 2, obstacles
