"""A goal for a real cell: `fasm goto` checks a pose against the cell (inverse kinematics, joint box) and puts it as
the operator, and moves an emulated cell's arm there; `fasm scenarios show S --start-joints` gives the joints to jog
the arm to, in PolyScope's degrees, with the flange's pose in UR's base frame."""

from __future__ import annotations

import math
import os
import queue
import signal
import subprocess
import threading

import numpy as np
import pytest

from fasm.cell import load_cell
from fasm.errors import ConfigError
from fasm.goal import Seed, check_goal, elbow_up_seed
from fasm.robot import ur5
from fasm.scenario import initial_configuration, load_scenario
from fasm.evaluation.launcher import credentials
from stack_helpers import FASM, start_emulator, time_limit

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`

BOX = load_cell("ur5-cell").controller
START = load_scenario("exp1-large-fast")


def pose_at(q) -> tuple[np.ndarray, np.ndarray]:
    kin = ur5().kinematics(np.asarray(q, dtype=float))
    return kin.ee_pos_W, kin.ee_quat_wxyz


def test_a_reachable_goal_gives_joints_inside_the_box_that_place_the_end_effector_there():
    q_true = np.array([0.5, -1.1, 1.5, -2.1, -1.5, -0.4])
    p, quat = pose_at(q_true)
    goal = check_goal(ur5(), p, quat, BOX.joint_min_rad, BOX.joint_max_rad, [Seed(tuple(q_true + 0.1), "near")])
    assert goal.seed == "near"
    np.testing.assert_allclose(goal.q_rad, q_true, atol=1e-6)  # the branch the seed is on
    p2, quat2 = pose_at(goal.q_rad)
    assert np.linalg.norm(p2 - p) < 1e-9 and abs(abs(float(quat2 @ quat)) - 1.0) < 1e-9


def test_a_goal_out_of_reach_is_refused_saying_why_and_what_to_do():
    p = (1.2, 0.3, 0.4)
    with pytest.raises(ConfigError) as e:
        check_goal(ur5(), p, START.task.quat_wxyz, BOX.joint_min_rad, BOX.joint_max_rad, [elbow_up_seed(p)])
    message = str(e.value)
    assert "out of the arm's reach" in message and "give a nearer position or another orientation" in message
    assert f"{math.dist(p, (0.0, 0.0, 0.089159)):.3f} m from the shoulder" in message, message


def test_a_goal_whose_joints_leave_the_box_is_refused_naming_the_joint():
    q_out = np.array([0.5, -1.1, 1.5, -2.1, -1.5, 0.6])  # wrist_3 at 0.6 rad: the box is [-2, 0]
    p, quat = pose_at(q_out)
    seeds = [Seed(tuple(q_out), "the arm's joints"), elbow_up_seed(p)]
    with pytest.raises(ConfigError) as e:
        check_goal(ur5(), p, quat, BOX.joint_min_rad, BOX.joint_max_rad, seeds, "ur5-cell.toml [controller]")
    message = str(e.value)
    assert "outside the joint box of ur5-cell.toml [controller]" in message, message
    assert "from the arm's joints it puts wrist_3_joint at +0.600 rad, outside [-2, 0]" in message, message
    assert "give another position or orientation" in message


def test_a_goal_takes_a_unit_quaternion():
    with pytest.raises(ConfigError, match="expected a unit quaternion QW QX QY QZ"):
        check_goal(ur5(), (0.5, 0.2, 0.3), (2.0, 0.0, 0.0, 0.0), BOX.joint_min_rad, BOX.joint_max_rad, [])


def ur_dh_flange(q) -> np.ndarray:
    """The flange's pose in UR's base frame from Universal Robots' published DH parameters of the UR5: a model of
    its own, independent of the URDF."""
    d = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
    a = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
    alpha = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
    T = np.eye(4)
    for th, di, ai, al in zip(q, d, a, alpha):
        ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(al), math.sin(al)
        T = T @ np.array([[ct, -st * ca, st * sa, ai * ct], [st, ct * ca, -ct * sa, ai * st], [0, sa, ca, di],
                          [0, 0, 0, 1]])
    return T


def test_start_joints_are_the_gateways_start_pose_in_polyscope_degrees_with_the_flange_in_ur_base(capsys):
    from fasm.cli import main
    from fasm.rotations import rotation_matrix_from_rotvec

    assert main(["scenarios", "show", "exp1-large-fast", "--start-joints"]) == 0
    out = capsys.readouterr().out
    q = initial_configuration(START, ur5())
    rows = [line.split() for line in out.splitlines() if line.strip().startswith(("Base", "Shoulder", "Elbow", "Wrist"))]
    assert [r[-1] for r in rows] == [f"{v:.4f}" for v in q]  # radians
    assert [r[-2] for r in rows] == [f"{v:.2f}" for v in np.degrees(q)]  # degrees, as PolyScope shows them
    assert [r[0] for r in rows] == ["Base", "Shoulder", "Elbow", "Wrist", "Wrist", "Wrist"]
    flange = out.split("no TCP offset: ", 1)[1].split(", ")
    values = [float(part.split()[1]) for part in flange]
    T = ur_dh_flange(q)
    np.testing.assert_allclose(values[:3], 1e3 * T[:3, 3], atol=0.1)  # mm, UR's base frame
    np.testing.assert_allclose(rotation_matrix_from_rotvec(values[3:]), T[:3, :3], atol=1e-3)


def test_start_joints_of_a_cell_say_it_has_none(capsys):
    from fasm.cli import main

    assert main(["scenarios", "show", "ur5-cell", "--start-joints"]) == 2
    assert "ur5-cell is a cell: it has no start pose" in capsys.readouterr().err


def lines_of(proc: subprocess.Popen) -> queue.Queue:
    """The process's stdout, line by line, as it comes."""
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    return lines


def goto(*argv: str, endpoint: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "FASM_ZENOH_PASSWORD": credentials()["operator"]}
    return subprocess.run(FASM + ["goto", *argv, "--connect", endpoint, "--timeout-s", "20"], env=env,
                          capture_output=True, text=True, timeout=60)


@pytest.mark.flaky(reruns=1)  # wall-clock motion on a shared 2-core machine: rerun, never loosened
def test_goto_moves_an_emulated_cells_arm_to_a_reachable_pose_and_refuses_an_unreachable_one(tmp_path):
    """`fasm up ur5-cell --plant ur` holds the arm where it stands; `fasm goto` (identity operator) moves it to the
    goal within 5 mm, and refuses a pose out of reach, which does not move it."""
    q0 = initial_configuration(START, ur5())
    emu = start_emulator(("--q0-rad", *map(repr, q0.tolist())), first_octet=200)
    stack = subprocess.Popen(FASM + ["up", "ur5-cell", "--plant", "ur", "--robot-ip", emu.ip, "--out", str(tmp_path)],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        with time_limit(90):
            lines = lines_of(stack)
            while "the router listens on" not in (line := lines.get(timeout=30)):
                pass
            endpoint = line.split("the router listens on ", 1)[1].split(";", 1)[0]
            p0, quat0 = pose_at(q0)
            target = p0 + np.array([-0.03, -0.04, 0.03])
            there = goto(*map(repr, target.tolist()), "--wait-s", "30", "--tolerance-m", "0.004", endpoint=endpoint)
            assert there.returncode == 0, there.stdout + there.stderr
            assert "fasm goto: put the reference pose" in there.stdout and "inverse kinematics from the arm's joints" \
                in there.stdout and "fasm goto: there:" in there.stdout, there.stdout
            q_there = np.array(emu.status()["q"])
            p, quat = pose_at(q_there)
            assert np.linalg.norm(p - target) < 0.005 and abs(float(quat @ quat0)) > math.cos(0.01)
            refused = goto("1.2", "0.3", "0.4", endpoint=endpoint)
            assert refused.returncode == 2 and "out of the arm's reach" in refused.stderr, refused.stderr
            assert "put the reference pose" not in refused.stdout
            p_after, _ = pose_at(np.array(emu.status()["q"]))
            assert np.linalg.norm(p_after - target) < 0.005  # still at the goal
    finally:
        stack.send_signal(signal.SIGINT)
        try:
            stack.wait(timeout=30)
        except subprocess.TimeoutExpired:  # fail, but leave no stack running for the next test
            os.killpg(stack.pid, signal.SIGKILL)
            stack.wait()
            raise AssertionError("`fasm up` did not stop within 30 s of Ctrl-C") from None
        finally:
            emu.stop()
    print(f"goto: {np.linalg.norm(p - target) * 1e3:.2f} mm from the goal")
