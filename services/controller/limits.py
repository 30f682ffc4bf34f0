"""Limits: the joint box, the velocity box U, the acceleration limit and the decay rates' bounds.

Each writes its constant rows into the QP's template once (`constant`) and the bounds that change into every step's
QP (`update`), in the rows `layout.ProblemLayout` gives it. With theta_{i+1} = theta_k + ts (u_0 + ... + u_i):

    joint box      theta_min - theta_k <= ts (u_0 + ... + u_i) + stop_s u_i <= theta_max - theta_k   (N x 6 rows)
    velocity box   |u_i| <= u_max                                                                   (variable box)
    acceleration   |u_i - u_{i-1}| <= a_max ts,  u_{-1} = u_prev                                     (N x 6 rows)
    decay rates    gamma_lo <= gamma <= gamma_hi, a floor for the pairs already inside the margin   (variable box)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fasm.controller import kernels
from fasm.controller.layout import ProblemLayout, stage_weights
from fasm.controller.qp import DenseQP
from fasm.controller_config import N_JOINTS, MPCConfig
from fasm.robot import kernel_array


# The rows keep the predicted joints this far inside the configured box: the plant does not stop exactly where the
# QP plans (its lag, and speedj's cap scaling every joint's acceleration by the leading one, carried joints of the
# recommended configuration up to 10 urad past a bound in the option sweeps).
JOINT_BOX_MARGIN_RAD = 1e-4


def joint_box_step(joint_min_rad: np.ndarray, joint_max_rad: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on theta_{i+1} - theta_k [rad]; a bound already broken only forbids moving further out
    (docs/DECISIONS.md, "The joint box and the world frame"), so the bounds always hold 0."""
    box_lo, box_hi = np.empty(N_JOINTS), np.empty(N_JOINTS)
    kernels.joint_box(np.asarray(joint_min_rad, dtype=float), np.asarray(joint_max_rad, dtype=float),
                      kernel_array(q), box_lo, box_hi)
    return box_lo, box_hi


@dataclass(frozen=True)
class JointBox:
    """The joint box Theta on every predicted configuration. With stop_s > 0 (MPCConfig.joint_stop_s) the rows
    bound where a joint comes to rest, theta_{i+1} + stop_s u_i, for a plant that keeps moving after a command."""

    joint_min_rad: np.ndarray
    joint_max_rad: np.ndarray
    ts_s: float
    stop_s: float

    @classmethod
    def from_config(cls, config: MPCConfig) -> "JointBox":
        """The configuration's box, JOINT_BOX_MARGIN_RAD inside on every side."""
        return cls(np.asarray(config.joint_min_rad, dtype=float) + JOINT_BOX_MARGIN_RAD,
                   np.asarray(config.joint_max_rad, dtype=float) - JOINT_BOX_MARGIN_RAD, config.ts_s, config.joint_stop_s)

    @property
    def box_time_s(self) -> float:
        """How long a command moves a joint in the box's rows: ts plus the stop time [s]."""
        return self.ts_s + self.stop_s

    def constant(self, layout: ProblemLayout, qp: DenseQP) -> None:
        """C's joint-box block: ts L (x) I + stop_s I."""
        r0, n_u = layout.joint_box_row0, layout.n_u
        L = stage_weights(layout.horizon).L
        qp.C[r0 : r0 + n_u, :n_u] = self.ts_s * np.kron(L, np.eye(N_JOINTS)) + self.stop_s * np.eye(n_u)

    def update(self, layout: ProblemLayout, q: np.ndarray, qp: DenseQP) -> tuple[np.ndarray, np.ndarray]:
        """The rows' bounds for the configuration q; the step's bounds on theta_{i+1} - theta_k [rad]."""
        box_lo, box_hi = np.empty(N_JOINTS), np.empty(N_JOINTS)
        kernels.fill_joint_box_rows(q, self.joint_min_rad, self.joint_max_rad, layout.joint_box_row0, layout.horizon,
                                    qp.l, qp.u, box_lo, box_hi)
        return box_lo, box_hi


@dataclass(frozen=True)
class VelocityBox:
    """U: |u_i| <= u_max [rad/s] on every command variable."""

    u_max_rad_s: float

    def constant(self, layout: ProblemLayout, qp: DenseQP) -> None:
        """The commands' variable bounds."""
        qp.l_box[: layout.n_u] = -self.u_max_rad_s
        qp.u_box[: layout.n_u] = self.u_max_rad_s


@dataclass(frozen=True)
class AccelerationBox:
    """|u_i - u_{i-1}| <= step = a_max ts [rad/s] (MPCConfig.accel_limit_rad_s2), u_{-1} the previous command."""

    step_rad_s: float

    def constant(self, layout: ProblemLayout, qp: DenseQP) -> None:
        """The difference rows and the bounds of every stage after the first."""
        r0, N = layout.accel_row0, layout.horizon
        qp.C[r0:, : layout.n_u] = np.kron(np.eye(N) - np.eye(N, k=-1), np.eye(N_JOINTS))
        qp.l[r0:] = -self.step_rad_s
        qp.u[r0:] = self.step_rad_s

    def update(self, layout: ProblemLayout, u_prev: np.ndarray, qp: DenseQP) -> None:
        """The first stage's bounds, centred on the previous command."""
        kernels.fill_first_accel_rows(u_prev, self.step_rad_s, layout.accel_row0, qp.l, qp.u)


@dataclass(frozen=True)
class DecayRateBox:
    """gamma_lo <= gamma <= gamma_hi: [gamma_min, 1] for FASM, gamma fixed to 1 for MPC-DC (H(x_{i+1}) >= 0) and to
    gamma_fixed for the fixed-gamma CBF MPC. With `floor_inside` (MPCConfig.gamma_floor_inside, FASM only) a pair
    already inside the margin (H < 0) has gamma >= max(floor, gamma_min): it must recover by that share of |H| a
    step."""

    lo: float
    hi: float
    floor_inside: float | None = None

    @classmethod
    def from_config(cls, config: MPCConfig) -> "DecayRateBox":
        """The bounds of the configuration's controller kind."""
        lo, hi = decay_rate_bounds(config)
        floor = config.gamma_floor_inside if config.kind == "fasm" else None
        return cls(lo, hi, None if floor is None else max(floor, config.gamma_min))

    def constant(self, layout: ProblemLayout, qp: DenseQP) -> None:
        """The decay rates' variable bounds."""
        qp.l_box[layout.n_u : layout.slack0] = self.lo
        qp.u_box[layout.n_u : layout.slack0] = self.hi

    def update(self, layout: ProblemLayout, H_now: np.ndarray, qp: DenseQP) -> None:
        """With a floor: the lower bounds of this step's pairs."""
        if self.floor_inside is None:
            return
        gamma_lo = qp.l_box[layout.n_u : layout.slack0]
        gamma_lo[:] = self.lo
        gamma_lo[(H_now < 0).reshape(-1)] = self.floor_inside


def decay_rate_bounds(config: MPCConfig) -> tuple[float, float]:
    """(gamma_lo, gamma_hi) of the configuration's controller kind (DecayRateBox)."""
    if config.kind == "fasm":
        return config.gamma_min, 1.0
    fixed = 1.0 if config.kind == "mpc-dc" else config.gamma_fixed
    return fixed, fixed
