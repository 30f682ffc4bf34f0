"""The sim's exchange with the controller without Zenoh: what a lockstep period sends and waits for, the command's
actuation delay, the controller's silence and its loss, and the realtime deadlines and latency report."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from fasm.messages import JointVelocityCommand, ObstacleEstimateMessage
from fasm.scenario import initial_configuration, load_scenario
from fasm.robot import ur5
from fasm.sim.lockstep import STEP_S, Lockstep, SimSettings, make_plant

SCENARIO = "exp1-small-fast"  # ts 0.04 s, delay 0.08 s, one obstacle sensed at 25 Hz without noise or latency
U = np.array([0.05, 0.0, 0.0, 0.0, 0.0, -0.04])


class Stack:
    """The rest of the stack as the sim's outbox: records what it sends, answers each state with U (unless told
    not to) and echoes each measurement's estimate as the controller holds it (unless told not to)."""

    def __init__(self, answer=lambda seq: True, echo: bool = True, latency_s: float = 0.0, clock=None) -> None:
        self.answer, self.echo, self.latency_s, self.clock = answer, echo, latency_s, clock
        self.sim: Lockstep | None = None
        self.sent: list[tuple[str, float]] = []
        self.states, self.truths, self.measurements = [], [], []

    def state(self, msg) -> None:
        self.states.append(msg)
        self.sent.append(("state", msg.t_s))
        if self.answer(msg.seq):
            if self.clock is not None:
                self.clock.t += self.latency_s
            self.sim.command(JointVelocityCommand(msg.seq, msg.t_s, msg.seq, U))

    def truth(self, msg) -> None:
        self.truths.append(msg)
        self.sent.append(("truth", msg.t_s))

    def measurement(self, msg) -> None:
        self.measurements.append(msg)
        self.sent.append(("measurement", msg.t_s))
        if self.echo:
            self.sim.estimate_held(ObstacleEstimateMessage(msg.seq, msg.t_s + 0.04, msg.obstacle_id, msg.t_s, 0.04,
                                                           msg.radius_m, 0.04, np.zeros(9)))


class Clock:
    """A wall clock that moves only when the sim sleeps or the test says so."""

    def __init__(self) -> None:
        self.t = 50.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(SCENARIO)


def make(scenario, stack: Stack, clock: Clock | None = None, **settings) -> Lockstep:
    settings = SimSettings(**{"lockstep": True, **settings})
    kwargs = {} if clock is None else {"clock": clock, "sleep": clock.sleep}
    sim = Lockstep(make_plant(scenario, settings), scenario, settings, stack, **kwargs)
    stack.sim = sim
    sim.start()
    return sim


def test_a_lockstep_period_sends_measurements_truth_and_state_then_steps_the_plant(scenario):
    stack = Stack()
    sim = make(scenario, stack)
    assert sim.substeps == 20 and sim.n_periods == int(round(scenario.task.duration_s / 0.04))
    for _ in range(3):
        assert sim.period() is None
    assert stack.sent == [(kind, t) for t in (0.0, 0.04, 0.08) for kind in ("measurement", "truth", "state")]
    assert [s.seq for s in stack.states] == [1, 2, 3]
    assert sim.plant.t_s == pytest.approx(0.12)
    np.testing.assert_allclose(stack.states[0].q_rad, initial_configuration(scenario, ur5()), atol=1e-12)
    obstacle = scenario.obstacles[0]
    for m in stack.measurements:
        assert (m.obstacle_id, m.sensor_id, m.frame, m.radius_m) == (0, "sim", "W", obstacle.radius_m)
        np.testing.assert_allclose(m.position_W, obstacle.position_at(m.t_s), atol=1e-12)
    for tr in stack.truths:
        np.testing.assert_allclose(tr.obstacles_W, obstacle.position_at(tr.t_s), atol=1e-12)
        assert tr.min_distance_m.shape == (1,) and tr.min_distance_m[0] > 0
    report = sim.finish()
    assert report["states"] == 4 and report["commands_matched"] == 4 and report["missed_deadlines"] == 0
    assert stack.sent[-2:] == [("truth", pytest.approx(0.12)), ("state", pytest.approx(0.12))]


def without_lag(scenario):
    """The scenario with its [plant] delay and cap but no lag: a command is reached within one period."""
    return scenario.replace(plant=dataclasses.replace(scenario.plant, lag_s=0.0))


def test_a_command_acts_the_actuation_delay_after_its_state(scenario):
    stack = Stack()
    sim = make(without_lag(scenario), stack)
    assert scenario.plant.delay_s == 0.08
    for _ in range(5):
        sim.period()
    qd = [s.qd_rad_s for s in stack.states]
    assert not any(v.any() for v in qd[:3])  # the command answering the state at 0 acts from 0.08 s on
    np.testing.assert_allclose(qd[3], U, atol=1e-12)  # within one period at 4 rad/s^2
    np.testing.assert_allclose(qd[4], U, atol=1e-12)


def test_a_run_is_deterministic(scenario):
    runs = []
    for _ in range(2):
        stack = Stack()
        sim = make(scenario, stack)
        for _ in range(6):
            sim.period()
        runs.append(np.array([s.q_rad for s in stack.states]))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_lockstep_stops_when_no_command_answers_the_state(scenario):
    stack = Stack(answer=lambda seq: False)
    sim = make(scenario, stack, command_wait_s=0.05)
    assert sim.period() == "no command for state 1 within 0.05 s; stopping"
    assert sim.plant.t_s == 0.0  # the plant waited


def test_a_stop_ends_the_wait_for_a_command(scenario):
    stack = Stack(answer=lambda seq: False)
    sim = make(scenario, stack, command_wait_s=10.0)
    sim.stop.set()
    t0 = time.monotonic()
    assert sim.period() is None
    assert time.monotonic() - t0 < 1.0


def test_lockstep_waits_until_the_controller_holds_the_newest_measurements_estimate(scenario):
    stack = Stack(echo=False)
    sim = make(scenario, stack, command_wait_s=0.05)
    assert sim.period() is None  # the observer's GPIO answers from the second measurement on: none to wait for
    assert sim.period() == ("the controller holds no estimate of the newest obstacle measurement after 0.05 s; "
                            "stopping (are the observer and the controller running, the controller with --lockstep?)")
    assert [kind for kind, _ in stack.sent] == ["measurement", "truth", "state", "measurement"]
    assert not sim.estimates_caught_up()
    old = stack.measurements[0]  # the echo of an older measurement is not enough
    sim.estimate_held(ObstacleEstimateMessage(1, old.t_s + 0.04, 0, old.t_s, 0.04, old.radius_m, 0.04, np.zeros(9)))
    assert not sim.estimates_caught_up()
    new = stack.measurements[1]
    sim.estimate_held(ObstacleEstimateMessage(2, new.t_s + 0.04, 0, new.t_s, 0.04, new.radius_m, 0.04, np.zeros(9)))
    assert sim.estimates_caught_up()


def test_a_gone_controller_brakes_the_arm_until_its_next_command_acts(scenario):
    stack = Stack()
    sim = make(without_lag(scenario), stack)
    for _ in range(5):
        sim.period()
    np.testing.assert_allclose(sim.plant.qd, U, atol=1e-12)
    assert sim.controller_gone() == "the controller is gone at t=0.200 s; braking"
    sim.period()  # the commands in flight are dropped; this period's acts only after the delay
    assert sim.plant.braking and np.abs(sim.plant.qd).max() < np.abs(U).max()
    for _ in range(3):
        sim.period()
    assert not sim.plant.braking
    np.testing.assert_allclose(sim.plant.qd, U, atol=1e-12)


def test_realtime_deadlines_are_the_controllers_periods(scenario):
    clock = Clock()
    stack = Stack(answer=lambda seq: seq in (1, 21, 61), latency_s=0.0003, clock=clock)
    sim = make(scenario, stack, clock, lockstep=False)  # the controller's rate by default 1 / ts_s: 25 Hz
    assert sim.control_period_s == scenario.cell.controller.ts_s
    assert sim.period() is None  # one control period: 20 plant steps, one state each
    assert [s.seq for s in stack.states] == list(range(1, 21))
    assert [s.t_s for s in stack.states] == pytest.approx([k * STEP_S for k in range(20)])
    assert [tr.t_s for tr in stack.truths] == pytest.approx([0.0, 0.01, 0.02, 0.03])  # 100 Hz
    assert clock.t == pytest.approx(50.0 + 0.04)  # paced to the wall clock, never waiting for an answer
    for _ in range(3):
        sim.period()
    clock.t += 0.05  # the answer to the last state (80, at 0.158 s) comes a period and more after it
    sim.command(JointVelocityCommand(4, 0.158, 80, U))
    sim.command(JointVelocityCommand(5, 0.158, 80, np.zeros(6)))  # a brake on that state, gone stale
    report = sim.finish()
    # periods at 0, 0.04, 0.08, 0.12 s: the third had no command (41 unanswered), the fourth's came late
    assert report["control_periods"] == 4 and report["control_rate_hz"] == pytest.approx(25.0)
    assert (report["skipped_periods"], report["late_commands"], report["missed_deadlines"]) == (1, 1, 2)
    assert report["missed_share"] == pytest.approx(0.5) and report["repeat_answers"] == 1
    assert report["states"] == 81 and report["commands_matched"] == 4
    assert report["state_to_command_ms"]["median"] == pytest.approx(0.3)
    assert report["state_to_command_ms"]["max"] == pytest.approx(52.0)  # sent 2 ms before the period ended


def test_a_controller_at_the_plants_rate_owes_a_command_every_state(scenario):
    clock = Clock()
    stack = Stack(answer=lambda seq: seq % 2 == 1, latency_s=0.0003, clock=clock)
    sim = make(scenario, stack, clock, lockstep=False, control_rate_hz=500.0)
    sim.period()
    report = sim.finish()
    # states 1, 3, ..., 21 answered, 2, 4, ..., 20 not: ten of the 20 periods missed
    assert report["control_periods"] == 20 and report["missed_deadlines"] == 10 and report["commands_matched"] == 11


def test_lockstep_disables_the_plants_watchdog_and_realtime_keeps_it(scenario):
    assert make_plant(scenario, SimSettings(lockstep=True)).command_timeout_s is None
    assert make_plant(scenario, SimSettings(lockstep=False, command_timeout_s=0.1)).command_timeout_s == 0.1
    assert make_plant(scenario, dataclasses.replace(SimSettings(), lockstep=False)).timestep_s == STEP_S


def test_the_sim_moves_the_joints_by_the_scenarios_plant(scenario):
    """The MuJoCo plant's joints are the evaluation loop's: the scenario's delay, lag and cap, substep by substep."""
    from fasm.plant import JointVelocityPlant
    from fasm.robot import ur5
    from fasm.scenario import initial_configuration

    assert scenario.plant.delay_s > 0 and scenario.plant.lag_s > 0 and scenario.plant.accel_limit_rad_s2 is not None
    sim = make_plant(scenario, SimSettings(lockstep=True))
    model = JointVelocityPlant(scenario.plant, initial_configuration(scenario, ur5()))
    u = np.array([0.6, -0.3, 0.2, 0.0, 0.4, -0.5])
    fastest = 0.0
    for k in range(10):
        sim.command(sim.t_s, (-1) ** (k // 3) * u)
        model.command(model.t_s, (-1) ** (k // 3) * u)
        for _ in range(20):
            sim.step()
            model.substep()
            np.testing.assert_array_equal(sim.q, model.q)
            np.testing.assert_array_equal(sim.qd, model.qd)
            fastest = max(fastest, float(np.max(np.abs(sim.qd))))
    assert fastest > 0.3  # it moved
