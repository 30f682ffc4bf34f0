"""UR5 kinematics (paper, eqs. `jaco1`, `jaco2`) and the rotation conventions, against finite differences."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from fasm.errors import ModelError
from fasm.robot import DEFAULT_CRITICAL_POINTS, CriticalPoint, RobotModel
from fasm.rotations import (
    T_base_link_base,
    base_link_from_ur_base,
    normalized,
    quat_rate_matrix,
    quat_wxyz_from_rotation_matrix,
    quat_wxyz_from_xyzw,
    quat_xyzw_from_wxyz,
    rotation_angle_between,
    rotation_matrix_from_quat_wxyz,
    rotation_matrix_from_rotvec,
    rotvec_from_rotation_matrix,
    same_hemisphere,
    ur_base_from_base_link,
)

FD_STEP = 1e-6


def random_configurations(rng: np.random.Generator, count: int) -> np.ndarray:
    return rng.uniform(-np.pi, np.pi, size=(count, 6))


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula."""
    k = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def pinocchio_frames(robot: RobotModel, q: np.ndarray):
    """Every frame's placement in W at q, by pinocchio (the oracle of the compiled chain kinematics)."""
    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    return data.oMf


def test_the_compiled_kinematics_is_pinocchios(robot, rng):
    """Points, capsule ends, their Jacobians and the end effector's pose as pinocchio computes them on the URDF."""
    model, data = robot.model, robot.model.createData()
    P = robot.n_points
    for q in random_configurations(rng, 50):
        kin = robot.kinematics(q)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        frames = robot.point_frame_ids + [model.getFrameId(f"fasm_capsule_{k}_{e}") for k in range(robot.n_capsules)
                                          for e in (0, 1)]
        where = np.array([data.oMf[f].translation for f in frames])
        J = np.array([pin.getFrameJacobian(model, data, f, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3] for f in frames])
        np.testing.assert_allclose(np.vstack([kin.points_W, kin.segments_W.reshape(-1, 3)]), where, rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.vstack([kin.J_points, kin.J_segments.reshape(-1, 3, 6)]), J, rtol=0, atol=1e-12)
        np.testing.assert_allclose(robot.point_positions(q), where[:P], rtol=0, atol=1e-12)
        xyz_quat = pin.SE3ToXYZQUAT(data.oMf[robot.ee_frame_id])
        np.testing.assert_allclose(kin.ee_quat_wxyz, quat_wxyz_from_xyzw(xyz_quat[3:]), rtol=0, atol=1e-12)  # same sign


def test_shapes(robot, start_q):
    kin = robot.kinematics(start_q)
    P = len(DEFAULT_CRITICAL_POINTS) + 1
    assert robot.n_points == P == 7
    assert kin.points_W.shape == (P, 3)
    assert kin.J_points.shape == (P, 3, 6)
    assert kin.J_ee.shape == (7, 6)
    np.testing.assert_array_equal(kin.points_W[0], kin.ee_pos_W)
    np.testing.assert_array_equal(kin.J_points[0], kin.J_ee[:3])


def test_point_jacobians_match_finite_differences(robot, rng):
    for q in random_configurations(rng, 5):
        kin = robot.kinematics(q)
        fd = np.empty_like(kin.J_points)
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = FD_STEP
            fd[:, :, j] = (robot.kinematics(q + dq).points_W - robot.kinematics(q - dq).points_W) / (2 * FD_STEP)
        np.testing.assert_allclose(kin.J_points, fd, rtol=0, atol=1e-6)


def test_end_effector_jacobian_matches_finite_differences_of_position_and_quaternion(robot, rng):
    for q in random_configurations(rng, 5):
        kin = robot.kinematics(q)
        fd = np.empty((7, 6))
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = FD_STEP
            plus, minus = robot.kinematics(q + dq), robot.kinematics(q - dq)
            quat_plus = same_hemisphere(plus.ee_quat_wxyz, kin.ee_quat_wxyz)
            quat_minus = same_hemisphere(minus.ee_quat_wxyz, kin.ee_quat_wxyz)
            fd[:3, j] = (plus.ee_pos_W - minus.ee_pos_W) / (2 * FD_STEP)
            fd[3:, j] = (quat_plus - quat_minus) / (2 * FD_STEP)
        np.testing.assert_allclose(kin.J_ee, fd, rtol=0, atol=1e-6)


def test_end_effector_quaternion_is_unit_and_matches_the_rotation(robot, rng):
    for q in random_configurations(rng, 10):
        quat = robot.kinematics(q).ee_quat_wxyz
        assert np.linalg.norm(quat) == pytest.approx(1.0, abs=1e-12)
        rotation = pinocchio_frames(robot, q)[robot.ee_frame_id].rotation
        np.testing.assert_allclose(rotation_matrix_from_quat_wxyz(quat), rotation, atol=1e-12)


def test_shoulder_critical_point_is_on_the_base_axis(robot, rng):
    """The shoulder_link origin lies on the pan axis: it never moves, so its Jacobian is zero."""
    for q in random_configurations(rng, 3):
        kin = robot.kinematics(q)
        np.testing.assert_allclose(kin.points_W[1], [0.0, 0.0, 0.089159], atol=1e-9)
        np.testing.assert_allclose(kin.J_points[1], 0.0, atol=1e-12)


def test_inverse_kinematics_reaches_point_a(robot, exp1_scenario, start_q):
    task = exp1_scenario.task
    kin = robot.kinematics(start_q)
    target_quat = normalized(np.asarray(task.quat_wxyz))
    assert np.linalg.norm(kin.ee_pos_W - np.asarray(task.start_position_m)) < 1e-8
    assert rotation_angle_between(kin.ee_quat_wxyz, target_quat) < 1e-8
    assert np.all(np.abs(start_q) <= np.pi)


def test_inverse_kinematics_recovers_a_random_reachable_pose(robot, rng):
    q_true = rng.uniform(-1.5, 1.5, size=6)
    kin = robot.kinematics(q_true)
    q = robot.inverse_kinematics(kin.ee_pos_W, kin.ee_quat_wxyz, q_true + rng.uniform(-0.1, 0.1, size=6))
    reached = robot.kinematics(q)
    assert np.linalg.norm(reached.ee_pos_W - kin.ee_pos_W) < 1e-8
    assert rotation_angle_between(reached.ee_quat_wxyz, kin.ee_quat_wxyz) < 1e-8


def test_inverse_kinematics_of_an_unreachable_pose_raises(robot, exp1_scenario):
    task = exp1_scenario.task
    with pytest.raises(ModelError, match="out of reach"):
        robot.inverse_kinematics(np.array([3.0, 0.0, 0.2]), normalized(np.asarray(task.quat_wxyz)), np.asarray(task.ik_seed_rad))


def test_unknown_critical_point_frame_lists_the_frames():
    with pytest.raises(ModelError) as info:
        RobotModel((CriticalPoint("elbow_of_nowhere"),))
    message = str(info.value)
    assert "'elbow_of_nowhere'" in message
    for frame in ("ee_link", "forearm_link", "wrist_3_link", "base_link"):
        assert frame in message


def test_critical_point_offset_is_expressed_in_its_link_frame(robot, rng):
    offset = np.array([0.01, -0.02, 0.05])
    moved = RobotModel((CriticalPoint("forearm_link", tuple(offset)),))
    for q in random_configurations(rng, 3):
        link = pinocchio_frames(robot, q)[robot.model.getFrameId("forearm_link")]
        np.testing.assert_allclose(moved.kinematics(q).points_W[1], link.translation + link.rotation @ offset, atol=1e-12)


# ---- rotations ----


def random_unit_quaternions(rng: np.random.Generator, count: int) -> np.ndarray:
    q = rng.normal(size=(count, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_quaternion_reorderings_round_trip(rng):
    for q in random_unit_quaternions(rng, 20):
        np.testing.assert_array_equal(quat_wxyz_from_xyzw(quat_xyzw_from_wxyz(q)), q)
        np.testing.assert_array_equal(quat_xyzw_from_wxyz(q), [q[1], q[2], q[3], q[0]])


def test_rotation_matrix_and_quaternion_round_trip(rng):
    for q in random_unit_quaternions(rng, 200):
        R = rotation_matrix_from_quat_wxyz(q)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        back = quat_wxyz_from_rotation_matrix(R)
        assert back[0] >= 0.0
        np.testing.assert_allclose(back, q if q[0] >= 0 else -q, atol=1e-12)


def test_rotation_matrix_of_a_known_quaternion():
    half = np.pi / 4  # 90 degrees about z
    R = rotation_matrix_from_quat_wxyz(np.array([np.cos(half), 0.0, 0.0, np.sin(half)]))
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_rotation_angle_between_is_sign_blind(rng):
    for q in random_unit_quaternions(rng, 20):
        assert rotation_angle_between(q, -q) == 0.0
        assert rotation_angle_between(q, q) == 0.0
    axis, angle = np.array([1.0, 2.0, -0.5]), 0.7
    q0 = random_unit_quaternions(rng, 1)[0]
    R1 = rotation_about(axis, angle) @ rotation_matrix_from_quat_wxyz(q0)
    assert rotation_angle_between(q0, quat_wxyz_from_rotation_matrix(R1)) == pytest.approx(angle, abs=1e-9)
    assert rotation_angle_between(-q0, quat_wxyz_from_rotation_matrix(R1)) == pytest.approx(angle, abs=1e-9)


def test_same_hemisphere_picks_the_nearer_sign(rng):
    for q in random_unit_quaternions(rng, 20):
        ref = random_unit_quaternions(rng, 1)[0]
        out = same_hemisphere(q, ref)
        assert np.dot(out, ref) >= 0
        assert np.allclose(out, q) or np.allclose(out, -q)


def test_normalized_refuses_a_zero_quaternion():
    with pytest.raises(ValueError, match="no direction"):
        normalized(np.zeros(4))


def test_quat_rate_matrix_matches_finite_differences_of_a_rotation(rng):
    """dq/dt = G(q) omega for R(t) = exp(t [omega]x) R0, omega in the world frame."""
    h = 1e-6
    for q0 in random_unit_quaternions(rng, 20):
        omega = rng.normal(size=3)
        R0 = rotation_matrix_from_quat_wxyz(q0)
        speed = np.linalg.norm(omega)
        plus = same_hemisphere(quat_wxyz_from_rotation_matrix(rotation_about(omega, speed * h) @ R0), q0)
        minus = same_hemisphere(quat_wxyz_from_rotation_matrix(rotation_about(omega, -speed * h) @ R0), q0)
        np.testing.assert_allclose(quat_rate_matrix(q0) @ omega, (plus - minus) / (2 * h), atol=1e-7)
        # a rate tangent to the unit sphere
        assert abs(np.dot(q0, quat_rate_matrix(q0) @ omega)) < 1e-12


def test_point_positions_agree_with_kinematics(robot, rng):
    for q in random_configurations(rng, 5):
        np.testing.assert_allclose(robot.point_positions(q), robot.kinematics(q).points_W, atol=1e-12)


@pytest.mark.parametrize("axis", [(1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (0, 1, -1), (1, 1, 1)])
def test_half_turns_round_trip(axis):
    """Rotations by pi (trace -1) take the non-trace branches of Shepperd's method."""
    R = rotation_about(np.asarray(axis, dtype=float), np.pi)
    q = quat_wxyz_from_rotation_matrix(R)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation_matrix_from_quat_wxyz(q), R, atol=1e-12)
    assert abs(q[0]) < 1e-12


# UR's base frame and rotation vectors
def test_T_base_link_base_is_a_half_turn_about_z():
    T = T_base_link_base()
    assert T == pytest.approx(np.array([[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
    p, r = base_link_from_ur_base([0.4, -0.1, 0.3], [0.0, 0.0, 0.0])
    assert p == pytest.approx([-0.4, 0.1, 0.3])
    assert rotation_matrix_from_rotvec(r) == pytest.approx(T[:3, :3])  # base axes seen from base_link


def test_frame_conversion_round_trips_and_matches_the_matrices(rng):
    T = T_base_link_base()
    for _ in range(200):
        p = rng.uniform(-1, 1, 3)
        axis = rng.normal(size=3)
        r = axis / np.linalg.norm(axis) * rng.uniform(0, math.pi)
        p2, r2 = base_link_from_ur_base(p, r)
        pose_base = np.eye(4)
        pose_base[:3, :3], pose_base[:3, 3] = rotation_matrix_from_rotvec(r), p
        expected = T @ pose_base
        assert p2 == pytest.approx(expected[:3, 3])
        assert rotation_matrix_from_rotvec(r2) == pytest.approx(expected[:3, :3], abs=1e-9)
        p3, r3 = ur_base_from_base_link(p2, r2)
        assert p3 == pytest.approx(p)
        assert rotation_matrix_from_rotvec(r3) == pytest.approx(rotation_matrix_from_rotvec(r), abs=1e-9)


@pytest.mark.parametrize("rotvec", [[0, 0, 0], [1e-9, 0, 0], [math.pi, 0, 0], [0, 0, -math.pi],
                                    [math.pi / math.sqrt(2), math.pi / math.sqrt(2), 0], [0, 0, math.pi - 1e-7]])
def test_rotvec_conversions_are_stable_at_zero_and_pi(rotvec):
    R = rotation_matrix_from_rotvec(rotvec)
    assert rotation_matrix_from_rotvec(rotvec_from_rotation_matrix(R)) == pytest.approx(R, abs=1e-9)
    assert np.linalg.norm(rotvec_from_rotation_matrix(R)) <= math.pi + 1e-12


@pytest.mark.parametrize("p, r", [([0, 0], [0, 0, 0]), ([0, 0, math.nan], [0, 0, 0]), ([0, 0, 0], [0, 1])])
def test_frame_conversion_rejects_bad_input(p, r):
    with pytest.raises(ValueError):
        base_link_from_ur_base(p, r)
