"""The safety options beyond the paper (docs/SAFETY.md, "Safety options"): the observer started at rest, the
least-violation fallback, the decay-rate floor inside the margin, the hold until every obstacle is seen, the
joint-box stop time and the look-ahead along the obstacle's path. Every one is off by default, which is the paper's
controller."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fasm.controller.mpc import FasmController, Reference, cbf_rows
from fasm.controller_config import MPCConfig
from fasm.errors import ConfigError
from fasm.obstacle import ObstacleEstimate
from fasm.gpio_bound import GpioGains, gpio_bound
from fasm.observer.gpio import GpioObserver
from fasm.scenario import load_scenario
from fasm.status import StepStatus
from sweep_helpers import assert_same_draws, run_case

GAINS = GpioGains(alpha=(5.0, 10.0, 2.0), ts_s=0.04, eta=0.9999, delta_cm=0.8)
P0 = np.array([0.60, -0.40, 0.16])


def estimate(centre, radius, velocity=(0.0, 0.0, 0.0)) -> ObstacleEstimate:
    D = np.vstack([np.asarray(centre, dtype=float), np.asarray(velocity, dtype=float), np.zeros(3)])
    return ObstacleEstimate(0, 0.0, D, 0.04, radius, gpio_bound(GAINS).r_d_m)


@pytest.fixture
def reference(exp1_scenario) -> Reference:
    return Reference(*exp1_scenario.task.target_at(0.0))


def test_an_observer_started_at_rest_estimates_from_the_first_measurement():
    assert GpioObserver(0, 0.1, GAINS).update(0.0, P0) is None  # the paper's: two measurements first
    obs = GpioObserver(0, 0.1, GAINS, start_at_rest=True)
    est = obs.update(0.0, P0)
    assert est is not None
    np.testing.assert_allclose(est.position_W, P0)
    assert np.linalg.norm(est.velocity_W) < 1e-12
    obs.reset()
    assert obs.update(1.0, P0) is not None  # and again after a reset


def test_bad_option_values_are_refused():
    with pytest.raises(ConfigError, match="fallback='pray': choose one of brake, least-violation"):
        MPCConfig(fallback="pray")
    with pytest.raises(ConfigError, match="gamma_floor_inside"):
        MPCConfig(gamma_floor_inside=0.0)
    with pytest.raises(ConfigError, match="wait_for_obstacles"):
        MPCConfig(wait_for_obstacles=1)
    with pytest.raises(ConfigError, match="accel_limit_from_plant = true and accel_limit_rad_s2 = 4.0: set one"):
        MPCConfig(accel_limit_from_plant=True, accel_limit_rad_s2=4.0)
    with pytest.raises(ConfigError, match="accel_limit_from_plant=1: expected true or false"):
        MPCConfig(accel_limit_from_plant=1)


def test_the_controller_takes_the_plants_acceleration_cap_when_told(robot):
    from fasm.scenario import PlantSettings

    scenario = load_scenario("exp1-large-fast-remedies")
    assert scenario.cell.controller.accel_limit_from_plant and scenario.plant.accel_limit_rad_s2 == 4.0
    config = scenario.controller_settings(max_obstacles=2)
    assert (config.accel_limit_rad_s2, config.accel_limit_from_plant, config.max_obstacles) == (4.0, False, 2)
    assert FasmController(config, robot).layout.has_accel_rows
    ideal = scenario.replace(plant=PlantSettings(delay_s=0.01))  # no cap: no rows
    assert ideal.controller_settings(max_obstacles=1).accel_limit_rad_s2 is None
    paper = load_scenario("exp1-large-fast")  # off by default: the paper's controller has no acceleration rows
    assert paper.controller_settings(max_obstacles=1) == dataclasses.replace(paper.cell.controller, max_obstacles=1)


def test_the_plants_acceleration_cap_in_the_qp_clears_an_obstacle_at_the_hand():
    """tests/cases/obstacle-at-the-hand-of-a-ur-plant.toml (N = 5, the options; docs/SAFETY.md, "Run 239"): the obstacle starts 0.7 cm from the end
    effector of a UR-like plant (4 rad/s^2, 30 ms lag). Without the cap in its QP the controller plans a recovery of
    its barrier the joints cannot follow, and the obstacle reaches the end effector; with it, the QP plans the motion
    the joints can make, its barrier row fails at once and the least-violation fallback leaves at full acceleration."""
    _, scenario, trace = run_case("obstacle-at-the-hand-of-a-ur-plant")
    assert scenario.cell.controller.accel_limit_from_plant and scenario.plant.accel_limit_rad_s2 == 4.0
    assert not trace.collided_points
    assert run_case("obstacle-at-the-hand-of-a-ur-plant", "controller.accel_limit_from_plant=false")[2].collided_points


def test_least_violation_moves_away_where_braking_stops(robot, exp1_scenario, start_q, reference):
    kin = robot.kinematics(start_q)
    # An obstacle just touching the wrist and rushing at it: no command keeps H from falling enough this step.
    normal = np.array([0.0, 0.0, 1.0])
    centre = kin.points_W[4] + 0.10 * normal
    fast = estimate(centre, 0.05, velocity=-2.0 * normal)
    base = dataclasses.replace(exp1_scenario.cell.controller, max_obstacles=1)
    braking = FasmController(base, robot).step(start_q, reference, [fast], 0.0)
    assert braking.diagnostics.braking and not braking.diagnostics.qp_found
    np.testing.assert_array_equal(braking.u_rad_s, np.zeros(6))
    rescue = FasmController(dataclasses.replace(base, fallback="least-violation"), robot).step(start_q, reference, [fast], 0.0)
    assert rescue.diagnostics.status is StepStatus.LEAST_VIOLATION and rescue.diagnostics.braking  # counted as a fallback
    assert np.max(np.abs(rescue.u_rad_s)) <= base.u_max_rad_s + 1e-9
    away = (kin.J_points[4] @ rescue.u_rad_s) @ (kin.points_W[4] - centre)
    assert away > 0  # the wrist moves away from the obstacle


def closing_and_far(robot, start_q):
    """An obstacle 10 cm above the wrist closing at 2 m/s (no QP keeps its rows), and one 2 m above the hand."""
    kin = robot.kinematics(start_q)
    normal = np.array([0.0, 0.0, 1.0])
    return (estimate(kin.points_W[4] + 0.10 * normal, 0.05, velocity=-2.0 * normal),
            estimate(kin.ee_pos_W + np.array([0.0, 0.0, 2.0]), 0.05))


def test_the_least_violation_fallback_solves_a_second_qp_only_without_a_solution(robot, exp1_scenario, start_q,
                                                                                 reference):
    """An infeasible step (DAQP proves it) solves the least-violation QP, whose slacks say how far it breaks the
    rows; a feasible step makes one solve. The step's time and iterations count both solves."""
    from fasm.controller.fallbacks import PATH_SLACK_WEIGHT, SLACK_WEIGHT

    fast, far = closing_and_far(robot, start_q)
    cfg = dataclasses.replace(exp1_scenario.cell.controller, max_obstacles=1, fallback="least-violation")
    controller = FasmController(cfg, robot)
    out = controller.step(start_q, reference, [fast], 0.0)
    assert out.diagnostics.status is StepStatus.LEAST_VIOLATION and out.diagnostics.braking
    solver, rqp = controller.least_violation.rescue
    n = controller.layout.n
    assert rqp.H[n, n] == 2 * SLACK_WEIGHT and rqp.H[n + 1, n + 1] == 2 * PATH_SLACK_WEIGHT < rqp.H[n, n]
    calls = []
    rescue_solve = solver.solve
    solver.solve = lambda qp: calls.append(1) or rescue_solve(qp)
    clear = controller.step(start_q, reference, [far], 0.08)
    assert clear.diagnostics.status is StepStatus.SOLVED and clear.diagnostics.qp_status == "DAQP_OPTIMAL"
    assert calls == []
    controller.reset()
    again = controller.step(start_q, reference, [fast], 0.0)
    assert again.diagnostics.status is StepStatus.LEAST_VIOLATION and calls == [1]
    assert np.max(np.abs(again.u_rad_s)) <= cfg.u_max_rad_s + 1e-9


def test_with_soft_barrier_rows_a_step_makes_one_solve(robot, exp1_scenario, start_q, reference):
    """The soft-barriers fallback is the step's own QP with slacks: one solve a step, flagged LEAST_VIOLATION
    while the barrier rows cannot all be kept, an ordinary solution with both slacks zero once they can; the hard QP
    of the same step is infeasible then."""
    fast, far = closing_and_far(robot, start_q)
    cfg = dataclasses.replace(exp1_scenario.cell.controller, max_obstacles=1, fallback="soft-barriers")
    controller = FasmController(cfg, robot)
    hard = FasmController(dataclasses.replace(cfg, fallback="brake"), robot)
    calls, solutions = [], []
    solve = controller.solver.solve
    controller.solver.solve = lambda qp: calls.append(1) or solutions.append(solve(qp)) or solutions[-1]

    def clear_slacks(c):
        return solutions[-1].z[c.layout.slack0:]
    for step in range(2):
        out = controller.step(start_q, reference, [fast], 0.0)
        assert out.diagnostics.status is StepStatus.LEAST_VIOLATION and len(calls) == step + 1
        assert np.max(np.abs(out.u_rad_s)) <= cfg.u_max_rad_s + 1e-9
        assert not hard.step(start_q, reference, [fast], 0.0).diagnostics.qp_found
    clear = controller.step(start_q, reference, [far], 0.08)
    assert clear.diagnostics.status is StepStatus.SOLVED and clear.diagnostics.qp_status == "DAQP_OPTIMAL"
    assert clear.diagnostics.qp_found and len(calls) == 3
    assert not clear.diagnostics.braking and np.all(np.abs(clear_slacks(controller)) < 1e-12)


def test_wait_for_obstacles_holds_until_every_slot_has_an_estimate(robot, exp1_scenario, start_q, reference):
    cfg = dataclasses.replace(exp1_scenario.cell.controller, max_obstacles=1, wait_for_obstacles=True)
    controller = FasmController(cfg, robot)
    held = controller.step(start_q, reference, [], 0.0)
    np.testing.assert_array_equal(held.u_rad_s, np.zeros(6))
    assert held.diagnostics.status is StepStatus.WAITING_FOR_OBSTACLES and held.diagnostics.qp_status == ""
    assert held.diagnostics.braking
    far = estimate(robot.kinematics(start_q).ee_pos_W + np.array([0, 0, 2.0]), 0.05)
    assert np.max(np.abs(controller.step(start_q, reference, [far], 0.04).u_rad_s)) > 0


def test_the_decay_rate_floor_applies_only_inside_the_margin(robot, exp1_scenario, start_q, reference):
    kin = robot.kinematics(start_q)
    near = estimate(kin.points_W[4] + np.array([0, 0, 0.08]), 0.05)  # inside r_safe of the wrist only
    plain = dataclasses.replace(exp1_scenario.cell.controller, max_obstacles=1)
    floored = dataclasses.replace(plain, gamma_floor_inside=0.05)
    controller = FasmController(floored, robot)
    step = controller.step(start_q, reference, [near], 0.0)
    H, gamma = step.diagnostics.H_m[0], step.diagnostics.gamma[0]
    assert step.diagnostics.qp_found and np.any(H < 0)
    assert np.all(gamma[H < 0] >= 0.05 - 1e-5)  # within the solver's tolerance
    assert np.any(gamma[H >= 0] < 0.05)
    paper = FasmController(plain, robot).step(start_q, reference, [near], 0.0)
    assert np.min(paper.diagnostics.gamma[0][H < 0]) < 0.05  # the paper's bounds let it relax
    far = estimate(kin.ee_pos_W + np.array([0, 0, 2.0]), 0.05)  # the floor leaves with the obstacle
    np.testing.assert_array_equal(controller.build(start_q, kin, reference, [far], 0.04)[0].l_box[controller.layout.n_u :], plain.gamma_min)


def test_the_options_scenario_differs_from_exp1_only_in_the_options():
    a, b = load_scenario("exp1-large-fast"), load_scenario("exp1-large-fast-remedies")
    options = dict(fallback="least-violation", gamma_floor_inside=0.5, wait_for_obstacles=True, joint_stop_s=0.3,
                   obstacle_lookahead_s=3.0, accel_limit_from_plant=True, robot_model="body")
    assert b.cell.controller == dataclasses.replace(a.cell.controller, **options)
    assert b.cell.observer == dataclasses.replace(a.cell.observer, start_at_rest=True)
    assert (b.task, b.plant, b.sensor, b.obstacles) == (a.task, a.plant, a.sensor, a.obstacles)


def test_the_options_sweep_draws_the_slow_sweeps_runs():
    from fasm.evaluation.sweep_file import load_sweep

    # The same nominal motion: the stop time never acts (the task stays off the box), the others need obstacles.
    assert_same_draws(load_sweep("slow"), load_sweep("slow-remedies"))


def _wrist_3_peak(robot, exp1_scenario, start_q, joint_stop_s: float) -> float:
    """Highest wrist_3 angle [rad] of the UR-like plant (80 ms delay, 30 ms lag, 4 rad/s^2) when the reference lies
    past wrist_3's upper bound (0 rad) and the joint starts 0.6 rad below it: a full-speed run at the box."""
    from fasm.scenario import PlantSettings
    from fasm.plant import JointVelocityPlant

    q0 = np.array(start_q, dtype=float)
    q0[5] = -0.6
    goal = q0.copy()
    goal[5] = 0.6
    kin_goal = robot.kinematics(goal)
    reference = Reference(kin_goal.ee_pos_W, kin_goal.ee_quat_wxyz)
    config = dataclasses.replace(exp1_scenario.cell.controller, max_obstacles=1, joint_stop_s=joint_stop_s)
    controller = FasmController(config, robot)
    plant = JointVelocityPlant(PlantSettings(substep_s=0.002, delay_s=0.08, lag_s=0.03, accel_limit_rad_s2=4.0), q0)
    peak = -np.inf
    for k in range(75):  # 3 s
        step = controller.step(plant.q.copy(), reference, [], plant.t_s)
        plant.command(plant.t_s, step.u_rad_s)
        for _ in range(20):
            plant.substep()
            peak = max(peak, plant.q[5])
    return peak


def test_the_stop_time_keeps_a_lagging_plant_inside_the_joint_box(robot, exp1_scenario, start_q):
    upper = exp1_scenario.cell.controller.joint_max_rad[5]
    assert _wrist_3_peak(robot, exp1_scenario, start_q, 0.0) > upper + 0.01  # the paper's rows: carried past the box
    assert _wrist_3_peak(robot, exp1_scenario, start_q, 0.3) <= upper + 1e-6


def test_the_stop_time_adds_to_the_joint_box_rows_and_is_checked(robot, exp1_scenario):
    config = dataclasses.replace(exp1_scenario.cell.controller, horizon=3, joint_stop_s=0.3)
    controller = FasmController(config, robot)
    lay = controller.layout
    rows = controller.workspace.qp.C[lay.n_cbf_rows : lay.n_cbf_rows + lay.n_u, : lay.n_u]
    # theta_{i+1} + stop u_i = theta_k + ts (u_0 + ... + u_i) + stop u_i, for every joint
    ts = config.ts_s
    expected = np.kron(np.array([[ts + 0.3, 0, 0], [ts, ts + 0.3, 0], [ts, ts, ts + 0.3]]), np.eye(6))
    np.testing.assert_allclose(rows, expected)
    with pytest.raises(ConfigError, match="joint_stop_s"):
        MPCConfig(joint_stop_s=-0.1)


def _distance_to_segment(x: np.ndarray, a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance of each row of x to the segment [a, a + d]."""
    along = np.clip((x - a) @ d / (d @ d), 0.0, 1.0)
    return np.linalg.norm(x - (a + along[:, None] * d), axis=1)


def _first_stage_slacks(cfg, kin, rows, u, gamma, o1, sweep, r_safe, H0_path):
    """For (u, gamma): each point's slack in its first-stage row, and the exact slack of the CBFSC it linearises,
    on the distance to the segment [o1, o1 + sweep] at the next state."""
    C_u, c_gamma, lower = rows[:3]
    x1 = kin.points_W + cfg.ts_s * np.einsum("pkj,j->pk", kin.J_points, u)
    row_slack = C_u @ u + c_gamma[0, :, 0] * gamma - lower[0, :, 0]
    return row_slack, _distance_to_segment(x1, o1, sweep) - r_safe[0] - (1 - gamma) * H0_path


def test_the_lookahead_rows_bound_the_distance_to_the_obstacles_path(robot, start_q, rng):
    """With a look-ahead the barrier of each point is its distance to the segment the centre covers, [o, o + T v],
    and its row the tangent of that distance: never above it (so never above the distance to o_1 either), equal to
    it at the reference."""
    cfg = MPCConfig(horizon=1)
    kin = robot.kinematics(start_q)
    P = robot.n_points
    o0 = kin.ee_pos_W + np.array([0.25, 0.05, 0.02])
    velocity = np.array([-0.15, 0.0, 0.0])  # at the arm
    o1 = o0 + cfg.ts_s * velocity
    sweep = 2.0 * velocity
    r_safe = np.array([0.05])
    u_ref = rng.uniform(-0.5, 0.5, size=(1, 6))
    rows = C_u, c_gamma, lower, H_now = cbf_rows(cfg, kin, u_ref, np.stack([o0, o1])[None], r_safe, sweep[None])
    H0_path = _distance_to_segment(kin.points_W, o0, sweep) - r_safe[0]
    np.testing.assert_allclose(H_now[0], H0_path, atol=1e-12)
    np.testing.assert_allclose(c_gamma[0, :, 0], H0_path, atol=1e-12)
    H0_sphere = np.linalg.norm(kin.points_W - o0, axis=1) - r_safe[0]
    assert np.all(H0_path <= H0_sphere + 1e-12) and np.any(H0_path < H0_sphere - 0.05)  # the path ahead is nearer
    for trial in range(6):
        u = u_ref[0] if trial == 0 else rng.uniform(-0.6, 0.6, size=6)
        gamma = rng.uniform(0.0, 1.0, size=P)
        row_slack, exact_slack = _first_stage_slacks(cfg, kin, rows, u, gamma, o1, sweep, r_safe, H0_path)
        assert np.all(row_slack <= exact_slack + 1e-12)
        if trial == 0:
            np.testing.assert_allclose(row_slack, exact_slack, atol=1e-12)


def test_a_point_on_the_obstacles_path_still_gets_a_lower_bound(robot, start_q, rng):
    """The reference prediction of the end effector lies on the segment itself (distance 0, no normal from it):
    its row takes a normal across the segment, which still bounds the distance to the segment from below."""
    cfg = MPCConfig(horizon=1)
    kin = robot.kinematics(start_q)
    u_ref = rng.uniform(-0.5, 0.5, size=(1, 6))
    x1_ref = kin.points_W + cfg.ts_s * np.einsum("pkj,j->pk", kin.J_points, u_ref[0])
    r_safe = np.array([0.01])
    for sweep in (np.array([-0.45, 0.0, 0.0]), np.array([0.0, 0.0, 0.45])):  # across it +z, and +x for a vertical one
        o1 = x1_ref[0] - 0.5 * sweep
        o0 = o1 + np.array([0.3, 0.0, 0.0])  # now the end effector is outside the margin
        rows = C_u, _, lower, _ = cbf_rows(cfg, kin, u_ref, np.stack([o0, o1])[None], r_safe, sweep[None])
        assert np.all(np.isfinite(C_u)) and np.all(np.isfinite(lower))
        H0_path = _distance_to_segment(kin.points_W, o0, sweep) - r_safe[0]
        # The first trial moves the end effector along the segment (it stays on it); then random commands.
        along_path = u_ref[0] + np.linalg.pinv(kin.J_points[0]) @ (0.1 * sweep / np.linalg.norm(sweep))
        for u in [along_path] + [rng.uniform(-0.6, 0.6, size=6) for _ in range(20)]:
            gamma = rng.uniform(0.0, 1.0, size=robot.n_points)
            row_slack, exact_slack = _first_stage_slacks(cfg, kin, rows, u, gamma, o1, sweep, r_safe, H0_path)
            assert np.all(row_slack <= exact_slack + 1e-12)


def test_a_point_inside_the_margin_keeps_the_sphere_as_its_barrier(robot, start_q, rng):
    """With a look-ahead, a point already inside the sphere's margin gets the sphere's rows (it must get away from
    the obstacle itself first), the others the path's."""
    cfg = MPCConfig(horizon=2)
    kin = robot.kinematics(start_q)
    o0 = kin.ee_pos_W + np.array([0.03, 0.0, 0.0])  # the end effector inside the margin, the other points not
    velocity = np.array([-0.15, 0.0, 0.0])
    centres = (o0 + cfg.ts_s * np.outer(np.arange(3), velocity))[None]
    r_safe = np.array([0.05])
    u_ref = rng.uniform(-0.3, 0.3, size=(2, 6))
    sphere = cbf_rows(cfg, kin, u_ref, centres, r_safe)
    path = cbf_rows(cfg, kin, u_ref, centres, r_safe, 3.0 * velocity[None])
    inside = np.linalg.norm(kin.points_W - o0, axis=1) < r_safe[0]
    assert inside[0] and not inside.all()
    rows_inside = np.repeat(inside, cfg.horizon)
    np.testing.assert_array_equal(path[0][rows_inside], sphere[0][rows_inside])
    np.testing.assert_array_equal(path[2].reshape(-1)[rows_inside], sphere[2].reshape(-1)[rows_inside])
    np.testing.assert_array_equal(path[3][0, inside], sphere[3][0, inside])
    outside_H, sphere_H = path[3][0, ~inside], sphere[3][0, ~inside]
    assert np.all(outside_H <= sphere_H) and np.any(outside_H < sphere_H - 0.01)  # the path ahead is nearer


def test_the_lookahead_is_checked_and_off_by_default():
    assert MPCConfig().obstacle_lookahead_s == 0.0
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ConfigError, match="obstacle_lookahead_s"):
            MPCConfig(obstacle_lookahead_s=bad)


@pytest.mark.parametrize("case", ["joint-box-corner-1", "joint-box-corner-2", "joint-box-corner-3"])
def test_the_lookahead_steps_out_of_the_path_instead_of_back_into_a_joint_box_corner(case):
    """tests/cases/joint-box-corner-*.toml (FASM N = 5, the safety options; docs/SAFETY.md): with the sphere alone the
    arm backs away in front of an obstacle until shoulder and elbow sit on their bounds, where the obstacle catches
    the upper arm; keeping 3 s of its path clear, the arm moves out of the way and no point is touched."""
    _, scenario, path = run_case(case)
    assert scenario.cell.controller.obstacle_lookahead_s == 3.0
    assert run_case(case, "controller.obstacle_lookahead_s=0.0")[2].collided_points
    assert not path.collided_points and path.min_h_fine_m > 0.005


def test_the_joints_stay_inside_the_box_where_the_plant_carries_them_past_the_qps_stop(monkeypatch):
    """tests/cases/joint-box-carried-past.toml (the recommended configuration, body model): the plant's lag and
    speedj's cap carry wrist_3 past the bound where the QP stops it; the rows' margin keeps it inside."""
    import fasm.controller.limits as limits

    _, _, kept = run_case("joint-box-carried-past")
    assert not kept.joint_limits_violated
    monkeypatch.setattr(limits, "JOINT_BOX_MARGIN_RAD", 0.0)
    assert run_case("joint-box-carried-past")[2].joint_limits_violated  # without it the joint leaves the box


def test_the_soft_rows_give_each_barrier_row_the_slack_of_its_kind(robot, start_q, reference):
    """With the look-ahead, a point outside the sphere's margin has rows of the obstacle's path, and one inside it the
    sphere's: in the soft QP the first take the cheap slack, the others the dear one."""
    from fasm.controller.fallbacks import (PATH_SLACK_PRICE, SOFT_PATH_SLACK_WEIGHT, SOFT_SPHERE_SLACK_WEIGHT,
                                           SPHERE_SLACK_PRICE)

    config = dataclasses.replace(MPCConfig(), max_obstacles=1, horizon=2, fallback="soft-barriers",
                                 obstacle_lookahead_s=3.0)
    controller = FasmController(config, robot)
    ee = robot.kinematics(start_q).ee_pos_W
    # the end effector inside the sphere's margin, the obstacle moving along the arm so that points are in its path
    obstacle = estimate(ee + np.array([0.0, 0.0, 0.05]), 0.05, velocity=(0.0, 0.0, -0.3))
    qp, H_now = controller.build(start_q, robot.kinematics(start_q), reference, [obstacle], 0.0)
    s, rows, N = controller.layout.slack0, controller.layout.n_cbf_rows, config.horizon
    assert qp.g[s] == SPHERE_SLACK_PRICE > qp.g[s + 1] == PATH_SLACK_PRICE
    assert qp.H[s, s] == SOFT_SPHERE_SLACK_WEIGHT > qp.H[s + 1, s + 1] == SOFT_PATH_SLACK_WEIGHT
    path = qp.C[:rows, s + 1].reshape(-1, N)  # (pair, stage)
    np.testing.assert_array_equal(qp.C[:rows, s] + qp.C[:rows, s + 1], 1.0)  # every barrier row takes one slack
    assert path[0].tolist() == [0.0, 0.0]  # the end effector, inside the sphere's margin: the sphere's rows
    assert np.any(path[1:] == 1.0)  # points outside it: the path's rows
    assert np.all(qp.C[rows:, s:] == 0.0)  # the joint box and the other rows stay hard
    assert (qp.l_box[s:] == 0.0).all()


def test_a_controller_refuses_a_plant_acceleration_it_was_not_given(robot):
    with pytest.raises(ConfigError, match="controller_settings"):
        FasmController(MPCConfig(accel_limit_from_plant=True), robot)


@pytest.mark.parametrize("case", ["fallback-keeps-the-sphere-n5", "fallback-keeps-the-sphere-n1"])
def test_the_fallback_keeps_the_sphere_before_the_path(case):
    """Escapable runs up to 0.15 m/s that collided with one slack for every barrier row, the obstacle 2.6 cm (N = 5)
    and 2.3 mm (N = 1) inside a point, and do not without the look-ahead (docs/SAFETY.md, "The fallback's two
    slacks"). With the path's rows on a cheaper slack neither collides."""
    _, scenario, trace = run_case(case)
    assert scenario.cell.controller.obstacle_lookahead_s > 0 and max(o.velocity_m_s[0] ** 2 + o.velocity_m_s[1] ** 2
                                                                 + o.velocity_m_s[2] ** 2 for o in scenario.obstacles) <= 0.15 ** 2
    assert not trace.collided_points and np.any(trace.braking)  # the fallback moved the arm
