"""A nonlinear reference for the FASM controller: the same optimal control problem without linearisation (CasADi + IPOPT).

Decision variables and cost are FasmController's (services/controller/, fasm.controller.mpc); only the prediction is exact:

    min  sum_{i=0}^{N-1} Q ||x_e(theta_{i+1}) - s||^2 + R ||u_i||^2 + N sum_m (P_gamma gamma[m, 0]^2 + P_j sum_j gamma[m, j]^2)
    s.t. theta_{i+1} = theta_i + ts u_i,  theta_0 = theta_k                        (exact forward kinematics x_p(theta))
         H(x_p(theta_{i+1}), o_{i+1}) >= (1 - gamma[m, p]) H(x_p(theta_i), o_i)    (flexible CBFSC, every p, m, i)
         H(x, o) = ||x - o|| - (d_min + R_o + r_d),  o_i = C A^i D_hat            (GPIO prediction, as parameters)
         |u_i| <= u_max,  theta_{i+1} in Theta,  |u_i - u_{i-1}| <= a ts (if configured)
         gamma_min <= gamma <= 1  (fixed to 1 for "mpc-dc", to gamma_fixed for "cbf-fixed")

Theta is the joint box of docs/DECISIONS.md, "The joint box and the world frame". The bilinear term gamma H(x_i) is
kept as it is (no reference prediction: docs/DECISIONS.md, "The bilinear term: one linearised QP a step", does not
apply). Obstacles are spheres: a capsule is refused. The NLP is built once per controller with fixed size; every
step sets its parameters and bounds and warm-starts IPOPT from the previous solution shifted by one stage. Empty obstacle slots get rows with infinite bounds (and a far-away centre).
By default the states theta_1..theta_N are variables tied by equality rows (lifted): the same problem as the condensed
one, with a sparse Hessian, 1.7 times faster at N = 10 (IpoptSettings.lifted=False gives the condensed form).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from fasm.controller_config import N_JOINTS, MPCConfig
from fasm.controller.mpc import ControlStep, FasmController, ProblemLayout, Reference, StepDiagnostics, braking_command, decay_rate_cost, joint_box_step
from fasm.controller import kernels
from fasm.errors import ConfigError, ModelError, SolverError
from fasm.obstacle import ObstacleEstimate, predict_positions
from fasm.robot import RobotModel
from fasm.rotations import quat_wxyz_from_xyzw
from fasm.status import StepStatus

if TYPE_CHECKING:
    import casadi

IPOPT_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
REVOLUTE_JOINTS = ("JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned")
FAR_AWAY_M = 1e3  # centre of an empty obstacle slot, whose rows also get infinite bounds
NORM_EPS_M2 = 1e-12  # ||d|| is computed as sqrt(||d||^2 + eps): smooth at d = 0, off by < 1e-11 m for ||d|| >= 5 cm


def _casadi():
    try:
        import casadi
    except ImportError as e:
        raise SolverError("the nonlinear reference needs CasADi with IPOPT: run `pip install 'fasm[reference]'`") from e
    return casadi


@dataclass(frozen=True)
class IpoptSettings:
    """IPOPT tolerances and iteration cap. A solve is used only with an IPOPT_SUCCESS status and no constraint broken
    by more than `feasibility_tol` (IPOPT's own default for the acceptable level would allow 1 cm on a barrier)."""

    tol: float = 1e-6  # on IPOPT's scaled KKT error
    acceptable_tol: float = 1e-4
    constr_viol_tol: float = 1e-8  # [m] on a barrier row, [rad] on a joint-box row
    # IPOPT's default: an interior point stops with x - bound ~ mu / multiplier, so a decay rate resting on
    # gamma_min = 1e-6 comes out near 1e-4; 1e-8 takes it to gamma_min at twice the iterations.
    compl_inf_tol: float = 1e-4
    feasibility_tol: float = 1e-6
    max_iter: int = 100
    warm_start_duals: bool = True  # pass the shifted multipliers of the previous solve (warm_start_init_point)
    mu_init: float = 1e-5  # a warm start sits near the solution: a small barrier parameter keeps it there
    warm_start_push: float = 1e-6  # how far IPOPT pushes warm-started primals and multipliers off their bounds
    lifted: bool = True  # theta_1..theta_N as variables with theta_{i+1} = theta_i + ts u_i as equality rows

    def __post_init__(self) -> None:
        tolerances = {"tol": self.tol, "acceptable_tol": self.acceptable_tol, "constr_viol_tol": self.constr_viol_tol,
                      "compl_inf_tol": self.compl_inf_tol, "feasibility_tol": self.feasibility_tol}
        for name, value in tolerances.items():
            if not value > 0:
                raise ConfigError(f"{name}={value!r}: expected a positive tolerance")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 0):
            raise ConfigError(f"max_iter={self.max_iter!r}: expected a whole number of iterations >= 0")
        if not (self.mu_init > 0 and self.warm_start_push > 0):
            raise ConfigError(f"mu_init={self.mu_init}, warm_start_push={self.warm_start_push}: expected positive values")


# ---- symbolic kinematics ----


def _quat_mul(a, b):
    """Hamilton product of two (w, x, y, z) quaternions given as 4-sequences of CasADi or float scalars."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _quat_of_rotation(rotation: np.ndarray) -> tuple[float, ...]:
    import pinocchio as pin

    return tuple(quat_wxyz_from_xyzw(pin.Quaternion(np.asarray(rotation, dtype=float)).coeffs()))


def _revolute_axes(robot: RobotModel) -> list[np.ndarray]:
    """Unit rotation axis of every joint (in the joint frame), checking the model has only 1-dof revolute joints."""
    model = robot.model
    axes = [np.zeros(3)]
    for j in range(1, model.njoints):
        joint = model.joints[j]
        if joint.shortname() not in REVOLUTE_JOINTS or joint.nq != 1 or joint.nv != 1:
            raise ModelError(
                f"joint {model.names[j]!r} is a {joint.shortname()}: the symbolic kinematics handles only "
                f"{', '.join(REVOLUTE_JOINTS)}"
            )
        data = joint.createData()
        joint.calc(data, np.zeros(model.nq))
        S = np.asarray(data.S, dtype=float).reshape(6)
        axes.append(S[3:] / np.linalg.norm(S[3:]))
    return axes


def symbolic_forward_kinematics(robot: RobotModel, q: "casadi.SX") -> tuple["casadi.SX", "casadi.SX"]:
    """Barrier-point positions (3, P+1) [m] in W (column 0: end effector) and the end-effector quaternion (4,) (w, x, y, z)
    at the symbolic joint angles q (6,) [rad], following the pinocchio model joint by joint.

    The quaternion is the product of the joints' half-angle quaternions and the constant placements: a smooth
    function of q that equals pinocchio's quaternion up to sign (q and -q are one rotation).
    """
    ca = _casadi()
    model = robot.model
    axes = _revolute_axes(robot)
    rot = [ca.SX.eye(3)]
    pos = [ca.SX.zeros(3)]
    quat = [(1.0, 0.0, 0.0, 0.0)]
    for j in range(1, model.njoints):
        parent = model.parents[j]
        placement = model.jointPlacements[j]
        a = axes[j]
        angle = q[model.joints[j].idx_q]
        c, s = ca.cos(angle), ca.sin(angle)
        K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        R_motion = c * np.eye(3) + s * K + (1.0 - c) * np.outer(a, a)  # Rodrigues: Rot(a, angle)
        R_parent = rot[parent]
        rot.append(ca.mtimes(ca.mtimes(R_parent, ca.DM(placement.rotation)), R_motion))
        pos.append(pos[parent] + ca.mtimes(R_parent, ca.DM(placement.translation)))
        half = angle / 2
        q_motion = (ca.cos(half), ca.sin(half) * a[0], ca.sin(half) * a[1], ca.sin(half) * a[2])
        quat.append(_quat_mul(_quat_mul(quat[parent], _quat_of_rotation(placement.rotation)), q_motion))
    columns = []
    for fid in robot.point_frame_ids:
        frame = model.frames[fid]
        joint = frame.parentJoint
        columns.append(pos[joint] + ca.mtimes(rot[joint], ca.DM(frame.placement.translation)))
    ee = model.frames[robot.ee_frame_id]
    ee_quat = _quat_mul(quat[ee.parentJoint], _quat_of_rotation(ee.placement.rotation))
    return ca.horzcat(*columns), ca.vertcat(*ee_quat)


def forward_kinematics_function(robot: RobotModel) -> "casadi.Function":
    """CasADi function q (6,) -> (points_W (3, P+1), ee_quat_wxyz (4,)) of `symbolic_forward_kinematics`."""
    ca = _casadi()
    q = ca.SX.sym("q", robot.nq)
    points, quat = symbolic_forward_kinematics(robot, q)
    return ca.Function("fk", [q], [points, quat], ["q"], ["points_W", "ee_quat_wxyz"])


# ---- the controller ----


@dataclass(frozen=True)
class NlpLayout(ProblemLayout):
    """FasmController's layout (n_u, n_gamma, the CBF rows, m rows in all) plus the lifted states; where each block
    sits in x (decision variables), g (constraints) and p (parameters):

    x = [u_0..u_{N-1} (6N), gamma (M P, obstacle-major), theta_1..theta_N (6N, lifted only)]
    g = [CBF rows (M, P, N), then N x 6 rows theta_{i+1} - theta_i - ts u_i = 0 (lifted) or theta_{i+1} - theta_k
         (condensed, bounded by the joint box), then N x 6 rows u_i - u_{i-1} (acceleration limit only)]
    p = [theta_k (6), reference position (3), reference quaternion (4), centres (M, N+1, 3), r_safe (M)]
    """

    lifted: bool = True

    @property
    def n_x(self) -> int:
        return self.n_u + self.n_gamma + (self.n_u if self.lifted else 0)

    @property
    def n_p(self) -> int:
        return N_JOINTS + 7 + self.max_obstacles * (3 * (self.horizon + 1) + 1)


def _shift(stages: np.ndarray) -> np.ndarray:
    """A flat copy of `stages` (..., N, k) moved one stage ahead along axis -2, the last stage repeated."""
    return np.concatenate([stages[..., 1:, :], stages[..., -1:, :]], axis=-2).reshape(-1)


class NonlinearReference:
    """FasmController's problem solved exactly with IPOPT: one NLP built at construction, warm-started every step."""

    gamma_bounds = FasmController.gamma_bounds  # one definition of the decay-rate bounds per controller kind

    def __init__(self, config: MPCConfig, robot: RobotModel, settings: IpoptSettings = IpoptSettings()) -> None:
        t0 = time.perf_counter()
        self.config = config
        self.robot = robot
        self.settings = settings
        has_accel = config.accel_limit_rad_s2 is not None
        self.layout = NlpLayout(config.horizon, robot.n_points, config.max_obstacles, has_accel, settings.lifted)
        self._gamma_lo, self._gamma_hi = self.gamma_bounds()
        self._joint_min = np.asarray(config.joint_min_rad, dtype=float)
        self._joint_max = np.asarray(config.joint_max_rad, dtype=float)
        self._fk = forward_kinematics_function(robot)
        self._solver = self._build_solver()
        self.u_prev = np.zeros(N_JOINTS)
        self.n_barriers = robot.n_points  # the NLP keeps the barrier points
        self.reset()
        self.nlp_build_time_s = time.perf_counter() - t0

    def reset(self, u_prev: np.ndarray | None = None) -> None:
        lay = self.layout
        self._u_guess = np.zeros((lay.horizon, N_JOINTS))
        self._gamma_guess = np.full(lay.n_gamma, self._gamma_lo)
        self._lam_x0: np.ndarray | None = None
        self._lam_g0: np.ndarray | None = None
        self.u_prev = np.zeros(N_JOINTS) if u_prev is None else np.asarray(u_prev, dtype=float).copy()

    def _build_solver(self) -> "casadi.Function":
        ca = _casadi()
        c, lay = self.config, self.layout
        N, M, P, ts = c.horizon, lay.max_obstacles, lay.n_points, c.ts_s
        lifted = lay.lifted
        x = ca.SX.sym("x", lay.n_x)
        p = ca.SX.sym("p", lay.n_p)
        U = [x[N_JOINTS * i : N_JOINTS * (i + 1)] for i in range(N)]
        gamma = x[lay.n_u : lay.n_u + lay.n_gamma]
        q0, s_pos, s_quat = p[:N_JOINTS], p[N_JOINTS : N_JOINTS + 3], p[N_JOINTS + 3 : N_JOINTS + 7]
        k = N_JOINTS + 7
        centres = [[p[k + 3 * (m * (N + 1) + i) : k + 3 * (m * (N + 1) + i) + 3] for i in range(N + 1)] for m in range(M)]
        r_safe = p[k + 3 * M * (N + 1) :]

        if lifted:
            t0 = lay.n_u + lay.n_gamma
            thetas = [q0] + [x[t0 + N_JOINTS * i : t0 + N_JOINTS * (i + 1)] for i in range(N)]
            dynamics = [thetas[i + 1] - thetas[i] - ts * U[i] for i in range(N)]
        else:
            moves = [ts * U[0]]  # theta_{i+1} - theta_k = ts (u_0 + ... + u_i)
            for i in range(1, N):
                moves.append(moves[-1] + ts * U[i])
            thetas = [q0] + [q0 + d for d in moves]
        points, quats = zip(*(symbolic_forward_kinematics(self.robot, th) for th in thetas))

        cost = 0
        for i in range(N):
            e_pos = points[i + 1][:, 0] - s_pos
            e_quat = quats[i + 1] - s_quat
            cost += c.Q * (ca.sumsqr(e_pos) + ca.sumsqr(e_quat)) + c.R * ca.sumsqr(U[i])
        cost += 0.5 * ca.dot(ca.DM(decay_rate_cost(c, lay)), gamma * gamma)  # N (P_gamma gamma_e^2 + P_j sum gamma_j^2)

        rows = []
        for m in range(M):
            H = [ca.sqrt(ca.sum1((points[i] - ca.repmat(centres[m][i], 1, P)) ** 2) + NORM_EPS_M2) - r_safe[m] for i in range(N + 1)]  # (1, P)
            for pt in range(P):
                g_mp = gamma[m * P + pt]
                rows += [H[i + 1][pt] - (1 - g_mp) * H[i][pt] for i in range(N)]
        rows += dynamics if lifted else moves
        if lay.has_accel_rows:
            rows += [U[0]] + [U[i] - U[i - 1] for i in range(1, N)]
        g = ca.vertcat(*rows) if rows else ca.SX(0, 1)
        s = self.settings
        options = {
            "print_time": False,
            "error_on_fail": False,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "tol": s.tol,
                "acceptable_tol": s.acceptable_tol,
                "constr_viol_tol": s.constr_viol_tol,
                "compl_inf_tol": s.compl_inf_tol,
                "acceptable_constr_viol_tol": s.feasibility_tol,
                "max_iter": s.max_iter,
                "warm_start_init_point": "yes" if s.warm_start_duals else "no",
                "mu_init": s.mu_init,
                "warm_start_bound_push": s.warm_start_push,
                "warm_start_slack_bound_push": s.warm_start_push,
                "warm_start_mult_bound_push": s.warm_start_push,
            },
        }
        return ca.nlpsol("fasm_nmpc", "ipopt", {"x": x, "p": p, "f": cost, "g": g}, options)

    def _shift_x(self, lam_x: np.ndarray) -> np.ndarray:
        lay = self.layout
        N = lay.horizon
        out = lam_x.copy()
        out[: lay.n_u] = _shift(lam_x[: lay.n_u].reshape(N, N_JOINTS))
        if lay.lifted:
            out[lay.n_u + lay.n_gamma :] = _shift(lam_x[lay.n_u + lay.n_gamma :].reshape(N, N_JOINTS))
        return out

    def _shift_g(self, lam_g: np.ndarray) -> np.ndarray:
        lay = self.layout
        N = lay.horizon
        out = lam_g.copy()
        out[: lay.n_cbf_rows] = _shift(lam_g[: lay.n_cbf_rows].reshape(-1, N, 1))
        for start in range(lay.n_cbf_rows, lay.m, lay.n_u):
            out[start : start + lay.n_u] = _shift(lam_g[start : start + lay.n_u].reshape(N, N_JOINTS))
        return out

    def parameters_and_bounds(self, q: np.ndarray, reference: Reference, obstacles: Sequence[ObstacleEstimate], t_s: float) -> tuple[np.ndarray, ...]:
        """(p, lbx, ubx, lbg, ubg, H_now) of this step: a function of its inputs and of u_prev (accel rows)."""
        c, lay = self.config, self.layout
        if len(obstacles) > lay.max_obstacles:
            raise ConfigError(f"{len(obstacles)} obstacles given to a controller built for at most {lay.max_obstacles}")
        if any(o.shape != "sphere" for o in obstacles):
            raise ConfigError("the nonlinear reference knows spheres only: a capsule obstacle was given; use the QP controller")
        N, M, P = c.horizon, lay.max_obstacles, lay.n_points
        points_now, quat_now = (v.full() for v in self._fk(q))
        quat_ref = np.asarray(reference.quat_wxyz, dtype=float)
        # same_hemisphere at theta_k, as FasmController: ||(+-x_quat) - s|| = ||x_quat - (+-s)||, over the horizon.
        if float(np.dot(quat_now.reshape(4), quat_ref)) < 0.0:
            quat_ref = -quat_ref
        centres = np.full((M, N + 1, 3), FAR_AWAY_M)
        r_safe = np.zeros(M)
        lbg = np.full(lay.m, -np.inf)
        ubg = np.full(lay.m, np.inf)
        H_now = np.full((M, P), np.inf)
        if obstacles:
            n = len(obstacles)
            times = t_s + c.ts_s * np.arange(N + 1)
            centres[:n] = np.stack([predict_positions(o, times) for o in obstacles])
            r_safe[:n] = [c.d_min_m + o.radius_m + o.r_d_m for o in obstacles]
            lbg[: n * P * N] = 0.0
            H_now[:n] = np.linalg.norm(points_now.T[None] - centres[:n, None, 0], axis=-1) - r_safe[:n, None]
        box_lo, box_hi = joint_box_step(self._joint_min, self._joint_max, q)
        lbx = np.concatenate([np.full(lay.n_u, -c.u_max_rad_s), np.full(lay.n_gamma, self._gamma_lo)])
        ubx = np.concatenate([np.full(lay.n_u, c.u_max_rad_s), np.full(lay.n_gamma, self._gamma_hi)])
        r0 = lay.n_cbf_rows
        if lay.lifted:
            lbx = np.concatenate([lbx, np.tile(q + box_lo, N)])
            ubx = np.concatenate([ubx, np.tile(q + box_hi, N)])
            lbg[r0 : r0 + lay.n_u] = 0.0
            ubg[r0 : r0 + lay.n_u] = 0.0
        else:
            lbg[r0 : r0 + lay.n_u] = np.tile(box_lo, N)
            ubg[r0 : r0 + lay.n_u] = np.tile(box_hi, N)
        if lay.has_accel_rows:
            step = c.accel_limit_rad_s2 * c.ts_s
            r1 = r0 + lay.n_u
            lbg[r1:] = -step
            ubg[r1:] = step
            lbg[r1 : r1 + N_JOINTS] += self.u_prev
            ubg[r1 : r1 + N_JOINTS] += self.u_prev
        p = np.concatenate([q, reference.position_W, quat_ref, centres.reshape(-1), r_safe])
        return p, lbx, ubx, lbg, ubg, H_now

    def _initial_guess(self, q: np.ndarray, lbx: np.ndarray, ubx: np.ndarray) -> np.ndarray:
        """The previous solution shifted by one stage; the lifted states re-rolled from q so they obey the dynamics."""
        lay = self.layout
        x0 = np.concatenate([self._u_guess.reshape(-1), self._gamma_guess])
        if lay.lifted:
            x0 = np.concatenate([x0, (q + self.config.ts_s * np.cumsum(self._u_guess, axis=0)).reshape(-1)])
        return np.minimum(np.maximum(x0, lbx), ubx)

    def step(self, q: np.ndarray, reference: Reference, obstacles: Sequence[ObstacleEstimate], t_s: float,
             expected_obstacles: int | None = None) -> ControlStep:
        """The joint velocities [rad/s] to apply now, and what led to them (`expected_obstacles` is FasmController's
        wait_for_obstacles count; the reference plans with the obstacles it is given)."""
        c, lay = self.config, self.layout
        t0 = time.perf_counter()
        q = np.asarray(q, dtype=float)
        p, lbx, ubx, lbg, ubg, H_now = self.parameters_and_bounds(q, reference, obstacles, t_s)
        box_lo, box_hi = joint_box_step(self._joint_min, self._joint_max, q)
        t_built = time.perf_counter()
        if not (np.isfinite(p).all() and np.isfinite(lbx).all() and np.isfinite(ubx).all() and not np.isnan(lbg).any() and not np.isnan(ubg).any()):
            status, found, iterations, x = "", False, 0, None
            step_status, detail = StepStatus.INVALID_INPUT, "non-finite state, reference or obstacle estimate"
        else:
            args = {"x0": self._initial_guess(q, lbx, ubx), "p": p, "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
            if self.settings.warm_start_duals and self._lam_g0 is not None:
                args["lam_x0"], args["lam_g0"] = self._lam_x0, self._lam_g0
            sol = self._solver(**args)
            stats = self._solver.stats()
            status = str(stats.get("return_status", "unknown"))
            iterations = int(stats.get("iter_count", 0))
            x = sol["x"].full().reshape(-1)
            g = sol["g"].full().reshape(-1)
            violation = max(np.max(lbg - g, initial=0.0), np.max(g - ubg, initial=0.0), np.max(lbx - x, initial=0.0), np.max(x - ubx, initial=0.0))
            found = status in IPOPT_SUCCESS and bool(np.isfinite(x).all()) and violation <= self.settings.feasibility_tol
            step_status = StepStatus.SOLVED if found else StepStatus.NO_SOLUTION
            broken = status in IPOPT_SUCCESS and not found
            detail = f"a constraint is broken by {violation:.1e} (> feasibility_tol)" if broken else ""
        t_solved = time.perf_counter()
        if found:
            u_all = x[: lay.n_u].reshape(c.horizon, N_JOINTS)
            # IPOPT relaxes bounds by a relative 1e-8: hold the command inside U, the acceleration limit and the box.
            u = np.empty(N_JOINTS)
            accel_step = np.inf if c.accel_limit_rad_s2 is None else c.accel_limit_rad_s2 * c.ts_s
            kernels.hold_command(u_all[0], box_lo, box_hi, c.ts_s, c.u_max_rad_s, self.u_prev, accel_step, u)
            gamma_all = np.minimum(np.maximum(x[lay.n_u : lay.n_u + lay.n_gamma], self._gamma_lo), self._gamma_hi)
            gamma = gamma_all.reshape(lay.max_obstacles, lay.n_points)
            self._u_guess = _shift(u_all).reshape(c.horizon, N_JOINTS)
            self._gamma_guess = gamma_all
            self._lam_x0 = self._shift_x(sol["lam_x"].full().reshape(-1))
            self._lam_g0 = self._shift_g(sol["lam_g"].full().reshape(-1))
        else:
            u = braking_command(c, self.u_prev)
            gamma = np.full((lay.max_obstacles, lay.n_points), np.nan)
            self._u_guess = np.repeat(u[None], c.horizon, axis=0)
            self._gamma_guess = np.full(lay.n_gamma, self._gamma_lo)
            self._lam_x0 = self._lam_g0 = None
        self.u_prev = u
        t_end = time.perf_counter()
        diagnostics = StepDiagnostics(
            H_m=H_now,
            gamma=gamma,
            status=step_status,
            qp_status=status,
            qp_found=found,
            braking=step_status.braking,
            iterations=iterations,
            build_time_ms=1e3 * (t_built - t0),
            solve_time_ms=1e3 * (t_solved - t_built),
            step_time_ms=1e3 * (t_end - t0),
            n_obstacles=len(obstacles),
            detail=detail,
        )
        return ControlStep(u, diagnostics)
