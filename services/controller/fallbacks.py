"""What a control step does when its QP has no solution (MPCConfig.fallback).

`Braking` is the paper's safe action: towards rest as fast as the acceleration limit allows.

With fallback = "least-violation" (`LeastViolation`, the recommended option) a step whose QP the solver proves
infeasible solves a second QP: the same rows and bounds, every barrier row of a sphere (or a capsule) relaxed by one
slack s >= 0 and every row of an obstacle's path by another, t >= 0, minimising SLACK_WEIGHT s^2 +
PATH_SLACK_WEIGHT t^2 plus 1e-3 on every other variable: the smallest motion that breaks the CBFSC least (it moves
away from an obstacle that a stop would let in), the path's rows before the sphere's. Feasible whenever u = 0 keeps
the other rows (the joint box and the acceleration limit stay hard). DAQP proves an infeasible QP infeasible in about
a millisecond, so the second solve is the only price.

With fallback = "soft-barriers" the step's one QP has soft barrier rows instead (`SoftBarriers`): every barrier row of a sphere (or a capsule)
may be broken by one slack s >= 0 and every row of an obstacle's path by another, t >= 0, each priced in the cost. The
QP is then feasible by construction whenever u = 0 keeps the hard rows (the joint box and the acceleration limit), so
a step makes one solve: when the barrier rows can be kept, the slacks stay at zero and the minimiser is the hard QP's
(an exact penalty: the prices are above the rows' multipliers, tests/test_soft_barriers.py); when they cannot, the
minimiser breaks the path's rows before the rows of where the obstacles are, and the least it can (it moves away from
an obstacle that a stop would let in). Such a step is flagged StepStatus.LEAST_VIOLATION. One solve a step, but where the
rows cannot be kept its motion still pursues the task among the least-violating ones, where LeastViolation's is the
smallest: on the slow-remedies sweep it collided in two escapable runs at N = 5 where LeastViolation collides in
one (docs/SAFETY.md, "Safety options"), so it is not the recommended option.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from fasm.controller.layout import ProblemLayout
from fasm.controller.qp import DenseQP, QPSolution, QPSolver, make_solver
from fasm.controller_config import N_JOINTS, MPCConfig

# The slacks' prices: linear [cost per m] and quadratic [cost per m^2] weights, against a tracking cost whose rows'
# multipliers reach ~2e4 on the corpus of the hardest steps. A linear price above the sum of the multipliers of the
# rows a slack relaxes makes the penalty exact (a feasible QP keeps its minimiser); on the corpus 1e5 on the paths'
# rows was not enough for one QP, 1e6 was. The sphere's price is a hundred times the path's: the fallback breaks a
# point's distance to where an obstacle will be before another point's distance to where it is. The quadratic weights
# keep the Hessian positive definite; DAQP failed on two corpus QPs with 1 instead of 1e3.
SPHERE_SLACK_PRICE = 1e8
PATH_SLACK_PRICE = 1e6
SOFT_SPHERE_SLACK_WEIGHT = 1e3
SOFT_PATH_SLACK_WEIGHT = 10.0
SLACK_MAX_M = 1e3  # the slacks' upper bound [m]: no bound in practice, a finite box for the solvers
# LeastViolation's QP: the cost of the slacks [1/m^2] against LEAST_MOTION_WEIGHT on every other variable.
SLACK_WEIGHT = 1e6
PATH_SLACK_WEIGHT = 1e4
LEAST_MOTION_WEIGHT = 1e-3


@dataclass(frozen=True)
class Braking:
    """The command with no plan: every joint towards rest by a_max ts a step (at once without a limit), within U."""

    accel_limit_rad_s2: float | None
    ts_s: float
    u_max_rad_s: float

    def command(self, u_prev: np.ndarray) -> np.ndarray:
        """The braking command [rad/s] after the previous command u_prev."""
        if self.accel_limit_rad_s2 is None:
            return np.zeros(N_JOINTS)
        step = self.accel_limit_rad_s2 * self.ts_s
        u = np.sign(u_prev) * np.maximum(np.abs(u_prev) - step, 0.0)
        return np.clip(u, -self.u_max_rad_s, self.u_max_rad_s)


def braking_command(config: MPCConfig, u_prev: np.ndarray) -> np.ndarray:
    """The safe action when the QP fails (Braking of the configuration)."""
    return Braking(config.accel_limit_rad_s2, config.ts_s, config.u_max_rad_s).command(u_prev)


@dataclass(frozen=True)
class SoftBarriers:
    """The two slack columns of the soft barrier rows: their prices and bounds (constant) and which rows take which
    (every step: a row of an obstacle's path takes t, any other barrier row s)."""

    n_slack: ClassVar[int] = 2

    def constant(self, layout: ProblemLayout, qp: DenseQP) -> None:
        """The slacks' cost and bounds, 0 <= s, t <= SLACK_MAX_M."""
        s = layout.slack0
        qp.H[s, s], qp.H[s + 1, s + 1] = SOFT_SPHERE_SLACK_WEIGHT, SOFT_PATH_SLACK_WEIGHT
        qp.g[s], qp.g[s + 1] = SPHERE_SLACK_PRICE, PATH_SLACK_PRICE
        qp.l_box[s : s + 2] = 0.0
        qp.u_box[s : s + 2] = SLACK_MAX_M

    def update(self, layout: ProblemLayout, path_rows: np.ndarray, qp: DenseQP) -> None:
        """The slack columns of this step's barrier rows (rows that bind nothing, at -inf, take one harmlessly)."""
        s, rows = layout.slack0, layout.n_cbf_rows
        np.subtract(1.0, path_rows, out=qp.C[:rows, s])
        qp.C[:rows, s + 1] = path_rows

    @staticmethod
    def slack(layout: ProblemLayout, z: np.ndarray) -> float:
        """How far a solution breaks a barrier row [m]: its larger slack."""
        s = layout.slack0
        return max(float(z[s]), float(z[s + 1]))


class LeastViolation:
    """The second QP of a step whose own QP has no solution (the module's docstring). Its arrays and its solver (the
    step's backend) are made at the first failed step and kept."""

    def __init__(self, config: MPCConfig, layout: ProblemLayout) -> None:
        self.config, self.layout = config, layout
        self.rescue: tuple[QPSolver, DenseQP] | None = None

    def solve(self, qp: DenseQP, path_rows: np.ndarray, budget_ms: float | None) -> QPSolution:
        """The least-violation QP's solution (the step is then StepStatus.LEAST_VIOLATION), z without the slacks
        and max_violation the larger slack (how far it breaks the step's own rows); a failed solution when it has
        none either."""
        n = self.layout.n
        solver, rqp = self.prepare()
        # Only the copied parts change with the step, and which slack each barrier row takes.
        rqp.C[:, :n] = qp.C
        rows = self.layout.n_cbf_rows
        np.subtract(1.0, path_rows, out=rqp.C[:rows, n])
        rqp.C[:rows, n + 1] = path_rows
        rqp.l_box[:n] = qp.l_box
        rqp.u_box[:n] = qp.u_box
        solver.time_budget_ms = budget_ms
        rescue = solver.solve(rqp._replace(l=qp.l, u=qp.u))
        if not rescue.found:
            return rescue._replace(z=rescue.z[:n])
        slack = max(float(rescue.z[n]), float(rescue.z[n + 1]))
        return rescue._replace(z=rescue.z[:n], max_violation=max(slack, rescue.max_violation))

    def prepare(self) -> tuple[QPSolver, DenseQP]:
        """Its solver and arrays, made now if not yet (before a first failed step, for a caller that wraps the
        solver)."""
        if self.rescue is None:
            self.rescue = self._parts()
        return self.rescue

    def _parts(self) -> tuple[QPSolver, DenseQP]:
        lay = self.layout
        n = lay.n
        H = np.zeros((n + 2, n + 2))
        H[np.arange(n), np.arange(n)] = LEAST_MOTION_WEIGHT
        H[n, n] = 2.0 * SLACK_WEIGHT
        H[n + 1, n + 1] = 2.0 * PATH_SLACK_WEIGHT
        C = np.zeros((lay.m, n + 2))  # the slacks' columns are written at every step
        l_box, u_box = np.zeros(n + 2), np.full(n + 2, SLACK_MAX_M)
        rqp = DenseQP(H, np.zeros(n + 2), C, np.zeros(lay.m), np.zeros(lay.m), l_box, u_box)
        config = self.config
        return make_solver(config.qp_solver, n + 2, lay.m, config.solver, config.solve_budget_ms), rqp
