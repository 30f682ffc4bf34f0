"""The body model (fasm.body): the capsules hold the collision meshes, and the barrier rows on them (kernels.
fill_body_rows) have the distance's gradient, at random configurations, at the segments' ends and for parallel
segments; a closed loop keeps the links clear where the points' barriers let a link in."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fasm.body import UR5_LINK_CAPSULES, body_capsules, capsule_distance, tool_capsule
from fasm.controller import kernels
from fasm.controller.barriers import CapsuleBarrier, SphereBarrier, slot_rows
from fasm.controller.layout import ProblemLayout
from fasm.controller_config import MPCConfig
from fasm.errors import ConfigError
from fasm.evaluation.body_fit import check_capsules, fit_capsule, mesh_vertices
from fasm.obstacle import ObstacleEstimate
from fasm.robot import ur5

TS = 0.04


def test_every_vertex_of_every_mesh_is_inside_its_links_capsule():
    fits = check_capsules()
    assert [f.capsule.link for f in fits] == [c.link for c in UR5_LINK_CAPSULES]
    for fit in fits:
        assert fit.max_vertex_distance_m <= 0.0, fit.capsule.link
        assert 0.3 < fit.overhead < 1.0  # the capsule holds the hull and adds less than its own volume


def test_the_fit_finds_a_known_capsule(rng):
    """Points on the surface of a known capsule: the fit holds them all and its volume is the capsule's to 3 % (Nelder-Mead, rounded outwards)."""
    a, b, r = np.array([0.0, 0.02, 0.0]), np.array([0.01, 0.0, 0.3]), 0.05
    axis = (b - a) / np.linalg.norm(b - a)
    directions = rng.normal(size=(1500, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    t = rng.uniform(-0.3, 1.3, 1500)
    ends = np.where((t < 0)[:, None], a, np.where((t > 1)[:, None], b, a + np.clip(t, 0, 1)[:, None] * (b - a)))
    radial = directions - np.where(((t >= 0) & (t <= 1))[:, None], (directions @ axis)[:, None] * axis, 0.0)
    radial /= np.linalg.norm(radial, axis=1)[:, None]
    points = ends + r * radial
    fitted = fit_capsule("test", points)
    assert np.all(capsule_distance(points, fitted) <= 1e-12)
    true_volume = np.pi * r * r * np.linalg.norm(b - a) + 4 / 3 * np.pi * r**3
    assert fitted.volume_m3 == pytest.approx(true_volume, rel=0.03)


def test_the_tool_is_a_capsule_along_the_flange_z_and_comes_first():
    assert body_capsules()[0].link == "wrist_3_link"
    with_tool = body_capsules(0.15, 0.04)
    assert with_tool[0] == tool_capsule(0.15, 0.04) and with_tool[0].end_m == (0.0, 0.0, 0.15)
    assert len(with_tool) == len(UR5_LINK_CAPSULES) + 1
    with pytest.raises(ConfigError, match="tool_length_m"):
        tool_capsule(-0.1, 0.02)
    with pytest.raises(ConfigError, match="robot_model='skeleton': choose one of points, body"):
        MPCConfig(robot_model="skeleton")


def brute_segment_distance(a0, a1, b0, b1, n=1001):
    s = np.linspace(0.0, 1.0, n)
    pa = a0 + s[:, None] * (a1 - a0)
    pb = b0 + s[:, None] * (b1 - b0)
    return float(np.min(np.linalg.norm(pa[:, None] - pb[None], axis=-1)))


def exact_segment_distance(a0, a1, b0, b1) -> float:
    s, t = kernels.closest_on_segments(a0, a1 - a0, b0, b1 - b0)
    return float(np.linalg.norm(a0 + s * (a1 - a0) - b0 - t * (b1 - b0)))


def test_closest_points_of_two_segments_against_brute_force(rng):
    cases = [tuple(rng.uniform(-0.3, 0.3, (4, 3)))for _ in range(30)]
    a0, a1 = np.zeros(3), np.array([0.3, 0.0, 0.0])
    cases += [(a0, a1, np.array([0.1, 0.1, 0.0]), np.array([0.5, 0.1, 0.0])),  # parallel, overlapping
              (a0, a1, np.array([0.4, 0.0, 0.1]), np.array([0.6, 0.0, 0.1])),  # parallel, beyond the end
              (a0, a0, np.array([0.4, 0.0, 0.1]), np.array([0.6, 0.0, 0.1])),  # a point and a segment
              (a0, a1, np.array([0.1, 0.2, 0.0]), np.array([0.1, 0.2, 0.0]))]  # a segment and a point
    for a0, a1, b0, b1 in cases:
        brute = brute_segment_distance(a0, a1, b0, b1)
        exact = exact_segment_distance(a0, a1, b0, b1)
        assert exact <= brute + 1e-12 and brute - exact < 1e-3  # the samples 1/1000 of a segment apart


def body_distance(robot, q, capsule_index, start, axis) -> float:
    """dist(capsule axis at q, obstacle segment [start, start + axis]) - the capsule's radius [m]."""
    kin = robot.kinematics(q)
    a0, a1 = kin.segments_W[capsule_index]
    return exact_segment_distance(a0, a1, start, start + axis) - kin.capsule_radii_m[capsule_index]


def rows_at(robot, q, estimate, barrier, r_safe=0.0):
    """The body rows of one obstacle at N = 1 with the plan at rest: C (P, n), lower (P,), H_now (P,)."""
    P = robot.n_capsules
    layout = ProblemLayout(1, P, 1, False)
    C, lower = np.zeros((layout.m, layout.n)), np.full(layout.m, -np.inf)
    H_now, path = np.full((1, P), np.inf), np.zeros(layout.n_cbf_rows)
    centres = np.repeat(estimate.position_W[None], 2, axis=0)
    barrier.write(TS, robot.kinematics(q), np.zeros((1, 6)), estimate, centres, r_safe, layout.n_u,
                  slot_rows(layout, 0, C, lower, H_now, path))
    return C[:P], lower[:P], H_now[0]


def check_gradient(robot, q, estimate, barrier, capsule_index, eps=1e-6, tol=2e-6):
    start, axis = barrier.segment(estimate, estimate.position_W[None])
    C, _, H_now = rows_at(robot, q, estimate, barrier)
    h0 = body_distance(robot, q, capsule_index, start[0], axis)
    assert H_now[capsule_index] == pytest.approx(h0, abs=1e-12)
    grad = np.empty(6)
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = eps
        grad[j] = (body_distance(robot, q + dq, capsule_index, start[0], axis)
                   - body_distance(robot, q - dq, capsule_index, start[0], axis)) / (2 * eps)
    np.testing.assert_allclose(C[capsule_index, :6] / TS, grad, atol=tol)


def sphere(centre, radius=0.05) -> ObstacleEstimate:
    return ObstacleEstimate(0, 0.0, np.vstack([np.asarray(centre, float), np.zeros((2, 3))]), TS, radius, 0.0)


def test_the_body_rows_have_the_distances_gradient_at_random_configurations(rng):
    robot = ur5()
    barrier = SphereBarrier(on_body=True)
    for _ in range(12):
        q = rng.uniform(-2.0, 2.0, 6)
        k = int(rng.integers(robot.n_capsules))
        a0, a1 = robot.kinematics(q).segments_W[k]
        centre = a0 + rng.uniform(0.2, 0.8) * (a1 - a0) + rng.normal(scale=0.15, size=3)
        check_gradient(robot, q, sphere(centre), barrier, k)


def test_the_body_rows_have_the_distances_gradient_beyond_a_segments_end(rng):
    robot = ur5()
    barrier = SphereBarrier(on_body=True)
    k = [c.link for c in robot.capsules].index("forearm_link")
    for _ in range(6):
        q = rng.uniform(-2.0, 2.0, 6)
        a0, a1 = robot.kinematics(q).segments_W[k]
        for end, other in ((a0, a1), (a1, a0)):
            outward = (end - other) / np.linalg.norm(end - other)
            check_gradient(robot, q, sphere(end + 0.12 * outward + 0.02 * rng.normal(size=3)), barrier, k)


def test_the_body_rows_have_the_distances_gradient_for_a_parallel_capsule(rng):
    """A capsule obstacle parallel to the upper arm and beside its middle: the closest pair is not unique along
    the overlap, the distance (and so the row) is the same for each; its gradient holds for a motion that keeps
    the segments parallel (a translation, here of the whole arm: the joints that do not turn the upper arm)."""
    robot = ur5()
    k = [c.link for c in robot.capsules].index("upper_arm_link")
    for _ in range(4):
        q = rng.uniform(-2.0, 2.0, 6)
        a0, a1 = robot.kinematics(q).segments_W[k]
        along = a1 - a0
        side = np.cross(along, rng.normal(size=3))
        side /= np.linalg.norm(side)
        centre = 0.5 * (a0 + a1) + 0.2 * side
        capsule = ObstacleEstimate(0, 0.0, np.vstack([centre, np.zeros((2, 3))]), TS, 0.05, 0.0, 0.2 * along)
        C, _, H_now = rows_at(robot, q, capsule, CapsuleBarrier(on_body=True))
        assert H_now[k] == pytest.approx(0.2 - robot.capsule_radii_m[k], abs=1e-9)
        # the row's gradient is the unit normal (side) through the closest link point's Jacobian: a rotation about
        # the vertical through the base (joint 0) moves that point, and so the distance, by n . (z x p)
        gradient = C[k, :6] / TS
        eps = 1e-6
        dq = np.zeros(6)
        dq[0] = eps
        fd = (body_distance(robot, q + dq, k, centre - 0.2 * along, 0.4 * along)
              - body_distance(robot, q - dq, k, centre - 0.2 * along, 0.4 * along)) / (2 * eps)
        assert gradient[0] == pytest.approx(fd, abs=1e-4)


def test_a_point_on_the_capsules_axis_takes_a_normal_that_bounds_it(robot):
    """An obstacle centre on the capsule's axis: the row is finite, with a unit-length normal."""
    robot = ur5()
    q = np.array([0.3, -1.0, 1.2, -0.5, 1.0, 0.0])
    k = 2
    a0, a1 = robot.kinematics(q).segments_W[k]
    C, lower, H_now = rows_at(robot, q, sphere(0.5 * (a0 + a1)), SphereBarrier(on_body=True))
    assert np.all(np.isfinite(C[k])) and np.isfinite(lower[k])
    assert H_now[k] == pytest.approx(-robot.capsule_radii_m[k], abs=1e-12)


def test_the_body_model_keeps_the_forearm_clear_where_the_points_let_it_in(robot, exp1_scenario, start_q):
    """A sphere beside the forearm, between its barrier point and wrist_1's, coming at it: the points' barriers
    do not see it reach the link, the body's do (min body clearance on the meshes, MuJoCo)."""
    from fasm.evaluation.experiment import simulate
    from fasm.scenario import ObstacleSettings

    points = robot.point_positions(start_q)
    middle, wrist_1 = points[3], points[4]
    along = (wrist_1 - middle) / np.linalg.norm(wrist_1 - middle)
    side = np.cross(along, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    target = 0.5 * (middle + wrist_1)
    speed = 0.1
    obstacle = ObstacleSettings(radius_m=0.05, position_m=tuple(target + 0.30 * side),
                                velocity_m_s=tuple(-speed * side))
    base = exp1_scenario.replace(obstacles=(obstacle,), task=exp1_scenario.task.cut(2.4))
    results = {}
    for model in ("points", "body"):
        scenario = base.replace(controller=dataclasses.replace(base.cell.controller, robot_model=model))
        results[model] = simulate(scenario, robot)
    assert results["points"].min_body_clearance_m < 0.0  # a link went in with the points clear
    assert results["points"].collided_points is False
    assert results["body"].min_body_clearance_m > 0.0


def test_the_path_look_ahead_acts_on_the_body_rows():
    """PathBarrier on the body: a capsule outside the sphere's margin keeps clear of the obstacle's path (its rows
    the fallback's cheaper path slack), one inside the margin keeps the sphere's rows."""
    from fasm.controller.barriers import PathBarrier

    robot = ur5()
    q = np.array([0.3, -1.0, 1.2, -0.5, 1.0, 0.0])
    k = [c.link for c in robot.capsules].index("forearm_link")
    a0, a1 = robot.kinematics(q).segments_W[k]
    side = np.cross(a1 - a0, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    for offset, path_row in ((0.5, 1.0), (0.05, 0.0)):  # r_safe 0.01 m (R_o in it) + the forearm capsule's 6.45 cm
        centre = 0.5 * (a0 + a1) + offset * side
        estimate = ObstacleEstimate(0, 0.0, np.vstack([centre, -0.2 * side, np.zeros(3)]), TS, 0.05, 0.0)
        barrier = PathBarrier(3.0, on_body=True)
        P = robot.n_capsules
        layout = ProblemLayout(1, P, 1, False)
        C, lower = np.zeros((layout.m, layout.n)), np.full(layout.m, -np.inf)
        H_now, path = np.full((1, P), np.inf), np.zeros(layout.n_cbf_rows)
        centres = np.vstack([centre, centre - 0.2 * side * TS])
        barrier.write(TS, robot.kinematics(q), np.zeros((1, 6)), estimate, centres, 0.01, layout.n_u,
                      slot_rows(layout, 0, C, lower, H_now, path))
        assert path[k] == path_row
        if path_row:  # the path [o, o + 3 s v] runs through the forearm's axis: H is below the sphere's
            assert H_now[0, k] == pytest.approx(-0.01 - robot.capsule_radii_m[k], abs=1e-9)


def test_the_shoulders_core_is_inside_its_mesh_at_every_pan_angle():
    """The cylinder escapability counts as fixed lies inside the shoulder mesh's convex hull (what the judge
    measures) for every rotation about the pan axis: an obstacle in it meets every motion."""
    from scipy.spatial import ConvexHull

    from fasm.evaluation.escapability import SHOULDER_CORE_RADIUS_M, SHOULDER_CORE_Z_M

    hull = ConvexHull(mesh_vertices("shoulder_link"))
    angle = np.linspace(0.0, 2 * np.pi, 720, endpoint=False)
    for z in np.linspace(*SHOULDER_CORE_Z_M, 23):
        ring = np.stack([SHOULDER_CORE_RADIUS_M * np.cos(angle), SHOULDER_CORE_RADIUS_M * np.sin(angle),
                         np.full_like(angle, z)], axis=1)
        assert np.all(ring @ hull.equations[:, :3].T + hull.equations[:, 3] <= 0.0)
