"""Escapability of a sweep's run: what proves that no motion of the arm keeps clear of its obstacles.

A barrier point moves at most as fast as the bound `point_speed_bounds` gives; an obstacle that contains all the
point can reach is met by every motion (`inescapable_reason`). A link that no joint moves is met by an obstacle that
enters it whatever the arm does (`fixed_link_reason`). `fasm.evaluation.escape` shows the converse where it can, by
construction.
"""

from __future__ import annotations

import numpy as np

from fasm.body import FIXED_LINKS
from fasm.robot import RobotModel
from fasm.scenario import Scenario


def point_speed_bounds(robot: RobotModel, u_max_rad_s: float) -> np.ndarray:
    """An upper bound (P,) [m/s] on each barrier point's speed in every configuration when every |qd_j| <= u_max:
    the point moves at most |qd_i| r_i for joint i, and r_i, its distance from joint i's axis, is at most the
    length of the kinematic chain from joint i's origin to the point (fixed link lengths, whatever q is)."""
    model = robot.model
    bounds = []
    for fid in robot.point_frame_ids:
        frame = model.frames[fid]
        chain = []  # the joints from the point's parent joint back to the base
        j = frame.parentJoint
        while j > 0:
            chain.append(j)
            j = model.parents[j]
        reach = float(np.linalg.norm(frame.placement.translation))  # from the parent joint's origin to the point
        total = 0.0
        for j in chain:  # chain[0] is the parent joint; reach grows by each link on the way back to the base
            total += reach
            reach += float(np.linalg.norm(model.jointPlacements[j].translation))
        bounds.append(u_max_rad_s * total)
    return np.array(bounds)


def inescapable_reason(scenario: Scenario, points0_W: np.ndarray, speed_bounds_m_s: np.ndarray, dt_s: float = 0.01) -> str | None:
    """Why no controller could keep clear, or None when nothing proves it.

    Barrier point p starts at p(0) and moves at most V_p (point_speed_bounds), so at time t it lies in the ball of
    radius V_p t around p(0). If an obstacle contains that whole ball at some t, every motion of the arm collides
    there (a collision is a barrier point inside a sphere, as `fasm experiment` judges): ||p(0) - o(t)|| + V_p t <=
    R_o. The test proves inescapability; it does not
    prove the converse (the arm is one rigid chain, and the bound ignores the reaction delay), so runs counted
    escapable include some that no controller could save: the rates of docs/SAFETY.md err against us."""
    points0 = points0_W
    times = np.arange(0.0, scenario.task.duration_s + 1e-9, dt_s)
    for j, obstacle in enumerate(scenario.obstacles):
        centres = obstacle.positions_at(times)  # (T, 3)
        gap = np.linalg.norm(points0[None] - centres[:, None], axis=-1) + speed_bounds_m_s[None] * times[:, None]
        hit = np.argwhere(gap < obstacle.radius_m)
        if len(hit):
            k, p = hit[0]
            return f"obstacle {j} contains all that barrier point {p} can reach by t = {times[k]:.2f} s"
    return None


def starts_inside_margin(scenario: Scenario, points0_W: np.ndarray) -> bool:
    """Whether an obstacle starts closer to a barrier point than the controller's safe radius less R_o (the
    observer margin r_d plus d_min): H < 0 from the first estimate on, where FASM's decay rates relax the CBFSC."""
    from fasm.cell import observer_margin_m

    margin = observer_margin_m(scenario.cell) + scenario.cell.controller.d_min_m
    return any(float(np.min(np.linalg.norm(points0_W - np.asarray(o.position_at(0.0)), axis=1))) - o.radius_m < margin
               for o in scenario.obstacles)


def fixed_link_reason(scenario: Scenario, q0_rad: np.ndarray) -> str | None:
    """Why no motion keeps the body clear, or None when nothing here proves it: an obstacle enters a link no joint
    moves (fasm.body.FIXED_LINKS: the base), judged on its collision mesh at every plant substep as the sweep judges
    the body (MuJoCo), or the shoulder's core (shoulder_core_reason), or a link before the arm can move out of its
    way (starts_in_body_reason). The joint angles only place the moving links: the fixed ones are where they are
    for every q."""
    if not scenario.obstacles:
        return None
    ts, dt = scenario.cell.controller.ts_s, scenario.plant.substep_s
    n = int(round(scenario.task.duration_s / ts)) * max(1, int(round(ts / dt)))
    times = dt * np.arange(1, n + 1)  # the substeps the judge sees, t = dt, 2 dt, ...
    if not all(_misses_the_fixed_links(o, times) for o in scenario.obstacles):
        base = _base_reason(scenario, q0_rad, times)
        if base is not None:
            return base
    return shoulder_core_reason(scenario, times) or starts_in_body_reason(scenario, q0_rad)


def _base_reason(scenario: Scenario, q0_rad: np.ndarray, times: np.ndarray) -> str | None:
    """An obstacle entering the base's mesh at one of `times` [s] (MuJoCo), or None."""
    from fasm.sim.body_clearance import BodyClearanceMeter  # MuJoCo, only where the body is judged

    n = len(times)
    meter = BodyClearanceMeter.for_obstacles(scenario.obstacles)
    links = [link for link in FIXED_LINKS if link in meter.links]
    if not links:
        return None
    centres = np.stack([o.positions_at(times) for o in scenario.obstacles], axis=1)  # (S, M, 3)
    hit = meter.measure(np.tile(np.asarray(q0_rad, dtype=float), (n, 1)), centres, links, distmax_m=0.0)
    m = int(np.argmin(hit.distance_m))
    if hit.distance_m[m] >= 0.0:
        return None
    return (f"obstacle {m} enters the fixed {hit.link[m]}, which no motion moves away ({-hit.distance_m[m] * 1000:.1f} mm "
            f"deep at t = {times[hit.substep[m]]:.3f} s)")


# Every vertex of the base's collision mesh lies within this distance of base_link's origin (its mesh's farthest,
# 0.1105 m; fasm.evaluation.body_fit.mesh_vertices).
FIXED_LINKS_REACH_M = 0.111


def _misses_the_fixed_links(obstacle, times: np.ndarray) -> bool:
    """Whether the obstacle stays out of the ball about W's origin that holds the fixed links' meshes: then it
    enters none of them (a cheap test before MuJoCo's)."""
    from fasm.obstacle import obstacle_distance

    centres = obstacle.positions_at(times)
    return bool(np.all(obstacle_distance(np.zeros((1, 3)), centres[:, None, :], obstacle.half_axis_W)[:, 0]
                       - obstacle.radius_m > FIXED_LINKS_REACH_M))


# The part of the shoulder's collision mesh that every angle of the shoulder pan joint keeps in place: a cylinder
# about the joint's axis, radius 5.6 cm, from 6.4 cm below to 4.2 cm above its origin (inside the mesh's convex hull
# at every angle: tests/test_body.py). An obstacle that enters it meets every motion.
SHOULDER_CORE_RADIUS_M = 0.056
SHOULDER_CORE_Z_M = (-0.064, 0.042)


def shoulder_core_reason(scenario: Scenario, times: np.ndarray) -> str | None:
    """Why no motion keeps the shoulder clear: a sphere obstacle entering the shoulder's core (SHOULDER_CORE_*)
    at one of `times` [s]; None when none does (capsule obstacles are not judged here)."""
    from fasm.robot import ur5

    origin_z = float(ur5().model.jointPlacements[1].translation[2])  # the pan joint's origin above base_link
    lo, hi = origin_z + SHOULDER_CORE_Z_M[0], origin_z + SHOULDER_CORE_Z_M[1]
    for m, o in enumerate(scenario.obstacles):
        if o.half_axis_W is not None:
            continue
        c = o.positions_at(times)
        dz = np.maximum(np.maximum(lo - c[:, 2], c[:, 2] - hi), 0.0)
        dr = np.maximum(np.hypot(c[:, 0], c[:, 1]) - SHOULDER_CORE_RADIUS_M, 0.0)
        inside = np.flatnonzero(np.hypot(dz, dr) < o.radius_m)
        if len(inside):
            return (f"obstacle {m} enters the shoulder's core, which no motion moves away (at t = "
                    f"{times[inside[0]]:.3f} s)")
    return None


# An upper bound on the speed [m/s] of any point of the arm's link shapes when every |qd| <= 0.6 rad/s: each joint
# turns a point at most 0.6 rad/s times its distance from the axis, at most the 1.3 m of the UR5's chain from the
# shoulder to the flange plus the widest capsule's 8.4 cm, summed over the six joints.
LINK_SPEED_BOUND_M_S = 6 * 0.6 * (1.3 + 0.084)


def starts_in_body_reason(scenario: Scenario, q0_rad: np.ndarray, window_s: float = 0.1) -> str | None:
    """Why no motion keeps the body clear: at a substep t the judge sees, an obstacle is deeper in a link at the
    start configuration than any point of the arm can have moved by then. The plant holds the start until the
    first command acts, `delay_s` after t = 0, and then moves no point faster than LINK_SPEED_BOUND_M_S, so that
    depth is V max(0, t - delay); t runs to delay + `window_s`. None when no obstacle is that deep."""
    from fasm.sim.body_clearance import BodyClearanceMeter  # MuJoCo, only where the body is judged

    if not scenario.obstacles:
        return None
    dt, delay = scenario.plant.substep_s, scenario.plant.delay_s
    meter = BodyClearanceMeter.for_obstacles(scenario.obstacles)
    q0 = np.asarray(q0_rad, dtype=float)
    for t in dt * np.arange(1, int(round((delay + window_s) / dt)) + 1):
        hit = meter.measure(q0, np.array([o.position_at(t) for o in scenario.obstacles]))
        m = int(np.argmin(hit.distance_m))
        if hit.distance_m[m] < -LINK_SPEED_BOUND_M_S * max(0.0, t - delay):
            return (f"obstacle {m} is {-hit.distance_m[m] * 1000:.1f} mm deep in {hit.link[m]} at t = {t:.3f} s, "
                    "deeper than any point of the arm can have moved by then")
    return None
