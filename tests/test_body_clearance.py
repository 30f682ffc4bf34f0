"""The body-clearance meter (services/sim/body_clearance.py): the pruned minimum equals brute force over every geom
and substep, its link is the brute force's, and it sees an obstacle the barrier points clear."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from fasm.body import IN_PLACE_LINKS
from fasm.errors import ConfigError
from fasm.metrics import true_clearance
from fasm.scenario import ObstacleSettings
from fasm.sim.body_clearance import BodyClearanceMeter
from fasm.sim.mujoco_plant import MujocoPlant

RADII = (0.05, 0.12, 0.08)
HALF_AXES = ((), (0.0, 0.1, 0.05), ())  # a sphere, a capsule, a sphere


def brute_force(meter: BodyClearanceMeter, q: np.ndarray, centres: np.ndarray, links=None):
    """Every robot geom against every obstacle at every substep, on MuJoCo's own kinematics."""
    model = meter.model
    data = mujoco.MjData(model)
    best = np.full(len(meter.radii_m), np.inf)
    names = [""] * len(best)
    for s in range(len(q)):
        data.qpos[:] = q[s]
        data.mocap_pos[:] = centres[s]
        mujoco.mj_kinematics(model, data)
        for g, link in zip(meter.robot_geoms, meter.geom_links):
            if links is not None and link not in links:
                continue
            for i, o in enumerate(meter.obstacle_geoms):
                d = mujoco.mj_geomDistance(model, data, int(g), int(o), 1e6, None)
                if d < best[i]:
                    best[i], names[i] = d, link
    return best, names


def forearm_obstacle(robot, q: np.ndarray, radius_m: float = 0.04, side_m: float = 0.06) -> ObstacleSettings:
    """A sphere side_m from the forearm's axis, three quarters of the way from the elbow to wrist_1: between the
    forearm's barrier point (its middle, row 3) and wrist_1's (row 4), far from both."""
    points = robot.point_positions(q)
    middle, wrist_1 = points[3], points[4]
    along = (wrist_1 - middle) / np.linalg.norm(wrist_1 - middle)
    side = np.cross(along, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    return ObstacleSettings(radius_m=radius_m, position_m=tuple(0.5 * (middle + wrist_1) + side_m * side))


def near_the_arm(robot, q: np.ndarray, rng: np.random.Generator, n: int, scale_m: float) -> np.ndarray:
    """n centres scattered around random barrier points of configuration q."""
    return robot.point_positions(q)[rng.choice(robot.n_points, n)] + rng.normal(scale=scale_m, size=(n, 3))


@pytest.mark.parametrize("scale_m", [0.05, 0.3])
def test_the_pruned_minimum_equals_brute_force(robot, rng, scale_m):
    meter = BodyClearanceMeter(RADII, HALF_AXES)
    for _ in range(12):
        S = int(rng.integers(1, 21))
        q0 = rng.uniform(-np.pi, np.pi, size=6)
        q = q0 + np.cumsum(rng.normal(scale=0.02, size=(S, 6)), axis=0)
        centres = near_the_arm(robot, q0, rng, len(RADII), scale_m)[None] + np.cumsum(
            rng.normal(scale=0.005, size=(S, len(RADII), 3)), axis=0)
        got = meter.measure(q, centres)
        want, names = brute_force(meter, q, centres)
        np.testing.assert_allclose(got.distance_m, want, rtol=0, atol=1e-9)
        assert list(got.link) == names
        # the substep it names is where that minimum is
        for i in range(len(RADII)):
            one = meter.measure(q[got.substep[i]], centres[got.substep[i]])
            assert one.distance_m[i] == pytest.approx(got.distance_m[i], abs=1e-9)


def test_a_link_subset_is_the_minimum_over_its_geoms(robot, rng):
    meter = BodyClearanceMeter(RADII, HALF_AXES)
    for _ in range(6):
        q = rng.uniform(-np.pi, np.pi, size=(4, 6))
        centres = np.stack([near_the_arm(robot, qi, rng, len(RADII), 0.1) for qi in q])
        centres[:, 0] = [0.05, 0.0, 0.1]  # against the base and the shoulder
        got = meter.measure(q, centres, IN_PLACE_LINKS)
        want, names = brute_force(meter, q, centres, IN_PLACE_LINKS)
        np.testing.assert_allclose(got.distance_m, want, rtol=0, atol=1e-9)
        assert list(got.link) == names and set(got.link) <= set(IN_PLACE_LINKS)
        assert np.all(got.distance_m >= meter.measure(q, centres).distance_m - 1e-12)
        capped = meter.measure(q, centres, IN_PLACE_LINKS, distmax_m=0.0)  # the verdict alone: only a penetration
        np.testing.assert_allclose(capped.distance_m, np.minimum(want, 0.0), rtol=0, atol=1e-9)
        assert list(capped.link) == [name if d < 0.0 else "" for d, name in zip(want, names)]


def test_the_lower_bounds_hold(robot, rng):
    meter = BodyClearanceMeter(RADII, HALF_AXES)
    q = rng.uniform(-np.pi, np.pi, size=(5, 6))
    centres = np.stack([near_the_arm(robot, qi, rng, len(RADII), 0.1) for qi in q])
    poses = meter.poses(q, centres)
    lb = meter.lower_bounds(poses)
    for s in range(len(q)):
        for i in range(len(RADII)):
            for j in range(len(meter.robot_geoms)):
                assert lb[s, i, j] <= meter.distance(poses, s, i, j) + 1e-9


def test_it_agrees_with_the_plant(robot, start_q):
    centres = np.array([robot.kinematics(start_q).ee_pos_W + [0.0, 0.0, 0.2], robot.point_positions(start_q)[2] + [0.1, 0.0, 0.0]])
    plant = MujocoPlant(start_q, [0.05, 0.05])
    plant.set_obstacles(centres)
    meter = BodyClearanceMeter((0.05, 0.05))
    np.testing.assert_allclose(meter.measure(start_q, centres).distance_m, plant.min_distances(), atol=1e-9)


def test_the_body_hits_where_the_points_clear(robot, start_q):
    """A sphere against the forearm's side, half-way between the forearm point (its middle) and wrist_1's."""
    obstacle = forearm_obstacle(robot, start_q)
    meter = BodyClearanceMeter.for_obstacles([obstacle])
    centre = np.asarray(obstacle.position_m)[None]
    body = meter.measure(start_q, centre)
    h_points = true_clearance(robot.point_positions(start_q), centre, [obstacle], 0.0)
    assert h_points.min() > 0.05  # every barrier point is more than 5 cm outside the sphere
    assert body.distance_m[0] < -0.005 and body.link == ("forearm_link",)


def test_shapes_and_links_are_checked():
    meter = BodyClearanceMeter((0.05,))
    with pytest.raises(ConfigError, match=r"q_rad must be \(S, 6\) joint angles and centres_W \(S, 1, 3\)"):
        meter.measure(np.zeros((3, 6)), np.zeros((2, 1, 3)))
    with pytest.raises(ConfigError, match=r"unknown links \['elbow'\]"):
        meter.measure(np.zeros(6), np.zeros((1, 3)), ("elbow",))
    with pytest.raises(ConfigError, match="positive finite radii"):
        BodyClearanceMeter((0.0,))
    empty = BodyClearanceMeter(())
    assert empty.measure(np.zeros((2, 6)), np.zeros((2, 0, 3))).distance_m.shape == (0,)


def test_the_closed_loop_judges_the_body_where_the_points_clear(robot, exp1_scenario, start_q):
    """`simulate` and `compute_metrics` with a sphere against the forearm from the start: the body collides, the
    points do not; without the body measured, only the points' verdict is there."""
    from fasm.evaluation.experiment import simulate
    from fasm.metrics import compute_metrics

    obstacle = forearm_obstacle(robot, start_q)
    scenario = exp1_scenario.replace(obstacles=(obstacle,), task=exp1_scenario.task.cut(0.2))
    trace = simulate(scenario, robot)
    m = compute_metrics(scenario, trace, None)
    assert m["collided"] is True and m["collided_points"] is False and m["min_h_m"] > 0.0
    assert m["min_body_clearance_m"] < -0.005 and m["closest_link"] == "forearm_link"
    assert m["collided_fixed_link"] is False and m["fixed_link"] is None
    K = len(trace.t_s)
    assert trace.body_clearance_m.shape == (K, 1) and trace.body_link.shape == (K, 1)
    # row 0 is the minimum over the first control step's substeps: the meter's value at those substeps
    assert trace.body_clearance_m[0, 0] <= BodyClearanceMeter.for_obstacles([obstacle]).measure(
        trace.q_rad[1], np.asarray(obstacle.position_m)[None]).distance_m[0] + 1e-9
    points_only = compute_metrics(scenario, simulate(scenario, robot, measure_body=False), None)
    assert points_only["collided"] is None and points_only["min_body_clearance_m"] is None
    assert points_only["collided_points"] is False


def test_an_obstacle_on_the_base_is_a_fixed_link_collision(robot, exp1_scenario):
    obstacle = ObstacleSettings(radius_m=0.05, position_m=(0.0, 0.0, 0.05))
    scenario = exp1_scenario.replace(obstacles=(obstacle,), task=exp1_scenario.task.cut(0.12))
    m = compute_metrics_of(scenario, robot)
    assert m["collided"] is True and m["collided_fixed_link"] is True and m["fixed_link"] in IN_PLACE_LINKS


def compute_metrics_of(scenario, robot) -> dict:
    from fasm.evaluation.experiment import simulate
    from fasm.metrics import compute_metrics

    return compute_metrics(scenario, simulate(scenario, robot), None)
