"""The nonlinear reference controller (services/controller/nmpc.py) and its comparison runs (services/sim/reference.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest


from fasm.controller.mpc import FasmController, Reference, braking_command
from fasm.controller_config import MPCConfig
from fasm.evaluation.nmpc import IpoptSettings, NonlinearReference, forward_kinematics_function
from fasm.errors import ConfigError
from fasm.obstacle import ObstacleEstimate
from fasm.gpio_bound import GpioGains, gpio_bound
from fasm.robot import CriticalPoint, DEFAULT_CRITICAL_POINTS, ur5
from fasm.scenario import load_scenario
from fasm.evaluation.experiment import simulate
from fasm.evaluation.reference import compare_with_reference, format_comparison, shortened
from fasm.status import StepStatus

TS = 0.04
U_MAX = 0.6
R_D = gpio_bound(GpioGains()).r_d_m
SMALL_RADIUS = 0.0866


def estimate(centre, radius: float = SMALL_RADIUS, velocity=(0.0, 0.0, 0.0), t_s: float = 0.0) -> ObstacleEstimate:
    D = np.vstack([np.asarray(centre, dtype=float), np.asarray(velocity, dtype=float), np.zeros(3)])
    return ObstacleEstimate(0, t_s, D, TS, radius, R_D)


@pytest.fixture
def config(exp1_scenario) -> MPCConfig:
    return dataclasses.replace(exp1_scenario.cell.controller, max_obstacles=1)


def exact_cost(robot, config: MPCConfig, q: np.ndarray, u_plan: np.ndarray, reference: Reference) -> float:
    """sum_i Q ||x_e(theta_{i+1}) - s||^2 + R ||u_i||^2 on pinocchio's kinematics (no obstacle: no gamma term)."""
    cost = 0.0
    theta = np.array(q, dtype=float)
    for u in u_plan:
        theta = theta + config.ts_s * u
        kin = robot.kinematics(theta)
        quat = kin.ee_quat_wxyz if np.dot(kin.ee_quat_wxyz, reference.quat_wxyz) >= 0 else -kin.ee_quat_wxyz
        e = np.concatenate([kin.ee_pos_W - reference.position_W, quat - reference.quat_wxyz])
        cost += config.Q * e @ e + config.R * u @ u
    return cost


# ---- symbolic kinematics ----


@pytest.mark.parametrize(
    "points",
    [DEFAULT_CRITICAL_POINTS, (CriticalPoint("forearm_link", (0.05, -0.02, 0.3)), CriticalPoint("wrist_3_link", (0.01, 0.02, -0.03)))],
    ids=["default-points", "offset-points"],
)
def test_symbolic_forward_kinematics_equals_pinocchio(points, rng):
    robot = ur5(points)
    fk = forward_kinematics_function(robot)
    for q in rng.uniform(-np.pi, np.pi, size=(50, 6)):
        points_W, quat = (v.full() for v in fk(q))
        kin = robot.kinematics(q)
        np.testing.assert_allclose(points_W.T, robot.point_positions(q), atol=1e-9, rtol=0)
        np.testing.assert_allclose(points_W.T, kin.points_W, atol=1e-9, rtol=0)
        quat = quat.reshape(4)
        sign = np.sign(np.dot(quat, kin.ee_quat_wxyz))  # one rotation, either sign (docs/DECISIONS.md, "The quaternion's sign")
        np.testing.assert_allclose(sign * quat, kin.ee_quat_wxyz, atol=1e-9, rtol=0)


# ---- one step against the QP ----


@pytest.mark.parametrize("horizon", [1, 5])
def test_one_step_without_obstacles_is_close_to_the_qp(robot, config, start_q, rng, horizon):
    # Both solve min sum Q||x_e - s||^2 + R||u||^2 from the same q; the QP predicts x_e(theta_k + ts S_i u) to first
    # order (frozen Jacobian, quaternion not renormalised), the NLP exactly. Over a 2 cm / 0.02 rad step the
    # neglected second-order terms are ~1e-4 of the motion (measured: 0.02 % at N = 1, 0.2 % at N = 5, where the
    # predicted displacement is five times longer); solver tolerances (ProxQP eps 1e-5, IPOPT tol 1e-6) add less.
    cfg = dataclasses.replace(config, horizon=horizon, max_obstacles=0)
    dq = rng.normal(size=6)
    target = robot.kinematics(start_q + 0.02 * dq / np.linalg.norm(dq))
    reference = Reference(target.ee_pos_W, target.ee_quat_wxyz)
    ours = FasmController(cfg, robot).step(start_q, reference, [], 0.0)
    nonlinear = NonlinearReference(cfg, robot).step(start_q, reference, [], 0.0)
    assert nonlinear.diagnostics.qp_status == "Solve_Succeeded" and not nonlinear.diagnostics.braking
    u_qp, u_nl = ours.u_rad_s, nonlinear.u_rad_s
    assert np.linalg.norm(u_qp) > 1e-3  # the reference is far enough to move
    assert np.linalg.norm(u_nl - u_qp) <= 0.01 * np.linalg.norm(u_qp)
    assert nonlinear.diagnostics.H_m.shape == (0, robot.n_points)
    if horizon == 1:  # the plan is u_0 alone: the NLP's is the better one on the exact cost it minimises
        assert exact_cost(robot, cfg, start_q, u_nl[None], reference) <= exact_cost(robot, cfg, start_q, u_qp[None], reference) + 1e-12


def test_reference_quaternion_sign_does_not_change_the_command(robot, config, start_q, exp1_scenario):
    position, quat = exp1_scenario.task.target_at(0.0)
    controller = NonlinearReference(dataclasses.replace(config, max_obstacles=0), robot)
    plus = controller.step(start_q, Reference(position, quat), [], 0.0).u_rad_s
    controller.reset()
    minus = controller.step(start_q, Reference(position, -quat), [], 0.0).u_rad_s
    np.testing.assert_allclose(minus, plus, atol=1e-9)


# ---- limits ----


def test_commands_respect_the_velocity_limit_and_the_joint_box(robot, config, start_q, exp1_scenario):
    # Point B (far: the velocity limit binds) with the orientation of wrist_3 turned 1.5 rad further, past its
    # bound wrist_3 <= 0: the box must stop the joint there.
    cfg = dataclasses.replace(config, max_obstacles=0)
    turned = robot.kinematics(start_q + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.5]))
    reference = Reference(exp1_scenario.task.target_at(0.0)[0], turned.ee_quat_wxyz)
    controller = NonlinearReference(cfg, robot)
    lo, hi = np.array(cfg.joint_min_rad), np.array(cfg.joint_max_rad)
    q = np.array(start_q)
    commands = []
    for k in range(30):
        step = controller.step(q, reference, [], k * TS)
        assert step.diagnostics.qp_found
        commands.append(step.u_rad_s)
        q = q + TS * step.u_rad_s
        assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9), f"step {k}: q = {q}"
    commands = np.array(commands)
    assert np.all(np.isfinite(commands)) and np.max(np.abs(commands)) <= U_MAX
    assert np.max(np.abs(commands)) == pytest.approx(U_MAX)  # the velocity limit is reached
    assert q[5] == pytest.approx(hi[5], abs=1e-6)  # and wrist_3 rests on its bound


def test_acceleration_limit_holds_on_solved_steps(robot, config, start_q, exp1_scenario):
    accel = 2.0
    cfg = dataclasses.replace(config, max_obstacles=0, horizon=3, accel_limit_rad_s2=accel)
    controller = NonlinearReference(cfg, robot)
    reference = Reference(*exp1_scenario.task.target_at(0.0))
    q, commands = np.array(start_q), [np.zeros(6)]
    for k in range(20):
        step = controller.step(q, reference, [], k * TS)
        assert step.diagnostics.qp_found
        commands.append(step.u_rad_s)
        q = q + TS * step.u_rad_s
    steps = np.abs(np.diff(np.array(commands), axis=0))
    assert np.max(steps) <= accel * TS + 1e-12
    assert np.max(steps) == pytest.approx(accel * TS, rel=1e-6)  # the limit is active while accelerating


# ---- barriers ----


@pytest.mark.parametrize("horizon", [1, 4])
def test_exact_barrier_keeps_every_point_safe_while_chasing_an_unsafe_target(robot, config, start_q, horizon):
    """Ideal plant and exact estimates: the flexible CBFSC holds on the true kinematics at every step, so H (with
    r_d) never falls below 0 beyond solver tolerance (FasmController needs a 1e-3 m allowance for its
    linearisation, tests/test_forward_invariance.py)."""
    cfg = dataclasses.replace(config, horizon=horizon, p_gamma=1.0)  # small P_gamma: run up to the boundary
    r_safe = cfg.d_min_m + SMALL_RADIUS + R_D
    kin = robot.kinematics(start_q)
    outward = (kin.points_W[0] - kin.points_W[-1]) / np.linalg.norm(kin.points_W[0] - kin.points_W[-1])  # wrist_3 -> tool
    o0 = kin.ee_pos_W + (r_safe + 0.03) * outward  # 3 cm outside r_safe, on the tool axis
    velocity = -0.05 * outward  # towards the arm
    controller = NonlinearReference(cfg, robot)
    q = np.array(start_q)
    H_prev = np.linalg.norm(robot.point_positions(q) - o0, axis=1) - r_safe
    assert np.all(H_prev > 0)
    smallest = np.inf
    for k in range(50):
        t = k * TS
        o = o0 + t * velocity
        step = controller.step(q, Reference(o, kin.ee_quat_wxyz), [estimate(o, velocity=velocity, t_s=t)], t)
        d = step.diagnostics
        assert d.qp_found, f"step {k}: {d.qp_status}"
        np.testing.assert_allclose(d.H_m[0], H_prev, atol=1e-12)
        q = q + TS * step.u_rad_s
        H = np.linalg.norm(robot.point_positions(q) - (o + TS * velocity), axis=1) - r_safe
        assert np.all(H >= (1.0 - d.gamma[0]) * H_prev - 1e-7), f"step {k}: the CBFSC is broken"  # QP: -6e-6 here
        assert np.all(H >= -1e-6)
        assert np.all((d.gamma >= cfg.gamma_min) & (d.gamma <= 1.0))
        smallest = min(smallest, H.min())
        H_prev = H
    assert smallest < 0.01  # the target pulled the arm right up to r_safe: the barrier was what held it


def test_closed_loop_run_of_exp1_large_fast_keeps_h_positive(robot):
    # 3.5 s of Experiment 1 with the large fast obstacle: the plant's 80 ms delay, lag and accel limit, the GPIO.
    scenario = shortened(load_scenario("exp1-large-fast"), 3.5)
    trace = simulate(scenario, robot, controller_factory=NonlinearReference)
    assert not trace.collided and trace.min_h_fine_m > 0.0
    assert not trace.braking.any() and not trace.joint_limits_violated
    assert np.max(np.abs(trace.u_rad_s)) <= U_MAX
    # without the barrier the same controller runs through the obstacle: this run was on a collision course
    free = simulate(scenario.replace(obstacles=()), robot, controller_factory=NonlinearReference)
    obstacle = scenario.obstacles[0]
    centres = np.array([obstacle.position_at(t) for t in free.t_s])
    points = np.array([robot.point_positions(q) for q in free.q_rad])
    h_free = np.linalg.norm(points - centres[:, None], axis=-1) - obstacle.radius_m - scenario.cell.controller.d_min_m
    assert h_free.min() < -0.05


# ---- failures ----


def test_hitting_the_iteration_cap_brakes_as_the_qp_controller_does(robot, config, start_q, exp1_scenario):
    cfg = dataclasses.replace(config, accel_limit_rad_s2=4.0)
    controller = NonlinearReference(cfg, robot, IpoptSettings(max_iter=1))
    u_prev = np.array([0.5, -0.5, 0.1, -0.1, 0.0, 0.3])
    controller.reset(u_prev)
    step = controller.step(start_q, Reference(*exp1_scenario.task.target_at(0.0)), [estimate([0.6, -0.4, 0.16])], 0.0)
    d = step.diagnostics
    assert d.qp_status == "Maximum_Iterations_Exceeded"
    assert d.braking and not d.qp_found and np.all(np.isnan(d.gamma))
    np.testing.assert_allclose(step.u_rad_s, braking_command(cfg, u_prev), atol=0)
    assert np.any(step.u_rad_s != 0)  # with an acceleration limit braking is gradual
    np.testing.assert_array_equal(controller.u_prev, step.u_rad_s)


def test_an_infeasible_distance_constraint_brakes_to_zero(robot, config, start_q, exp1_scenario):
    # MPC-DC inside a 5 m sphere: H(x_1) >= 0 cannot be reached in one step of 0.6 rad/s.
    controller = NonlinearReference(dataclasses.replace(config, kind="mpc-dc"), robot)
    controller.reset(np.full(6, 0.3))
    engulfing = estimate(robot.kinematics(start_q).ee_pos_W, radius=5.0)
    step = controller.step(start_q, Reference(*exp1_scenario.task.target_at(0.0)), [engulfing], 0.0)
    d = step.diagnostics
    assert d.braking and not d.qp_found and d.status is StepStatus.NO_SOLUTION
    assert np.all(d.H_m < 0)
    np.testing.assert_array_equal(step.u_rad_s, np.zeros(6))


def test_a_nan_estimate_brakes_and_the_next_step_recovers(robot, config, start_q, exp1_scenario):
    controller = NonlinearReference(config, robot)
    reference = Reference(*exp1_scenario.task.target_at(0.0))
    bad = ObstacleEstimate(0, 0.0, np.array([[np.nan, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), TS, SMALL_RADIUS, R_D)
    step = controller.step(start_q, reference, [bad], 0.0)
    d = step.diagnostics
    assert d.braking and d.status is StepStatus.INVALID_INPUT and d.qp_status == ""
    assert d.detail == "non-finite state, reference or obstacle estimate"
    np.testing.assert_array_equal(step.u_rad_s, np.zeros(6))
    recovered = controller.step(start_q, reference, [], TS)
    assert recovered.diagnostics.qp_found and np.any(recovered.u_rad_s != 0)


# ---- slots and diagnostics ----


def test_empty_slots_are_inactive_and_diagnostics_have_the_qp_shapes(robot, config, start_q, exp1_scenario):
    cfg = dataclasses.replace(config, max_obstacles=2)
    reference = Reference(*exp1_scenario.task.target_at(0.0))
    near = estimate(robot.kinematics(start_q).ee_pos_W + np.array([0.0, -0.25, 0.0]), velocity=(0.0, 0.1, 0.0))
    controller = NonlinearReference(cfg, robot)
    d = controller.step(start_q, reference, [near], 0.0).diagnostics
    assert d.qp_status == "Solve_Succeeded" and d.n_obstacles == 1
    assert d.H_m.shape == d.gamma.shape == (2, robot.n_points)
    r_safe = cfg.d_min_m + SMALL_RADIUS + R_D
    np.testing.assert_allclose(d.H_m[0], np.linalg.norm(robot.point_positions(start_q) - near.position_W, axis=1) - r_safe, atol=1e-12)
    assert np.all(np.isinf(d.H_m[1]))
    # an unconstrained gamma costs P gamma^2 only: it rests on gamma_min, up to IPOPT's complementarity tolerance
    assert np.all((d.gamma[1] >= cfg.gamma_min) & (d.gamma[1] <= 1e-3))
    strict = NonlinearReference(cfg, robot, IpoptSettings(compl_inf_tol=1e-9)).step(start_q, reference, [near], 0.0).diagnostics
    np.testing.assert_allclose(strict.gamma[1], cfg.gamma_min, atol=1e-6)
    assert d.step_time_ms >= d.solve_time_ms > 0 and d.iterations > 0
    # one obstacle in a one-slot controller gives the same command: the empty slot changes nothing
    alone = NonlinearReference(dataclasses.replace(config, max_obstacles=1), robot).step(start_q, reference, [near], 0.0)
    np.testing.assert_allclose(controller.u_prev, alone.u_rad_s, atol=1e-6)
    with pytest.raises(ConfigError, match="3 obstacles given to a controller built for at most 2"):
        controller.step(start_q, reference, [near, near, near], 0.0)


@pytest.mark.parametrize("kind, expected", [("mpc-dc", 1.0), ("cbf-fixed", 0.2)])
def test_baselines_keep_their_fixed_decay_rate(robot, config, start_q, exp1_scenario, kind, expected):
    controller = NonlinearReference(dataclasses.replace(config, kind=kind), robot)
    d = controller.step(start_q, Reference(*exp1_scenario.task.target_at(0.0)), [estimate([0.6, -0.4, 0.16])], 0.0).diagnostics
    assert d.qp_found
    np.testing.assert_array_equal(d.gamma, np.full((1, robot.n_points), expected))


# ---- comparison runs ----


def test_shortened_cuts_the_legs_and_refuses_a_bad_duration():
    scenario = load_scenario("exp2-small-slow")  # A -> B -> A
    first = scenario.task.legs[0].duration_s
    cut = shortened(scenario, first + 1.0)
    assert cut.task.duration_s == pytest.approx(first + 1.0) and len(cut.task.legs) == 2
    assert shortened(scenario, None) is scenario
    with pytest.raises(ConfigError, match="duration_s=0"):
        shortened(scenario, 0)


def test_compare_with_reference_runs_both_controllers_on_the_same_steps():
    result = compare_with_reference(("exp1-large-fast",), (1,), duration_s=0.4)
    (run,) = result["runs"]
    assert (run["scenario"], run["horizon"], run["duration_s"]) == ("exp1-large-fast", 1, pytest.approx(0.4))
    for label in ("ours", "reference"):
        assert run[label]["steps"] == 10 and run[label]["infeasible_steps"] == 0 and not run[label]["collided"]
    assert run["step_time_ratio_median"] == pytest.approx(run["reference"]["step_time_ms_median"] / run["ours"]["step_time_ms_median"])
    # ProxQP's own share of our step, and the step a ratio of 50 would need
    ours = run["ours"]
    assert 0 < ours["library_time_ms_median"] < ours["step_time_ms_median"] and "library_time_ms_median" not in run["reference"]
    assert run["step_time_ms_for_50x"]["p99"] == pytest.approx(run["reference"]["step_time_ms_p99"] / 50)
    table = format_comparison(result).splitlines()
    assert len(table) == 4 and table[2].startswith("| exp1-large-fast | 1 | ours |") and table[3].startswith("| exp1-large-fast | 1 | reference |")


def test_compare_with_reference_on_the_hard_three_obstacle_runs():
    result = compare_with_reference((), (1, 5), duration_s=0.3, obstacles=3)
    runs = result["runs"]
    assert [r["horizon"] for r in runs] == [5, 5, 5] and [r["obstacles"] for r in runs] == [3, 3, 2]
    for run in runs:
        assert run["ours"]["steps"] == run["reference"]["steps"] > 0
        assert run["step_time_ratio_max"] == pytest.approx(run["reference"]["step_time_ms_max"] / run["ours"]["step_time_ms_max"])
    with pytest.raises(ConfigError, match="horizons 5, 10"):
        compare_with_reference((), (1,), obstacles=3)


def test_lifted_and_condensed_forms_solve_the_same_problem(robot, config, start_q, exp1_scenario):
    cfg = dataclasses.replace(config, horizon=3)
    reference = Reference(*exp1_scenario.task.target_at(0.0))
    near = [estimate(robot.kinematics(start_q).ee_pos_W + np.array([0.0, -0.22, 0.0]), velocity=(0.0, 0.1, 0.0))]
    lifted = NonlinearReference(cfg, robot, IpoptSettings(lifted=True)).step(start_q, reference, near, 0.0)
    condensed = NonlinearReference(cfg, robot, IpoptSettings(lifted=False)).step(start_q, reference, near, 0.0)
    assert lifted.diagnostics.qp_found and condensed.diagnostics.qp_found
    assert np.max(lifted.diagnostics.gamma) > 1e-3  # the barrier is active: gamma left its lower bound
    np.testing.assert_allclose(lifted.u_rad_s, condensed.u_rad_s, atol=1e-5)
    # inactive decay rates sit within IPOPT's complementarity tolerance of gamma_min, each form at its own spot
    np.testing.assert_allclose(lifted.diagnostics.gamma, condensed.diagnostics.gamma, atol=1e-4)
