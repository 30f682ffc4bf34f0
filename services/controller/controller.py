"""The FASM controller: one condensed QP per control step (paper, eqs. `CBF`, `CBF2`, `sc`, `op`), composed of parts.

Decision variables z = [u_0, ..., u_{N-1}, gamma], u_i in R^6 [rad/s], and one decay rate per barrier point and
obstacle, gamma[m, p] (p = 0 is the end effector, penalised by P_gamma; p >= 1 the critical points, by P_j).

    min  sum_{i=0}^{N-1} Q ||x_e,i+1 - s||^2 + R ||u_i||^2 + P_gamma gamma_e^2 + P_j sum_j gamma_j^2   (costs)
    s.t. x_{i+1} = x_0 + ts J(theta_k) (u_0 + ... + u_i)                    (Jacobians frozen at theta_k)
         H(x_{p,i+1}, o_{i+1}) >= (1 - gamma[m, p]) H(x_{p,i}, o_i)         (barriers, every p, m, i)
         |u_i| <= u_max,  theta_k + ts (u_0 + ... + u_i) in Theta,  gamma_min <= gamma <= 1   (limits)

MPC-DC is the same problem with gamma fixed to 1 (H(x_{i+1}) >= 0); the fixed-gamma CBF MPC fixes gamma to a
constant. The parts are chosen once, at construction (`parts.compose`); a step assembles the QP (`assemble`),
solves it once, and advances the linearisation memory from the solution. Without a solution it brakes; a solve
stopped at its budget (MPCConfig.solve_budget_ms, SolverSettings.daqp_iter_limit) applies the previous plan's next
command if that still keeps every row of this step's QP, and brakes otherwise.
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple, Sequence

import numpy as np

from fasm.controller import kernels
from fasm.controller.assemble import Assembly, Workspace, assemble
from fasm.controller.costs import Reference
from fasm.controller.layout import ProblemLayout
from fasm.controller.limits import decay_rate_bounds
from fasm.controller.linearisation import Linearisation, after_braking, at_rest
from fasm.controller.fallbacks import LeastViolation, SoftBarriers
from fasm.controller.parts import Parts, compose
from fasm.controller.qp import DenseQP, QPSolution, make_solver
from fasm.controller_config import N_JOINTS, MPCConfig
from fasm.obstacle import ObstacleEstimate
from fasm.body import body_capsules
from fasm.robot import Kinematics, RobotModel, kernel_array, ur5
from fasm.status import StepStatus


class StepDiagnostics(NamedTuple):
    """What one control step saw and decided. Arrays are indexed [obstacle slot, barrier point].
    (NamedTuples, not frozen dataclasses, for the values made every step: 10 times cheaper to build.)"""

    H_m: np.ndarray  # H(x_p, o) with r_safe = d_min + R_o + r_d [m]; +inf for an empty slot
    gamma: np.ndarray  # decay rates chosen (or fixed)
    status: StepStatus  # what the step did and what that means for the arm (StepStatus.message)
    qp_status: str  # the solver's own exit word (QPSolution.status; "" when no solver ran)
    qp_found: bool
    braking: bool
    iterations: int
    build_time_ms: float
    solve_time_ms: float
    step_time_ms: float
    n_obstacles: int
    library_time_ms: float = 0.0  # of solve_time_ms, inside the solver library's calls (QPSolution.library_time_ms)
    # The solve stopped at its budget: the command is the previous plan's next one (StepStatus.BUDGET_PLAN) or the
    # braking command (StepStatus.BUDGET_BRAKE).
    over_budget: bool = False
    detail: str = ""  # why, where the status alone does not say: the reason an input was refused


class ControlStep(NamedTuple):
    """The command of one step [rad/s] and its diagnostics."""

    u_rad_s: np.ndarray
    diagnostics: StepDiagnostics


class FasmController:
    """Composes the parts of its configuration, owns the solver, the QP's workspace and the linearisation memory.

    The QP lives in arrays allocated once (`Workspace`): every step writes the parts that change into them, so a
    step makes no large allocation and few numpy calls (docs/BENCHMARKS.md)."""

    def __init__(self, config: MPCConfig, robot: RobotModel) -> None:
        self.config = config
        if config.robot_model == "body" and (config.tool_length_m or config.tool_radius_m):
            # the robot's capsules (the links', by default) and the configured tool's
            robot = ur5(robot.critical_points, body_capsules(config.tool_length_m, config.tool_radius_m))
        self.robot = robot
        self.parts: Parts = compose(config, self.n_barriers)
        self.layout: ProblemLayout = self.parts.layout
        self.solver = make_solver(config.qp_solver, self.layout.n, self.layout.m, config.solver, config.solve_budget_ms)
        self.least_violation = LeastViolation(config, self.layout) if config.fallback == "least-violation" else None
        self.workspace = Workspace(self.parts)
        self.memory: Linearisation = at_rest(config.horizon)

    @property
    def n_barriers(self) -> int:
        """The barrier elements per obstacle: the robot's points, or its capsules with robot_model = "body"."""
        return self.robot.n_capsules if self.config.robot_model == "body" else self.robot.n_points

    @property
    def u_prev(self) -> np.ndarray:
        """The command applied last [rad/s]."""
        return self.memory.u_prev

    @u_prev.setter
    def u_prev(self, u: np.ndarray) -> None:
        self.memory = self.memory._replace(u_prev=np.array(u, dtype=float))

    def reset(self, u_prev: np.ndarray | None = None) -> None:
        """Start over: a plan at rest, `u_prev` (default zero) as the previous command, no failed step before."""
        self.memory = at_rest(self.config.horizon, u_prev)

    def gamma_bounds(self) -> tuple[float, float]:
        """(gamma_lo, gamma_hi) of the controller's kind (limits.decay_rate_bounds)."""
        return decay_rate_bounds(self.config)

    def build(self, q: np.ndarray, kin: Kinematics, reference: Reference, obstacles: Sequence[ObstacleEstimate],
              t_s: float) -> tuple[DenseQP, np.ndarray]:
        """The QP of this step (in the controller's workspace, overwritten by the next build) and H of every
        (obstacle slot, point) now."""
        assembly = self._assemble(np.asarray(q, dtype=float), kin, reference, obstacles, t_s)
        return assembly.qp, assembly.H_now

    def _assemble(self, q: np.ndarray, kin: Kinematics, reference: Reference, obstacles: Sequence[ObstacleEstimate],
                  t_s: float) -> Assembly:
        assembly, self.memory = assemble(self.parts, q, kin, reference, obstacles, t_s, self.memory, self.workspace)
        return assembly

    def step(self, q: np.ndarray, reference: Reference, obstacles: Sequence[ObstacleEstimate], t_s: float,
             expected_obstacles: int | None = None) -> ControlStep:
        """The joint velocities [rad/s] to apply now, and what led to them. With wait_for_obstacles the arm holds
        still while fewer than `expected_obstacles` (default: every slot) have an estimate."""
        lay, parts = self.layout, self.parts
        t0 = time.perf_counter()
        q = kernel_array(q)
        kin = self.robot.kinematics(q)
        assembly = self._assemble(q, kin, reference, obstacles, t_s)
        t_built = time.perf_counter()
        expected = lay.max_obstacles if expected_obstacles is None else min(expected_obstacles, lay.max_obstacles)
        if parts.wait_for_obstacles and len(obstacles) < expected:
            solution, status = QPSolution(np.zeros(lay.n), False, "", 0, 0.0, np.inf), StepStatus.WAITING_FOR_OBSTACLES
        else:
            solution, status = self._solve(assembly)
        if solution.found and parts.soft_barriers is not None:
            slack = SoftBarriers.slack(lay, solution.z)
            if slack > self.config.solver.feasibility_tol:  # the barrier rows could not all be kept
                solution, status = solution._replace(max_violation=slack), StepStatus.LEAST_VIOLATION
        if solution.over_budget:
            plan = self._plan_within_rows(assembly)
            solution = solution._replace(z=solution.z if plan is None else plan, found=plan is not None)
            status = StepStatus.BUDGET_BRAKE if plan is None else StepStatus.BUDGET_PLAN
        u, gamma = self._command(solution, assembly)
        t_end = time.perf_counter()
        diagnostics = StepDiagnostics(
            H_m=assembly.H_now,
            gamma=gamma,
            status=status,
            qp_status=solution.status,
            qp_found=solution.found,
            braking=status.braking,
            iterations=solution.iterations,
            build_time_ms=1e3 * (t_built - t0),
            solve_time_ms=solution.solve_time_ms,
            step_time_ms=1e3 * (t_end - t0),
            n_obstacles=len(obstacles),
            library_time_ms=solution.library_time_ms,
            over_budget=solution.over_budget,
            detail=solution.invalid_input,
        )
        return ControlStep(u, diagnostics)

    def _solve(self, assembly: Assembly) -> tuple[QPSolution, StepStatus]:
        """The step's QP solved, and the step's status; with the least-violation fallback, when it has no solution
        (and its solve did not stop at the budget), the least-violation QP within what is left of the budget. The
        solution carries the iterations and times of both solves. (A solve stopped at its budget is given its
        status by the caller, which looks for a plan.)"""
        solution = self.solver.solve(assembly.qp)
        if solution.found or solution.over_budget or self.least_violation is None:
            return solution, _failed_or_solved(solution)
        budget = self.config.solve_budget_ms
        left = None if budget is None else max(budget - solution.solve_time_ms, 1e-3)
        rescue = self.least_violation.solve(assembly.qp, assembly.path_rows, left)
        merged = rescue._replace(iterations=solution.iterations + rescue.iterations,
                                 solve_time_ms=solution.solve_time_ms + rescue.solve_time_ms,
                                 library_time_ms=solution.library_time_ms + rescue.library_time_ms)
        if rescue.found:
            return merged, StepStatus.LEAST_VIOLATION
        if not rescue.over_budget:  # the step's own solve says why there is no command
            merged = merged._replace(status=solution.status, invalid_input=solution.invalid_input)
        return merged, _failed_or_solved(merged)

    def _command(self, solution: QPSolution, assembly: Assembly) -> tuple[np.ndarray, np.ndarray]:
        """The command of a solution and its decay rates (the braking command and NaN without one); advances the
        linearisation memory."""
        lay, parts = self.layout, self.parts
        u_prev = self.memory.u_prev
        if not solution.found:
            u = parts.braking.command(u_prev)
            self.memory = after_braking(self.memory, u)
            return u, np.full((lay.max_obstacles, lay.n_points), np.nan)
        # Within the solver's tolerance the solution may touch past a bound: the command is held inside U, the
        # acceleration limit and the joint box.
        u, gamma_flat = np.empty(N_JOINTS), np.empty(lay.n_gamma)
        u_reference = np.empty((lay.horizon, N_JOINTS))
        box = parts.decay_rate_box
        kernels.accept_solution(solution.z, lay.horizon, assembly.box_lo, assembly.box_hi,
                                parts.joint_box.box_time_s, parts.velocity_box.u_max_rad_s, u_prev,
                                parts.accel_step_rad_s, box.lo, box.hi, u, u_reference, gamma_flat)
        self.memory = Linearisation(u_reference, u)
        return u, gamma_flat.reshape(lay.max_obstacles, lay.n_points)

    def _plan_within_rows(self, assembly: Assembly) -> np.ndarray | None:
        """The previous plan shifted by one stage (the memory's linearisation reference) as a point of this step's
        QP, with every decay rate at its upper or at its lower bound and no slack, if one of the two keeps every row
        and bound to the feasibility tolerance; else None."""
        lay, qp = self.layout, assembly.qp
        z = np.zeros(lay.n)
        z[: lay.n_u] = self.memory.u_reference.reshape(-1)
        for bound in (qp.u_box, qp.l_box):
            z[lay.n_u : lay.slack0] = bound[lay.n_u : lay.slack0]
            if qp.max_violation(z) <= self.config.solver.feasibility_tol:
                return z
        return None


def _failed_or_solved(solution: QPSolution) -> StepStatus:
    """The status of one solve's outcome: solved, refused input, or no solution."""
    if solution.found:
        return StepStatus.SOLVED
    return StepStatus.INVALID_INPUT if solution.invalid_input else StepStatus.NO_SOLUTION


def compile_kernels(config: MPCConfig | None = None, robot: RobotModel | None = None) -> None:
    """One step of a throwaway controller, so that the compiled kernels are built (or loaded from numba's cache)
    before a timed loop starts rather than in its first step (about 1 ms once they are loaded)."""
    from fasm.robot import ur5

    config = dataclasses.replace(config or MPCConfig(), max_obstacles=1)
    robot = robot or ur5()
    q = 0.5 * (np.asarray(config.joint_min_rad) + np.asarray(config.joint_max_rad))
    kin = robot.kinematics(q)
    far = ObstacleEstimate(0, 0.0, np.vstack([kin.ee_pos_W + 1.0, np.zeros((2, 3))]), config.ts_s, 0.1, 0.01)
    FasmController(config, robot).step(q, Reference(kin.ee_pos_W, kin.ee_quat_wxyz), [far], 0.0)
