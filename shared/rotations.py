"""Rotation conventions in one place: FASM uses unit quaternions ordered w, x, y, z (`quat_wxyz`).

Pinocchio stores x, y, z, w; MuJoCo uses w, x, y, z; UR RTDE uses rotation vectors, in its Cartesian `base` frame:
the URDF `base_link` with the same origin, rotated by pi about z (joint angles are frame-free).
"""

from __future__ import annotations

import math

import numpy as np

from fasm.errors import InputError


def quat_wxyz_from_xyzw(quat_xyzw: np.ndarray) -> np.ndarray:
    """Reorder a pinocchio (x, y, z, w) quaternion to (w, x, y, z)."""
    return np.array([quat_xyzw[3], quat_xyzw[0], quat_xyzw[1], quat_xyzw[2]])


def quat_xyzw_from_wxyz(quat_wxyz: np.ndarray) -> np.ndarray:
    """Reorder a (w, x, y, z) quaternion to pinocchio's (x, y, z, w)."""
    return np.array([quat_wxyz[1], quat_wxyz[2], quat_wxyz[3], quat_wxyz[0]])


def normalized(quat_wxyz: np.ndarray) -> np.ndarray:
    """The unit quaternion along `quat_wxyz`."""
    quat_wxyz = np.asarray(quat_wxyz, dtype=float)
    norm = float(np.linalg.norm(quat_wxyz))
    if not np.isfinite(norm) or norm < 1e-9:
        raise InputError(f"quaternion {quat_wxyz} has no direction: expected a non-zero finite 4-vector (w, x, y, z)")
    return quat_wxyz / norm


def same_hemisphere(quat_wxyz: np.ndarray, reference_wxyz: np.ndarray) -> np.ndarray:
    """`quat_wxyz` or `-quat_wxyz`, whichever lies nearer to `reference_wxyz` (q and -q are one rotation)."""
    return -quat_wxyz if float(np.dot(quat_wxyz, reference_wxyz)) < 0.0 else quat_wxyz


def rotation_angle_between(quat_a_wxyz: np.ndarray, quat_b_wxyz: np.ndarray) -> float:
    """Angle [rad] of the rotation taking a to b, in [0, pi]; blind to the sign of either quaternion."""
    dot = abs(float(np.dot(normalized(quat_a_wxyz), normalized(quat_b_wxyz))))
    return 2.0 * float(np.arccos(min(1.0, dot)))


def quat_rate_matrix(quat_wxyz: np.ndarray) -> np.ndarray:
    """G (4 x 3) with dq/dt = G @ omega for an angular velocity omega [rad/s] expressed in the world frame.

    dq/dt = 1/2 [0, omega] (x) q, so G = 1/2 [[-x, -y, -z], [w, z, -y], [-z, w, x], [y, -x, w]].
    """
    w, x, y, z = quat_wxyz
    return 0.5 * np.array([[-x, -y, -z], [w, z, -y], [-z, w, x], [y, -x, w]])


def rotation_matrix_from_quat_wxyz(quat_wxyz: np.ndarray) -> np.ndarray:
    """The 3 x 3 rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = normalized(quat_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_wxyz_from_rotation_matrix(rotation: np.ndarray) -> np.ndarray:
    """The unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    m = np.asarray(rotation, dtype=float)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    unit = normalized(np.array(q))
    return -unit if unit[0] < 0 else unit


def rotation_matrix_from_rotvec(rotvec) -> np.ndarray:
    """Rodrigues: the rotation by |rotvec| [rad] about rotvec / |rotvec| (UR's pose convention)."""
    r = np.asarray(rotvec, dtype=float)
    if r.shape != (3,) or not np.all(np.isfinite(r)):
        raise InputError(f"rotation vector {rotvec!r}: expected 3 finite numbers [rad]")
    theta = float(np.linalg.norm(r))
    k = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    if theta < 1e-12:
        return np.eye(3) + k
    k /= theta
    return np.eye(3) + math.sin(theta) * k + (1.0 - math.cos(theta)) * (k @ k)


def rotvec_from_rotation_matrix(rotation) -> np.ndarray:
    """The rotation vector (angle in [0, pi] times the unit axis) of a rotation matrix; stable near 0 and pi."""
    m = np.asarray(rotation, dtype=float)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise InputError(f"rotation {rotation!r}: expected a finite 3 x 3 matrix")
    w = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])  # 2 sin(theta) axis
    cos = (float(np.trace(m)) - 1.0) / 2.0
    theta = math.atan2(0.5 * float(np.linalg.norm(w)), cos)  # accurate over all of [0, pi], unlike acos
    if theta < 1e-6:
        return 0.5 * w
    if math.pi - theta > 1e-4:
        return theta / (2.0 * math.sin(theta)) * w
    # near pi: the axis from the symmetric part (k k^T = (sym(R) - cos I) / (1 - cos)), its sign from w
    kk = ((m + m.T) / 2.0 - cos * np.eye(3)) / (1.0 - cos)
    i = int(np.argmax(np.diag(kk)))
    axis = kk[:, i] / math.sqrt(max(kk[i, i], 1e-300))
    if float(np.dot(axis, w)) < 0:
        axis = -axis
    return theta * axis / np.linalg.norm(axis)


R_BASE_LINK_BASE = np.array([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])  # Rz(pi)
R_BASE_LINK_BASE.setflags(write=False)


def T_base_link_base() -> np.ndarray:
    """The 4 x 4 pose of UR's `base` frame in the URDF `base_link` frame: a rotation by pi about z."""
    T = np.eye(4)
    T[:3, :3] = R_BASE_LINK_BASE
    return T


def base_link_from_ur_base(position_base_m, rotvec_base_rad) -> tuple[np.ndarray, np.ndarray]:
    """A Cartesian pose (position [m], rotation vector [rad]) in UR `base` -> the same pose in URDF `base_link`."""
    p = np.asarray(position_base_m, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise InputError(f"position {position_base_m!r}: expected 3 finite numbers [m]")
    R = R_BASE_LINK_BASE @ rotation_matrix_from_rotvec(rotvec_base_rad)
    return R_BASE_LINK_BASE @ p, rotvec_from_rotation_matrix(R)


def ur_base_from_base_link(position_base_link_m, rotvec_base_link_rad) -> tuple[np.ndarray, np.ndarray]:
    """A Cartesian pose in URDF `base_link` -> the same pose in UR `base` (what RTDE's TCP pose and speedL use)."""
    p = np.asarray(position_base_link_m, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise InputError(f"position {position_base_link_m!r}: expected 3 finite numbers [m]")
    R = R_BASE_LINK_BASE.T @ rotation_matrix_from_rotvec(rotvec_base_link_rad)
    return R_BASE_LINK_BASE.T @ p, rotvec_from_rotation_matrix(R)
