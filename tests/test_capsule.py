"""The capsule obstacle: its distance, its barrier's gradient, its rows in the QP, and a closed loop around one."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from fasm.controller.assemble import assemble
from fasm.controller.barriers import CapsuleBarrier
from fasm.controller.linearisation import at_rest
from fasm.controller.mpc import FasmController, Reference
from fasm.controller.parts import compose
from fasm.controller_config import MPCConfig
from fasm.errors import ConfigError
from fasm.evaluation.experiment import run_experiment, simulate
from fasm.metrics import true_clearance
from fasm.obstacle import ObstacleEstimate, obstacle_distance, segment_distance, segment_distance_gradient
from fasm.scenario import ObstacleSettings, load_scenario, scenario_from_dict, scenario_to_toml

CASES = Path(__file__).parent / "cases"
TS = 0.04


def capsule(centre, half_axis, radius=0.05, velocity=(0.0, 0.0, 0.0)) -> ObstacleEstimate:
    D = np.vstack([np.asarray(centre, dtype=float), np.asarray(velocity, dtype=float), np.zeros(3)])
    return ObstacleEstimate(0, 0.0, D, TS, radius, 0.01, np.asarray(half_axis, dtype=float))


def test_the_distance_to_a_segment_against_a_sampled_segment(rng):
    for _ in range(20):
        start, end = rng.uniform(-0.5, 0.5, 3), rng.uniform(-0.5, 0.5, 3)
        points = rng.uniform(-1.0, 1.0, (50, 3))
        samples = start + np.linspace(0.0, 1.0, 20001)[:, None] * (end - start)
        brute = np.linalg.norm(points[:, None] - samples[None], axis=-1).min(axis=1)
        exact = segment_distance(points, start, end)
        step = np.linalg.norm(end - start) / 20000
        assert np.all(exact <= brute + 1e-12) and np.all(brute - exact <= step)
    # a zero-length segment is a point; a capsule of zero half-axis a sphere
    p = rng.uniform(-1, 1, (10, 3))
    np.testing.assert_allclose(segment_distance(p, np.ones(3), np.ones(3)), np.linalg.norm(p - 1.0, axis=-1))
    np.testing.assert_allclose(obstacle_distance(p, np.ones(3), np.zeros(3)), obstacle_distance(p, np.ones(3), None))


def test_the_capsule_barrier_gradient_by_finite_differences(rng):
    barrier = CapsuleBarrier()
    o, a = np.array([0.4, -0.1, 0.3]), np.array([0.05, 0.1, 0.12])
    est = capsule(o, a)
    r_safe = 0.0426 + 0.05 + 0.001
    ends = [o - a, o + a]
    points = list(rng.uniform(-0.3, 0.3, (20, 3)) + o)
    # near the ends: just inside and beyond each end, off the axis
    for end, outward in ((ends[0], -a), (ends[1], a)):
        for along in (-0.02, -1e-3, 1e-3, 0.02):
            offset = rng.normal(size=3)
            offset -= (offset @ a) / (a @ a) * a
            points.append(end + along * outward / np.linalg.norm(outward) + 0.03 * offset / np.linalg.norm(offset))
    eps = 1e-6
    for x in points:
        grad = segment_distance_gradient(x, ends[0], ends[1])
        fd = np.array([(barrier.h(x + eps * e, est, o, r_safe) - barrier.h(x - eps * e, est, o, r_safe)) / (2 * eps)
                       for e in np.eye(3)])
        np.testing.assert_allclose(grad, fd, atol=1e-6)
        assert np.linalg.norm(grad) == pytest.approx(1.0)
    # on the axis the distance has no gradient: a unit vector across the axis, which bounds it from below
    on_axis = o + 0.3 * a
    n = segment_distance_gradient(on_axis, ends[0], ends[1])
    assert np.linalg.norm(n) == pytest.approx(1.0) and abs(n @ a) < 1e-12
    n_vertical = segment_distance_gradient(o, o - [0, 0, 0.1], o + [0, 0, 0.1])
    np.testing.assert_allclose(n_vertical, [1.0, 0.0, 0.0])
    for y in rng.uniform(-0.3, 0.3, (20, 3)) + o:
        assert segment_distance(y, ends[0], ends[1]) >= n @ (y - on_axis) - 1e-12  # the tangent stays below
    np.testing.assert_allclose(segment_distance_gradient(o, o, o), [0.0, 0.0, 1.0])  # zero length, at the centre


def test_the_capsule_rows_are_the_tangent_of_its_distance(robot, start_q, exp1_scenario):
    """N = 1: the row of point p is C_u = ts n^T J_p on the commands and H now on its gamma, with n the capsule
    distance's gradient at the predicted axis, and at u = 0 it reads H(x_1) >= (1 - gamma) H(x_0); a look-ahead
    leaves a capsule's rows as they are."""
    kin = robot.kinematics(start_q)
    pos, quat = exp1_scenario.task.target_at(1.0)
    o, a = kin.points_W[4] + np.array([0.0, 0.12, 0.02]), np.array([0.0, 0.0, 0.15])
    est = capsule(o, a, velocity=(0.0, -0.1, 0.0))
    cfg = MPCConfig(max_obstacles=1)
    parts = compose(cfg, robot.n_points)
    assembly, _ = assemble(parts, start_q, kin, Reference(pos, quat), [est], 0.0, at_rest(1))
    r_safe = cfg.d_min_m + est.radius_m + est.r_d_m
    o_1 = o + TS * np.array([0.0, -0.1, 0.0])
    for p in range(robot.n_points):
        H = obstacle_distance(kin.points_W[p], o, a) - r_safe
        assert assembly.H_now[0, p] == pytest.approx(H, abs=1e-12)
        n = segment_distance_gradient(kin.points_W[p], o_1 - a, o_1 + a)
        np.testing.assert_allclose(assembly.qp.C[p, :6], TS * n @ kin.J_points[p], atol=1e-12)
        assert assembly.qp.C[p, 6 + p] == pytest.approx(H, abs=1e-12)
        # lower = r_safe + H - n^T (x_p - y_1): at u = 0 the row reads H(x_1) >= (1 - gamma) H
        y_1 = obstacle_distance(kin.points_W[p], o_1, a)
        assert assembly.qp.l[p] == pytest.approx(H - (y_1 - r_safe), abs=1e-12)
    assert np.all(assembly.path_rows == 0.0)  # the fallback's slack of the obstacle itself
    looking = compose(dataclasses.replace(cfg, obstacle_lookahead_s=3.0), robot.n_points)
    ahead, _ = assemble(looking, start_q, kin, Reference(pos, quat), [est], 0.0, at_rest(1))
    np.testing.assert_array_equal(ahead.qp.C, assembly.qp.C)
    np.testing.assert_array_equal(ahead.qp.l, assembly.qp.l)


def test_a_capsule_in_a_scenario_file():
    table = {"name": "c", "task": {"start_position_m": [0.6, 0.3, 0.2], "quat_wxyz": [1.0, 0.0, 0.0, 0.0],
                                   "ik_seed_rad": [0.0] * 6,
                                   "legs": [{"position_m": [0.5, -0.3, 0.2], "duration_s": 1.0}]},
             "obstacles": [{"radius_m": 0.05, "position_m": [0.5, 0.0, 0.2], "shape": "capsule",
                            "half_axis_m": [0.0, 0.0, 0.15]}, {"radius_m": 0.1, "position_m": [0.0, 0.0, 1.0]}]}
    sc = scenario_from_dict(table, "c.toml")
    assert sc.obstacles[0].shape == "capsule" and sc.obstacles[1].shape == "sphere"
    text = scenario_to_toml(sc)
    assert text.count("shape = ") == 1 and "half_axis_m = [0.0, 0.0, 0.15]" in text  # spheres are written as before
    with pytest.raises(ConfigError, match="half_axis_m"):
        ObstacleSettings(radius_m=0.05, position_m=(0.0, 0.0, 0.0), shape="capsule")
    with pytest.raises(ConfigError, match="half_axis_m"):
        ObstacleSettings(radius_m=0.05, position_m=(0.0, 0.0, 0.0), shape="capsule", half_axis_m=(0.0, np.nan, 0.1))
    with pytest.raises(ConfigError, match="only a capsule"):
        ObstacleSettings(radius_m=0.05, position_m=(0.0, 0.0, 0.0), half_axis_m=(0.0, 0.0, 0.1))
    with pytest.raises(ConfigError, match="choose one of sphere, capsule"):
        ObstacleSettings(radius_m=0.05, position_m=(0.0, 0.0, 0.0), shape="box")


def test_true_clearance_of_a_capsule(rng):
    sc = load_scenario(str(CASES / "capsule-forearm.toml"))
    o = sc.obstacles[0]
    points = rng.uniform(-1, 1, (4, 7, 3))
    centres = np.stack([o.positions_at(np.arange(4.0))], axis=1)
    h = true_clearance(points, centres, sc.obstacles, 0.001)
    expected = segment_distance(points, centres[:, 0, None] - o.half_axis_W, centres[:, 0, None] + o.half_axis_W)
    np.testing.assert_allclose(h[:, 0], expected - o.radius_m - 0.001)


class _SphereOnly(FasmController):
    """A controller told only the capsule's centre: it keeps clear of a sphere of the capsule's radius."""

    def step(self, q, reference, obstacles, t_s, expected_obstacles=None):
        spheres = [dataclasses.replace(o, half_axis_W=None) for o in obstacles]
        return super().step(q, reference, spheres, t_s, expected_obstacles)


def test_fasm_n1_avoids_a_moving_forearm_capsule(robot):
    """A forearm-like capsule (radius 0.05 m, 0.3 m long) crosses the arm's path: the obstacle-free run goes
    through it; FASM N = 1 keeps every barrier point clear at every substep (and a controller that sees only the
    capsule's centre does not)."""
    sc = load_scenario(str(CASES / "capsule-forearm.toml"))
    o = sc.obstacles[0]
    assert o.shape == "capsule" and o.radius_m == 0.05 and 2 * np.linalg.norm(o.half_axis_W) == pytest.approx(0.3)
    assert np.linalg.norm(o.velocity_m_s) > 0 and sc.cell.controller.kind == "fasm" and sc.cell.controller.horizon == 1

    blind = simulate(sc.replace(obstacles=()), robot)
    points = np.stack([robot.point_positions(q) for q in blind.q_rad])
    assert true_clearance(points, o.positions_at(blind.t_s)[:, None], sc.obstacles, 0.001).min() < 0.0  # a threat

    trace = run_experiment(sc, with_baseline=False).trace
    assert not trace.collided_points and trace.min_h_fine_m > 0.0 and np.min(trace.h_true_m) > 0.0
    assert not trace.joint_limits_violated
    sphere_only = simulate(sc, robot, controller_factory=_SphereOnly)
    assert sphere_only.min_h_fine_m < trace.min_h_fine_m - 0.03


def test_the_obstacle_messages_carry_and_check_the_half_axis():
    from fasm.messages import ObstacleEstimateMessage, ObstacleMeasurement, MessageError

    a = np.array([0.0, 0.05, 0.14])
    meas = ObstacleMeasurement.decode(ObstacleMeasurement(3, 1.5, 0, 0.05, np.array([0.5, 0.0, 0.2]), "sim", "W", a).encode())
    np.testing.assert_array_equal(meas.half_axis, a)
    sphere = ObstacleMeasurement.decode(ObstacleMeasurement(3, 1.5, 0, 0.05, np.array([0.5, 0.0, 0.2])).encode())
    assert sphere.half_axis is None
    est = ObstacleEstimateMessage(7, 1.54, 0, 1.5, 0.04, 0.05, 0.0426, np.arange(9.0), a)
    back = ObstacleEstimateMessage.decode(est.encode()).to_estimate()
    assert back.shape == "capsule"
    np.testing.assert_array_equal(back.half_axis_W, a)
    plain = ObstacleEstimateMessage.decode(ObstacleEstimateMessage(7, 1.54, 0, 1.5, 0.04, 0.05, 0.0426, np.arange(9.0)).encode())
    assert plain.to_estimate().shape == "sphere"
    for bad, match in ((np.array([0.0, 0.1]), "expected 3"), (np.zeros(4), "expected 3"),
                       (np.array([0.0, np.nan, 0.1]), "non-finite"), (np.array([np.inf, 0.0, 0.1]), "non-finite")):
        with pytest.raises(MessageError, match=match):
            ObstacleEstimateMessage.decode(dataclasses.replace(est, half_axis_W=bad).encode())
        with pytest.raises(MessageError, match=match):
            ObstacleMeasurement.decode(dataclasses.replace(meas, half_axis_W=bad).encode())


def test_the_observer_carries_the_half_axis_to_its_estimates():
    from fasm.cell import PerceptionSensor
    from fasm.gpio_bound import GpioGains
    from fasm.observer.tracks import Tracks

    tracks = Tracks(GpioGains((5.0, 10.0, 2.0), 0.04, 0.9999, 0.8), (PerceptionSensor("sim"),), clock="sim")
    a = np.array([0.0, 0.0, 0.15])
    assert tracks.measure(0, "sim", "W", 0.0, np.array([0.5, 0.0, 0.2]), 0.05, 0.0, a) is None  # starts from two
    estimate = tracks.measure(0, "sim", "W", 0.04, np.array([0.5, 0.004, 0.2]), 0.05, 0.0, a)
    assert estimate.shape == "capsule" and estimate.radius_m == 0.05
    np.testing.assert_array_equal(estimate.half_axis_W, a)
    np.testing.assert_allclose(estimate.velocity_W, [0.0, 0.1, 0.0], atol=1e-9)  # the centre, estimated as a sphere's
    assert tracks.measure(1, "sim", "W", 0.0, np.zeros(3), 0.05, 0.0) is None
    assert tracks.measure(1, "sim", "W", 0.04, np.zeros(3), 0.05, 0.0).shape == "sphere"


def test_the_mujoco_plant_has_a_capsule_geom(start_q):
    import mujoco

    from fasm.sim.mujoco_plant import MujocoPlant

    a = np.array([0.1, 0.0, 0.1])
    plant = MujocoPlant(start_q, [0.05, 0.05], obstacle_half_axes_m=((), tuple(a)))
    geoms = [plant.model.geom(f"obstacle_{i}") for i in range(2)]
    assert geoms[0].type[0] == mujoco.mjtGeom.mjGEOM_SPHERE and geoms[1].type[0] == mujoco.mjtGeom.mjGEOM_CAPSULE
    np.testing.assert_allclose(geoms[1].size[:2], [0.05, np.linalg.norm(a)])
    centre = plant.data.xpos[plant.model.body("forearm_link").id].copy()
    plant.set_obstacles(np.array([centre + [0.0, 0.3, 0.0], centre + [0.0, 0.3, 0.0]]))
    axis_z = plant.data.geom_xmat[geoms[1].id].reshape(3, 3)[:, 2]
    np.testing.assert_allclose(abs(axis_z @ a) / np.linalg.norm(a), 1.0, atol=1e-12)  # along a, whatever the sign
    sphere_d, capsule_d = plant.min_distances()
    assert capsule_d <= sphere_d  # the capsule holds the sphere of its radius around its centre
    with pytest.raises(ConfigError, match="obstacle_half_axes_m"):
        MujocoPlant(start_q, [0.05], obstacle_half_axes_m=((0.0, 0.1),))


def test_the_points_escape_oracle_refuses_a_capsule():
    from fasm.evaluation.escape import EscapeSettings, find_escape

    with pytest.raises(ConfigError, match="spheres only"):  # the body's oracle covers the capsule with spheres
        find_escape(load_scenario(str(CASES / "capsule-forearm.toml")), settings=EscapeSettings(robot_model="points"))
