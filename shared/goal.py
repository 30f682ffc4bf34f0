"""A goal for a cell's arm: a reference pose in W, checked against the cell before an operator puts it (`fasm goto`).

A goal is accepted when the robot model's inverse kinematics reaches it from one of the seeds, tried in turn (the
arm's own joints first: the controller moves from there, so that is the branch it reaches), and the joint angles it
gives lie inside the cell's joint box. Units: m, rad; frame W (URDF base_link).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple, Sequence

import numpy as np

from fasm.errors import ConfigError, ModelError
from fasm.robot import JOINT_NAMES

if TYPE_CHECKING:
    from fasm.robot import RobotModel

UR5_REACH_M = 0.85  # the UR5's reach from its shoulder, as Universal Robots state it
SHOULDER_W_M = (0.0, 0.0, 0.089159)  # the shoulder-lift axis on the base axis (the URDF's shoulder_pan -> lift)
# An elbow-up branch (exp1's ik_seed_rad) whose base is turned toward the goal: the seed when nothing better is known.
ELBOW_UP_RAD = (0.0, -0.90, 1.35, -2.0, -1.57, -0.05)


class Seed(NamedTuple):
    """Joint angles [rad] to start the inverse kinematics from, and what they are (for messages)."""

    q_rad: tuple[float, ...]
    name: str


@dataclass(frozen=True)
class Goal:
    """A checked goal: the pose [m, quaternion (w, x, y, z)] in W, the joint angles [rad] the inverse kinematics
    gives for it and the seed it started from."""

    position_W_m: tuple[float, ...]
    quat_wxyz: tuple[float, ...]
    q_rad: tuple[float, ...]
    seed: str


def elbow_up_seed(position_W_m: Sequence[float]) -> Seed:
    """The elbow-up seed with the base turned toward the goal."""
    return Seed((math.atan2(position_W_m[1], position_W_m[0]), *ELBOW_UP_RAD[1:]),
                "the elbow-up branch turned toward the goal")


def check_goal(robot: RobotModel, position_W_m: Sequence[float], quat_wxyz: Sequence[float],
               joint_min_rad: Sequence[float], joint_max_rad: Sequence[float], seeds: Sequence[Seed],
               where: str = "the cell's [controller]") -> Goal:
    """The goal if the inverse kinematics reaches the pose from one of `seeds` (in turn) inside the joint box
    [joint_min_rad, joint_max_rad]; else ConfigError saying why (out of reach, or outside the box: which joint, by
    how much) and what to do. `where` names the joint box's file for the message."""
    p = np.asarray(position_W_m, dtype=float)
    quat = np.asarray(quat_wxyz, dtype=float)
    if p.shape != (3,) or quat.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(quat))):
        raise ConfigError(f"goal {list(position_W_m)} {list(quat_wxyz)}: expected X Y Z [m] and a quaternion QW QX QY QZ")
    norm = float(np.linalg.norm(quat))
    if not 0.9 < norm < 1.1:
        raise ConfigError(f"quaternion {quat.tolist()} (norm {norm:.3f}): expected a unit quaternion QW QX QY QZ")
    quat = quat / norm
    lo, hi = np.asarray(joint_min_rad, dtype=float), np.asarray(joint_max_rad, dtype=float)
    outside: list[str] = []
    for seed in seeds:
        try:
            q = robot.inverse_kinematics(p, quat, np.asarray(seed.q_rad, dtype=float))
        except ModelError:
            continue
        bad = [i for i in range(len(q)) if not lo[i] <= q[i] <= hi[i]]
        if not bad:
            return Goal(tuple(p.tolist()), tuple(quat.tolist()), tuple(q.tolist()), seed.name)
        outside.append(f"from {seed.name} it puts " + ", ".join(
            f"{JOINT_NAMES[i]} at {q[i]:+.3f} rad, outside [{lo[i]:g}, {hi[i]:g}]" for i in bad))
    pose = f"p = {np.round(p, 4).tolist()} m, q_wxyz = {np.round(quat, 4).tolist()}"
    if outside:
        raise ConfigError(f"goal {pose} is outside the joint box of {where}: the inverse kinematics reaches it, but "
                          f"{'; '.join(outside)}; give another position or orientation (or widen joint_min_rad / "
                          "joint_max_rad in the cell file, if the cell allows it)")
    reach = float(np.linalg.norm(p - np.asarray(SHOULDER_W_M)))
    raise ConfigError(f"goal {pose} is out of the arm's reach: the inverse kinematics finds no joint angles for it "
                      f"from {', '.join(s.name for s in seeds)}; it is {reach:.3f} m from the shoulder (the UR5 "
                      f"reaches {UR5_REACH_M} m, less near its base and for orientations the wrist cannot take): "
                      "give a nearer position or another orientation")
