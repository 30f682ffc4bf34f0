"""The controller built from parts: the composition follows the configuration, the assembly is a pure function,
and each limit writes the rows its docstring gives."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fasm.controller.assemble import Workspace, assemble
from fasm.controller.barriers import CapsuleBarrier, PathBarrier, SphereBarrier
from fasm.controller.fallbacks import SoftBarriers
from fasm.controller.layout import ProblemLayout
from fasm.controller.limits import AccelerationBox, DecayRateBox, JointBox, VelocityBox
from fasm.controller.linearisation import Linearisation, after_braking, at_rest
from fasm.controller.mpc import FasmController, Reference
from fasm.controller.parts import compose
from fasm.controller.qp import DenseQP
from fasm.controller_config import MPCConfig
from fasm.obstacle import ObstacleEstimate

TS = 0.04


def estimate(centre, radius=0.05, velocity=(0.0, 0.0, 0.0), half_axis=None) -> ObstacleEstimate:
    D = np.vstack([np.asarray(centre, dtype=float), np.asarray(velocity, dtype=float), np.zeros(3)])
    return ObstacleEstimate(0, 0.0, D, TS, radius, 0.01, None if half_axis is None else np.asarray(half_axis, float))


@pytest.fixture
def reference(exp1_scenario) -> Reference:
    pos, quat = exp1_scenario.task.target_at(1.0)
    return Reference(pos, quat)


def test_the_parts_follow_the_configuration(robot):
    plain = compose(MPCConfig(), robot.n_points)
    assert isinstance(plain.barriers["sphere"], SphereBarrier) and not isinstance(plain.barriers["sphere"], PathBarrier)
    assert isinstance(plain.barriers["capsule"], CapsuleBarrier)
    assert plain.acceleration is None and plain.decay_rate_box == DecayRateBox(1e-6, 1.0, None)
    assert plain.joint_box.stop_s == 0.0 and not plain.wait_for_obstacles
    assert plain.soft_barriers is None and plain.layout.n_slack == 0

    cfg = MPCConfig(obstacle_lookahead_s=3.0, fallback="least-violation", gamma_floor_inside=0.5, joint_stop_s=0.3,
                    accel_limit_rad_s2=4.0, wait_for_obstacles=True)
    parts = compose(cfg, robot.n_points)
    assert parts.barriers["sphere"] == PathBarrier(3.0)
    assert isinstance(parts.barriers["capsule"], CapsuleBarrier)  # a capsule keeps its own barrier (see its docstring)
    assert parts.soft_barriers == SoftBarriers() and parts.layout.n_slack == 2
    assert parts.decay_rate_box.floor_inside == 0.5
    assert parts.joint_box.stop_s == 0.3 and parts.joint_box.box_time_s == pytest.approx(TS + 0.3)
    assert parts.acceleration == AccelerationBox(4.0 * TS) and parts.layout.has_accel_rows
    assert parts.wait_for_obstacles
    # The floor is FASM's alone; MPC-DC fixes gamma to 1.
    dc = compose(dataclasses.replace(cfg, kind="mpc-dc"), robot.n_points)
    assert dc.decay_rate_box == DecayRateBox(1.0, 1.0, None)


def test_assemble_is_a_pure_function(robot, start_q, reference, rng):
    cfg = MPCConfig(horizon=3, max_obstacles=3, accel_limit_rad_s2=4.0, obstacle_lookahead_s=2.0,
                    gamma_floor_inside=0.3)
    parts = compose(cfg, robot.n_points)
    kin = robot.kinematics(start_q)
    obstacles = [estimate(kin.ee_pos_W + [0.0, -0.3, 0.05], velocity=(0.0, 0.1, 0.0)),
                 estimate(kin.points_W[3] + [0.02, 0.0, 0.0], radius=0.1),  # inside the margin: the floor applies
                 estimate(kin.points_W[2] + [0.2, 0.1, 0.0], half_axis=(0.0, 0.0, 0.15))]
    memory = Linearisation(rng.uniform(-0.3, 0.3, size=(3, 6)), rng.uniform(-0.3, 0.3, size=6))
    kept = Linearisation(memory.u_reference.copy(), memory.u_prev.copy())
    first, memory_1 = assemble(parts, start_q, kin, reference, obstacles, 0.2, memory)
    second, memory_2 = assemble(parts, start_q, kin, reference, obstacles, 0.2, memory)
    for a, b in zip(first, second):
        for x, y in zip(a, b) if isinstance(a, DenseQP) else [(a, b)]:
            np.testing.assert_array_equal(x, y)
    assert first.qp.C is not second.qp.C  # without a workspace, new arrays every time
    for given, out_1, out_2 in zip(kept, memory_1, memory_2):
        np.testing.assert_array_equal(given, out_1)
        np.testing.assert_array_equal(given, out_2)
    for given, now in zip(kept, memory):  # the memory passed in is not changed
        np.testing.assert_array_equal(given, now)
    assert np.any(first.qp.l_box[parts.layout.n_u:] == 0.3)  # the floor on the pair inside

    # A workspace gives the same QP, whatever an assembly with more obstacles left in it.
    ws = Workspace(parts)
    assemble(parts, start_q, kin, reference, obstacles, 0.2, memory, ws)
    fewer, _ = assemble(parts, start_q, kin, reference, obstacles[:1], 0.2, memory, ws)
    fresh, _ = assemble(parts, start_q, kin, reference, obstacles[:1], 0.2, memory)
    for x, y in zip(fewer.qp, fresh.qp):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(fewer.path_rows, fresh.path_rows)


def test_the_controller_advances_its_memory_from_the_solution(robot, start_q, reference):
    controller = FasmController(MPCConfig(horizon=3), robot)
    step = controller.step(start_q, reference, [], 0.0)
    assert step.diagnostics.qp_found
    np.testing.assert_array_equal(controller.memory.u_prev, step.u_rad_s)
    assert controller.memory.u_reference.shape == (3, 6)
    braked = after_braking(controller.memory, np.full(6, 0.1))
    np.testing.assert_array_equal(braked.u_reference, np.full((3, 6), 0.1))
    controller.reset()
    for given, rest in zip(controller.memory, at_rest(3)):
        np.testing.assert_array_equal(given, rest)


def _template(layout: ProblemLayout) -> DenseQP:
    return DenseQP(np.zeros((layout.n, layout.n)), np.zeros(layout.n), np.zeros((layout.m, layout.n)),
                   np.full(layout.m, -np.inf), np.full(layout.m, np.inf), np.zeros(layout.n), np.zeros(layout.n))


def test_the_joint_box_rows():
    """theta_min - theta_k <= ts (u_0 + ... + u_i) + stop_s u_i <= theta_max - theta_k, every stage; a bound the
    configuration already breaks forbids only moving further out."""
    N, stop = 3, 0.2
    layout = ProblemLayout(N, 2, 1, False)
    box = JointBox(np.full(6, -1.0), np.full(6, 1.0), TS, stop)
    qp = _template(layout)
    box.constant(layout, qp)
    q = np.array([0.0, 0.5, -0.9, 1.2, -1.5, 0.99])  # joints 3 and 4 outside the box
    lo, hi = box.update(layout, q, qp)
    np.testing.assert_allclose(lo, [-1.0, -1.5, -0.1, -2.2, 0.0, -1.99])
    np.testing.assert_allclose(hi, [1.0, 0.5, 1.9, 0.0, 2.5, 0.01])
    r0 = layout.joint_box_row0
    rows = slice(r0, r0 + 6 * N)
    np.testing.assert_array_equal(qp.l[rows], np.tile(lo, N))
    np.testing.assert_array_equal(qp.u[rows], np.tile(hi, N))
    u = np.random.default_rng(1).uniform(-1, 1, 6 * N)
    stages = u.reshape(N, 6)
    expected = TS * np.cumsum(stages, axis=0) + stop * stages
    np.testing.assert_allclose(qp.C[rows, : 6 * N] @ u, expected.reshape(-1), atol=1e-15)
    assert np.all(qp.C[rows, 6 * N :] == 0.0) and np.all(qp.C[: layout.n_cbf_rows] == 0.0)


def test_the_velocity_and_acceleration_boxes():
    N = 2
    layout = ProblemLayout(N, 3, 2, True)
    qp = _template(layout)
    VelocityBox(0.6).constant(layout, qp)
    np.testing.assert_array_equal(qp.l_box[: 6 * N], -0.6)
    np.testing.assert_array_equal(qp.u_box[: 6 * N], 0.6)
    assert np.all(qp.l_box[6 * N :] == 0.0)  # the decay rates are the DecayRateBox's
    step = 4.0 * TS
    accel = AccelerationBox(step)
    accel.constant(layout, qp)
    u_prev = np.linspace(-0.3, 0.3, 6)
    accel.update(layout, u_prev, qp)
    r0 = layout.accel_row0
    np.testing.assert_allclose(qp.l[r0 : r0 + 6], u_prev - step)
    np.testing.assert_allclose(qp.u[r0 : r0 + 6], u_prev + step)
    np.testing.assert_array_equal(qp.l[r0 + 6 :], -step)
    u = np.random.default_rng(2).uniform(-1, 1, 6 * N)
    stages = u.reshape(N, 6)
    np.testing.assert_allclose(qp.C[r0:, : 6 * N] @ u, np.concatenate([stages[0], stages[1] - stages[0]]))
    assert r0 + 6 * N == layout.m

    gamma = DecayRateBox(1e-6, 1.0, 0.5)
    gamma.constant(layout, qp)
    H_now = np.array([[0.1, -0.01, 0.2], [np.inf, np.inf, np.inf]])
    gamma.update(layout, H_now, qp)
    np.testing.assert_array_equal(qp.l_box[6 * N :], [1e-6, 0.5, 1e-6, 1e-6, 1e-6, 1e-6])
    np.testing.assert_array_equal(qp.u_box[6 * N :], 1.0)
