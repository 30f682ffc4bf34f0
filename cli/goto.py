"""`fasm goto X Y Z [QW QX QY QZ]`: a reference pose for a cell's arm, checked against the cell (fasm.goal: the
inverse kinematics reaches it inside the joint box) and put as the operator on the key the controller follows."""

from __future__ import annotations

import argparse
import math
import threading
import time
from typing import Any

import numpy as np

from fasm.cli.common import keys
from fasm.errors import ConfigError, FasmError


class _LatestState:
    """The newest joint angles [rad] on the joint-state key (None before the first), and an event set by each."""

    def __init__(self) -> None:
        self.q_rad: np.ndarray | None = None
        self.fresh = threading.Event()

    def __call__(self, sample: Any) -> None:
        from fasm.messages import JointState, MessageError

        try:
            self.q_rad = JointState.decode(sample.payload.to_bytes()).q_rad
        except MessageError:
            return
        self.fresh.set()


def _seeds(q_now: np.ndarray | None, scenario: Any, position: tuple[float, ...]) -> list:
    """The inverse kinematics' seeds in turn: the arm's joints, the scenario's start branch, the elbow-up one."""
    from fasm.goal import Seed, elbow_up_seed

    seeds = [Seed(tuple(q_now.tolist()), "the arm's joints")] if q_now is not None else []
    if scenario is not None:
        seeds.append(Seed(tuple(scenario.task.ik_seed_rad), f"{scenario.source_name} ik_seed_rad"))
    return seeds + [elbow_up_seed(position)]


def _orientation(args: argparse.Namespace, q_now: np.ndarray | None, scenario: Any, robot: Any) -> tuple[float, ...]:
    """The goal's quaternion: the one given, else the arm's own, else the scenario's task's."""
    if args.quat:
        if len(args.quat) != 4:
            raise ConfigError(f"goto {' '.join(map(str, args.quat))}: after X Y Z give all four of QW QX QY QZ, or none "
                              "(the arm keeps its orientation)")
        return tuple(args.quat)
    if q_now is not None:
        return tuple(robot.kinematics(q_now).ee_quat_wxyz.tolist())
    if scenario is not None:
        return tuple(scenario.task.quat_wxyz)
    raise ConfigError("no joint state came, so the arm's orientation is unknown: give QW QX QY QZ after X Y Z")


def _errors(robot: Any, q_rad: np.ndarray, goal: Any) -> tuple[float, float]:
    """The end effector's distance [m] and rotation angle [rad] from the goal at q_rad."""
    from fasm.rotations import rotation_angle_between

    kin = robot.kinematics(q_rad)
    return (float(np.linalg.norm(kin.ee_pos_W - np.asarray(goal.position_W_m))),
            rotation_angle_between(kin.ee_quat_wxyz, np.asarray(goal.quat_wxyz)))


def _wait_until_there(state: _LatestState, robot: Any, goal: Any, wait_s: float, tolerance_m: float) -> None:
    """Follow the joint state until the end effector is within tolerance_m of the goal; FasmError after wait_s."""
    deadline = time.monotonic() + wait_s
    error_m = error_rad = math.nan
    while time.monotonic() < deadline:
        state.fresh.clear()
        if state.q_rad is not None:
            error_m, error_rad = _errors(robot, state.q_rad, goal)
            if error_m <= tolerance_m:
                print(f"fasm goto: there: the end effector is {error_m * 1e3:.2f} mm and {error_rad:.4f} rad from the "
                      "goal", flush=True)
                return
        state.fresh.wait(0.1)
    raise FasmError(f"the arm did not reach the goal within {wait_s:g} s: the end effector is {error_m * 1e3:.1f} mm "
                    f"and {error_rad:.3f} rad from it (an obstacle in the way, or the controller braking: see its log)")


def cmd_goto(args: argparse.Namespace) -> int:
    """Check the goal against the cell, put it as the reference pose and say what was put."""
    from fasm.cell import load_cell_or_scenario
    from fasm.goal import check_goal
    from fasm.messages import ReferencePose
    from fasm.robot import ur5
    from fasm.transport import connection_from_args, open_session

    cell, scenario = load_cell_or_scenario(args.cell)
    robot, k = ur5(), keys(args, cell)
    position = (args.x_m, args.y_m, args.z_m)
    session = open_session(connection_from_args(args))
    try:
        state = _LatestState()
        session.declare_subscriber(k.joint_state, state)
        if not state.fresh.wait(args.timeout_s):
            print(f"fasm goto: no joint state on {k.joint_state} within {args.timeout_s:g} s: the goal is checked "
                  "from the seeds alone", flush=True)
        q_now = state.q_rad
        goal = check_goal(robot, position, _orientation(args, q_now, scenario, robot), cell.controller.joint_min_rad,
                          cell.controller.joint_max_rad, _seeds(q_now, scenario, position), cell.where("controller"))
        publisher = session.declare_publisher(k.reference)
        deadline = time.monotonic() + args.timeout_s
        while not publisher.matching_status.matching:  # the controller's subscription has reached this session
            if time.monotonic() > deadline:
                raise FasmError(f"no controller follows {k.reference} (none subscribed within {args.timeout_s:g} s): "
                                f"start the stack first (`fasm up {args.cell} --plant ur --robot-ip IP`) and give "
                                "its router with --connect")
            time.sleep(0.02)
        publisher.put(ReferencePose(0, time.time(), np.asarray(goal.position_W_m), np.asarray(goal.quat_wxyz)).encode())
        q = np.asarray(goal.q_rad)
        print(f"fasm goto: put the reference pose p_W = {np.round(goal.position_W_m, 4).tolist()} m, q_wxyz = "
              f"{np.round(goal.quat_wxyz, 4).tolist()} on {k.reference}\n"
              f"  inverse kinematics from {goal.seed}, inside the joint box of {cell.where('controller')}:\n"
              f"  q = {np.round(q, 4).tolist()} rad = {np.round(np.degrees(q), 2).tolist()} deg", flush=True)
        if args.wait_s > 0:
            _wait_until_there(state, robot, goal, args.wait_s, args.tolerance_m)
    finally:
        session.close()
    return 0


def add_goto(sub: Any) -> None:
    """`fasm goto`."""
    from fasm.transport import add_connection_args

    p = sub.add_parser("goto", help="give a cell's arm a goal: put a reference pose in W, checked against the cell",
                       usage="fasm goto X Y Z [QW QX QY QZ] [options]",
                       description="Put a reference pose in W (URDF base_link) for the controller to follow, as the "
                       "identity operator, after checking it against the cell: the robot model's inverse kinematics "
                       "must reach it (seeded with the arm's current joints, then the scenario's ik_seed_rad, then an "
                       "elbow-up branch) with joint angles inside the cell's joint box. Prints the pose and the joint "
                       "angles it put; refuses, saying why, a pose out of reach or outside the box (nothing is put).")
    p.add_argument("x_m", type=float, metavar="X", help="the goal's x in W [m]")
    p.add_argument("y_m", type=float, metavar="Y", help="the goal's y in W [m]")
    p.add_argument("z_m", type=float, metavar="Z", help="the goal's z in W [m]")
    p.add_argument("quat", type=float, nargs="*", metavar="Q", help="QW QX QY QZ: the goal's orientation as a unit "
                   "quaternion in W (default: the arm's own, else the scenario's task's)")
    p.add_argument("--cell", default="ur5-cell", metavar="CELL_OR_SCENARIO", help="the cell or scenario the stack "
                   "runs (`fasm up CELL_OR_SCENARIO --plant ur`): its joint box and robot")
    p.add_argument("--robot", help="robot name in the key expressions (default: the cell's robot, ur5)")
    p.add_argument("--timeout-s", type=float, default=5.0, metavar="S", help="wait this long for the arm's joint "
                   "state and for the controller's subscription [s]")
    p.add_argument("--wait-s", type=float, default=0.0, metavar="S", help="then follow the arm this long until it "
                   "is within --tolerance-m of the goal, an error if it is not (0: put the goal and return) [s]")
    p.add_argument("--tolerance-m", type=float, default=0.005, metavar="M", help="with --wait-s: how near the end "
                   "effector must come [m]")
    add_connection_args(p, "operator")
    p.set_defaults(func=cmd_goto)
