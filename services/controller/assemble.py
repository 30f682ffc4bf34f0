"""The QP of one control step, assembled from the parts by one function of explicit inputs.

    assemble(parts, q, kin, reference, obstacles, t_s, memory) -> (Assembly, memory)

reads the state (q and its kinematics), the reference pose, the obstacle estimates and the linearisation memory, and
nothing else; it changes none of them. The memory comes back as it went in: only a step's solution advances it
(`FasmController.step`). A `Workspace` lets the controller reuse one set of QP arrays for a whole run (no large
allocation a step, docs/BENCHMARKS.md); without one, every call makes new arrays.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np

from fasm.controller.barriers import slot_rows
from fasm.controller.costs import Reference
from fasm.controller.linearisation import Linearisation
from fasm.controller.parts import Parts
from fasm.controller.qp import DenseQP
from fasm.errors import ConfigError
from fasm.obstacle import ObstacleEstimate, predict_positions
from fasm.robot import Kinematics


class Assembly(NamedTuple):
    """One step's QP and what the step needs of its assembly besides."""

    qp: DenseQP
    H_now: np.ndarray  # (max_obstacles, P): H of every (slot, point) now [m]; +inf for an empty slot
    path_rows: np.ndarray  # (n_cbf_rows,): 1.0 for a barrier row of an obstacle's path, 0.0 else
    box_lo: np.ndarray  # (6,): the step's joint box on theta_{i+1} - theta_k [rad]
    box_hi: np.ndarray  # (6,)


class Workspace:
    """QP arrays that successive assemblies overwrite: the template's constant rows stay, the barrier rows of
    obstacle slots that emptied are cleared. An Assembly made in a workspace is valid until the next one."""

    def __init__(self, parts: Parts) -> None:
        self.qp = parts.template()
        self.path_rows = np.zeros(parts.layout.n_cbf_rows)
        self.rows_in_use = 0  # barrier rows the last assembly wrote; the rest hold zeros and -inf

    def claim(self, rows: int) -> None:
        """The next assembly writes `rows` barrier rows: clear those beyond them that the last one wrote."""
        if rows < self.rows_in_use:
            self.qp.C[rows : self.rows_in_use] = 0.0
            self.qp.l[rows : self.rows_in_use] = -np.inf
            self.path_rows[rows : self.rows_in_use] = 0.0
        self.rows_in_use = rows


def assemble(parts: Parts, q: np.ndarray, kin: Kinematics, reference: Reference,
             obstacles: Sequence[ObstacleEstimate], t_s: float, memory: Linearisation,
             workspace: Workspace | None = None) -> tuple[Assembly, Linearisation]:
    """The QP of the step at time t_s [s] in configuration q [rad] (kinematics `kin`), from the parts: the tracking
    cost, one barrier per obstacle (by its shape, in its slot), the limits. A function of its inputs alone."""
    lay = parts.layout
    ws = Workspace(parts) if workspace is None else workspace
    qp = ws.qp
    M = len(obstacles)
    if M > lay.max_obstacles:
        raise ConfigError(f"{M} obstacles given to a controller built for at most {lay.max_obstacles}")
    e, J_ee = parts.tracking.pose_error(kin, reference.position_W, reference.quat_wxyz)
    parts.tracking.write(J_ee, e, qp.H, qp.g)

    H_now = np.full((lay.max_obstacles, lay.n_points), np.inf)
    ws.claim(M * lay.rows_per_slot)
    if M:
        times = t_s + parts.ts_s * np.arange(lay.horizon + 1)
        for slot, estimate in enumerate(obstacles):
            centres = predict_positions(estimate, times)
            r_safe = parts.d_min_m + estimate.radius_m + estimate.r_d_m
            rows = slot_rows(lay, slot, qp.C, qp.l, H_now, ws.path_rows)
            parts.barrier(estimate.shape).write(parts.ts_s, kin, memory.u_reference, estimate, centres, r_safe,
                                                lay.n_u, rows)
    if parts.soft_barriers is not None:
        parts.soft_barriers.update(lay, ws.path_rows, qp)
    parts.decay_rate_box.update(lay, H_now, qp)
    box_lo, box_hi = parts.joint_box.update(lay, q, qp)
    if parts.acceleration is not None:
        parts.acceleration.update(lay, memory.u_prev, qp)
    return Assembly(qp, H_now, ws.path_rows, box_lo, box_hi), memory
