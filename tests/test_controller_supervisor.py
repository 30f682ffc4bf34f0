"""The controller's supervision without Zenoh: stale states and estimates brake, a restarted plant starts over, the
rate, the reference (pose message, task legs, held pose), the obstacle slots and the observer's liveliness."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from fasm.controller.mpc import FasmController, Reference, braking_command
from fasm.controller.supervisor import ControllerNodeSettings, ControllerSupervisor
from fasm.messages import JointState, ObstacleEstimateMessage, ReferencePose
from fasm.robot import ur5
from fasm.rotations import normalized
from fasm.scenario import Leg, Task, initial_configuration, load_scenario
from fasm.status import StepStatus

SCENARIO = "exp1-small-fast"
TS_S = 0.04
U = np.array([0.3, -0.2, 0.1, 0.0, 0.05, -0.1])  # what the fake controller's QP answers


class FakeController:
    """FasmController's interface: records each step's inputs and answers U (the QP's work is not under test)."""

    def __init__(self, config, braking: bool = False) -> None:
        self.config = config
        self.u_prev = np.zeros(6)
        self.steps: list[SimpleNamespace] = []
        self.resets: list[np.ndarray | None] = []
        self.braking = braking

    def step(self, q, reference, obstacles, t_s, expected_obstacles=None):
        self.steps.append(SimpleNamespace(q=q, reference=reference, obstacles=list(obstacles), t_s=t_s,
                                          expected=expected_obstacles))
        self.u_prev = U.copy()
        slots, points = self.config.max_obstacles, ur5().n_points
        H = np.arange(slots * points, dtype=float).reshape(slots, points)
        gamma = np.full((slots, points), np.nan)
        d = SimpleNamespace(H_m=H, gamma=gamma, status=StepStatus.SOLVED, qp_status="DAQP_OPTIMAL", detail="",
                            braking=self.braking, iterations=4,
                            solve_time_ms=0.1, step_time_ms=0.2, library_time_ms=0.05)
        return SimpleNamespace(u_rad_s=U.copy(), diagnostics=d)

    def reset(self, u_prev=None) -> None:
        self.resets.append(None if u_prev is None else np.array(u_prev))
        self.u_prev = np.zeros(6) if u_prev is None else np.array(u_prev, dtype=float)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def robot():
    return ur5()


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(SCENARIO)


@pytest.fixture(scope="module")
def q0(scenario, robot) -> np.ndarray:
    return initial_configuration(scenario, robot)


def make(scenario, robot, slots: int = 1, task: Task | None | str = "scenario", config_changes: dict | None = None,
         **settings) -> tuple[ControllerSupervisor, FakeController, Clock]:
    config = dataclasses.replace(scenario.controller_settings(max_obstacles=slots), **(config_changes or {}))
    controller = FakeController(config)
    clock = Clock()
    sup = ControllerSupervisor(controller, robot, ControllerNodeSettings(**settings), scenario.task if task == "scenario" else task,
                               clock=clock)
    return sup, controller, clock


def state(seq: int, t_s: float, q: np.ndarray) -> JointState:
    return JointState(seq, t_s, q, np.zeros(6))


def estimate(obstacle_id: int, t_meas_s: float, position) -> ObstacleEstimateMessage:
    D = np.concatenate([np.asarray(position, dtype=float), np.zeros(6)])  # at rest
    return ObstacleEstimateMessage(obstacle_id, t_meas_s + TS_S, obstacle_id, t_meas_s, TS_S, 0.0866, 0.0426, D)


def test_a_step_answers_the_state_with_the_controllers_command_and_diagnostics(scenario, robot, q0):
    sup, ctl, clock = make(scenario, robot)
    sup.joint_state(state(7, 1.0, q0))
    clock.t += 0.003
    tick = sup.tick(fresh=True)
    assert (tick.command.seq, tick.command.t_s, tick.command.state_seq) == (1, 1.0, 7)
    np.testing.assert_array_equal(tick.command.u_rad_s, U)
    assert tick.status == "running" and tick.t_s == 1.0 and tick.log == []
    clock.t += 0.001
    d = sup.answered(tick)
    assert (d.seq, d.state_seq, d.n_obstacles, d.n_points, d.status, d.qp_status, d.braking, d.stale) == (
        1, 7, 0, robot.n_points, StepStatus.SOLVED, "DAQP_OPTIMAL", False, "")
    assert d.latency_ms == pytest.approx(4.0)  # from the state's arrival to the command's put
    assert d.H_m.size == 0 and d.gamma.size == 0
    np.testing.assert_array_equal(d.u_rad_s, U)
    assert sup.counts["steps"] == 1 and sup.counts["braking"] == 0
    report = sup.report()
    assert report["steps"] == 1 and report["arrival_to_command_ms"]["steps"] == 1
    assert report["arrival_to_command_ms"]["max"] == pytest.approx(4.0)


def test_answered_needs_a_step(scenario, robot):
    sup, _, _ = make(scenario, robot)
    with pytest.raises(ValueError, match="made no step"):
        sup.answered(sup.tick(fresh=False))


def test_realtime_brakes_on_what_was_sent_last_once_the_newest_state_is_too_old(scenario, robot, q0):
    limit = 2.0  # [rad/s^2]: braking steps u_prev towards zero by limit * ts
    sup, ctl, clock = make(scenario, robot, config_changes={"accel_limit_rad_s2": limit}, realtime=True)
    tick = sup.tick(fresh=False)
    assert tick.command is None and tick.status == "waiting for joint state"  # no state yet: nothing to brake from
    sup.joint_state(state(1, 0.5, q0))
    step = sup.tick(fresh=True)
    sent = step.command.u_rad_s
    clock.t += 0.04  # a period without a new state, the last one 40 ms old: no command, the plant goes on
    quiet = sup.tick(fresh=False)
    assert quiet.command is None and quiet.status is None and sup.counts["periods_without_state"] == 1
    clock.t += 0.04  # 80 ms old, beyond state_max_age_s = 50 ms
    brake = sup.tick(fresh=False)
    expected = braking_command(ctl.config, sent)
    assert np.abs(expected).max() > 0 and np.abs(expected).max() < np.abs(sent).max()
    np.testing.assert_allclose(brake.command.u_rad_s, expected)
    assert (brake.command.seq, brake.command.t_s, brake.command.state_seq) == (2, 0.5, 1)
    assert brake.diagnostics is None and brake.status == "waiting for joint state" and brake.t_s == 0.0
    np.testing.assert_allclose(ctl.resets[-1], expected)  # the next brake goes on from this one
    clock.t += 0.04
    again = sup.tick(fresh=False)
    np.testing.assert_allclose(again.command.u_rad_s, braking_command(ctl.config, expected))
    assert again.command.seq == 3 and sup.counts["stale_state"] == 2 and sup.counts["steps"] == 1


def test_a_late_loop_with_a_fresh_state_in_hand_steps_without_braking(scenario, robot, q0):
    sup, ctl, clock = make(scenario, robot, realtime=True)
    sup.joint_state(state(1, 0.0, q0))
    sup.tick(fresh=True)
    for k in range(2, 101):  # the loop overran by 200 ms while the plant went on publishing at 500 Hz
        clock.t += 0.002
        sup.joint_state(state(k, (k - 1) * 0.002, q0))
    tick = sup.tick(fresh=True)
    assert tick.command.state_seq == 100 and tick.diagnostics is not None  # a step on the newest state, not a brake
    assert tick.library_time_ms == 0.05  # the step's time inside the solver library, for the evaluation loop
    assert sup.counts["stale_state"] == 0 and sup.counts["states_superseded"] == 98


def test_a_state_delivered_late_is_stale_against_its_own_timestamp(scenario, robot, q0):
    sup, ctl, clock = make(scenario, robot, realtime=True)
    sup.joint_state(state(1, 0.0, q0))
    assert sup.tick(fresh=True).diagnostics is not None
    clock.t += 0.1  # the link held the next states back: this one arrives 100 ms after the plant took it
    sup.joint_state(state(2, 0.002, q0))
    assert sup.state_age_s(sup._state) == pytest.approx(0.098)
    tick = sup.tick(fresh=True)
    assert tick.diagnostics is None and tick.command.state_seq == 2 and sup.counts["stale_state"] == 1
    clock.t += 0.002
    sup.joint_state(state(3, 0.104, q0))  # the link caught up: fresh again
    assert sup.tick(fresh=True).diagnostics is not None and sup.counts["stale_state"] == 1


def test_a_restarted_plants_clock_is_measured_afresh(scenario, robot, q0):
    sup, _, clock = make(scenario, robot, realtime=True)
    sup.joint_state(state(1, 50.0, q0))
    sup.tick(fresh=True)
    clock.t += 0.04
    sup.joint_state(state(1, 0.0, q0))  # a new plant, its clock from 0
    assert sup.state_age_s(sup._state) == 0.0
    assert sup.tick(fresh=True).diagnostics is not None and sup.counts["stale_state"] == 0


def test_in_realtime_every_period_steps_on_the_newest_state_however_little_plant_time_passed(scenario, robot, q0):
    sup, ctl, clock = make(scenario, robot, realtime=True)
    for k in range(3):  # a plant that lags the wall clock: 40 ms periods, its states only 30 ms apart
        clock.t += 0.04
        sup.joint_state(state(k + 1, k * 0.03, q0))
        assert sup.tick(fresh=True).diagnostics is not None
    assert len(ctl.steps) == 3


def test_next_period_keeps_the_grid_and_counts_the_periods_a_late_loop_skips(scenario, robot):
    sup, _, _ = make(scenario, robot, rate_hz=50.0)
    assert sup.next_period(1.0, 1.005) == pytest.approx(1.02)
    assert sup.counts["periods_overrun"] == 0
    assert sup.next_period(1.0, 1.065) == pytest.approx(1.08)  # 1.02, 1.04 and 1.06 went by: three skipped
    assert sup.counts["periods_overrun"] == 3


def test_the_default_rate_is_one_step_per_prediction_step(scenario, robot):
    sup, _, _ = make(scenario, robot)
    assert sup.period_s == scenario.cell.controller.ts_s


def test_lockstep_never_brakes_for_want_of_a_state(scenario, robot, q0):
    sup, ctl, _ = make(scenario, robot, realtime=False)
    sup.joint_state(state(1, 0.0, q0))
    sup.tick(fresh=True)
    tick = sup.tick(fresh=False)
    assert tick.command is None and tick.status == "waiting for joint state"
    assert sup.counts["stale_state"] == 0 and ctl.resets == []


def test_wait_for_state_is_true_once_per_new_state(scenario, robot, q0):
    sup, _, _ = make(scenario, robot, realtime=True, state_max_age_s=0.01)
    assert not sup.wait_for_state()
    sup.joint_state(state(1, 0.0, q0))
    sup.joint_state(state(2, 0.002, q0))
    assert sup.wait_for_state()
    assert not sup.wait_for_state()


def test_states_no_step_read_are_counted_superseded(scenario, robot, q0):
    sup, _, _ = make(scenario, robot, rate_hz=500.0)
    sup.joint_state(state(1, 0.0, q0))
    sup.tick(fresh=True)
    sup.joint_state(state(2, 0.002, q0))
    sup.joint_state(state(3, 0.004, q0))
    sup.tick(fresh=True)  # 3 replaced 2 before a step read it
    assert sup.counts["states_superseded"] == 1
    sup.joint_state(state(7, 0.012, q0))  # 4, 5 and 6 never reached the loop (a ring of one keeps the newest)
    sup.tick(fresh=True)
    assert sup.counts["states_superseded"] == 4


def test_in_lockstep_the_rate_caps_steps_per_second_of_plant_time(scenario, robot, q0):
    sup, ctl, _ = make(scenario, robot, rate_hz=25.0, realtime=False)
    stepped = []
    for k in range(41):  # 500 Hz states over 80 ms of plant time
        sup.joint_state(state(k + 1, k * 0.002, q0))
        tick = sup.tick(fresh=True)
        if tick.command is not None:
            stepped.append(tick.command.state_seq)
        else:
            assert tick.status is None and tick.diagnostics is None  # a skipped state publishes nothing
    assert stepped == [1, 21, 41]
    assert [round(s.t_s, 6) for s in ctl.steps] == [0.0, 0.04, 0.08]


def test_the_reference_follows_the_task_legs_from_the_first_state(scenario, robot, q0):
    a, b = (0.5, 0.2, 0.3), (0.5, -0.2, 0.3)
    task = Task(scenario.task.start_position_m, scenario.task.quat_wxyz, scenario.task.ik_seed_rad,
                legs=(Leg(a, 1.0), Leg(b, 1.0)))
    sup, ctl, _ = make(scenario, robot, task=task)
    for seq, t in enumerate((10.0, 10.5, 10.96, 11.0, 11.5, 12.5), start=1):  # the plant's clock starts at 10 s
        sup.joint_state(state(seq, t, q0))
        sup.tick(fresh=True)
    positions = [tuple(s.reference.position_W) for s in ctl.steps]
    assert positions == [a, a, a, b, b, b]  # the last leg holds after the task's end
    quat = normalized(np.asarray(scenario.task.quat_wxyz))
    for s in ctl.steps:
        np.testing.assert_allclose(s.reference.quat_wxyz, quat)


def test_a_reference_pose_replaces_the_task_with_a_unit_quaternion(scenario, robot, q0):
    sup, ctl, _ = make(scenario, robot)
    target, quat = np.array([0.4, 0.1, 0.3]), np.array([0.7, 0.1, 0.7, 0.1])
    sup.reference(ReferencePose(1, 0.0, target, 1.05 * quat / np.linalg.norm(quat)))
    sup.joint_state(state(1, 0.0, q0))
    sup.tick(fresh=True)
    ref = ctl.steps[-1].reference
    np.testing.assert_array_equal(ref.position_W, target)
    np.testing.assert_allclose(ref.quat_wxyz, quat / np.linalg.norm(quat))
    assert np.linalg.norm(ref.quat_wxyz) == pytest.approx(1.0)


def test_with_no_task_the_arm_holds_the_pose_of_the_first_state_and_again_after_a_restart(scenario, robot, q0):
    sup, ctl, _ = make(scenario, robot, task=None)
    q1 = q0 + np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    for seq, (t, q) in enumerate(((0.0, q0), (0.04, q1), (0.0, q1), (0.04, q0)), start=1):
        sup.joint_state(state(seq, t, q))
        sup.tick(fresh=True)
    held = [s.reference.position_W for s in ctl.steps]
    kin0, kin1 = robot.kinematics(q0), robot.kinematics(q1)
    for ref, kin in zip(held, (kin0, kin0, kin1, kin1)):  # the pose at the first state of each run
        np.testing.assert_allclose(ref, kin.ee_pos_W)
    np.testing.assert_allclose(ctl.steps[0].reference.quat_wxyz, normalized(kin0.ee_quat_wxyz))


def test_a_plant_whose_time_goes_back_starts_over(scenario, robot, q0):
    sup, ctl, _ = make(scenario, robot)
    sup.estimate(estimate(0, 10.0, [2.0, 2.0, 2.0]))
    for seq, t in enumerate((10.0, 10.04), start=1):
        sup.joint_state(state(seq, t, q0))
        tick = sup.tick(fresh=True)
    assert len(ctl.steps[-1].obstacles) == 1 and ctl.resets == []
    sup.joint_state(state(3, 0.0, q0))
    tick = sup.tick(fresh=True)
    assert tick.log == ["plant time went back to 0.0 s from 10.04 s; starting over"]
    assert sup.counts["plant_restarts"] == 1
    assert ctl.resets == [None]  # the controller forgets its previous solution
    assert ctl.steps[-1].obstacles == []  # and the old run's estimates are gone
    assert tick.command.state_seq == 3 and tick.command.seq == 3  # the command sequence goes on
    np.testing.assert_array_equal(ctl.steps[-1].reference.position_W, scenario.task.target_at(0.0)[0])
    sup.joint_state(state(4, 0.04, q0))  # the new run goes on without restarting again
    assert sup.tick(fresh=True).log == [] and sup.counts["plant_restarts"] == 1


def test_an_estimate_too_old_or_from_the_future_brakes_and_is_logged_once(scenario, robot, q0):
    sup, ctl, _ = make(scenario, robot, config_changes={"estimate_max_age_s": 0.25})
    far = [2.0, 2.0, 2.0]  # nowhere near the arm: only the age matters
    sup.joint_state(state(1, 1.0, q0))
    assert not sup.answered(sup.tick(fresh=True)).braking

    sup.estimate(estimate(0, 0.0, far))  # measured 1 s before the next state
    logs, diags = [], []
    for seq, t in ((2, 1.04), (3, 1.08), (4, 1.12)):
        sup.joint_state(state(seq, t, q0))
        tick = sup.tick(fresh=True)
        logs.append(tick.log)
        diags.append(sup.answered(tick))
        np.testing.assert_array_equal(tick.command.u_rad_s, np.zeros(6))  # no acceleration limit: a full stop
    assert all(d.stale == "obstacle 0" and d.braking and d.n_obstacles == 1 for d in diags)
    assert len(logs[0]) == 1 and logs[0][0].startswith("braking: obstacle 0 was measured at 0.000 s on the stack clock")
    assert "estimate_max_age_s = 0.25 s" in logs[0][0] and logs[1:] == [[], []]
    np.testing.assert_array_equal(ctl.resets[-1], np.zeros(6))  # the controller goes on from the brake
    assert sup.counts["stale_estimate"] == 3 and sup.counts["braking"] == 3

    sup.estimate(estimate(0, 1.15, far))  # fresh
    sup.joint_state(state(5, 1.16, q0))
    tick = sup.tick(fresh=True)
    d = sup.answered(tick)
    assert d.stale == "" and not d.braking and tick.log == []
    np.testing.assert_array_equal(tick.command.u_rad_s, U)

    sup.estimate(estimate(0, 1.6, far))  # from the future of this clock: 0.4 s ahead
    sup.joint_state(state(6, 1.2, q0))
    tick = sup.tick(fresh=True)
    assert sup.answered(tick).stale == "obstacle 0" and len(tick.log) == 1  # stale again: logged again
    assert "-0.400 s apart" in tick.log[0]


def test_a_lost_observer_brakes_and_forgets_its_estimates(scenario, robot, q0):
    sup, ctl, _ = make(scenario, robot)
    assert sup.observer(False) is None and not sup.observer_lost  # not seen yet: its absence is no loss
    assert sup.observer(True) is None
    sup.estimate(estimate(0, 0.0, [2.0, 2.0, 2.0]))
    sup.joint_state(state(1, 0.0, q0))
    assert sup.answered(sup.tick(fresh=True)).n_obstacles == 1
    message = sup.observer(False)
    assert message.startswith("braking: the observer's liveliness token is gone")
    sup.joint_state(state(2, 0.04, q0))
    tick = sup.tick(fresh=True)
    d = sup.answered(tick)
    assert d.stale == "observer" and d.braking and d.n_obstacles == 0
    np.testing.assert_array_equal(tick.command.u_rad_s, np.zeros(6))
    assert sup.counts["observer_lost"] == 1 and sup.counts["stale_estimate"] == 1
    assert sup.observer(True) is None and not sup.observer_lost  # back
    sup.joint_state(state(3, 0.08, q0))
    assert not sup.answered(sup.tick(fresh=True)).braking


def test_an_ended_track_is_forgotten_and_counted(scenario, robot, q0):
    sup, ctl, _ = make(scenario, robot)
    sup.estimate(estimate(3, 0.0, [2.0, 2.0, 2.0]))
    assert not sup.track_ended(4) and sup.counts["tracks_dropped"] == 0  # an unknown id
    assert sup.track_ended(3) and sup.counts["tracks_dropped"] == 1
    sup.joint_state(state(1, 0.0, q0))
    assert sup.answered(sup.tick(fresh=True)).n_obstacles == 0


def test_the_nearest_obstacle_takes_the_only_slot_and_the_rest_are_counted(scenario, robot, q0):
    sup, ctl, _ = make(scenario, robot, slots=1)
    point = robot.point_positions(q0)[0]
    sup.estimate(estimate(5, 0.0, point + [1.5, 0.0, 0.0]))
    sup.estimate(estimate(9, 0.0, point + [0.0, 0.0, 0.35]))
    sup.joint_state(state(1, 0.0, q0))
    d = sup.answered(sup.tick(fresh=True))
    assert [o.obstacle_id for o in ctl.steps[-1].obstacles] == [9]
    assert d.n_obstacles == 1 and d.n_unconsidered == 1 and sup.counts["unconsidered_obstacles_max"] == 1


def test_an_estimate_beyond_the_controllers_tracks_is_refused(scenario, robot):
    sup, _, _ = make(scenario, robot)
    for i in range(64):
        assert sup.estimate(estimate(i, 0.0, [2.0, 2.0, 2.0])) is None
    assert sup.estimate(estimate(64, 0.0, [2.0, 2.0, 2.0])) == "estimate of an obstacle beyond the controller's tracks"
    assert sup.estimate(estimate(3, 0.1, [2.0, 2.0, 2.0])) is None  # a known one is updated


def test_wait_for_obstacles_expects_the_scenarios_and_every_measured_obstacle(scenario, robot, q0):
    sup, ctl, _ = make(scenario, robot, slots=4, config_changes={"wait_for_obstacles": True})
    sup.expected_obstacles = 1
    expected = []
    for seq, action in enumerate((lambda: None, lambda: sup.measured(4), lambda: sup.measured(7),
                                  lambda: sup.measured(8), lambda: sup.measured(9), lambda: sup.track_ended(9)), start=1):
        # the unknown track 9 ending changes nothing: only a known track's end forgets its measurement
        action()
        sup.joint_state(state(seq, seq * TS_S, q0))
        sup.tick(fresh=True)
        expected.append(ctl.steps[-1].expected)
    sup.estimate(estimate(9, 0.0, [2.0, 2.0, 2.0]))
    sup.track_ended(9)  # a known track ended: its measurement is forgotten with it
    sup.joint_state(state(7, 7 * TS_S, q0))
    sup.tick(fresh=True)
    assert expected + [ctl.steps[-1].expected] == [1, 1, 2, 3, 4, 4, 3]
    sup.observer(True)
    sup.observer(False)  # an observer lost: what it reported is forgotten
    sup.joint_state(state(8, 8 * TS_S, q0))
    sup.tick(fresh=True)
    assert ctl.steps[-1].expected == 1


def test_with_the_real_controller_a_step_is_the_controllers_step_on_the_task(scenario, robot, q0):
    config = scenario.controller_settings(max_obstacles=1)
    sup = ControllerSupervisor(FasmController(config, robot), robot, ControllerNodeSettings(realtime=False), scenario.task)
    reference = FasmController(config, robot)
    q = q0.copy()
    for seq in range(1, 6):
        t = 3.0 + seq * TS_S
        sup.joint_state(state(seq, t, q))
        u = sup.tick(fresh=True).command.u_rad_s
        expected = reference.step(q, Reference(*scenario.task.target_at(t - 3.0 - TS_S)), [], t).u_rad_s
        np.testing.assert_array_equal(u, expected)
        q = q + TS_S * u
    assert np.abs(u).max() > 0.05
