"""What the escape oracle's search keeps clear and how far it is: the body's capsules or the paper's barrier points
as segments between points of a kinematic model, the spheres that cover a capsule obstacle, and the exact
point-to-segment distance as a CasADi expression (fasm.evaluation.escape, its rows)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from fasm.body import LinkCapsule
from fasm.robot import CriticalPoint, RobotModel, ur5
from fasm.scenario import ObstacleSettings


def capsule_end_points(capsules: tuple[LinkCapsule, ...]) -> tuple[CriticalPoint, ...]:
    """The ends of the capsules' axes as points on their links, start then end of each in turn."""
    return tuple(CriticalPoint(c.link, tuple(end)) for c in capsules for end in (c.start_m, c.end_m))


class Elements(NamedTuple):
    """What the search keeps clear: element e is the segment from barrier point start[e] to end[e] of `robot` (the
    same point for the paper's points) thickened by radius_m[e], kept margin_m further from every obstacle."""

    robot: RobotModel
    start: np.ndarray  # (E,) indices into robot's barrier points
    end: np.ndarray
    radius_m: np.ndarray
    margin_m: float


def search_elements(robot: RobotModel, robot_model: str, d_min_m: float) -> Elements:
    """The body's capsules (each an axis between two points of a model whose barrier points are the capsules' ends,
    with d_min as margin) or the paper's barrier points (no margin: its rows)."""
    if robot_model == "points":
        index = np.arange(robot.n_points)
        return Elements(robot, index, index, np.zeros(robot.n_points), 0.0)
    ends = ur5(capsule_end_points(robot.capsules))
    k = np.arange(robot.n_capsules)
    return Elements(ends, 1 + 2 * k, 2 + 2 * k, np.asarray(robot.capsule_radii_m, dtype=float), float(d_min_m))


def obstacle_spheres(obstacle: ObstacleSettings, excess_m: float) -> tuple[np.ndarray, float]:
    """Offsets (n, 3) [m] from the obstacle's centre and a radius [m] of spheres whose union holds the obstacle: the
    sphere itself, or for a capsule of radius R spheres of radius R + e centred along its axis at most
    2 sqrt((R + e)^2 - R^2) apart, both ends included. A point of the capsule lies within R of an axis point p, and
    p within half that spacing of a centre c (across the axis from it), so |x - c|^2 <= R^2 + spacing^2 / 4."""
    if obstacle.half_axis_W is None:
        return np.zeros((1, 3)), obstacle.radius_m
    a = obstacle.half_axis_W
    r = obstacle.radius_m + excess_m
    spacing = 2.0 * math.sqrt(r * r - obstacle.radius_m ** 2)
    n = max(2, math.ceil(2.0 * float(np.linalg.norm(a)) / spacing) + 1)
    return np.linspace(-1.0, 1.0, n)[:, None] * a[None], r


def segment_point_distance(A, B, C, inv_length2: np.ndarray):
    """Distances (1, L) between the points C (3, L) and the segments [A, B] (3, L), CasADi expressions: the
    nearest point is A + t* (B - A), t* = clamp(<C - A, B - A> inv_length2, 0, 1), inv_length2 (L,) the
    segments' constant 1 / |B - A|^2 (0 for a point). The distance is C^1 in A, B and C wherever it is positive."""
    import casadi as ca

    if not np.any(inv_length2):  # points only: their own distance
        diff = A - C
        return ca.sqrt(ca.sum1(diff * diff) + 1e-12)
    D = B - A
    t = ca.fmin(ca.fmax(ca.sum1((C - A) * D) * ca.DM(inv_length2).T, 0.0), 1.0)
    diff = A + ca.repmat(t, 3, 1) * D - C
    return ca.sqrt(ca.sum1(diff * diff) + 1e-12)
