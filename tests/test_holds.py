"""A real arm's holds and the phantom obstacles that wait through them: the hold log from a gateway's causes, the
phantom player's clock and samples, the recorder's judgement on that clock, and the summary's lines."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fasm.cli.common import summary_text
from fasm.holds import Hold, HoldCause, HoldLog, Step, hold_of_status
from fasm.messages import ControllerDiagnostics, JointState
from fasm.perception.phantom import PhantomObstacles
from fasm.recorder.stream_metrics import StreamLog, build_result, phantom_time
from fasm.robot import ur5
from fasm.scenario import initial_configuration, load_scenario
from fasm.status import StepStatus

T0 = 1.7e9  # a Unix time: the host clock of a real cell
SCENARIO = "exp1-large-fast"  # one obstacle from [0.60, -0.40, 0.18] along +y at 0.145 m/s, sensed at 25 Hz


def test_a_hold_opens_at_the_first_cause_keeps_the_causes_that_follow_and_closes_when_ready():
    log = HoldLog()
    assert log.update(T0, HoldCause.NO_COMMAND) and log.held is HoldCause.NO_COMMAND
    assert log.update(T0 + 0.01, HoldCause.PROGRAM_STOPPED) and log.held is HoldCause.PROGRAM_STOPPED
    assert not log.update(T0 + 1.0, HoldCause.PROGRAM_STOPPED)  # the same cause again: no change
    assert log.update(T0 + 4.0, HoldCause.LINK_RECHECK) and log.update(T0 + 4.5, HoldCause.NO_COMMAND)
    assert log.update(T0 + 4.6, None) and log.held is None
    assert log.update(T0 + 20.0, HoldCause.SAFETY_STOP)
    first = Hold((Step(HoldCause.NO_COMMAND, T0), Step(HoldCause.PROGRAM_STOPPED, T0 + 0.01),
                  Step(HoldCause.LINK_RECHECK, T0 + 4.0), Step(HoldCause.NO_COMMAND, T0 + 4.5)), T0 + 4.6)
    assert log.holds == [first, Hold((Step(HoldCause.SAFETY_STOP, T0 + 20.0),))]
    assert first.cause is HoldCause.PROGRAM_STOPPED  # the one that held it longest, not the first
    # a program re-uploaded in 18 ms, then 28 ms to the controller's next command: the program held it
    quick = Hold((Step(HoldCause.PROGRAM_STOPPED, T0), Step(HoldCause.NO_COMMAND, T0 + 0.018)), T0 + 0.046)
    assert quick.cause is HoldCause.PROGRAM_STOPPED
    assert Hold((Step(HoldCause.NO_COMMAND, T0),), T0 + 1.0).cause is HoldCause.NO_COMMAND
    assert log.held_s(T0 + 22.0) == pytest.approx(6.6)
    # the time not held: 10 s from the start less the 4.6 s hold; from 20 s on it stands still
    assert log.free_time_s(T0, T0 + 10.0) == pytest.approx(5.4)
    assert log.free_time_s(T0, T0 + 20.0) == pytest.approx(15.4)
    assert log.free_time_s(T0, T0 + 30.0) == pytest.approx(15.4)
    assert log.free_time_s(T0, T0 + 2.0) == pytest.approx(0.0)
    # times never go back: a ready stamped before the hold began ends it at its start
    log.update(T0 + 19.0, None)
    assert log.holds[-1].end_s == T0 + 20.0
    d = first.to_dict(T0)
    assert d == {"cause": "program_stopped", "message": HoldCause.PROGRAM_STOPPED.message, "start_s": 0.0,
                 "end_s": 4.6, "duration_s": 4.6, "causes": [["no_command", 0.0], ["program_stopped", 0.01],
                                                             ["link_recheck", 4.0], ["no_command", 4.5]]}
    assert Hold.from_dict(json.loads(json.dumps(d)), T0) == first


def test_a_gateway_status_names_its_hold_or_says_why_it_cannot_be_read():
    assert hold_of_status(json.dumps({"dropped": {}, "hold": "safety_stop"})) is HoldCause.SAFETY_STOP
    assert hold_of_status(json.dumps({"dropped": {}, "hold": None})) is None
    with pytest.raises(ValueError, match="without \"hold\""):
        hold_of_status(json.dumps({"dropped": {}}))
    with pytest.raises(ValueError, match="hold cause 'asleep': expected one of not_started, link_down"):
        hold_of_status(json.dumps({"hold": "asleep"}))
    with pytest.raises(ValueError, match="not JSON"):
        hold_of_status("{")
    # the last status of a stopping gateway (every service's "stopped") carries no fields: the run is over
    assert hold_of_status(json.dumps({"dropped": {}}), "stopped") is HoldCause.RUN_ENDED


def test_phantoms_wait_at_their_pose_with_fresh_stamps_while_the_arm_is_held():
    sc = load_scenario(SCENARIO)
    start = np.array(sc.obstacles[0].position_at(0.0))
    v = np.array(sc.obstacles[0].position_at(1.0)) - start
    player = PhantomObstacles(sc, T0)  # held until the gateway says ready
    waiting = player.due(T0 + 1.0)
    # 25 Hz from the first state on, stamped on the stack clock, all at the start pose
    assert [m.t_s - T0 for m in waiting] == pytest.approx([0.04 * k for k in range(26)])
    assert all(np.allclose(m.position_W, start) for m in waiting)
    assert player.hold(T0 + 1.0, None)  # ready: the clock runs from here
    moving = player.due(T0 + 3.0)
    assert moving[-1].t_s == pytest.approx(T0 + 3.0)
    np.testing.assert_allclose(moving[-1].position_W, start + 2.0 * v, atol=1e-9)
    assert player.hold(T0 + 3.0, HoldCause.PROGRAM_STOPPED)
    held = player.due(T0 + 5.0)
    assert len(held) == 50 and all(np.allclose(m.position_W, start + 2.0 * v) for m in held)
    # a hold learnt late counts from the last sample placed, never before it: the clock stays the one played
    assert player.hold(T0 + 4.0, None) and player.holds.holds[-1].end_s == T0 + 5.0
    np.testing.assert_allclose(player.due(T0 + 6.0)[-1].position_W, start + 3.0 * v, atol=1e-9)
    assert player.obstacle_time_s(T0 + 6.0) == pytest.approx(3.0)
    clock = player.clock()
    assert clock["t0_s"] == T0 and [(h["cause"], h["start_s"], h["end_s"]) for h in clock["holds"]] == [
        ("not_started", 0.0, 1.0), ("program_stopped", 3.0, 5.0)]
    # the recorder's reading of that clock is the player's
    assert phantom_time(json.loads(json.dumps(clock)), T0)(T0 + 6.0) == pytest.approx(3.0)


def stream(t0_s: float, seconds: float = 6.0, every: int = 20) -> StreamLog:
    """The arm standing at the start pose, a controller step every `every` states at 500 Hz."""
    sc = load_scenario(SCENARIO)
    q0 = initial_configuration(sc, ur5())
    log = StreamLog()
    for k in range(int(seconds * 500)):
        t = t0_s + k / 500
        log.states[k + 1] = JointState(k + 1, t, q0, np.zeros(6))
        if k % every == 0:
            log.diagnostics.append(ControllerDiagnostics(len(log.diagnostics) + 1, t, k + 1, 0, 0, np.zeros(0),
                                                         np.zeros(0), np.zeros(6), StepStatus.SOLVED, False, "", 3, 0.1, 0.2,
                                                         0.5))
    return log


def test_the_recorder_judges_phantoms_on_the_players_clock_and_reports_the_holds():
    """The arm stands at its start pose for 6 s. On the wall clock the obstacle would reach it (min h < 0); the
    player held it for the first 4 s (the arm was held), so the run is judged on 2 s of motion."""
    sc = load_scenario(SCENARIO)
    robot = ur5()
    unheld = build_result(sc, robot, stream(T0)).metrics
    assert unheld["min_h_m"] < 0 and unheld["collided_points"] and "holds" not in unheld
    log = stream(T0)
    log.gateway_holds = [Hold((Step(HoldCause.NO_COMMAND, T0), Step(HoldCause.PROGRAM_STOPPED, T0 + 0.02)),
                              T0 + 4.0).to_dict()]
    log.phantom_clock = {"t0_s": T0, "holds": [Hold((Step(HoldCause.NO_COMMAND, T0),), T0 + 4.0).to_dict(T0)]}
    result = build_result(sc, robot, log)
    m = result.metrics
    two_s = build_result(sc, robot, stream(T0, seconds=2.0)).metrics
    assert m["min_h_m"] == pytest.approx(two_s["min_h_m"], abs=1e-9) and m["min_h_m"] > 0
    assert not m["collided_points"]
    start = np.array(sc.obstacles[0].position_at(0.0))
    waited = result.trace.t_s < 4.0
    assert np.allclose(result.trace.obstacle_W[waited, 0], start)
    np.testing.assert_allclose(result.trace.obstacle_W[-1, 0], sc.obstacles[0].position_at(result.trace.t_s[-1] - 4.0))
    assert m["holds"] == [{"cause": "program_stopped", "message": HoldCause.PROGRAM_STOPPED.message, "start_s": 0.0,
                           "end_s": 4.0, "duration_s": 4.0, "causes": [["no_command", 0.0], ["program_stopped", 0.02]]}]
    assert m["held_s"] == pytest.approx(4.0) and m["phantoms_waited_s"] == pytest.approx(4.0)
    assert m["phantom_time_s"] == pytest.approx(result.trace.t_s[-1] - 4.0, abs=0.04)
    text = summary_text(m)
    lines = text.splitlines()
    assert lines[3] == "  arm held: 1 time(s), 4.00 s in all"
    assert lines[4] == ("    0.00 s to 4.00 s: program_stopped: the control program is not running (the gateway "
                        "re-uploads it) (in turn: no_command at 0.00 s, program_stopped at 0.02 s)")
    assert lines[5].startswith("  the phantom obstacles waited 4.00 s for the arm")
    assert "arm held" not in summary_text(unheld)  # the sim's runs: no gateway, no holds
