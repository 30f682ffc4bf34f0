"""UR's Cartesian ``base`` frame and the URDF ``base_link``: the same origin, rotated by pi about z (joint angles are
frame-free), and the rotation-vector conversions of UR's pose convention."""

from __future__ import annotations

import math

import numpy as np

from fasm.errors import InputError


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
