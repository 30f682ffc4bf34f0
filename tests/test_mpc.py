"""The FASM controller (services/controller/, through fasm.controller.mpc): cost and barrier rows, closed loop, limits, braking."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fasm.controller.mpc import FasmController, Reference, braking_command, cbf_rows, joint_box_step, stage_weights, tracking_cost
from fasm.controller.limits import JOINT_BOX_MARGIN_RAD
from fasm.controller.linearisation import Linearisation
from fasm.controller_config import MPCConfig
from fasm.errors import ConfigError
from fasm.obstacle import ObstacleEstimate, predict_positions
from fasm.gpio_bound import GpioGains, gpio_bound
from fasm.rotations import rotation_angle_between, same_hemisphere

TS = 0.04
U_MAX = 0.6
R_D = gpio_bound(GpioGains()).r_d_m
SMALL_RADIUS = 0.0866


def static_estimate(centre: np.ndarray, radius: float = SMALL_RADIUS, velocity=(0.0, 0.0, 0.0), t_s: float = 0.0) -> ObstacleEstimate:
    D = np.vstack([np.asarray(centre, dtype=float), np.asarray(velocity, dtype=float), np.zeros(3)])
    return ObstacleEstimate(0, t_s, D, TS, radius, R_D)


@pytest.fixture
def config(exp1_scenario) -> MPCConfig:
    return exp1_scenario.cell.controller


@pytest.fixture
def reference_b(exp1_scenario) -> Reference:
    position, quat = exp1_scenario.task.target_at(0.0)
    return Reference(position, quat)


def closed_loop(controller: FasmController, q0: np.ndarray, reference: Reference, obstacles, steps: int):
    """Ideal plant theta_{k+1} = theta_k + ts u_k; returns (q_final, commands, diagnostics)."""
    q = np.array(q0, dtype=float)
    commands, diags = [], []
    for k in range(steps):
        step = controller.step(q, reference, obstacles, k * TS)
        commands.append(step.u_rad_s)
        diags.append(step.diagnostics)
        q = q + TS * step.u_rad_s
    return q, np.array(commands), diags


# ---- configuration ----


def test_defaults_are_the_papers():
    c = MPCConfig()
    assert (c.kind, c.horizon, c.ts_s, c.Q, c.R, c.u_max_rad_s) == ("fasm", 1, 0.04, 2000.0, 50.0, 0.6)
    assert c.joint_max_rad[5] == 0.0 and c.joint_min_rad[4] == -2.0  # docs/DECISIONS.md, "The joint box and the world frame"
    assert c.p_j_effective == c.p_gamma


def test_unknown_kind_names_the_options():
    with pytest.raises(ConfigError, match=r"'bogus' is unknown; choose one of fasm, mpc-dc, cbf-fixed"):
        MPCConfig(kind="bogus")


@pytest.mark.parametrize("horizon", [0, 51, 1.5])
def test_bad_horizon_names_the_range(horizon):
    with pytest.raises(ConfigError, match=rf"horizon={horizon!r}: expected a whole number of steps from 1 to 50"):
        MPCConfig(horizon=horizon)


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"u_max_rad_s": 0.0}, "u_max_rad_s=0.0"),
        ({"gamma_fixed": 1.5}, "gamma_fixed=1.5"),
        ({"joint_min_rad": (0.0,) * 6, "joint_max_rad": (0.0,) * 6}, "every minimum must be below its maximum"),
        ({"accel_limit_rad_s2": -1.0}, "accel_limit_rad_s2=-1.0"),
    ],
)
def test_bad_values_are_refused(changes, match):
    with pytest.raises(ConfigError, match=match):
        MPCConfig(**changes)


# ---- QP building blocks ----


def test_tracking_cost_is_the_expanded_quadratic(robot, start_q, reference_b, rng):
    """The u-block of build(): sum_i Q ||e + ts J_ee (u_0 + ... + u_i)||^2 + R ||u_i||^2 = 1/2 u^T H u + g^T u + const,
    with e = (x_e - s, q_e - s_q) (7,)."""
    N = 3
    cfg = MPCConfig(horizon=N)
    controller = FasmController(cfg, robot)
    kin = robot.kinematics(start_q)
    qp, _ = controller.build(start_q, kin, reference_b, [], 0.0)
    n_u = 6 * N
    H, g = qp.H[:n_u, :n_u], qp.g[:n_u]
    np.testing.assert_allclose(H, H.T, atol=1e-9)
    e = np.concatenate([kin.ee_pos_W - reference_b.position_W, kin.ee_quat_wxyz - reference_b.quat_wxyz])
    const = N * cfg.Q * e @ e
    for _ in range(5):
        u = rng.normal(size=(N, 6))
        cum = np.cumsum(u, axis=0)
        direct = sum(cfg.Q * np.sum((e + TS * kin.J_ee @ cum[i]) ** 2) + cfg.R * np.sum(u[i] ** 2) for i in range(N))
        z = u.reshape(-1)
        assert 0.5 * z @ H @ z + g @ z + const == pytest.approx(direct, rel=1e-10)


def test_decay_rates_are_penalised_by_p_gamma_and_p_j(robot, start_q, reference_b):
    """sum_i P gamma^2 over N stages: Hessian diagonal 2 N P_gamma for the end effector, 2 N P_j for the others."""
    N = 2
    cfg = MPCConfig(horizon=N, p_gamma=150.0, p_j=400.0)
    qp, _ = FasmController(cfg, robot).build(start_q, robot.kinematics(start_q), reference_b, [], 0.0)
    gamma_block = qp.H[6 * N :, 6 * N :]
    np.testing.assert_allclose(np.diag(gamma_block), [2 * N * 150.0] + [2 * N * 400.0] * (robot.n_points - 1))
    np.testing.assert_array_equal(gamma_block - np.diag(np.diag(gamma_block)), 0.0)
    np.testing.assert_array_equal(qp.H[: 6 * N, 6 * N :], 0.0)


def test_cbf_rows_for_one_stage_are_the_tangent_of_the_flexible_cbfsc(robot, start_q, rng):
    """Row: C_u u + H_0 gamma >= lower  <=>  n^T (x_0 + ts J u - o_1) - r_safe >= (1 - gamma) H(x_0, o_0),
    with n the unit normal at the reference; a lower bound of H(x_1, o_1) that touches it at u = u_reference."""
    cfg = MPCConfig(horizon=1)
    kin = robot.kinematics(start_q)
    P = robot.n_points
    o0 = kin.ee_pos_W + np.array([0.05, -0.25, 0.02])
    o1 = o0 + np.array([0.0, 0.006, 0.0])
    centres = np.stack([o0, o1])[None]
    r_safe = np.array([0.001 + SMALL_RADIUS + R_D])
    u_ref = rng.uniform(-0.5, 0.5, size=(1, 6))
    C_u, c_gamma, lower, H_now = cbf_rows(cfg, kin, u_ref, centres, r_safe)
    assert C_u.shape == (P, 6) and c_gamma.shape == (1, P, 1) and lower.shape == (1, P, 1) and H_now.shape == (1, P)
    H0 = np.linalg.norm(kin.points_W - o0, axis=1) - r_safe[0]
    np.testing.assert_allclose(H_now[0], H0, atol=1e-12)
    np.testing.assert_allclose(c_gamma[0, :, 0], H0, atol=1e-12)
    for trial in range(6):
        u = u_ref[0] if trial == 0 else rng.uniform(-0.6, 0.6, size=6)
        gamma = rng.uniform(0.0, 1.0, size=P)
        x1 = kin.points_W + TS * np.einsum("pkj,j->pk", kin.J_points, u)
        H1 = np.linalg.norm(x1 - o1, axis=1) - r_safe[0]
        row_slack = C_u @ u + c_gamma[0, :, 0] * gamma - lower[0, :, 0]
        exact_slack = H1 - (1 - gamma) * H0
        assert np.all(row_slack <= exact_slack + 1e-12)  # conservative
        if trial == 0:
            np.testing.assert_allclose(row_slack, exact_slack, atol=1e-12)


def test_cbf_rows_over_a_horizon_use_the_reference_prediction(robot, start_q, rng):
    N = 3
    cfg = MPCConfig(horizon=N)
    kin = robot.kinematics(start_q)
    P = robot.n_points
    centres = (kin.ee_pos_W + np.array([0.0, -0.3, 0.0]) + np.outer(np.arange(N + 1), [0.0, 0.005, 0.0]))[None]
    r_safe = np.array([0.1])
    u_ref = rng.uniform(-0.5, 0.5, size=(N, 6))
    C_u, c_gamma, lower, _ = cbf_rows(cfg, kin, u_ref, centres, r_safe)
    cum_ref = np.vstack([np.zeros(6), np.cumsum(u_ref, axis=0)])
    x_ref = kin.points_W[:, None] + TS * np.einsum("pkj,ij->pik", kin.J_points, cum_ref)
    u = rng.uniform(-0.6, 0.6, size=(N, 6))
    cum = np.cumsum(u, axis=0)
    gamma = rng.uniform(0, 1, size=P)
    for p in range(P):
        for i in range(N):
            H_i = np.linalg.norm(x_ref[p, i] - centres[0, i]) - r_safe[0]
            n = (x_ref[p, i + 1] - centres[0, i + 1]) / np.linalg.norm(x_ref[p, i + 1] - centres[0, i + 1])
            x_next = kin.points_W[p] + TS * kin.J_points[p] @ cum[i]
            expected = n @ (x_next - centres[0, i + 1]) - r_safe[0] - (1 - gamma[p]) * H_i
            row = p * N + i
            got = C_u[row] @ u.reshape(-1) + c_gamma[0, p, i] * gamma[p] - lower[0, p, i]
            assert got == pytest.approx(expected, abs=1e-12)


def test_barrier_sign_far_from_and_inside_an_obstacle(robot, config, start_q, reference_b):
    controller = FasmController(config, robot)
    kin = robot.kinematics(start_q)
    r_safe = config.d_min_m + SMALL_RADIUS + R_D
    far = static_estimate([2.0, -2.0, 2.0])
    _, H_far = controller.build(start_q, kin, reference_b, [far], 0.0)
    assert np.all(H_far > 0)
    np.testing.assert_allclose(H_far[0], np.linalg.norm(kin.points_W - far.position_W, axis=1) - r_safe, atol=1e-12)
    inside = static_estimate(kin.ee_pos_W + np.array([0.0, 0.0, 0.5 * r_safe]))
    _, H_in = controller.build(start_q, kin, reference_b, [inside], 0.0)
    assert H_in[0, 0] == pytest.approx(-0.5 * r_safe)
    assert H_in[0, 0] < 0
    _, H_none = controller.build(start_q, kin, reference_b, [], 0.0)
    assert np.all(np.isinf(H_none))  # empty slot


@pytest.mark.parametrize("lookahead_s", [0.0, 3.0])
def test_build_places_the_rows_in_the_qp_layout_and_clears_slots_that_empty(robot, start_q, reference_b, rng, lookahead_s):
    """build() writes into QP arrays it keeps: the result must be the pieces (tracking_cost, cbf_rows,
    joint_box_step) at their places, whatever the previous builds left there; with a look-ahead, cbf_rows along
    each obstacle's estimated velocity."""
    N, M = 3, 2
    cfg = MPCConfig(horizon=N, max_obstacles=M, accel_limit_rad_s2=4.0, obstacle_lookahead_s=lookahead_s)
    controller = FasmController(cfg, robot)
    kin = robot.kinematics(start_q)
    P, n_u = robot.n_points, 6 * N
    controller.memory = Linearisation(rng.uniform(-0.3, 0.3, size=(N, 6)), rng.uniform(-0.3, 0.3, size=6))
    a = static_estimate(kin.ee_pos_W + [0.0, -0.3, 0.05], velocity=(0.0, 0.1, 0.0))
    b = static_estimate(kin.points_W[3] + [0.2, 0.1, 0.0], velocity=(-0.05, 0.0, 0.0))

    quat = same_hemisphere(kin.ee_quat_wxyz, reference_b.quat_wxyz)
    J_ee = kin.J_ee if quat is kin.ee_quat_wxyz else np.vstack([kin.J_ee[:3], -kin.J_ee[3:]])
    e = np.concatenate([kin.ee_pos_W - reference_b.position_W, quat - reference_b.quat_wxyz])
    H_uu, g_u = tracking_cost(cfg, stage_weights(N), J_ee, e)

    def expected(obstacles):
        rows = P * N * len(obstacles)
        C = np.zeros((controller.layout.m, controller.layout.n))
        lower = np.full(controller.layout.m, -np.inf)
        if obstacles:
            times = 0.0 + TS * np.arange(N + 1)
            centres = np.stack([predict_positions(o, times) for o in obstacles])
            r_safe = np.array([cfg.d_min_m + o.radius_m + o.r_d_m for o in obstacles])
            sweep = lookahead_s * np.array([o.velocity_W for o in obstacles])
            C_u, c_gamma, low, _ = cbf_rows(cfg, kin, controller.memory.u_reference, centres, r_safe, sweep)
            C[:rows, :n_u] = C_u
            C[np.arange(rows), n_u + np.arange(rows) // N] = c_gamma.reshape(-1)
            lower[:rows] = low.reshape(-1)
        return H_uu, g_u, C[:rows], lower[:rows]

    for obstacles in ([a, b], [a], [], [b, a], [b]):
        qp, _ = controller.build(start_q, kin, reference_b, obstacles, 0.0)
        H_uu, g_u, C_rows, low_rows = expected(obstacles)
        rows = len(C_rows)
        np.testing.assert_allclose(qp.H[:n_u, :n_u], H_uu, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(qp.g[:n_u], g_u, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(qp.C[:rows], C_rows, atol=1e-12)
        np.testing.assert_allclose(qp.l[:rows], low_rows, atol=1e-12)
        cbf_end = controller.layout.n_cbf_rows
        assert np.all(qp.C[rows:cbf_end] == 0.0) and np.all(qp.l[rows:cbf_end] == -np.inf)  # empty slots bind nothing
        box_lo, box_hi = joint_box_step(np.array(cfg.joint_min_rad) + JOINT_BOX_MARGIN_RAD,
                                        np.array(cfg.joint_max_rad) - JOINT_BOX_MARGIN_RAD, start_q)
        np.testing.assert_array_equal(qp.l[cbf_end : cbf_end + n_u], np.tile(box_lo, N))
        np.testing.assert_array_equal(qp.u[cbf_end : cbf_end + n_u], np.tile(box_hi, N))
        step = cfg.accel_limit_rad_s2 * TS
        accel = slice(cbf_end + n_u, cbf_end + n_u + 6)
        np.testing.assert_allclose(qp.l[accel], controller.u_prev - step)
        np.testing.assert_allclose(qp.u[accel], controller.u_prev + step)
        assert np.all(qp.l[cbf_end + n_u + 6 :] == -step)


def test_build_refuses_more_obstacles_than_slots(robot, config, start_q, reference_b):
    controller = FasmController(config, robot)
    obstacles = [static_estimate([2.0, 2.0, 2.0]), static_estimate([-2.0, 2.0, 2.0])]
    with pytest.raises(ConfigError, match="2 obstacles given to a controller built for at most 1"):
        controller.build(start_q, robot.kinematics(start_q), reference_b, obstacles, 0.0)


def test_joint_box_bounds_only_forbid_moving_further_out():
    cfg = MPCConfig(horizon=2)
    q = np.array([0.0, -2.6, 1.0, 0.0, 0.0, 0.1])  # shoulder_lift below -2.5, wrist_3 above 0
    lo, hi = joint_box_step(np.array(cfg.joint_min_rad), np.array(cfg.joint_max_rad), q)
    np.testing.assert_allclose(lo, [-2.5, 0.0, -3.5, -2.5, -2.0, -2.1])
    np.testing.assert_allclose(hi, [2.5, 5.1, 1.5, 2.5, 2.0, 0.0])


def test_braking_command_without_and_with_an_acceleration_limit():
    u_prev = np.array([0.5, -0.5, 0.1, -0.1, 0.0, 0.3])
    np.testing.assert_array_equal(braking_command(MPCConfig(), u_prev), np.zeros(6))
    limited = braking_command(MPCConfig(accel_limit_rad_s2=4.0), u_prev)  # 0.16 rad/s per step
    np.testing.assert_allclose(limited, [0.34, -0.34, 0.0, 0.0, 0.0, 0.14], atol=1e-12)


# ---- closed loop and steps ----


def test_without_obstacles_the_end_effector_converges_to_the_reference(robot, config, start_q, reference_b):
    controller = FasmController(config, robot)
    e0 = np.linalg.norm(robot.kinematics(start_q).ee_pos_W - reference_b.position_W)
    q, commands, diags = closed_loop(controller, start_q, reference_b, [], 300)
    kin = robot.kinematics(q)
    assert np.linalg.norm(kin.ee_pos_W - reference_b.position_W) < 0.2 * e0
    assert all(d.qp_found and not d.braking for d in diags)
    assert np.max(np.abs(commands)) <= U_MAX
    assert np.max(np.abs(commands)) == pytest.approx(U_MAX)  # the limit is reached: the test exercises it


def test_commands_respect_the_velocity_limit_with_an_obstacle(robot, config, start_q, reference_b):
    controller = FasmController(config, robot)
    # the paper's fast small obstacle, ideally estimated
    obstacle = static_estimate([0.60, -0.40, 0.16], velocity=(0.0, 0.145, 0.0))
    q = np.array(start_q)
    for k in range(150):
        t = k * TS
        est = static_estimate(obstacle.position_W + t * obstacle.velocity_W, velocity=obstacle.velocity_W, t_s=t)
        step = controller.step(q, reference_b, [est], t)
        assert np.all(np.abs(step.u_rad_s) <= U_MAX)
        assert np.all(np.isfinite(step.u_rad_s))
        q = q + TS * step.u_rad_s


def test_infeasible_step_brakes_to_zero(robot, config, start_q, reference_b):
    # Inside a 5 m sphere the distance constraint H(x_1) >= 0 cannot be met in one step of 0.6 rad/s.
    # (FASM's own rows stay feasible there: a tiny gamma only asks H not to fall.)
    controller = FasmController(dataclasses.replace(config, kind="mpc-dc"), robot)
    controller.reset(np.full(6, 0.3))
    engulfing = static_estimate(robot.kinematics(start_q).ee_pos_W, radius=5.0)
    step = controller.step(start_q, reference_b, [engulfing], 0.0)
    d = step.diagnostics
    assert d.braking and not d.qp_found
    assert np.all(d.H_m < 0)
    assert np.all(np.isnan(d.gamma))
    np.testing.assert_array_equal(step.u_rad_s, np.zeros(6))
    np.testing.assert_array_equal(controller.u_prev, np.zeros(6))


def test_infeasible_step_with_acceleration_limit_slows_down_at_most_that_fast(robot, config, start_q, reference_b):
    accel = 4.0
    controller = FasmController(dataclasses.replace(config, kind="mpc-dc", accel_limit_rad_s2=accel), robot)
    u_prev = np.array([0.5, -0.5, 0.1, -0.1, 0.0, 0.3])
    controller.reset(u_prev)
    engulfing = static_estimate(robot.kinematics(start_q).ee_pos_W, radius=5.0)
    step = controller.step(start_q, reference_b, [engulfing], 0.0)
    u = step.u_rad_s
    assert step.diagnostics.braking
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= U_MAX)
    assert np.all(np.abs(u - u_prev) <= accel * TS + 1e-12)
    assert np.all(np.abs(u) <= np.abs(u_prev))
    assert np.all(u * u_prev >= 0)  # towards zero, never past it
    np.testing.assert_allclose(u, np.sign(u_prev) * np.maximum(np.abs(u_prev) - accel * TS, 0.0), atol=1e-12)


def test_a_nan_estimate_brakes_and_the_next_step_recovers(robot, config, start_q, reference_b):
    controller = FasmController(config, robot)
    bad = ObstacleEstimate(0, 0.0, np.array([[np.nan, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), TS, SMALL_RADIUS, R_D)
    step = controller.step(start_q, reference_b, [bad], 0.0)
    assert step.diagnostics.braking
    np.testing.assert_array_equal(step.u_rad_s, np.zeros(6))
    recovered = controller.step(start_q, reference_b, [], TS)
    assert recovered.diagnostics.qp_found and np.any(recovered.u_rad_s != 0)


def test_acceleration_limit_holds_on_solved_steps(robot, config, start_q, reference_b):
    accel = 2.0
    controller = FasmController(dataclasses.replace(config, accel_limit_rad_s2=accel), robot)
    _, commands, diags = closed_loop(controller, start_q, reference_b, [], 40)
    assert all(d.qp_found for d in diags)
    steps = np.diff(np.vstack([np.zeros(6), commands]), axis=0)
    assert np.max(np.abs(steps)) <= accel * TS + 1e-12


def near_obstacle(robot, start_q) -> ObstacleEstimate:
    """A small obstacle 20 cm beside the end effector, moving towards it."""
    kin = robot.kinematics(start_q)
    return static_estimate(kin.ee_pos_W + np.array([0.0, -0.25, 0.0]), velocity=(0.0, 0.1, 0.0))


@pytest.mark.parametrize("kind, expected", [("mpc-dc", 1.0), ("cbf-fixed", 0.2)])
def test_baselines_keep_their_decay_rate(robot, config, start_q, reference_b, kind, expected):
    controller = FasmController(dataclasses.replace(config, kind=kind, gamma_fixed=0.2), robot)
    assert controller.gamma_bounds() == (expected, expected)
    obstacle = near_obstacle(robot, start_q)
    step = controller.step(start_q, reference_b, [obstacle], 0.0)
    assert step.diagnostics.qp_found
    np.testing.assert_allclose(step.diagnostics.gamma, expected, atol=1e-6)


def test_fasm_decay_rates_are_decision_variables_within_bounds(robot, config, start_q, reference_b):
    controller = FasmController(config, robot)
    assert controller.gamma_bounds() == (config.gamma_min, 1.0)
    step = controller.step(start_q, reference_b, [near_obstacle(robot, start_q)], 0.0)
    gamma = step.diagnostics.gamma
    assert step.diagnostics.qp_found
    tol = config.solver.feasibility_tol
    assert np.all(gamma >= config.gamma_min - tol) and np.all(gamma <= 1.0 + tol)
    assert np.ptp(gamma) > 1e-3  # chosen per point, not one fixed value


def test_a_joint_outside_its_bound_stays_feasible_and_does_not_move_further_out(robot, config, start_q):
    q = np.array(start_q)
    q[5] = 0.1  # wrist_3 above its maximum 0
    q_target = q.copy()
    q_target[5] = 0.6  # a reference that pulls wrist_3 further out
    kin_target = robot.kinematics(q_target)
    reference = Reference(kin_target.ee_pos_W, kin_target.ee_quat_wxyz)
    free = FasmController(dataclasses.replace(config, joint_max_rad=(2.5,) * 6), robot)
    assert free.step(q, reference, [], 0.0).u_rad_s[5] > 0.1  # without the bound it would move out
    controller = FasmController(config, robot)
    tol = config.solver.feasibility_tol
    for k in range(10):
        step = controller.step(q, reference, [], k * TS)
        assert step.diagnostics.qp_found and not step.diagnostics.braking
        assert TS * step.u_rad_s[5] <= tol
        q = q + TS * step.u_rad_s
    assert q[5] <= 0.1 + 2 * tol


def test_reference_quaternion_sign_does_not_change_the_command(robot, config, start_q, reference_b):
    """docs/DECISIONS.md, "The quaternion's sign": s and -s are the same orientation."""
    flipped = Reference(reference_b.position_W, -reference_b.quat_wxyz)
    a, b = FasmController(config, robot), FasmController(config, robot)
    q_a = np.array(start_q)
    q_b = np.array(start_q)
    for k in range(5):
        u_a = a.step(q_a, reference_b, [], k * TS).u_rad_s
        u_b = b.step(q_b, flipped, [], k * TS).u_rad_s
        np.testing.assert_allclose(u_a, u_b, atol=1e-9)
        q_a, q_b = q_a + TS * u_a, q_b + TS * u_b


def test_orientation_converges_with_a_flipped_reference(robot, config, start_q):
    """Rotate wrist_3 by 0.3 rad and track the start pose given as -q: the same run as with +q, and it converges."""
    kin0 = robot.kinematics(start_q)
    q_start = np.array(start_q)
    q_start[5] -= 0.3
    finals = []
    for sign in (1.0, -1.0):
        controller = FasmController(config, robot)
        q, _, diags = closed_loop(controller, q_start, Reference(kin0.ee_pos_W, sign * kin0.ee_quat_wxyz), [], 300)
        assert all(d.qp_found for d in diags)
        finals.append(q)
    np.testing.assert_allclose(finals[0], finals[1], atol=1e-8)
    angle0 = rotation_angle_between(robot.kinematics(q_start).ee_quat_wxyz, kin0.ee_quat_wxyz)
    assert angle0 == pytest.approx(0.3, abs=1e-6)
    assert rotation_angle_between(robot.kinematics(finals[1]).ee_quat_wxyz, kin0.ee_quat_wxyz) < 0.2 * angle0


def test_horizon_five_also_converges(robot, config, start_q, reference_b):
    controller = FasmController(dataclasses.replace(config, horizon=5), robot)
    e0 = np.linalg.norm(robot.kinematics(start_q).ee_pos_W - reference_b.position_W)
    q, commands, diags = closed_loop(controller, start_q, reference_b, [], 300)
    assert all(d.qp_found for d in diags)
    assert np.linalg.norm(robot.kinematics(q).ee_pos_W - reference_b.position_W) < 0.2 * e0
    assert np.max(np.abs(commands)) <= U_MAX


def test_two_obstacle_slots_and_none(robot, config, start_q, reference_b):
    kin = robot.kinematics(start_q)
    two = FasmController(dataclasses.replace(config, max_obstacles=2), robot)
    near = static_estimate(kin.ee_pos_W + np.array([0.0, -0.25, 0.0]))
    above = static_estimate(kin.ee_pos_W + np.array([0.0, 0.0, 0.3]))
    step = two.step(start_q, reference_b, [near, above], 0.0)
    r_safe = config.d_min_m + SMALL_RADIUS + R_D
    assert step.diagnostics.qp_found and step.diagnostics.n_obstacles == 2
    for slot, est in enumerate((near, above)):
        np.testing.assert_allclose(step.diagnostics.H_m[slot], np.linalg.norm(kin.points_W - est.position_W, axis=1) - r_safe)
    one = two.step(start_q, reference_b, [near], TS)  # an empty slot stays +inf and costs nothing
    assert one.diagnostics.qp_found and np.all(np.isinf(one.diagnostics.H_m[1]))
    none = FasmController(dataclasses.replace(config, max_obstacles=0), robot)
    step0 = none.step(start_q, reference_b, [], 0.0)
    assert step0.diagnostics.qp_found and step0.diagnostics.gamma.shape == (0, robot.n_points)
