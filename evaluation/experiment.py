"""One closed-loop run of a scenario: plant, moving obstacles, sensor, GPIO observers and the controller.

The system the stack runs, on a simulated clock: the controller service's `ControllerSupervisor` (stale inputs,
obstacle slots, rate, reference) in lockstep, fed the JointState, ObstacleEstimateMessage and observer liveliness
the node hands it, and the joints moved by `fasm.plant.JointVelocityPlant` as in the MuJoCo sim. Deterministic for
a given scenario (the sensor noise is seeded) and as fast as the CPU allows.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from fasm.errors import RunError
from fasm.controller.mpc import FasmController, compile_kernels
from fasm.controller.supervisor import ControllerNodeSettings, ControllerSupervisor, Tick
from fasm.controller_config import MPCConfig
from fasm.cell import observer_gains
from fasm.messages import ControllerDiagnostics, JointState, ObstacleEstimateMessage
from fasm.obstacle import ObstacleEstimate
from fasm.observer.gpio import GpioObserver
from fasm.plant import JointVelocityPlant
from fasm.robot import Kinematics, RobotModel, ur5
from fasm.scenario import Scenario, initial_configuration
from fasm.obstacle_sensor import ObstacleSensor
from fasm.metrics import JOINT_BOX_TOL_RAD, RunResult, Trace, compute_metrics, true_clearance

if TYPE_CHECKING:
    from fasm.sim.body_clearance import BodyClearanceMeter

RECORDED = ("t", "q", "u", "ee", "quat", "ref", "refq", "H", "h", "gamma", "obs", "est", "vel", "brake", "status",
            "qp_status", "iter", "solve", "step", "library")



class _Record:
    """The control steps' series and the substeps' verdicts of one run; `body` measures the link shapes (None: not
    measured)."""

    def __init__(self, body: BodyClearanceMeter | None = None) -> None:
        self.series: dict[str, list] = {k: [] for k in RECORDED}
        self.min_h = np.inf
        self.collided = False
        self.box_violated = False
        self.body = body
        self.body_series: list[np.ndarray] = []
        self.body_links: list[tuple[str, ...]] = []
        self.fixed_min = 0.0  # the deepest penetration of a fixed link, and that link ("": none)
        self.fixed_link = ""

    def step(self, sc: Scenario, cfg: MPCConfig, t: float, q: np.ndarray, kin: Kinematics, ref: tuple[np.ndarray, np.ndarray],
             tick: Tick, slots: Sequence[ObstacleEstimate], P: int) -> None:
        """One control step's values, from the supervisor's tick: its diagnostics are per obstacle slot, `slots`
        the estimates in them (the supervisor's book in id order: every obstacle fits a slot)."""
        M = len(sc.obstacles)
        d: ControllerDiagnostics = tick.diagnostics
        H, gamma = np.full((M, P), np.inf), np.full((M, P), np.nan)
        est, vel = np.full((M, 3), np.nan), np.full((M, 3), np.nan)
        H_slots, g_slots = d.H_m.reshape(d.n_obstacles, P), d.gamma.reshape(d.n_obstacles, P)
        for slot, e in enumerate(slots):
            H[e.obstacle_id] = H_slots[slot]
            gamma[e.obstacle_id] = np.where(g_slots[slot] < 0, np.nan, g_slots[slot])  # the wire's -1: none
            est[e.obstacle_id] = e.position_W + (t - e.t_s) * e.velocity_W
            vel[e.obstacle_id] = e.velocity_W
        centres = np.array([o.position_at(t) for o in sc.obstacles]).reshape(M, 3)
        h = true_clearance(kin.points_W, centres, sc.obstacles, cfg.d_min_m)
        for key, value in (("t", t), ("q", q), ("u", d.u_rad_s), ("ee", kin.ee_pos_W), ("quat", kin.ee_quat_wxyz),
                           ("ref", ref[0]), ("refq", ref[1]), ("H", H), ("h", h), ("gamma", gamma), ("obs", centres),
                           ("est", est), ("vel", vel), ("brake", d.braking), ("status", d.status), ("qp_status", d.qp_status),
                           ("iter", d.iterations), ("solve", d.solve_time_ms), ("step", d.step_time_ms),
                           ("library", tick.library_time_ms)):
            self.series[key].append(value)

    def substeps(self, sc: Scenario, cfg: MPCConfig, robot: RobotModel, q_sub: np.ndarray, t_sub: np.ndarray) -> None:
        """Judge every plant substep of a control step (the fine distance of the metrics), in one array operation."""
        lo, hi = np.array(cfg.joint_min_rad), np.array(cfg.joint_max_rad)
        self.box_violated |= bool(np.any(q_sub < lo - JOINT_BOX_TOL_RAD) or np.any(q_sub > hi + JOINT_BOX_TOL_RAD))
        if sc.obstacles:
            points = robot.point_positions(q_sub)  # (substeps, P, 3)
            centres = np.stack([o.positions_at(t_sub) for o in sc.obstacles], axis=1)  # (substeps, M, 3)
            h = true_clearance(points, centres, sc.obstacles, cfg.d_min_m)
            self.min_h = min(self.min_h, float(h.min()))
            self.collided |= bool(np.any(h + cfg.d_min_m < 0.0))
            if self.body is not None:
                poses = self.body.poses(q_sub, centres)
                body = self.body.clearance(poses)
                fixed = self.body.clearance(poses, self.body.fixed_links, distmax_m=0.0)  # only a penetration counts
                self.body_series.append(body.distance_m)
                self.body_links.append(body.link)
                i = int(np.argmin(fixed.distance_m))
                if fixed.distance_m[i] < self.fixed_min:
                    self.fixed_min, self.fixed_link = float(fixed.distance_m[i]), fixed.link[i]
        elif self.body is not None:
            self.body_series.append(np.zeros(0))
            self.body_links.append(())

    def trace(self, n_steps: int, M: int, P: int) -> Trace:
        """The run's Trace."""
        arr = {k: np.asarray(v) for k, v in self.series.items() if k not in ("status", "qp_status")}
        return Trace(
            t_s=arr["t"], q_rad=arr["q"], u_rad_s=arr["u"], ee_pos_W=arr["ee"], ee_quat_wxyz=arr["quat"],
            ref_pos_W=arr["ref"], ref_quat_wxyz=arr["refq"], H_m=arr["H"].reshape(n_steps, M, P),
            h_true_m=arr["h"].reshape(n_steps, M, -1 if M else 0), gamma=arr["gamma"].reshape(n_steps, M, P),
            obstacle_W=arr["obs"].reshape(n_steps, M, 3), obstacle_est_W=arr["est"].reshape(n_steps, M, 3),
            obstacle_vel_est=arr["vel"].reshape(n_steps, M, 3), braking=arr["brake"].astype(bool),
            status=self.series["status"], qp_status=self.series["qp_status"], iterations=arr["iter"],
            solve_time_ms=arr["solve"], step_time_ms=arr["step"], min_h_fine_m=float(self.min_h), collided_points=self.collided,
            joint_limits_violated=self.box_violated, library_time_ms=arr["library"],
            body_clearance_m=None if self.body is None else np.array(self.body_series).reshape(n_steps, M),
            body_link=None if self.body is None else np.array(self.body_links, dtype=object).reshape(n_steps, M),
            fixed_link_hit=None if self.body is None else self.fixed_link,
        )


def _estimate_message(seq: int, t_meas_s: float, e: ObstacleEstimate) -> ObstacleEstimateMessage:
    """The observer service's message of an estimate (fasm.observer.node)."""
    return ObstacleEstimateMessage(seq, e.t_s, e.obstacle_id, t_meas_s, e.ts_s, e.radius_m, e.r_d_m, e.D.reshape(-1),
                                   () if e.half_axis_W is None else e.half_axis_W)


def simulate(scenario: Scenario, robot: RobotModel | None = None, progress: Callable[[int, int], None] | None = None,
             controller_factory: Callable[[MPCConfig, RobotModel], FasmController] = FasmController,
             measure_body: bool = True) -> Trace:
    """Run the scenario once and record everything; `progress(done, total)` is told every 5 % of the steps.
    `controller_factory(config, robot)` builds the controller the supervisor drives (anything with
    FasmController's `config`, `u_prev`, `n_barriers`, `reset` and `step`).

    Each control period, as a lockstep period of the stack: the sensor's measurements due go through the GPIO
    observers and their estimates into the supervisor, then the joint state at t = k ts; the supervisor's command
    is issued to the plant at t, which then runs the period's substeps.
    `measure_body`: judge every substep by the robot's link shapes too (MuJoCo's BodyClearanceMeter), as
    `compute_metrics`' `collided` does; without it the trace holds the barrier points' verdict alone."""
    robot = robot or ur5()
    sc = scenario
    cfg = sc.controller_settings(max_obstacles=len(sc.obstacles))
    compile_kernels(cfg, robot)  # so that no step of the run times numba's compilation or cache load
    controller = controller_factory(cfg, robot)
    # H and gamma per barrier element (the points, or the body's capsules); h_true_m per point, the paper's quantity
    n_barriers = controller.n_barriers
    plant = JointVelocityPlant(sc.plant, initial_configuration(sc, robot))
    supervisor = ControllerSupervisor(controller, robot, ControllerNodeSettings(realtime=False), sc.task,
                                      expected_obstacles=len(sc.obstacles), clock=lambda: plant.t_s)
    supervisor.observer(True)  # the observer's liveliness token
    gains = observer_gains(sc.cell)
    observers = [GpioObserver(i, o.radius_m, gains, sc.cell.observer.use_margin, sc.cell.observer.start_at_rest, o.half_axis_W)
                 for i, o in enumerate(sc.obstacles)]
    sensor = ObstacleSensor(sc.sensor, sc.obstacles)
    ts = cfg.ts_s
    n_steps = int(round(sc.task.duration_s / ts))
    substeps = max(1, int(round(ts / sc.plant.substep_s)))
    if measure_body:
        from fasm.sim.body_clearance import BodyClearanceMeter  # MuJoCo, only where the body is measured

        record = _Record(BodyClearanceMeter.for_obstacles(sc.obstacles))
    else:
        record = _Record()
    report_every = max(1, n_steps // 20)
    q_sub = np.empty((substeps, len(plant.q)))
    t_sub = np.empty(substeps)
    held: dict[int, ObstacleEstimate] = {}  # the estimates the supervisor holds, by obstacle id
    n_estimates = 0
    for k in range(n_steps):
        t = k * ts
        if progress is not None and k % report_every == 0:
            progress(k, n_steps)
        for meas in sensor.poll(t):
            estimate = observers[meas.obstacle_id].update(meas.t_meas_s, meas.position_W)
            if estimate is not None:
                n_estimates += 1
                if supervisor.estimate(_estimate_message(n_estimates, meas.t_meas_s, estimate)) is None:
                    held[meas.obstacle_id] = estimate
        q = plant.q
        state = JointState(k + 1, t, q, plant.qd)
        supervisor.joint_state(state)
        tick = supervisor.tick(fresh=True)
        if tick.command is None or tick.diagnostics is None:
            raise RunError(f"{sc.name}: the supervisor made no step at t = {t} s ({tick.status}): the loop steps "
                               f"once per state at the controller's own period")
        plant.command(t, tick.command.u_rad_s)
        reference = supervisor.reference_at(state)
        record.step(sc, cfg, t, q, robot.kinematics(q), (reference.position_W, reference.quat_wxyz), tick,
                    [held[i] for i in sorted(held)], n_barriers)
        for i in range(substeps):
            plant.substep()
            q_sub[i], t_sub[i] = plant.q, plant.t_s
        record.substeps(sc, cfg, robot, q_sub, t_sub)
    if progress is not None:
        progress(n_steps, n_steps)
    return record.trace(n_steps, len(sc.obstacles), n_barriers)


def run_experiment(scenario: Scenario, with_baseline: bool = True, progress: Callable[[int, int], None] | None = None) -> RunResult:
    """Run the scenario, and its obstacle-free twin for the trigger moment."""
    robot = ur5()
    twin = with_baseline and bool(scenario.obstacles)
    total = 2 if twin else 1
    trace = simulate(scenario, robot, (lambda d, n: progress(d, n * total)) if progress else None)
    baseline = simulate(scenario.replace(obstacles=()), robot, (lambda d, n: progress(n + d, n * total)) if progress else None) if twin else None
    return RunResult(scenario, trace, compute_metrics(scenario, trace, baseline), baseline)
