"""Forward invariance of the safe set (paper, Theorem 1): start safe, chase a target inside the obstacle, stay safe.

Ideal plant theta_{k+1} = theta_k + ts u_k, exact obstacle estimates (D = [o, v, 0]) with the default observer's r_d,
so the only approximations left are the controller's: frozen Jacobians and linearised distances.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from fasm.controller.mpc import FasmController, Reference
from fasm.obstacle import ObstacleEstimate
from fasm.gpio_bound import GpioGains, gpio_bound

TS = 0.04
STEPS = 150
R_D = gpio_bound(GpioGains()).r_d_m
TOL = 1e-6
# H itself (with r_d) is kept >= 0 only for the linear prediction x + ts J u; the true forward kinematics is curved,
# so H can dip below zero by a second-order amount (~1e-4 m seen), which r_d (and d_min) absorb.
LINEARISATION_TOL_M = 1e-3

angle = st.floats(0.0, 2 * np.pi)
elevation = st.floats(-np.pi / 2, np.pi / 2)
cases = st.fixed_dictionaries(
    {
        "dq": st.lists(st.floats(-0.3, 0.3, allow_nan=False), min_size=6, max_size=6),
        "direction": st.tuples(angle, elevation),
        "gap_m": st.floats(0.005, 0.15),
        "radius_m": st.floats(0.05, 0.2),
        "moving": st.booleans(),
        "velocity": st.tuples(angle, elevation),
        "speed_m_s": st.floats(0.0, 0.05),
        # small P_gamma lets gamma grow, so the arm runs right up to the r_safe boundary: the hardest case
        "p_gamma": st.sampled_from([1.0, 20.0, 1000.0]),
    }
)


def unit_vector(azimuth: float, elevation: float) -> np.ndarray:
    return np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])


def starts_outside(ok: bool) -> None:
    """The precondition of a fixed case (hypothesis's `assume` serves the drawn ones): not an AssertionError, which
    the xfail below expects from the safety check alone."""
    if not ok:
        raise ValueError("the case must start with every barrier point outside r_safe")


def run_case(robot, config, start_q, case, horizon: int, precondition=assume) -> None:
    cfg = dataclasses.replace(config, horizon=horizon, p_gamma=case["p_gamma"])
    lo, hi = np.array(cfg.joint_min_rad), np.array(cfg.joint_max_rad)
    q = np.clip(np.asarray(start_q) + np.asarray(case["dq"]), lo, hi)
    kin = robot.kinematics(q)
    direction = unit_vector(*case["direction"])
    R_o = case["radius_m"]
    r_safe = cfg.d_min_m + R_o + R_D
    # the obstacle centre just outside r_safe of the end effector, along a random direction
    o0 = kin.ee_pos_W + (r_safe + case["gap_m"]) * direction
    velocity = case["speed_m_s"] * unit_vector(*case["velocity"]) if case["moving"] else np.zeros(3)
    H0 = np.linalg.norm(kin.points_W - o0, axis=1) - r_safe
    precondition(bool(np.all(H0 >= 0.0)))  # every barrier point starts outside r_safe

    controller = FasmController(cfg, robot)
    for k in range(STEPS):
        t = k * TS
        o = o0 + t * velocity
        estimate = ObstacleEstimate(0, t, np.vstack([o, velocity, np.zeros(3)]), TS, R_o, R_D)
        reference = Reference(o, kin.ee_quat_wxyz)  # chase the obstacle centre: an unsafe target
        step = controller.step(q, reference, [estimate], t)
        assert np.all(np.abs(step.u_rad_s) <= cfg.u_max_rad_s)
        q = q + TS * step.u_rad_s
        o_next = o0 + (t + TS) * velocity
        h_true = np.linalg.norm(robot.point_positions(q) - o_next, axis=1) - R_o - cfg.d_min_m
        assert np.all(h_true >= -TOL), f"step {k + 1}: h = {h_true.min():.6f} m at point {int(h_true.argmin())}"
        assert np.all(h_true - R_D >= -LINEARISATION_TOL_M)


# derandomize: the same 25 examples in every run, so that CI on main is reproducible; a case found by a random run
# that fails is kept below as a test of its own.
SETTINGS = settings(max_examples=25, deadline=None, database=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


@SETTINGS
@given(case=cases)
def test_fasm_horizon_1_keeps_every_barrier_point_safe_while_chasing_an_unsafe_target(robot, exp1_scenario, start_q, case):
    run_case(robot, exp1_scenario.cell.controller, start_q, case, horizon=1)


@SETTINGS
@given(case=cases)
def test_fasm_horizon_5_keeps_every_barrier_point_safe_while_chasing_an_unsafe_target(robot, exp1_scenario, start_q, case):
    run_case(robot, exp1_scenario.cell.controller, start_q, case, horizon=5)


# Found by a random run of the test above: with P_gamma = 1 the N = 5 QP fails while a 3 cm/s
# obstacle closes on the elbow; the paper's safe action, a stop, lets it take 1.2 mm beyond the margin r_d (h itself
# stays >= 0). A known limit of braking (docs/SAFETY.md, "Safety options"); strict: this fails once it is fixed.
BRAKING_LETS_THE_OBSTACLE_IN = {"dq": [0.0, 0.0, 0.25, 0.0, 0.0, 0.0], "direction": (4.0, 0.0), "gap_m": 0.125,
                                "radius_m": 0.1875, "moving": True, "velocity": (3.0, 0.0), "speed_m_s": 0.03125,
                                "p_gamma": 1.0}


@pytest.mark.xfail(strict=True, raises=AssertionError, reason="braking after a failed QP lets a moving obstacle into the margin r_d")
def test_fasm_horizon_5_found_case_braking_lets_the_obstacle_into_the_margin(robot, exp1_scenario, start_q):
    run_case(robot, exp1_scenario.cell.controller, start_q, BRAKING_LETS_THE_OBSTACLE_IN, horizon=5, precondition=starts_outside)
