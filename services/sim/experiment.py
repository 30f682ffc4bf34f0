"""One closed-loop run of a scenario: plant, moving obstacles, sensor, GPIO observers and the controller.

Deterministic for a given scenario (the sensor noise is seeded) and as fast as the CPU allows.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np

from fasm.controller.mpc import FasmController, MPCConfig, Reference, compile_kernels
from fasm.errors import ConfigError
from fasm.observer.gpio import GpioObserver, gpio_bound, scenario_gains
from fasm.robot import RobotModel, ur5
from fasm.rotations import rotation_angle_between
from fasm.scenario import Scenario
from fasm.obstacle_sensor import ObstacleSensor
from fasm.sim.plant import KinematicPlant

TRIGGER_RISE_M = 0.005  # SPEC decision 7
JOINT_BOX_TOL_RAD = 1e-6


@dataclass
class Trace:
    """Time series of one run; control-step arrays have one row per step k at t[k]."""

    t_s: np.ndarray
    q_rad: np.ndarray  # (K, 6) measured at the step
    u_rad_s: np.ndarray  # (K, 6) commanded
    ee_pos_W: np.ndarray  # (K, 3)
    ee_quat_wxyz: np.ndarray  # (K, 4)
    ref_pos_W: np.ndarray  # (K, 3)
    ref_quat_wxyz: np.ndarray  # (K, 4)
    H_m: np.ndarray  # (K, M, P) controller's H (with r_safe)
    h_true_m: np.ndarray  # (K, M, P) true ||x - o|| - R_o - d_min
    gamma: np.ndarray  # (K, M, P)
    obstacle_W: np.ndarray  # (K, M, 3) true centres
    obstacle_est_W: np.ndarray  # (K, M, 3) estimated centres at the step (NaN before the observer starts)
    obstacle_vel_est: np.ndarray  # (K, M, 3)
    braking: np.ndarray  # (K,) bool
    qp_status: list[str]
    iterations: np.ndarray
    solve_time_ms: np.ndarray
    step_time_ms: np.ndarray
    min_h_fine_m: float  # minimum of h over every plant substep
    collided: bool
    joint_limits_violated: bool
    proxqp_time_ms: np.ndarray | None = None  # (K,) of solve_time_ms, inside ProxQP's own calls (None: not recorded)


@dataclass(frozen=True)
class RunResult:
    scenario: Scenario
    trace: Trace
    metrics: dict
    baseline: Trace | None = None  # the obstacle-free run of the same controller, for the trigger moment


def with_overrides(scenario: Scenario, *, controller: str | None = None, horizon: int | None = None,
                   p_gamma: float | None = None, delay_s: float | None = None) -> Scenario:
    """The scenario with command-line overrides applied."""
    changes = {}
    if controller is not None:
        changes["kind"] = controller
    if horizon is not None:
        changes["horizon"] = horizon
    if p_gamma is not None:
        changes["p_gamma"] = p_gamma
    out = scenario.replace(controller=dataclasses.replace(scenario.controller, **changes)) if changes else scenario
    if delay_s is not None:
        if delay_s < 0:
            raise ConfigError(f"--delay-s {delay_s}: expected a delay >= 0 s")
        out = out.replace(plant=dataclasses.replace(out.plant, delay_s=delay_s))
    return out


def initial_configuration(scenario: Scenario, robot: RobotModel) -> np.ndarray:
    task = scenario.task
    q0 = robot.inverse_kinematics(np.array(task.start_position_m), np.array(task.quat_wxyz) / np.linalg.norm(task.quat_wxyz), np.array(task.ik_seed_rad))
    lo, hi = np.array(scenario.controller.joint_min_rad), np.array(scenario.controller.joint_max_rad)
    if np.any(q0 < lo) or np.any(q0 > hi):
        raise ConfigError(
            f"{scenario.name}: the start pose's inverse kinematics from ik_seed_rad gives q={np.round(q0, 3).tolist()}, "
            "outside the joint box; change ik_seed_rad to pick another branch"
        )
    return q0


def simulate(scenario: Scenario, robot: RobotModel | None = None, progress: Callable[[int, int], None] | None = None,
             controller_factory: Callable[[MPCConfig, RobotModel], FasmController] = FasmController) -> Trace:
    """Run the scenario once and record everything; `progress(done, total)` is told every 5 % of the steps.
    `controller_factory(config, robot)` builds the controller (anything with FasmController's `step`)."""
    robot = robot or ur5()
    sc = scenario
    cfg = sc.controller_settings(max_obstacles=len(sc.obstacles))
    compile_kernels(cfg, robot)  # so that no step of the run times numba's compilation or cache load
    controller = controller_factory(cfg, robot)
    gains = scenario_gains(sc)
    observers = [GpioObserver(i, o.radius_m, gains, sc.observer.use_margin, sc.observer.start_at_rest)
                 for i, o in enumerate(sc.obstacles)]
    sensor = ObstacleSensor(sc.sensor, sc.obstacles)
    plant = KinematicPlant(sc.plant, initial_configuration(sc, robot))
    ts = cfg.ts_s
    n_steps = int(round(sc.task.duration_s / ts))
    substeps = max(1, int(round(ts / sc.plant.substep_s)))
    M, P = len(sc.obstacles), robot.n_points
    radii = np.array([o.radius_m for o in sc.obstacles])
    lo, hi = np.array(cfg.joint_min_rad), np.array(cfg.joint_max_rad)

    rec: dict[str, list] = {k: [] for k in ("t", "q", "u", "ee", "quat", "ref", "refq", "H", "h", "gamma", "obs", "est", "vel", "brake", "status", "iter", "solve", "step", "proxqp")}
    min_h = np.inf
    collided = False
    box_violated = False

    def true_h(points_W: np.ndarray, t: float) -> np.ndarray:
        if M == 0:
            return np.zeros((0, P))
        centres = np.stack([o.position_at(t) for o in sc.obstacles])
        dist = np.linalg.norm(points_W[None] - centres[:, None], axis=-1)
        return dist - radii[:, None] - cfg.d_min_m

    report_every = max(1, n_steps // 20)
    q_sub = np.empty((substeps, len(plant.q)))
    t_sub = np.empty(substeps)
    for k in range(n_steps):
        t = k * ts
        if progress is not None and k % report_every == 0:
            progress(k, n_steps)
        for meas in sensor.poll(t):
            observers[meas.obstacle_id].update(meas.t_meas_s, meas.position_W)
        estimates = [e for e in (obs.estimate() for obs in observers) if e is not None]
        ref_pos, ref_quat = sc.task.target_at(t)
        q = plant.q.copy()
        step = controller.step(q, Reference(ref_pos, ref_quat), estimates, t)
        plant.command(t, step.u_rad_s)
        kin = robot.kinematics(q)
        d = step.diagnostics
        H = np.full((M, P), np.inf)
        gamma = np.full((M, P), np.nan)
        est = np.full((M, 3), np.nan)
        vel = np.full((M, 3), np.nan)
        for slot, e in enumerate(estimates):
            H[e.obstacle_id], gamma[e.obstacle_id] = d.H_m[slot], d.gamma[slot]
            est[e.obstacle_id] = e.position_W + (t - e.t_s) * e.velocity_W
            vel[e.obstacle_id] = e.velocity_W
        for key, value in (("t", t), ("q", q), ("u", step.u_rad_s), ("ee", kin.ee_pos_W), ("quat", kin.ee_quat_wxyz),
                           ("ref", ref_pos), ("refq", ref_quat), ("H", H), ("h", true_h(kin.points_W, t)), ("gamma", gamma),
                           ("obs", np.array([o.position_at(t) for o in sc.obstacles]).reshape(M, 3)), ("est", est), ("vel", vel),
                           ("brake", d.braking), ("status", d.qp_status), ("iter", d.iterations), ("solve", d.solve_time_ms),
                           ("step", d.step_time_ms), ("proxqp", d.proxqp_time_ms)):
            rec[key].append(value)
        # Every substep is judged (the fine distance of the metrics), in one array operation per control step.
        for i in range(substeps):
            plant.substep()
            q_sub[i], t_sub[i] = plant.q, plant.t_s
        box_violated |= bool(np.any(q_sub < lo - JOINT_BOX_TOL_RAD) or np.any(q_sub > hi + JOINT_BOX_TOL_RAD))
        if M:
            points = np.stack([robot.point_positions(qi) for qi in q_sub])  # (substeps, P, 3)
            centres = np.stack([o.positions_at(t_sub) for o in sc.obstacles], axis=1)  # (substeps, M, 3)
            h = np.linalg.norm(points[:, None] - centres[:, :, None], axis=-1) - radii[None, :, None] - cfg.d_min_m
            min_h = min(min_h, float(h.min()))
            collided |= bool(np.any(h + cfg.d_min_m < 0.0))
    if progress is not None:
        progress(n_steps, n_steps)
    arr = {k: np.asarray(v) for k, v in rec.items() if k != "status"}
    return Trace(
        t_s=arr["t"], q_rad=arr["q"], u_rad_s=arr["u"], ee_pos_W=arr["ee"], ee_quat_wxyz=arr["quat"],
        ref_pos_W=arr["ref"], ref_quat_wxyz=arr["refq"], H_m=arr["H"].reshape(n_steps, M, P),
        h_true_m=arr["h"].reshape(n_steps, M, P), gamma=arr["gamma"].reshape(n_steps, M, P),
        obstacle_W=arr["obs"].reshape(n_steps, M, 3), obstacle_est_W=arr["est"].reshape(n_steps, M, 3),
        obstacle_vel_est=arr["vel"].reshape(n_steps, M, 3), braking=arr["brake"].astype(bool), qp_status=rec["status"],
        iterations=arr["iter"], solve_time_ms=arr["solve"], step_time_ms=arr["step"],
        min_h_fine_m=float(min_h), collided=collided, joint_limits_violated=box_violated, proxqp_time_ms=arr["proxqp"],
    )


def _stats(values_ms: np.ndarray) -> dict:
    return {"median": float(np.median(values_ms)), "p99": float(np.percentile(values_ms, 99)), "max": float(np.max(values_ms))}


def trigger_time(trace: Trace, baseline: Trace) -> float | None:
    """First time the end-effector altitude exceeds the obstacle-free run's by 5 mm (SPEC decision 7)."""
    rise = trace.ee_pos_W[:, 2] - baseline.ee_pos_W[: len(trace.t_s), 2]
    above = np.nonzero(rise > TRIGGER_RISE_M)[0]
    return float(trace.t_s[above[0]]) if len(above) else None


def compute_metrics(scenario: Scenario, trace: Trace, baseline: Trace | None) -> dict:
    """The run's summary, SI units (see docs/RESULTS.md for each definition)."""
    c = scenario.controller
    gamma_e = trace.gamma[:, :, 0] if trace.gamma.shape[1] else np.full((len(trace.t_s), 1), np.nan)
    final_pos_err = float(np.linalg.norm(trace.ee_pos_W[-1] - trace.ref_pos_W[-1]))
    final_rot_err = rotation_angle_between(trace.ee_quat_wxyz[-1], trace.ref_quat_wxyz[-1])
    finite_gamma = gamma_e[np.isfinite(gamma_e)]
    r_d = gpio_bound(scenario_gains(scenario)).r_d_m if scenario.observer.use_margin else 0.0
    return {
        "scenario": scenario.name,
        "controller": {"kind": c.kind, "horizon": c.horizon, "p_gamma": c.p_gamma},
        "plant": {"delay_s": scenario.plant.delay_s, "lag_s": scenario.plant.lag_s, "accel_limit_rad_s2": scenario.plant.accel_limit_rad_s2},
        "duration_s": float(len(trace.t_s) * c.ts_s),
        "collided": bool(trace.collided),
        "min_h_m": float(trace.min_h_fine_m) if np.isfinite(trace.min_h_fine_m) else None,
        # The same distance less the observer margin r_d: below 0 the safety criterion H >= 0 was broken.
        "min_H_m": float(trace.min_h_fine_m - r_d) if np.isfinite(trace.min_h_fine_m) else None,
        "max_ee_altitude_m": float(trace.ee_pos_W[:, 2].max()),
        "trigger_time_s": trigger_time(trace, baseline) if baseline is not None and scenario.obstacles else None,
        "max_gamma_e": float(finite_gamma.max()) if len(finite_gamma) else None,
        "final_position_error_m": final_pos_err,
        "final_orientation_error_rad": final_rot_err,
        "max_abs_joint_velocity": float(np.abs(trace.u_rad_s).max()),
        "joint_limits_violated": bool(trace.joint_limits_violated),
        "infeasible_steps": int(trace.braking.sum()),
        "steps": int(len(trace.t_s)),
        "solve_time_ms": _stats(trace.solve_time_ms),
        "step_time_ms": _stats(trace.step_time_ms),
    }


def run_experiment(scenario: Scenario, with_baseline: bool = True, progress: Callable[[int, int], None] | None = None) -> RunResult:
    """Run the scenario, and its obstacle-free twin for the trigger moment."""
    robot = ur5()
    twin = with_baseline and bool(scenario.obstacles)
    total = 2 if twin else 1
    trace = simulate(scenario, robot, (lambda d, n: progress(d, n * total)) if progress else None)
    baseline = simulate(scenario.replace(obstacles=()), robot, (lambda d, n: progress(n + d, n * total)) if progress else None) if twin else None
    return RunResult(scenario, trace, compute_metrics(scenario, trace, baseline), baseline)
