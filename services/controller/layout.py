"""The condensed QP's layout: its variables, its rows, and the constant structure of the stage sums."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from fasm.controller_config import N_JOINTS


@dataclass(frozen=True)
class ProblemLayout:
    """Sizes of the condensed QP and where each part's rows and columns lie.

    Columns: [u_0 .. u_{N-1} (6 each), gamma (one per obstacle slot and barrier point, ordered (slot, point)),
    slacks (with soft barrier rows: one for the rows of where the obstacles are, one for the rows of their paths)].
    Rows: [barrier rows ordered (slot, point, stage), joint-box rows (N x 6), acceleration rows (N x 6, optional)].
    """

    horizon: int
    n_points: int
    max_obstacles: int
    has_accel_rows: bool
    n_slack: int = 0  # 2 with soft barrier rows (fallbacks.SoftBarriers), else 0

    @property
    def n_u(self) -> int:
        """Number of command variables, 6 N."""
        return N_JOINTS * self.horizon

    @property
    def n_gamma(self) -> int:
        """Number of decay-rate variables, one per (slot, point)."""
        return self.n_points * self.max_obstacles

    @property
    def slack0(self) -> int:
        """Column of the first slack (when n_slack), after the decay rates."""
        return self.n_u + self.n_gamma

    @property
    def n(self) -> int:
        """Number of variables."""
        return self.n_u + self.n_gamma + self.n_slack

    @property
    def rows_per_slot(self) -> int:
        """Barrier rows of one obstacle slot, P N."""
        return self.n_points * self.horizon

    @property
    def n_cbf_rows(self) -> int:
        """Barrier rows of every slot, the first rows of C."""
        return self.max_obstacles * self.rows_per_slot

    @property
    def joint_box_row0(self) -> int:
        """First joint-box row."""
        return self.n_cbf_rows

    @property
    def accel_row0(self) -> int:
        """First acceleration row (when has_accel_rows)."""
        return self.n_cbf_rows + self.n_u

    @property
    def m(self) -> int:
        """Number of rows."""
        return self.n_cbf_rows + self.n_u * (2 if self.has_accel_rows else 1)


class StageWeights(NamedTuple):
    """Constant structure of the condensed prediction over N stages."""

    L: np.ndarray  # (N, N): L[i, l] = 1 for l <= i, as x_{i+1} uses u_0..u_i
    W: np.ndarray  # (N, N): W[a, b] = N - max(a, b), the stages that see both u_a and u_b
    w: np.ndarray  # (N,): w[a] = N - a, the stages that see u_a


def stage_weights(horizon: int) -> StageWeights:
    """L, W and w of an N-stage horizon."""
    idx = np.arange(horizon)
    L = (idx[None, :] <= idx[:, None]).astype(float)
    W = (horizon - np.maximum(idx[:, None], idx[None, :])).astype(float)
    return StageWeights(L, W, (horizon - idx).astype(float))
