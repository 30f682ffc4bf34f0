"""The recorder's metrics of a distributed run are on the run's own time base, whatever the stack clock reads.

A gateway run carries Unix time (about 1.7e9 s) and a controller on the wall clock may step on more states than
one per ts_s; the same run on a clock starting at 0 must give the same judgement.
"""

from __future__ import annotations

import numpy as np
import pytest

from fasm.messages import ControllerDiagnostics, JointState, PlantTruth
from fasm.recorder.stream_metrics import StreamLog, build_result
from fasm.robot import ur5
from fasm.scenario import load_scenario
from fasm.scenario import initial_configuration
from fasm.status import StepStatus

RATE_HZ = 500.0
RUN_S = 3.0
HOST_T0_S = 1.7e9


def stream(t0_s: float, every: int) -> StreamLog:
    """The arm lifting its shoulder at 0.2 rad/s for RUN_S from the start pose; a controller step every `every`
    states (1: a step on every state, as a wall-clock controller fed at 500 Hz may do)."""
    scenario = load_scenario("exp1-large-fast")
    q0 = initial_configuration(scenario, ur5())
    log = StreamLog()
    n = int(RUN_S * RATE_HZ)
    u = np.array([0.0, -0.2, 0.0, 0.0, 0.0, 0.0])
    for k in range(n):
        t_rel = k / RATE_HZ
        q = q0 + u * t_rel
        log.states[k + 1] = JointState(k + 1, t0_s + t_rel, q, u)
        if k % every == 0:
            log.diagnostics.append(ControllerDiagnostics(
                len(log.diagnostics) + 1, t0_s + t_rel, k + 1, 0, 0, np.zeros(0), np.zeros(0), u, StepStatus.SOLVED,
                False, "", 3, 0.1, 0.2, 0.5))
    return log


@pytest.fixture(scope="module")
def judged():
    scenario = load_scenario("exp1-large-fast")
    robot = ur5()
    return {(t0, every): build_result(scenario, robot, stream(t0, every)) for t0 in (0.0, HOST_T0_S)
            for every in (1, int(round(scenario.cell.controller.ts_s * RATE_HZ)))}


def test_metrics_on_the_host_clock_equal_those_on_a_clock_from_zero(judged):
    for every in {e for _, e in judged}:
        zero, host = judged[(0.0, every)], judged[(HOST_T0_S, every)]
        assert host.metrics["t_start_s"] == HOST_T0_S and zero.metrics["t_start_s"] == 0.0
        assert host.trace.t_s[0] == 0.0 and host.trace.t_s == pytest.approx(zero.trace.t_s, abs=1e-6)
        # the obstacle moves at 0.145 m/s: evaluated at 1.7e9 s it would be 2.5e8 m away, and min h with it
        assert host.metrics["min_h_m"] == pytest.approx(zero.metrics["min_h_m"], abs=1e-6)
        assert host.trace.obstacle_W == pytest.approx(zero.trace.obstacle_W, abs=1e-6)
        assert np.all(np.abs(host.trace.obstacle_W[:, 0, 1] - (-0.40)) <= 0.145 * RUN_S + 1e-6)
        assert host.trace.ref_pos_W == pytest.approx(zero.trace.ref_pos_W, abs=1e-6)
        for key in ("duration_s", "max_ee_altitude_m", "final_position_error_m", "collided", "steps"):
            assert host.metrics[key] == pytest.approx(zero.metrics[key], abs=1e-6), key


def test_duration_is_the_runs_span_not_steps_times_ts(judged):
    ts_s = load_scenario("exp1-large-fast").cell.controller.ts_s
    last = (int(RUN_S * RATE_HZ) - 1) / RATE_HZ
    every_state = judged[(HOST_T0_S, 1)]
    assert every_state.metrics["steps"] == int(RUN_S * RATE_HZ)  # 1500 steps x 0.04 s would say 60 s
    assert every_state.metrics["duration_s"] == pytest.approx(last + ts_s, abs=1e-6)
    every_ts = judged[(HOST_T0_S, int(round(ts_s * RATE_HZ)))]
    # a step every ts_s: the span is the same number as steps x ts_s, as `fasm experiment` says it
    assert every_ts.metrics["duration_s"] == pytest.approx(every_ts.metrics["steps"] * ts_s, abs=1e-6)
    assert every_ts.metrics["duration_s"] == pytest.approx(RUN_S, abs=ts_s)


def test_the_body_verdict_comes_from_the_sims_truth():
    """Without PlantTruth (a real arm) the body is not measured; with it, `collided` is the body's and the points'
    verdict stays apart."""
    scenario = load_scenario("exp1-large-fast")
    robot = ur5()
    unmeasured = build_result(scenario, robot, stream(0.0, 20)).metrics
    assert unmeasured["collided"] is None and unmeasured["min_body_clearance_m"] is None
    assert unmeasured["closest_link"] is None and unmeasured["collided_fixed_link"] is None
    assert unmeasured["collided_points"] is False
    log = stream(0.0, 20)
    for k, (d, link, fixed) in enumerate([(0.05, "wrist_1_link", 0.3), (-0.01, "forearm_link", 0.2), (0.02, "forearm_link", 0.25)]):
        log.truths.append(PlantTruth(k + 1, 0.5 + k * 0.002, np.zeros(3), np.array([0.1]), np.array([d]), link,
                                     np.array([fixed]), "shoulder_link"))
    result = build_result(scenario, robot, log)
    m = result.metrics
    assert m["collided"] is True and m["min_body_clearance_m"] == pytest.approx(-0.01)
    assert m["closest_link"] == "forearm_link" and m["collided_fixed_link"] is False and m["fixed_link"] is None
    assert m["collided_points"] is False and m["min_h_m"] > 0.0
    # the three truths fall in the row of the step at 0.48 s (a step every 20 states: 0.04 s); the others hold none
    body = result.trace.body_clearance_m
    row = int(np.flatnonzero(np.isfinite(body[:, 0]))[0])
    assert np.isfinite(body[:, 0]).sum() == 1 and result.trace.t_s[row] == pytest.approx(0.48)
    log.truths.append(PlantTruth(9, 1.0, np.zeros(3), np.array([0.1]), np.array([0.1]), "upper_arm_link",
                                 np.array([-0.002]), "base_link"))
    m = build_result(scenario, robot, log).metrics
    assert m["collided_fixed_link"] is True and m["fixed_link"] == "base_link"
