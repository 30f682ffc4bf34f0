"""Fallbacks: what a control step does when its QP has no solution (MPCConfig.fallback).

`Brake` is the paper's safe action: towards rest as fast as the acceleration limit allows. `LeastViolation` first
solves the same rows with slacks on the barrier rows, minimised, and applies the motion that breaks the CBFSC least
(it moves away from an obstacle that a stop would let in); it brakes when that fails too.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from fasm.controller.layout import ProblemLayout
from fasm.controller.qp import DenseQP, ProxQPSolver, QPSolution
from fasm.controller_config import N_JOINTS, MPCConfig, SolverSettings

RESCUE_MAX_ITER = 50  # outer iterations of the least-violation fallback's QP
# Its resets after hard solves: at 10, the step's own QP's threshold, its solves of the sweeps' hardest runs fail
# several times as often.
RESCUE_RESET_AFTER = 20
SLACK_WEIGHT = 1e6  # the least-violation fallback: the cost of the slack [1/m^2] against 1e-3 on every other variable
# The slack of the rows of an obstacle's path (MPCConfig.obstacle_lookahead_s) costs less: the fallback breaks a
# point's distance to where an obstacle will be before another point's distance to where it is.
PATH_SLACK_WEIGHT = 1e4  # [1/m^2]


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


class Fallback(Protocol):
    """How a step's QP is solved, and what replaces a solution when there is none."""

    def solve(self, solver: ProxQPSolver, qp: DenseQP, path_rows: np.ndarray) -> QPSolution:
        """A solution of the step's QP, or the fallback's (status "LEAST_VIOLATION"), or a failed one."""
        ...

    def reset(self) -> None:
        """Forget the steps before."""
        ...


class Brake:
    """The paper's: the QP alone; a step without a solution brakes."""

    def solve(self, solver: ProxQPSolver, qp: DenseQP, path_rows: np.ndarray) -> QPSolution:
        """The step's QP's solution."""
        return solver.solve(qp)

    def reset(self) -> None:
        """Nothing to forget."""


class LeastViolation:
    """The least-violation QP: the step's rows and bounds, every barrier row of a sphere (or a capsule) relaxed by
    one slack s >= 0 and every row of an obstacle's path by another, t >= 0, minimising SLACK_WEIGHT s^2 +
    PATH_SLACK_WEIGHT t^2 plus 1e-3 on every other variable. Feasible whenever u = 0 keeps the other rows (the joint
    box and the acceleration limit stay hard). Its solver and arrays are made at the first failed step and kept."""

    def __init__(self, layout: ProblemLayout, settings: SolverSettings) -> None:
        self.layout = layout
        self.settings = settings
        self.rescue: tuple[ProxQPSolver, DenseQP] | None = None
        self.failed_last = False  # the last step's QP had no solution

    def reset(self) -> None:
        """The next step starts with its own QP."""
        self.failed_last = False

    def solve(self, solver: ProxQPSolver, qp: DenseQP, path_rows: np.ndarray) -> QPSolution:
        """The step's QP, and when that fails the least-violation QP. After a failed step the fallback goes first:
        ProxQP does not detect an infeasible QP, which runs to the iteration cap (docs/BENCHMARKS.md, "Several
        obstacles"), and the step after a failed one is most often infeasible too. Within the feasibility tolerance
        of its slack every barrier row can be met, and the step's own QP is solved after all; above it, that QP has
        no solution and is not tried. The solution carries the iterations and the time of every solve made."""
        solves: list[QPSolution] = []
        rescue, tried = None, self.failed_last
        if tried:
            rescue = self.least_violation(qp, path_rows, solves)
            if rescue is not None and rescue.max_violation > self.settings.feasibility_tol:
                return _with_totals(rescue, solves)
        solution = solver.solve(qp)
        solves.append(solution)
        if not solution.found:
            if not tried:
                rescue = self.least_violation(qp, path_rows, solves)
            solution = rescue or solution
        self.failed_last = not solution.found or solution.status == "LEAST_VIOLATION"
        return _with_totals(solution, solves)

    def least_violation(self, qp: DenseQP, path_rows: np.ndarray, solves: list[QPSolution]) -> QPSolution | None:
        """The least-violation QP's solution (status "LEAST_VIOLATION", z without the slacks), or None when it fails
        too; every solve made is appended to `solves`. Its max_violation is the larger slack (or its own
        violation, if larger): how far the step's own rows are broken by it."""
        n = self.layout.n
        if self.rescue is None:
            self.rescue = self._rescue_parts()
        solver, rqp = self.rescue
        # Only the copied parts change with the step, and which slack each barrier row takes; the cost and the
        # slacks' bounds stay.
        rqp.C[:, :n] = qp.C
        rows = self.layout.n_cbf_rows
        np.subtract(1.0, path_rows, out=rqp.C[:rows, n])
        rqp.C[:rows, n + 1] = path_rows
        rqp.l_box[:n] = qp.l_box
        rqp.u_box[:n] = qp.u_box
        problem = rqp._replace(l=qp.l, u=qp.u)
        warm = solver.starts_warm
        rescue = solver.solve(problem)
        solves.append(rescue)
        if not rescue.found and warm:
            # Its rows change much between the steps that need it, and a warm start with the scaling of an earlier
            # step sometimes stalls at the cap. The solver has restarted (a failed solve does not seed the next
            # one): solved again, cold and rescaled for these rows, it most often converges (docs/BENCHMARKS.md,
            # "Several obstacles"; rescaling at every solve instead made the common, warm solve slower). A cold
            # solve that failed would fail again.
            rescue = solver.solve(problem)
            solves.append(rescue)
        if not rescue.found:
            return None
        slack = max(float(rescue.z[n]), float(rescue.z[n + 1]))
        return rescue._replace(z=rescue.z[:n], status="LEAST_VIOLATION", max_violation=max(slack, rescue.max_violation))

    def _rescue_parts(self) -> tuple[ProxQPSolver, DenseQP]:
        """The least-violation QP's solver and arrays: the variables and two slacks in [0, 1e3] (which rows take
        which is set at every step), and the cost."""
        lay = self.layout
        n = lay.n
        H = np.zeros((n + 2, n + 2))
        H[np.arange(n), np.arange(n)] = 1e-3
        H[n, n] = 2.0 * SLACK_WEIGHT
        H[n + 1, n + 1] = 2.0 * PATH_SLACK_WEIGHT
        C = np.zeros((lay.m, n + 2))  # the slacks' columns are written at every step (least_violation)
        l_box = np.zeros(n + 2)
        u_box = np.full(n + 2, 1e3)
        rqp = DenseQP(H, np.zeros(n + 2), C, np.zeros(lay.m), np.zeros(lay.m), l_box, u_box)
        # The slack's QP is feasible by construction but slower to converge (up to 36 outer iterations seen, ProxQP's
        # info.iter_ext), so it has a cap of RESCUE_MAX_ITER outer iterations. It keeps ProxQP's plain stopping test:
        # with its multipliers at the slack weight's scale the duality-gap check ran it into the cap (tests/test_qp.py,
        # test_the_fallback_keeps_the_plain_stopping_test). Its motion is an emergency's: the least violation, to the
        # feasibility tolerance, not a tracking optimum. (Its objective is left as it is: its smallest diagonal is 1e-3.)
        settings = dataclasses.replace(self.settings, max_iter=max(self.settings.max_iter, RESCUE_MAX_ITER),
                                       check_duality_gap=False, reset_after_inner_iterations=RESCUE_RESET_AFTER)
        return ProxQPSolver(n + 2, lay.m, settings), rqp


def _with_totals(solution: QPSolution, solves: list[QPSolution]) -> QPSolution:
    """`solution` with the iterations and the solve time of all of a step's solves, the failed ones included."""
    if len(solves) == 1:
        return solution
    return solution._replace(iterations=sum(s.iterations for s in solves), solve_time_ms=sum(s.solve_time_ms for s in solves),
                             proxqp_time_ms=sum(s.proxqp_time_ms for s in solves))
