"""The UR5 of example-robot-data, loaded with pinocchio: critical points, end-effector pose and their Jacobians.

World frame W is the URDF's `base_link` (docs/DECISIONS.md, "The joint box and the world frame").
Joint order is the URDF's: shoulder_pan, shoulder_lift, elbow, wrist_1, wrist_2, wrist_3.
"""

from __future__ import annotations

import functools
import importlib.metadata
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import njit

from fasm.body import LinkCapsule, body_capsules
from fasm.errors import ModelError
from fasm.rotations import rotation_matrix_from_quat_wxyz

URDF_IN_WHEEL = "ur_description/urdf/ur5_robot.urdf"
END_EFFECTOR_FRAME = "ee_link"
JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)


@dataclass(frozen=True)
class CriticalPoint:
    """A point fixed on a link: `offset_m` is expressed in the frame of `frame` [m]."""

    frame: str
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


# One point on every moving link of the UR5, as in the paper (six in all): link midpoints where the link is long.
DEFAULT_CRITICAL_POINTS = (
    CriticalPoint("shoulder_link", (0.0, 0.0, 0.0)),
    CriticalPoint("upper_arm_link", (0.0, -0.06, 0.2125)),
    CriticalPoint("forearm_link", (0.0, 0.0, 0.196)),
    CriticalPoint("wrist_1_link", (0.0, 0.0, 0.0)),
    CriticalPoint("wrist_2_link", (0.0, 0.0, 0.0)),
    CriticalPoint("wrist_3_link", (0.0, 0.0, 0.0)),
)


class Kinematics(NamedTuple):
    """Kinematic quantities at one configuration, all in the world frame W.

    `points_W` (P+1, 3) and `J_points` (P+1, 3, 6) hold the barrier points: row 0 is the end-effector origin, rows
    1..P the critical points. `J_ee` (7, 6) maps joint velocities [rad/s] to d/dt (position [m], quat_wxyz).
    `segments_W` (K, 2, 3) and `J_segments` (K, 2, 3, 6) hold the ends of the body model's capsule axes
    (RobotModel.capsules, their radii in `capsule_radii_m` (K,)).
    """

    points_W: np.ndarray
    J_points: np.ndarray
    ee_pos_W: np.ndarray
    ee_quat_wxyz: np.ndarray
    J_ee: np.ndarray
    segments_W: np.ndarray
    J_segments: np.ndarray
    capsule_radii_m: np.ndarray


def example_robot_data_dir() -> Path:
    """The `robots/` folder inside the installed example-robot-data wheel."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as e:
        raise ModelError(
            "the UR5 model comes from the example-robot-data wheel, which is not installed: "
            "run `make venv` (or `pip install example-robot-data`)"
        ) from e
    for file in dist.files or ():
        if str(file).endswith(URDF_IN_WHEEL):
            urdf = Path(str(dist.locate_file(file)))
            if urdf.is_file():
                return urdf.parents[2]
    raise ModelError(
        f"example-robot-data {dist.version} is installed but holds no {URDF_IN_WHEEL}: "
        "reinstall it with `pip install --force-reinstall example-robot-data`"
    )


def ur5_urdf_path() -> Path:
    """Path of `ur5_robot.urdf` inside the installed example-robot-data wheel."""
    return example_robot_data_dir() / URDF_IN_WHEEL


class RobotModel:
    """UR5 kinematics for a fixed set of critical points and body capsules (fasm.body).

    Holds a pinocchio model and its `Data` workspace; `kinematics(q)` is a function of q alone.
    """

    def __init__(self, critical_points: tuple[CriticalPoint, ...] = DEFAULT_CRITICAL_POINTS,
                 capsules: tuple[LinkCapsule, ...] | None = None) -> None:
        import pinocchio as pin

        self._pin = pin
        self.model = pin.buildModelFromUrdf(str(ur5_urdf_path()))
        if tuple(self.model.names[1:]) != JOINT_NAMES:
            raise ModelError(f"unexpected joints in {ur5_urdf_path()}: {list(self.model.names[1:])}, expected {JOINT_NAMES}")
        self.critical_points = tuple(critical_points)
        self.ee_frame_id = self._frame_id(END_EFFECTOR_FRAME)
        self.point_frame_ids = [self.ee_frame_id]
        for i, point in enumerate(self.critical_points):
            parent = self.model.frames[self._frame_id(point.frame)]
            placement = parent.placement * pin.SE3(np.eye(3), np.asarray(point.offset_m, dtype=float))
            frame = pin.Frame(f"fasm_critical_point_{i}", parent.parentJoint, placement, pin.FrameType.OP_FRAME)
            self.point_frame_ids.append(self.model.addFrame(frame))
        self.capsules = body_capsules() if capsules is None else tuple(capsules)
        self._end_frame_ids = []  # the capsules' segment ends, (start, end) of each in turn
        for i, capsule in enumerate(self.capsules):
            parent = self.model.frames[self._frame_id(capsule.link)]
            for e, end in enumerate((capsule.start_m, capsule.end_m)):
                placement = parent.placement * pin.SE3(np.eye(3), np.asarray(end, dtype=float))
                frame = pin.Frame(f"fasm_capsule_{i}_{e}", parent.parentJoint, placement, pin.FrameType.OP_FRAME)
                self._end_frame_ids.append(self.model.addFrame(frame))
        self.capsule_radii_m = np.array([c.radius_m for c in self.capsules])
        self._all_frame_ids = self.point_frame_ids + self._end_frame_ids
        # each point as its parent joint and its position in that joint's frame: kinematics places them all from
        # the six joint placements in one array operation (faster than a binding call for each frame)
        frames = [self.model.frames[fid] for fid in self._all_frame_ids]
        self._parent = np.array([f.parentJoint for f in frames])
        self._local = np.array([f.placement.translation for f in frames])
        self._ee_joint = self.model.frames[self.ee_frame_id].parentJoint
        self._ee_placement = self.model.frames[self.ee_frame_id].placement.homogeneous.copy()
        self.data = self.model.createData()
        self.nq = self.model.nq
        self._joint_placements, self._joint_axes = _revolute_chain(pin, self.model)
        # _moved_by[p, v] = 1 when velocity v moves point p (the joints between the base and its link)
        self._moved_by = np.zeros((len(self._all_frame_ids), self.model.nv))
        for p, fid in enumerate(self._all_frame_ids):
            for joint in self.model.supports[self.model.frames[fid].parentJoint]:
                if joint > 0:
                    self._moved_by[p, self.model.joints[joint].idx_v] = 1.0

    @property
    def n_capsules(self) -> int:
        """Number of body capsules."""
        return len(self.capsules)

    @property
    def n_points(self) -> int:
        """Number of barrier points: the end effector plus the critical points."""
        return len(self.point_frame_ids)

    def _frame_id(self, name: str) -> int:
        if not self.model.existFrame(name):
            names = sorted({f.name for f in self.model.frames if not f.name.startswith("fasm_")})
            raise ModelError(f"frame {name!r} is not in the UR5 model; frames are: {', '.join(names)}")
        return self.model.getFrameId(name)

    def kinematics(self, q: np.ndarray) -> Kinematics:
        """Positions and Jacobians of every barrier point and capsule end, and the end-effector pose, at joint angles
        q [rad]: the chain's forward kinematics in one compiled kernel (`_chain_kinematics`; tests/test_robot.py
        holds it to pinocchio's frames and Jacobians)."""
        q = kernel_array(q)
        n = len(self._parent)
        every, J_every = np.empty((n, 3)), np.empty((n, 3, self.nq))
        J_ee, quat_wxyz = np.empty((7, self.nq)), np.empty(4)
        _chain_kinematics(q, self._joint_placements, self._joint_axes, self._parent, self._local, self._moved_by,
                          self._ee_joint, self._ee_placement, every, J_every, J_ee, quat_wxyz)
        P, K = len(self.point_frame_ids), len(self.capsules)
        points = every[:P]
        return Kinematics(points, J_every[:P], points[0].copy(), quat_wxyz, J_ee, every[P:].reshape(K, 2, 3),
                          J_every[P:].reshape(K, 2, 3, self.nq), self.capsule_radii_m)

    def frame_pose_W(self, q: np.ndarray, frame: str) -> tuple[np.ndarray, np.ndarray]:
        """The position (3,) [m] and rotation matrix (3, 3) in W of a frame of the URDF (e.g. "tool0") at q [rad]."""
        fid = self._frame_id(frame)
        self._pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        pose = self.data.oMf[fid]
        return np.array(pose.translation), np.array(pose.rotation)

    def point_positions(self, q: np.ndarray) -> np.ndarray:
        """Barrier-point positions (P+1, 3) [m] in W at q, without Jacobians (row 0: end effector); q of shape
        (S, 6) gives them at each of S configurations, (S, P+1, 3)."""
        q = kernel_array(q)
        P = len(self.point_frame_ids)
        many = q.reshape(-1, self.nq)
        out = np.empty((len(many), P, 3))
        _chain_points(many, self._joint_placements, self._joint_axes, self._parent[:P], self._local[:P], out)
        return out.reshape(*q.shape[:-1], P, 3)

    def inverse_kinematics(
        self,
        ee_pos_W: np.ndarray,
        ee_quat_wxyz: np.ndarray,
        q_seed: np.ndarray,
        tol: float = 1e-10,
        max_iter: int = 200,
    ) -> np.ndarray:
        """Joint angles [rad] placing the end effector at the pose, found by damped Newton steps from `q_seed`."""
        pin = self._pin
        target = pin.SE3(rotation_matrix_from_quat_wxyz(ee_quat_wxyz), np.asarray(ee_pos_W, dtype=float))
        q = np.asarray(q_seed, dtype=float).copy()
        for _ in range(max_iter):
            pin.framesForwardKinematics(self.model, self.data, q)
            err = pin.log6(self.data.oMf[self.ee_frame_id].actInv(target)).vector
            if float(np.linalg.norm(err)) < tol:
                return (q + np.pi) % (2 * np.pi) - np.pi
            J = pin.computeFrameJacobian(self.model, self.data, q, self.ee_frame_id, pin.ReferenceFrame.LOCAL)
            q = q + J.T @ np.linalg.solve(J @ J.T + 1e-10 * np.eye(6), err)
        raise ModelError(
            f"no inverse-kinematics solution near q_seed={np.round(q_seed, 3).tolist()} for the end-effector pose "
            f"p={list(ee_pos_W)} m, q_wxyz={list(ee_quat_wxyz)}: the pose may be out of reach; give a closer seed"
        )


def kernel_array(x) -> np.ndarray:
    """`x` as the kernels take it: float, C-contiguous and writable (a decoded message's arrays are read-only views,
    which numba would compile a second signature for), copied only when it is not already."""
    return np.require(x, dtype=float, requirements=("C", "W"))


@functools.lru_cache(maxsize=8)
def ur5(critical_points: tuple[CriticalPoint, ...] = DEFAULT_CRITICAL_POINTS,
        capsules: tuple[LinkCapsule, ...] | None = None) -> RobotModel:
    """A shared UR5 model for one set of critical points and body capsules (default: the links', no tool), built
    once: parsing the URDF takes milliseconds."""
    return RobotModel(critical_points, capsules)


def _revolute_chain(pin, model) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's placement in its parent's frame (homogeneous, (nj, 4, 4)) and its rotation axis in its own frame
    ((nj, 3)), for a serial chain of revolute joints (joint j's parent is j - 1; index 0 is the universe)."""
    nj = model.njoints
    if any(model.parents[j] != j - 1 for j in range(1, nj)) or model.nq != nj - 1 or model.nv != nj - 1:
        raise ModelError(f"{ur5_urdf_path()}: the kinematics expect a serial chain of one-axis revolute joints")
    data = model.createData()
    pin.computeJointJacobians(model, data, pin.neutral(model))  # data.J[3:, j] = R_j axis_j
    placements = np.zeros((nj, 4, 4))
    axes = np.zeros((nj, 3))
    placements[0] = np.eye(4)
    for j in range(1, nj):
        placements[j] = model.jointPlacements[j].homogeneous
        axes[j] = data.oMi[j].rotation.T @ data.J[3:, model.joints[j].idx_v]
        if not np.isclose(np.linalg.norm(axes[j]), 1.0):
            raise ModelError(f"{ur5_urdf_path()}: joint {model.names[j]} is not a revolute joint about one axis")
    return placements, axes


@njit(cache=True, nogil=True)
def _joint_frames(q: np.ndarray, placements: np.ndarray, axes: np.ndarray, oMi: np.ndarray) -> None:
    """oMi[j] = oMi[j - 1] placements[j] Rot(axes[j], q[j - 1]): every joint's frame in W (oMi[0] the universe)."""
    oMi[0] = placements[0]
    local = np.empty((4, 4))
    for j in range(1, placements.shape[0]):
        ax, ay, az = axes[j, 0], axes[j, 1], axes[j, 2]
        c, s = np.cos(q[j - 1]), np.sin(q[j - 1])
        v = 1.0 - c
        rot = np.array([[c + ax * ax * v, ax * ay * v - az * s, ax * az * v + ay * s],
                        [ay * ax * v + az * s, c + ay * ay * v, ay * az * v - ax * s],
                        [az * ax * v - ay * s, az * ay * v + ax * s, c + az * az * v]])
        P = placements[j]
        for r in range(3):  # local = placements[j] [rot 0; 0 1]
            for k in range(3):
                local[r, k] = P[r, 0] * rot[0, k] + P[r, 1] * rot[1, k] + P[r, 2] * rot[2, k]
            local[r, 3] = P[r, 3]
        local[3, 0], local[3, 1], local[3, 2], local[3, 3] = 0.0, 0.0, 0.0, 1.0
        oMi[j] = oMi[j - 1] @ local


@njit(cache=True, nogil=True)
def _chain_points(q: np.ndarray, placements: np.ndarray, axes: np.ndarray, parent: np.ndarray, local: np.ndarray,
                  out: np.ndarray) -> None:
    """out[s, p]: point p (local[p] in joint parent[p]'s frame) in W at each configuration q[s]."""
    oMi = np.empty((placements.shape[0], 4, 4))
    for i in range(q.shape[0]):
        _joint_frames(q[i], placements, axes, oMi)
        _place_points(oMi, parent, local, out[i])


@njit(cache=True, nogil=True)
def _quat_wxyz_from_rotation(R: np.ndarray, out: np.ndarray) -> None:
    """The unit quaternion (w, x, y, z) of rotation R, by Eigen's branch rule (pinocchio's: the same sign)."""
    t = R[0, 0] + R[1, 1] + R[2, 2]
    if t > 0.0:
        t = np.sqrt(t + 1.0)
        out[0] = 0.5 * t
        t = 0.5 / t
        out[1], out[2], out[3] = (R[2, 1] - R[1, 2]) * t, (R[0, 2] - R[2, 0]) * t, (R[1, 0] - R[0, 1]) * t
    else:
        i = 0
        if R[1, 1] > R[0, 0]:
            i = 1
        if R[2, 2] > R[i, i]:
            i = 2
        j, k = (i + 1) % 3, (i + 2) % 3
        t = np.sqrt(R[i, i] - R[j, j] - R[k, k] + 1.0)
        out[1 + i] = 0.5 * t
        t = 0.5 / t
        out[0] = (R[k, j] - R[j, k]) * t
        out[1 + j] = (R[j, i] + R[i, j]) * t
        out[1 + k] = (R[k, i] + R[i, k]) * t


@njit(cache=True, nogil=True)
def _chain_kinematics(q: np.ndarray, placements: np.ndarray, axes: np.ndarray, parent: np.ndarray, local: np.ndarray,
                      moved_by: np.ndarray, ee_joint: int, ee_placement: np.ndarray, every: np.ndarray,
                      J_every: np.ndarray, J_ee: np.ndarray, quat_wxyz: np.ndarray) -> None:
    """Every point in W (`every`) with its Jacobian (`J_every`), the end effector's quaternion and J_ee (see
    `_point_jacobians`), from the joint frames at q."""
    nj = placements.shape[0]
    oMi = np.empty((nj, 4, 4))
    _joint_frames(q, placements, axes, oMi)
    _place_points(oMi, parent, local, every)
    J_W = np.empty((6, nj - 1))  # joint j's motion: linear velocity of W's origin p_j x w_j, angular w_j, in W
    for j in range(1, nj):
        R = oMi[j]
        w = np.array([R[0, 0] * axes[j, 0] + R[0, 1] * axes[j, 1] + R[0, 2] * axes[j, 2],
                      R[1, 0] * axes[j, 0] + R[1, 1] * axes[j, 1] + R[1, 2] * axes[j, 2],
                      R[2, 0] * axes[j, 0] + R[2, 1] * axes[j, 1] + R[2, 2] * axes[j, 2]])
        px, py, pz = R[0, 3], R[1, 3], R[2, 3]
        J_W[0, j - 1], J_W[1, j - 1], J_W[2, j - 1] = py * w[2] - pz * w[1], pz * w[0] - px * w[2], px * w[1] - py * w[0]
        J_W[3, j - 1], J_W[4, j - 1], J_W[5, j - 1] = w[0], w[1], w[2]
    ee = oMi[ee_joint] @ ee_placement
    _quat_wxyz_from_rotation(ee[:3, :3], quat_wxyz)
    w, x, y, z = quat_wxyz[0], quat_wxyz[1], quat_wxyz[2], quat_wxyz[3]
    G = 0.5 * np.array([[-x, -y, -z], [w, z, -y], [-z, w, x], [y, -x, w]])  # fasm.rotations.quat_rate_matrix
    _point_jacobians(J_W, every, moved_by, G, J_every, J_ee)


@njit(cache=True, nogil=True)
def _point_jacobians(J_W: np.ndarray, points_W: np.ndarray, moved_by: np.ndarray, G: np.ndarray,
                     J_points: np.ndarray, J_ee: np.ndarray) -> None:
    """J_points[p] = (v + omega x x_p) over the velocities that move point p, from the joint Jacobian J_W (6, nv:
    linear velocity of the point at W's origin, angular velocity, both in W); J_ee = [J_points[0]; G omega_ee],
    G (4 x 3) the quaternion rate matrix of the end effector."""
    for p in range(points_W.shape[0]):
        px, py, pz = points_W[p, 0], points_W[p, 1], points_W[p, 2]
        for v in range(J_W.shape[1]):
            if moved_by[p, v] == 0.0:
                J_points[p, 0, v] = 0.0
                J_points[p, 1, v] = 0.0
                J_points[p, 2, v] = 0.0
            else:
                wx, wy, wz = J_W[3, v], J_W[4, v], J_W[5, v]
                J_points[p, 0, v] = J_W[0, v] + (wy * pz - wz * py)
                J_points[p, 1, v] = J_W[1, v] + (wz * px - wx * pz)
                J_points[p, 2, v] = J_W[2, v] + (wx * py - wy * px)
    for v in range(J_W.shape[1]):
        for k in range(3):
            J_ee[k, v] = J_points[0, k, v]
        m = moved_by[0, v]
        for r in range(4):
            J_ee[3 + r, v] = G[r, 0] * (J_W[3, v] * m) + G[r, 1] * (J_W[4, v] * m) + G[r, 2] * (J_W[5, v] * m)


@njit(cache=True, nogil=True)
def _place_points(placements: np.ndarray, parent: np.ndarray, local: np.ndarray, out: np.ndarray) -> None:
    """out[p] = R t + o of point p: its position local[p] in its parent joint's frame, placed by that joint's
    homogeneous placement in W (placements[parent[p]])."""
    for p in range(local.shape[0]):
        M = placements[parent[p]]
        for k in range(3):
            out[p, k] = M[k, 0] * local[p, 0] + M[k, 1] * local[p, 1] + M[k, 2] * local[p, 2] + M[k, 3]
