"""A nonlinear reference for the FASM controller: the same optimal control problem without linearisation (CasADi + IPOPT).

Decision variables and cost are FasmController's (services/controller/mpc.py); only the prediction is exact:

    min  sum_{i=0}^{N-1} Q ||x_e(theta_{i+1}) - s||^2 + R ||u_i||^2 + N sum_m (P_gamma gamma[m, 0]^2 + P_j sum_j gamma[m, j]^2)
    s.t. theta_{i+1} = theta_i + ts u_i,  theta_0 = theta_k                        (exact forward kinematics x_p(theta))
         H(x_p(theta_{i+1}), o_{i+1}) >= (1 - gamma[m, p]) H(x_p(theta_i), o_i)    (flexible CBFSC, every p, m, i)
         H(x, o) = ||x - o|| - (d_min + R_o + r_d),  o_i = C A^i D_hat            (GPIO prediction, as parameters)
         |u_i| <= u_max,  theta_{i+1} in Theta (SPEC decision 3),  |u_i - u_{i-1}| <= a ts (if configured)
         gamma_min <= gamma <= 1  (fixed to 1 for "mpc-dc", to gamma_fixed for "cbf-fixed")

The bilinear term gamma H(x_i) is kept as it is (no reference prediction, SPEC decision 5 does not apply). The NLP is
built once per controller with fixed size; every step sets its parameters and bounds and warm-starts IPOPT from the
previous solution shifted by one stage. Empty obstacle slots get rows with infinite bounds (and a far-away centre).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from fasm.controller.mpc import (
    N_JOINTS,
    ControlStep,
    FasmController,
    MPCConfig,
    Reference,
    StepDiagnostics,
    braking_command,
    joint_box_step,
)
from fasm.errors import ConfigError, ModelError, SolverError
from fasm.obstacle import ObstacleEstimate, predict_positions
from fasm.robot import RobotModel
from fasm.rotations import quat_wxyz_from_xyzw

if TYPE_CHECKING:
    import casadi

IPOPT_SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
REVOLUTE_JOINTS = ("JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned")
FAR_AWAY_M = 1e3  # centre of an empty obstacle slot, whose rows also get infinite bounds
NORM_EPS_M2 = 1e-12  # ||d|| is computed as sqrt(||d||^2 + eps): smooth at d = 0, off by < 1e-12 m for ||d|| >= 0.5 m


def _casadi():
    try:
        import casadi
    except ImportError as e:
        raise SolverError("the nonlinear reference needs CasADi with IPOPT: run `pip install 'fasm[reference]'`") from e
    return casadi


@dataclass(frozen=True)
class IpoptSettings:
    """IPOPT tolerances. tol is on the scaled KKT error; a solve counts only with IPOPT_SUCCESS statuses."""

    tol: float = 1e-6
    acceptable_tol: float = 1e-4
    max_iter: int = 100
    warm_start_duals: bool = True  # pass the shifted multipliers of the previous solve (warm_start_init_point)
    mu_init: float = 1e-3  # a warm start sits near the solution: a small barrier parameter keeps it there
    lifted: bool = True  # theta_1..theta_N as variables with theta_{i+1} = theta_i + ts u_i as equality rows

    def __post_init__(self) -> None:
        if not (self.tol > 0 and self.acceptable_tol > 0):
            raise ConfigError(f"tol={self.tol}, acceptable_tol={self.acceptable_tol}: expected positive tolerances")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 0):
            raise ConfigError(f"max_iter={self.max_iter!r}: expected a whole number of iterations >= 0")
        if not self.mu_init > 0:
            raise ConfigError(f"mu_init={self.mu_init}: expected a positive barrier parameter")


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
class NlpLayout:
    """Where each block sits in x (decision variables), g (constraints) and p (parameters)."""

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
    def n_cbf(self) -> int:
        return self.max_obstacles * self.n_points * self.horizon  # ordered (obstacle, point, stage)

    @property
    def n_g(self) -> int:
        return self.n_cbf + self.n_u * (2 if self.has_accel_rows else 1)  # then box rows, then accel rows

    @property
    def n_p(self) -> int:
        # q (6), reference position (3), reference quaternion (4), centres (M, N+1, 3), r_safe (M)
        return N_JOINTS + 7 + self.max_obstacles * (3 * (self.horizon + 1) + 1)


class NonlinearReference:
    """FasmController's problem solved exactly with IPOPT: one NLP built at construction, warm-started every step."""

    gamma_bounds = FasmController.gamma_bounds  # one definition of the decay-rate bounds per controller kind

    def __init__(self, config: MPCConfig, robot: RobotModel, settings: IpoptSettings = IpoptSettings()) -> None:
        t0 = time.perf_counter()
        self.config = config
        self.robot = robot
        self.settings = settings
        self.layout = NlpLayout(config.horizon, robot.n_points, config.max_obstacles, config.accel_limit_rad_s2 is not None)
        self._gamma_lo, self._gamma_hi = self.gamma_bounds()
        self._joint_min = np.asarray(config.joint_min_rad, dtype=float)
        self._joint_max = np.asarray(config.joint_max_rad, dtype=float)
        self._fk = forward_kinematics_function(robot)
        self._solver = self._build_solver()
        lay = self.layout
        self._lbx = np.concatenate([np.full(lay.n_u, -config.u_max_rad_s), np.full(lay.n_gamma, self._gamma_lo)])
        self._ubx = np.concatenate([np.full(lay.n_u, config.u_max_rad_s), np.full(lay.n_gamma, self._gamma_hi)])
        self.u_prev = np.zeros(N_JOINTS)
        self.reset()
        self.nlp_build_time_s = time.perf_counter() - t0

    def reset(self, u_prev: np.ndarray | None = None) -> None:
        lay = self.layout
        self._x0 = np.concatenate([np.zeros(lay.n_u), np.full(lay.n_gamma, self._gamma_lo)])
        self._lam_x0: np.ndarray | None = None
        self._lam_g0: np.ndarray | None = None
        self.u_prev = np.zeros(N_JOINTS) if u_prev is None else np.asarray(u_prev, dtype=float).copy()

    def _build_solver(self) -> "casadi.Function":
        ca = _casadi()
        c, lay = self.config, self.layout
        N, M, P, ts = c.horizon, lay.max_obstacles, lay.n_points, c.ts_s
        lifted = self.settings.lifted
        x = ca.SX.sym("x", lay.n_u + lay.n_gamma + (lay.n_u if lifted else 0))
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
        weights = np.tile(np.concatenate([[c.p_gamma], np.full(P - 1, c.p_j_effective)]), M)
        cost += N * ca.dot(ca.DM(weights), gamma * gamma)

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
                "max_iter": s.max_iter,
                "warm_start_init_point": "yes" if s.warm_start_duals else "no",
                "mu_init": s.mu_init,
            },
        }
        return ca.nlpsol("fasm_nmpc", "ipopt", {"x": x, "p": p, "f": cost, "g": g}, options)

    def _shift(self, values: np.ndarray, block: str) -> np.ndarray:
        """A solution vector of x or g moved one stage ahead, the last stage repeated."""
        lay = self.layout
        N = lay.horizon
        out = values.copy()
        if block == "x":
            u = values[: lay.n_u].reshape(N, N_JOINTS)
            out[: lay.n_u] = np.concatenate([u[1:], u[-1:]]).reshape(-1)
            return out
        cbf = values[: lay.n_cbf].reshape(-1, N)
        out[: lay.n_cbf] = np.concatenate([cbf[:, 1:], cbf[:, -1:]], axis=1).reshape(-1)
        for start in range(lay.n_cbf, lay.n_g, lay.n_u):
            stages = values[start : start + lay.n_u].reshape(N, N_JOINTS)
            out[start : start + lay.n_u] = np.concatenate([stages[1:], stages[-1:]]).reshape(-1)
        return out

    def parameters(self, q: np.ndarray, reference: Reference, obstacles: Sequence[ObstacleEstimate], t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(p, lbg, ubg, H_now) of this step: a function of its inputs and of u_prev (accel rows)."""
        c, lay = self.config, self.layout
        if len(obstacles) > lay.max_obstacles:
            raise ConfigError(f"{len(obstacles)} obstacles given to a controller built for at most {lay.max_obstacles}")
        N, M, P = c.horizon, lay.max_obstacles, lay.n_points
        points_now, quat_now = (v.full() for v in self._fk(q))
        quat_ref = np.asarray(reference.quat_wxyz, dtype=float)
        # same_hemisphere at theta_k, as FasmController: ||+-x_quat - s|| = ||x_quat -+ s||, kept over the horizon.
        if float(np.dot(quat_now.reshape(4), quat_ref)) < 0.0:
            quat_ref = -quat_ref
        centres = np.full((M, N + 1, 3), FAR_AWAY_M)
        r_safe = np.zeros(M)
        lbg = np.full(lay.n_g, -np.inf)
        ubg = np.full(lay.n_g, np.inf)
        H_now = np.full((M, P), np.inf)
        if obstacles:
            n = len(obstacles)
            times = t_s + c.ts_s * np.arange(N + 1)
            centres[:n] = np.stack([predict_positions(o, times) for o in obstacles])
            r_safe[:n] = [c.d_min_m + o.radius_m + o.r_d_m for o in obstacles]
            lbg[: n * P * N] = 0.0
            H_now[:n] = np.linalg.norm(points_now.T[None] - centres[:n, None, 0], axis=-1) - r_safe[:n, None]
        box_lo, box_hi = joint_box_step(self._joint_min, self._joint_max, q)
        r0 = lay.n_cbf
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
        return p, lbg, ubg, H_now

    def step(self, q: np.ndarray, reference: Reference, obstacles: Sequence[ObstacleEstimate], t_s: float) -> ControlStep:
        """The joint velocities [rad/s] to apply now, and what led to them."""
        c, lay = self.config, self.layout
        t0 = time.perf_counter()
        q = np.asarray(q, dtype=float)
        p, lbg, ubg, H_now = self.parameters(q, reference, obstacles, t_s)
        box_lo, box_hi = joint_box_step(self._joint_min, self._joint_max, q)
        t_built = time.perf_counter()
        if not (np.isfinite(p).all() and not np.isnan(lbg).any() and not np.isnan(ubg).any()):
            status, found, iterations, x = "INVALID_INPUT: non-finite state, reference or obstacle estimate", False, 0, None
        else:
            args = {"x0": self._x0, "p": p, "lbx": self._lbx, "ubx": self._ubx, "lbg": lbg, "ubg": ubg}
            if self.settings.warm_start_duals and self._lam_g0 is not None:
                args["lam_x0"], args["lam_g0"] = self._lam_x0, self._lam_g0
            sol = self._solver(**args)
            stats = self._solver.stats()
            status = str(stats.get("return_status", "unknown"))
            iterations = int(stats.get("iter_count", 0))
            x = np.asarray(sol["x"], dtype=float).reshape(-1)
            found = status in IPOPT_SUCCESS and bool(np.isfinite(x).all())
        t_solved = time.perf_counter()
        if found:
            u_all = x[: lay.n_u].reshape(c.horizon, N_JOINTS)
            # IPOPT relaxes bounds by a relative 1e-8: hold the command inside U, the acceleration limit and the box.
            lo = np.maximum(box_lo / c.ts_s, -c.u_max_rad_s)
            hi = np.minimum(box_hi / c.ts_s, c.u_max_rad_s)
            if c.accel_limit_rad_s2 is not None:
                step = c.accel_limit_rad_s2 * c.ts_s
                lo = np.maximum(lo, self.u_prev - step)
                hi = np.minimum(hi, self.u_prev + step)
            u = np.minimum(np.maximum(u_all[0], lo), hi)
            gamma = np.minimum(np.maximum(x[lay.n_u :], self._gamma_lo), self._gamma_hi).reshape(lay.max_obstacles, lay.n_points)
            self._x0 = self._shift(np.minimum(np.maximum(x, self._lbx), self._ubx), "x")
            self._lam_x0 = self._shift(np.asarray(sol["lam_x"], dtype=float).reshape(-1), "x")
            self._lam_g0 = self._shift(np.asarray(sol["lam_g"], dtype=float).reshape(-1), "g")
        else:
            u = braking_command(c, self.u_prev)
            gamma = np.full((lay.max_obstacles, lay.n_points), np.nan)
            self._x0 = np.concatenate([np.tile(u, c.horizon), np.full(lay.n_gamma, self._gamma_lo)])
            self._lam_x0 = self._lam_g0 = None
        self.u_prev = u
        t_end = time.perf_counter()
        diagnostics = StepDiagnostics(
            H_m=H_now,
            gamma=gamma,
            qp_status=status,
            qp_found=found,
            braking=not found,
            iterations=iterations,
            build_time_ms=1e3 * (t_built - t0),
            solve_time_ms=1e3 * (t_solved - t_built),
            step_time_ms=1e3 * (t_end - t0),
            n_obstacles=len(obstacles),
        )
        return ControlStep(u, diagnostics)
