"""Cost terms of the condensed QP: pose tracking on the commands, and the decay rates' penalty.

    sum_{i=0}^{N-1} Q ||x_e,i+1 - s||^2 + R ||u_i||^2 + P_gamma gamma_e^2 + P_j sum_j gamma_j^2

Both are quadratic; only the tracking term changes from step to step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fasm.controller import kernels
from fasm.controller.layout import ProblemLayout, StageWeights, stage_weights
from fasm.controller_config import N_JOINTS, MPCConfig
from fasm.robot import Kinematics
from fasm.rotations import same_hemisphere

# Rows of the pose Jacobian that change sign with the quaternion: q and -q are one rotation.
_FLIP_ROWS = np.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0])[:, None]


@dataclass(frozen=True)
class Reference:
    """Desired end-effector pose s in the world frame W."""

    position_W: np.ndarray
    quat_wxyz: np.ndarray

    @property
    def pose(self) -> np.ndarray:
        """(7,): position [m] and quaternion wxyz."""
        return np.concatenate([self.position_W, self.quat_wxyz])


@dataclass(frozen=True)
class PoseTracking:
    """Tracking of the end-effector pose s = (position [m], quaternion wxyz) over the horizon.

    With e = x_e,0 - s (7,) and x_e,i+1 = x_e,0 + ts J_ee (u_0 + ... + u_i):
        H_uu = 2 Q ts^2 W (x) J^T J + 2 R I,   g_u = 2 Q ts w (x) J^T e   (W, w from layout.stage_weights).
    The quaternion error is taken in the reference's hemisphere.
    """

    Q: float
    R: float
    ts_s: float
    weights: StageWeights

    @classmethod
    def from_config(cls, config: MPCConfig) -> "PoseTracking":
        """The tracking cost of the configuration's weights and horizon."""
        return cls(config.Q, config.R, config.ts_s, stage_weights(config.horizon))

    def pose_error(self, kin: Kinematics, position_W: np.ndarray, quat_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(e (7,), J_ee (7, 6)): the pose error and the pose Jacobian, both in the reference's hemisphere."""
        e = np.empty(7)
        np.subtract(kin.ee_pos_W, position_W, out=e[:3])
        quat = same_hemisphere(kin.ee_quat_wxyz, quat_wxyz)
        J_ee = kin.J_ee if quat is kin.ee_quat_wxyz else kin.J_ee * _FLIP_ROWS
        np.subtract(quat, quat_wxyz, out=e[3:])
        return e, J_ee

    def write(self, J_ee: np.ndarray, pose_error: np.ndarray, H: np.ndarray, g: np.ndarray) -> None:
        """H[:6N, :6N] and g[:6N] of the cost."""
        Q, ts = self.Q, self.ts_s
        kernels.fill_tracking(self.weights.W, self.weights.w, J_ee, pose_error, 2.0 * Q * ts * ts, 2.0 * Q * ts,
                              2.0 * self.R, H, g)

    def terms(self, J_ee: np.ndarray, pose_error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H_uu (6N, 6N), g_u (6N,)) as new arrays."""
        n_u = N_JOINTS * self.weights.w.shape[0]
        H, g = np.empty((n_u, n_u)), np.empty(n_u)
        self.write(J_ee, pose_error, H, g)
        return H, g


@dataclass(frozen=True)
class DecayRateCost:
    """sum_i P ||gamma||^2: the N stages share one gamma per point and obstacle, P_gamma on the end effector's
    (point 0), P_j on the critical points'."""

    p_gamma: float
    p_j: float
    horizon: int

    @classmethod
    def from_config(cls, config: MPCConfig) -> "DecayRateCost":
        """The penalty of the configuration."""
        return cls(config.p_gamma, config.p_j_effective, config.horizon)

    def diagonal(self, layout: ProblemLayout) -> np.ndarray:
        """The diagonal of the Hessian's gamma block (n_gamma,)."""
        per_point = np.full(layout.n_points, self.p_j)
        per_point[0] = self.p_gamma
        return 2.0 * self.horizon * np.tile(per_point, layout.max_obstacles)


def tracking_cost(config: MPCConfig, weights: StageWeights, J_ee: np.ndarray, pose_error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H_uu, g_u) of the configuration's PoseTracking, with the given stage weights."""
    return PoseTracking(config.Q, config.R, config.ts_s, weights).terms(J_ee, pose_error)


def decay_rate_cost(config: MPCConfig, layout: ProblemLayout) -> np.ndarray:
    """Diagonal of the Hessian block of sum_i P ||gamma||^2 (DecayRateCost)."""
    return DecayRateCost.from_config(config).diagonal(layout)
