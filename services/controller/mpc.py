"""The FASM controller: one condensed QP per control step (paper, eqs. `CBF`, `CBF2`, `sc`, `op`).

Decision variables z = [u_0, ..., u_{N-1}, gamma], u_i in R^6 [rad/s], and one decay rate per barrier point and
obstacle, gamma[m, p] (p = 0 is the end effector, penalised by P_gamma; p >= 1 the critical points, by P_j).

    min  sum_{i=0}^{N-1} Q ||x_e,i+1 - s||^2 + R ||u_i||^2 + P_gamma gamma_e^2 + P_j sum_j gamma_j^2
    s.t. x_{i+1} = x_0 + ts J(theta_k) (u_0 + ... + u_i)                    (Jacobians frozen at theta_k)
         H(x_{p,i+1}, o_{i+1}) >= (1 - gamma[m, p]) H(x_{p,i}, o_i)         (flexible CBFSC, every p, m, i)
         H(x, o) = ||x - o|| - (d_min + R_o + r_d),  o_i = C A^i D_hat       (GPIO prediction)
         |u_i| <= u_max,  theta_k + ts (u_0 + ... + u_i) in Theta,  gamma_min <= gamma <= 1

H(x_{i+1}) is replaced by its tangent at the reference prediction (the previous solution shifted), a lower bound of
the convex norm, so the rows stay conservative; H(x_i) for i >= 1 is evaluated on that reference (SPEC decision 5).
For N = 1 only the tangent remains. MPC-DC is the same problem with gamma fixed to 1 (H(x_{i+1}) >= 0); the
fixed-gamma CBF MPC fixes gamma to a constant.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from fasm.errors import ConfigError
from fasm.obstacle import ObstacleEstimate, predict_positions
from fasm.robot import Kinematics, RobotModel
from fasm.rotations import same_hemisphere
from fasm.controller import kernels
from fasm.controller.qp import DenseQP, ProxQPSolver, QPSolution
from fasm.controller_config import N_JOINTS, MPCConfig

RESCUE_MAX_ITER = 50  # outer iterations of the least-violation fallback's QP
RESCUE_RESET_AFTER = 20  # its resets after hard solves: at 10, like the step's own QP since 2026-12-17, it failed 15 times in run 522, not 4
SLACK_WEIGHT = 1e6  # the least-violation fallback: the cost of the slack [1/m^2] against 1e-3 on every other variable
# The slack of the rows of an obstacle's path (MPCConfig.obstacle_lookahead_s) costs less: the fallback breaks a
# point's distance to where an obstacle will be before another point's distance to where it is.
PATH_SLACK_WEIGHT = 1e4  # [1/m^2]
INF = np.inf


@dataclass(frozen=True)
class Reference:
    """Desired end-effector pose s in the world frame W."""

    position_W: np.ndarray
    quat_wxyz: np.ndarray

    @property
    def pose(self) -> np.ndarray:
        return np.concatenate([self.position_W, self.quat_wxyz])


class StepDiagnostics(NamedTuple):
    """What one control step saw and decided. Arrays are indexed [obstacle slot, barrier point].
    (NamedTuples, not frozen dataclasses, for the values made every step: 10 times cheaper to build.)"""

    H_m: np.ndarray  # H(x_p, o) with r_safe = d_min + R_o + r_d [m]; +inf for an empty slot
    gamma: np.ndarray  # decay rates chosen (or fixed)
    qp_status: str
    qp_found: bool
    braking: bool
    iterations: int
    build_time_ms: float
    solve_time_ms: float
    step_time_ms: float
    n_obstacles: int
    proxqp_time_ms: float = 0.0  # of solve_time_ms, inside ProxQP's own calls (QPSolution.proxqp_time_ms)


class ControlStep(NamedTuple):
    u_rad_s: np.ndarray
    diagnostics: StepDiagnostics


@dataclass(frozen=True)
class ProblemLayout:
    """Sizes and constant structure of the condensed QP."""

    horizon: int
    n_points: int
    max_obstacles: int
    has_accel_rows: bool

    @property
    def n_u(self) -> int:
        return N_JOINTS * self.horizon

    @property
    def n_gamma(self) -> int:
        return self.n_points * self.max_obstacles

    @property
    def n(self) -> int:
        return self.n_u + self.n_gamma

    @property
    def n_cbf_rows(self) -> int:
        return self.max_obstacles * self.n_points * self.horizon

    @property
    def m(self) -> int:
        return self.n_cbf_rows + self.n_u * (2 if self.has_accel_rows else 1)


class StageWeights(NamedTuple):
    """Constant structure of the condensed prediction over N stages."""

    L: np.ndarray  # (N, N): L[i, l] = 1 for l <= i, as x_{i+1} uses u_0..u_i
    W: np.ndarray  # (N, N): W[a, b] = N - max(a, b), the stages that see both u_a and u_b
    w: np.ndarray  # (N,): w[a] = N - a, the stages that see u_a


def stage_weights(horizon: int) -> StageWeights:
    idx = np.arange(horizon)
    L = (idx[None, :] <= idx[:, None]).astype(float)
    W = (horizon - np.maximum(idx[:, None], idx[None, :])).astype(float)
    return StageWeights(L, W, (horizon - idx).astype(float))


def tracking_cost(config: MPCConfig, weights: StageWeights, J_ee: np.ndarray, pose_error: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H_uu, g_u) of sum_i Q ||e + ts J_ee (u_0 + ... + u_i)||^2 + R ||u_i||^2, with e = x_e,0 - s (7,):
    H_uu = 2 Q ts^2 W (x) J^T J + 2 R I, g_u = 2 Q ts w (x) J^T e (W, w from stage_weights)."""
    n_u = N_JOINTS * config.horizon
    H, g = np.empty((n_u, n_u)), np.empty(n_u)
    _fill_tracking(config, weights, J_ee, pose_error, H, g)
    return H, g


def _fill_tracking(config: MPCConfig, weights: StageWeights, J_ee: np.ndarray, pose_error: np.ndarray,
                   H: np.ndarray, g: np.ndarray) -> None:
    Q, ts = config.Q, config.ts_s
    kernels.fill_tracking(weights.W, weights.w, J_ee, pose_error, 2.0 * Q * ts * ts, 2.0 * Q * ts, 2.0 * config.R, H, g)


def decay_rate_cost(config: MPCConfig, layout: ProblemLayout) -> np.ndarray:
    """Diagonal of the Hessian block of sum_i P ||gamma||^2: N stages share one gamma per point and obstacle."""
    per_point = np.full(layout.n_points, config.p_j_effective)
    per_point[0] = config.p_gamma
    return 2.0 * config.horizon * np.tile(per_point, layout.max_obstacles)


def cbf_rows(
    config: MPCConfig,
    kin: Kinematics,
    u_reference: np.ndarray,
    obstacle_centres: np.ndarray,
    r_safe_m: np.ndarray,
    sweep_m: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Flexible CBFSC rows, ordered (obstacle, point, stage), and H(x_p, o) now.

    Returns (C_u (M P N, 6N), c_gamma (M, P, N), lower (M, P, N), H_now (M, P)) such that the row of (m, p, i) reads
        C_u[row] @ u + c_gamma[m, p, i] * gamma[m, p] >= lower[m, p, i],
    with, at the reference prediction x_ref (the previous solution shifted by one step, `u_reference` (N, 6)) and
    the predicted centres o_i (`obstacle_centres` (M, N+1, 3)):
        H(x_{i+1}) >= n^T (x_0 + ts J S_i u - o_{i+1}) - r_safe,  n the unit normal of x_ref,i+1 - o_{i+1}
    (a tangent of the convex norm, so never above it; a point at the centre itself takes n = +z), and
        H(x_i) = ||x_ref,i - o_i|| - r_safe on the reference (exact at i = 0), c_gamma = H(x_i),
        lower = r_safe + H(x_i) - n^T (x_0 - o_{i+1}).
    With `sweep_m` (M, 3) (MPCConfig.obstacle_lookahead_s times the estimated velocity), H is the distance to the
    segment [o_i, o_i + sweep] and o_i in these formulas its point nearest to x_ref,i: the tangent of the distance to
    a convex set, so still a lower bound of it (and of the distance to o_i); for a point inside the sphere's margin
    now (||x_p - o_0|| < r_safe) the rows stay the sphere's.
    The controller writes the same rows straight into its QP (kernels.fill_cbf_rows).
    """
    N = config.horizon
    M, P = obstacle_centres.shape[0], kin.points_W.shape[0]
    n_u = N_JOINTS * N
    C = np.zeros((M * P * N, n_u + M * P))
    lower = np.empty(M * P * N)
    H_now = np.empty((M, P))
    sweep = np.zeros((M, 3)) if sweep_m is None else np.ascontiguousarray(sweep_m, dtype=float)
    kernels.fill_cbf_rows(config.ts_s, kin.points_W, kin.J_points, np.ascontiguousarray(u_reference, dtype=float),
                          np.ascontiguousarray(obstacle_centres, dtype=float), sweep, np.asarray(r_safe_m, dtype=float),
                          n_u, n_u, C, lower, H_now, np.empty(M * P * N))
    rows = np.arange(M * P * N)
    c_gamma = C[rows, n_u + rows // N].reshape(M, P, N)
    return C[:, :n_u], c_gamma, lower.reshape(M, P, N), H_now


def joint_box_step(joint_min_rad: np.ndarray, joint_max_rad: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on theta_{i+1} - theta_k [rad]; a bound already broken only forbids moving further out (SPEC
    decision 3), so the bounds always hold 0."""
    box_lo, box_hi = np.empty(N_JOINTS), np.empty(N_JOINTS)
    kernels.joint_box(np.asarray(joint_min_rad, dtype=float), np.asarray(joint_max_rad, dtype=float),
                      np.asarray(q, dtype=float), box_lo, box_hi)
    return box_lo, box_hi


def braking_command(config: MPCConfig, u_prev: np.ndarray) -> np.ndarray:
    """The safe action when the QP fails: towards rest as fast as the acceleration limit allows, within U."""
    if config.accel_limit_rad_s2 is None:
        return np.zeros(N_JOINTS)
    step = config.accel_limit_rad_s2 * config.ts_s
    u = np.sign(u_prev) * np.maximum(np.abs(u_prev) - step, 0.0)
    return np.clip(u, -config.u_max_rad_s, config.u_max_rad_s)


class FasmController:
    """Builds and solves the QP of one control step; keeps only the warm start and the previous solution.

    The QP lives in arrays allocated once: every build writes the parts that change into them (the constant rows
    and bounds stay), so a step makes no large allocation and few numpy calls (docs/BENCHMARKS.md)."""

    def __init__(self, config: MPCConfig, robot: RobotModel) -> None:
        if config.accel_limit_from_plant:  # only a scenario knows its plant: Scenario.controller_settings resolves it
            raise ConfigError("accel_limit_from_plant is set: build the controller from Scenario.controller_settings(), "
                              "which gives it the plant's acceleration cap, or set accel_limit_rad_s2 yourself")
        self.config = config
        self.robot = robot
        self.layout = ProblemLayout(config.horizon, robot.n_points, config.max_obstacles, config.accel_limit_rad_s2 is not None)
        self.solver = ProxQPSolver(self.layout.n, self.layout.m, config.solver)
        self.weights = stage_weights(config.horizon)
        self._qp = self._constant_parts()
        self._gamma_lo, self._gamma_hi = self.gamma_bounds()
        self._joint_min = np.asarray(config.joint_min_rad, dtype=float)
        self._joint_max = np.asarray(config.joint_max_rad, dtype=float)
        self._u_reference = np.zeros((config.horizon, N_JOINTS))
        self.u_prev = np.zeros(N_JOINTS)
        self._pose_error = np.zeros(7)
        self._flip_rows = np.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0])[:, None]
        self._rows_in_use = 0  # CBF rows filled by the last build; the rest hold zeros and -inf
        self._box_lo, self._box_hi = np.zeros(N_JOINTS), np.zeros(N_JOINTS)
        # |u - u_prev| <= accel_step per step; inf without an acceleration limit (the kernels' "no bound")
        self._accel_step = INF if config.accel_limit_rad_s2 is None else config.accel_limit_rad_s2 * config.ts_s
        self._rescue: tuple[ProxQPSolver, DenseQP] | None = None  # the least-violation fallback, made when first needed
        self._failed_last = False  # the last step's QP had no solution
        self._no_sweep = np.zeros((self.layout.max_obstacles, 3))  # MPCConfig.obstacle_lookahead_s = 0: the spheres
        self._path_rows = np.zeros(self.layout.n_cbf_rows)  # 1.0 for a barrier row of an obstacle's path, 0.0 a sphere's

    def reset(self, u_prev: np.ndarray | None = None) -> None:
        self._u_reference[:] = 0.0
        self._failed_last = False
        self.u_prev = np.zeros(N_JOINTS) if u_prev is None else np.asarray(u_prev, dtype=float).copy()

    def _least_violation(self, qp: DenseQP, solves: list[QPSolution]) -> QPSolution | None:
        """The fallback QP: the same rows and bounds, every barrier row of a sphere relaxed by one slack s >= 0 and
        every row of an obstacle's path by another, t >= 0, minimising SLACK_WEIGHT s^2 + PATH_SLACK_WEIGHT t^2 plus
        a small regularisation. Feasible whenever u = 0 keeps the other rows (the joint box and the acceleration
        limit stay hard); its solution is the command that breaks the CBFSC least, the spheres' rows first. None
        when it fails too. Every solve made is appended to `solves`. The solution's max_violation is the larger
        slack (or the fallback's own violation, if larger): how far the step's own rows are broken by it."""
        n = self.layout.n
        if self._rescue is None:
            self._rescue = self._rescue_parts()
        solver, rqp = self._rescue
        # Only the copied parts change with the step, and which slack each barrier row takes; the cost and the
        # slacks' bounds stay.
        rqp.C[:, :n] = qp.C
        rows = self.layout.n_cbf_rows
        np.subtract(1.0, self._path_rows, out=rqp.C[:rows, n])
        rqp.C[:rows, n + 1] = self._path_rows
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

    def _solve(self, qp: DenseQP) -> QPSolution:
        """The step's QP, and with the least-violation fallback, its QP when that fails. After a failed step the
        fallback goes first: ProxQP does not detect an infeasible QP, which runs to the iteration cap (most of a
        slow step: docs/BENCHMARKS.md, "Several obstacles"), and the step after a failed one is most often
        infeasible too. The fallback's slack tells: within the feasibility tolerance every barrier row can be met,
        and the step's own QP is solved after all; above it, that QP has no solution and is not tried. The
        solution returned carries the iterations and the time of every solve the step made."""
        if self.config.fallback != "least-violation":
            return self.solver.solve(qp)
        solves: list[QPSolution] = []
        rescue, tried = None, self._failed_last
        if tried:
            rescue = self._least_violation(qp, solves)
            if rescue is not None and rescue.max_violation > self.config.solver.feasibility_tol:
                return _with_totals(rescue, solves)
        solution = self.solver.solve(qp)
        solves.append(solution)
        if not solution.found:
            if not tried:
                rescue = self._least_violation(qp, solves)
            solution = rescue or solution
        self._failed_last = not solution.found or solution.status == "LEAST_VIOLATION"
        return _with_totals(solution, solves)

    def _rescue_parts(self) -> tuple[ProxQPSolver, DenseQP]:
        """The least-violation QP's solver and arrays, made at the first failed step and kept: the variables and two
        slacks in [0, 1e3], s on the barrier rows of the spheres and t on those of the obstacles' paths (which rows
        take which is set at every step), the cost SLACK_WEIGHT s^2 + PATH_SLACK_WEIGHT t^2 plus 1e-3 on every
        other variable."""
        lay = self.layout
        n = lay.n
        H = np.zeros((n + 2, n + 2))
        H[np.arange(n), np.arange(n)] = 1e-3
        H[n, n] = 2.0 * SLACK_WEIGHT
        H[n + 1, n + 1] = 2.0 * PATH_SLACK_WEIGHT
        C = np.zeros((lay.m, n + 2))  # the slacks' columns are written at every step (_least_violation)
        l_box = np.zeros(n + 2)
        u_box = np.full(n + 2, 1e3)
        rqp = DenseQP(H, np.zeros(n + 2), C, np.zeros(lay.m), np.zeros(lay.m), l_box, u_box)
        # The slack's QP is feasible by construction but slower to converge (up to 36 outer iterations seen, ProxQP's
        # info.iter_ext), so it keeps the old cap of 50 outer iterations. It keeps ProxQP's plain stopping test: with its
        # multipliers at the slack weight's scale the duality-gap check ran it into the cap (tests/test_qp.py,
        # test_the_fallback_keeps_the_plain_stopping_test). Its motion is an emergency's: the least violation, to the
        # feasibility tolerance, not a tracking optimum. (Its objective is left as it is: its smallest diagonal is 1e-3.)
        settings = dataclasses.replace(self.config.solver, max_iter=max(self.config.solver.max_iter, RESCUE_MAX_ITER),
                                       check_duality_gap=False, reset_after_inner_iterations=RESCUE_RESET_AFTER)
        return ProxQPSolver(n + 2, lay.m, settings), rqp

    def gamma_bounds(self) -> tuple[float, float]:
        c = self.config
        if c.kind == "fasm":
            return c.gamma_min, 1.0
        fixed = 1.0 if c.kind == "mpc-dc" else c.gamma_fixed
        return fixed, fixed

    def _constant_parts(self) -> DenseQP:
        """The QP arrays with the rows and bounds that do not change from step to step filled in."""
        c, lay = self.config, self.layout
        N, n_u = c.horizon, lay.n_u
        H = np.zeros((lay.n, lay.n))
        H[n_u:, n_u:] = np.diag(decay_rate_cost(c, lay))
        C = np.zeros((lay.m, lay.n))
        r0 = lay.n_cbf_rows
        C[r0 : r0 + n_u, :n_u] = c.ts_s * np.kron(self.weights.L, np.eye(N_JOINTS)) + c.joint_stop_s * np.eye(n_u)
        lower = np.full(lay.m, -INF)
        upper = np.full(lay.m, INF)
        if lay.has_accel_rows:
            step = c.accel_limit_rad_s2 * c.ts_s
            C[r0 + n_u :, :n_u] = np.kron(np.eye(N) - np.eye(N, k=-1), np.eye(N_JOINTS))
            lower[r0 + n_u :] = -step
            upper[r0 + n_u :] = step
        g_lo, g_hi = self.gamma_bounds()
        l_box = np.concatenate([np.full(n_u, -c.u_max_rad_s), np.full(lay.n_gamma, g_lo)])
        u_box = np.concatenate([np.full(n_u, c.u_max_rad_s), np.full(lay.n_gamma, g_hi)])
        return DenseQP(H, np.zeros(lay.n), C, lower, upper, l_box, u_box)

    def build(self, q: np.ndarray, kin: Kinematics, reference: Reference, obstacles: Sequence[ObstacleEstimate], t_s: float) -> tuple[DenseQP, np.ndarray]:
        """The QP of this step and H of every (obstacle slot, point) now; a function of its inputs and of the
        previous solution (the linearisation reference and, with an acceleration limit, u_prev). The QP's arrays
        are the controller's own and are overwritten by the next build."""
        c, lay, qp = self.config, self.layout, self._qp
        M = len(obstacles)
        if M > lay.max_obstacles:
            raise ConfigError(f"{M} obstacles given to a controller built for at most {lay.max_obstacles}")
        N = c.horizon
        # q and -q are one rotation: the error is taken in the reference's hemisphere.
        e = self._pose_error
        np.subtract(kin.ee_pos_W, reference.position_W, out=e[:3])
        quat = same_hemisphere(kin.ee_quat_wxyz, reference.quat_wxyz)
        J_ee = kin.J_ee if quat is kin.ee_quat_wxyz else kin.J_ee * self._flip_rows
        np.subtract(quat, reference.quat_wxyz, out=e[3:])
        _fill_tracking(c, self.weights, J_ee, e, qp.H, qp.g)

        H_now = np.full((lay.max_obstacles, lay.n_points), INF)
        rows = M * lay.n_points * N
        if rows < self._rows_in_use:  # slots emptied since the last step: their rows bind nothing again
            qp.C[rows : self._rows_in_use] = 0.0
            qp.l[rows : self._rows_in_use] = -INF
            self._path_rows[rows : self._rows_in_use] = 0.0
        self._rows_in_use = rows
        if M:
            times = t_s + c.ts_s * np.arange(N + 1)
            centres = np.stack([predict_positions(o, times) for o in obstacles])
            r_safe = np.array([c.d_min_m + o.radius_m + o.r_d_m for o in obstacles])
            sweep = self._no_sweep[:M]
            if c.obstacle_lookahead_s > 0:
                sweep = c.obstacle_lookahead_s * np.array([o.velocity_W for o in obstacles], dtype=float)
            kernels.fill_cbf_rows(c.ts_s, kin.points_W, kin.J_points, self._u_reference, centres, sweep, r_safe,
                                  lay.n_u, lay.n_u, qp.C, qp.l, H_now, self._path_rows)
        if c.gamma_floor_inside is not None and c.kind == "fasm":
            gamma_lo = qp.l_box[lay.n_u :]
            gamma_lo[:] = self._gamma_lo
            gamma_lo[(H_now < 0).reshape(-1)] = max(c.gamma_floor_inside, c.gamma_min)
        kernels.fill_bounds(q, self._joint_min, self._joint_max, self.u_prev, self._accel_step, lay.n_cbf_rows, N,
                            lay.has_accel_rows, qp.l, qp.u, self._box_lo, self._box_hi)
        return qp, H_now

    def step(self, q: np.ndarray, reference: Reference, obstacles: Sequence[ObstacleEstimate], t_s: float,
             expected_obstacles: int | None = None) -> ControlStep:
        """The joint velocities [rad/s] to apply now, and what led to them. With wait_for_obstacles the arm holds
        still while fewer than `expected_obstacles` (default: every slot) have an estimate."""
        c, lay = self.config, self.layout
        t0 = time.perf_counter()
        q = np.asarray(q, dtype=float)
        kin = self.robot.kinematics(q)
        qp, H_now = self.build(q, kin, reference, obstacles, t_s)
        t_built = time.perf_counter()
        expected = lay.max_obstacles if expected_obstacles is None else min(expected_obstacles, lay.max_obstacles)
        if c.wait_for_obstacles and len(obstacles) < expected:
            solution = QPSolution(np.zeros(lay.n), False, "WAITING_FOR_OBSTACLES", 0, 0.0, INF)
        else:
            solution = self._solve(qp)
        if solution.found:
            # Within the solver's tolerance the solution may touch past a bound: the command is held inside U, the
            # acceleration limit and the joint box.
            u = np.empty(N_JOINTS)
            gamma = np.empty(lay.n_gamma)
            kernels.accept_solution(solution.z, c.horizon, self._box_lo, self._box_hi, c.ts_s + c.joint_stop_s, c.u_max_rad_s,
                                    self.u_prev, self._accel_step, self._gamma_lo, self._gamma_hi, u, self._u_reference, gamma)
            gamma = gamma.reshape(lay.max_obstacles, lay.n_points)
        else:
            u = braking_command(c, self.u_prev)
            self._u_reference[:] = u
            gamma = np.full((lay.max_obstacles, lay.n_points), np.nan)
        self.u_prev = u
        t_end = time.perf_counter()
        diagnostics = StepDiagnostics(
            H_m=H_now,
            gamma=gamma,
            qp_status=solution.status,
            qp_found=solution.found,
            braking=not solution.found or solution.status == "LEAST_VIOLATION",
            iterations=solution.iterations,
            build_time_ms=1e3 * (t_built - t0),
            solve_time_ms=solution.solve_time_ms,
            step_time_ms=1e3 * (t_end - t0),
            n_obstacles=len(obstacles),
            proxqp_time_ms=solution.proxqp_time_ms,
        )
        return ControlStep(u, diagnostics)


def _with_totals(solution: QPSolution, solves: list[QPSolution]) -> QPSolution:
    """`solution` with the iterations and the solve time of all of a step's solves, the failed ones included."""
    if len(solves) == 1:
        return solution
    return solution._replace(iterations=sum(s.iterations for s in solves), solve_time_ms=sum(s.solve_time_ms for s in solves),
                             proxqp_time_ms=sum(s.proxqp_time_ms for s in solves))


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
