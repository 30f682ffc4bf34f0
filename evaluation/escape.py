"""A constructive escapability oracle: joint-velocity commands that keep the arm clear of every true obstacle for a
whole run, found by CasADi + IPOPT with perfect foresight and proven by replaying them.

`inescapable_reason` and `fixed_link_reason` (escapability.py) prove that no motion escapes; this module shows, when
it can, that one does. What is kept clear is the body (`robot_model = "body"`: every capsule of the robot's body
model, fasm.body, each holding its link's collision mesh) or the paper's seven barrier points ("points"). The
search is a direct transcription at the control period ts, aligned with the plant's actuation delay:

    max  min(s, s_cap) - w_u sum ||u_k||^2 ts - w_du sum ||u_k - u_{k-1}||^2        (no task: clearance only)
    s.t. d(e(q_j), o_m(t_j)) - R_o - r_e - margin >= s    at every node and interval midpoint j, element e, obstacle m
         q_{k+1} = q_k + A qd_k + B u_k,  qd_{k+1} = alpha qd_k + (1 - alpha) u_k   (the plant, exact: PlantModel)
         |u_k| <= u_max,  q_j in the joint box,  |u_k - u_{k-1}| <= a ts (the controller's limit, if any)
         |u_k - qd_k| <= a_max lag          (the plant's acceleration cap never clips, so the model stays exact)

A body element is a capsule's axis segment [a(q), b(q)] of radius r_e; its distance to an obstacle centre o is
exact, |a + t* (b - a) - o| with t* = clamp(<o - a, b - a> / |b - a|^2, 0, 1): the distance to a convex set is C^1
in both, so IPOPT sees a smooth gradient (only the Hessian jumps where t* reaches 0 or 1), at one row per (element,
obstacle, time), and the margin is d_min. A capsule obstacle is a row of spheres along its axis that holds it
(`obstacle_spheres`: each at most `EscapeSettings.sphere_excess_m` larger). A barrier point is an element of zero
length and radius, with no margin (the paper's rows).

An escape counts only when `replay` drives the sweep's own plant (`fasm.plant`) with the commands and `simulate` (the
sweep's judge, with a controller that plays them back) agrees: for the body, no link's collision mesh within an
obstacle at any substep (MuJoCo, `fasm.sim.body_clearance`), for the points none inside a sphere, and the joint box
kept. Then the run is escapable by construction; an obstacle that enters a fixed link (the base) makes it not
escapable, proven before any search; otherwise it is undecided.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from fasm.controller.mpc import ControlStep, StepDiagnostics
from fasm.controller_config import ROBOT_MODELS, MPCConfig
from fasm.errors import ConfigError, RunError
from fasm.robot import RobotModel, ur5
from fasm.status import StepStatus
from fasm.scenario import PlantSettings, Scenario
from fasm.metrics import JOINT_BOX_TOL_RAD
from fasm.obstacle import segment_distance
from fasm.scenario import initial_configuration
from fasm.evaluation.escape_body import Elements, obstacle_spheres, search_elements, segment_point_distance
from fasm.evaluation.experiment import simulate
from fasm.plant import JointVelocityPlant

ESCAPE_SHOWN = "escape shown"
UNDECIDED = "undecided"
NOT_ESCAPABLE = "not escapable"
GUESSES = ("rest", "repulse", "random")


@dataclass(frozen=True)
class EscapeSettings:
    """How hard the oracle looks. Lengths [m], times [s]."""

    clearance_cap_m: float = 0.03  # clearance beyond this earns nothing: then the cost only asks for little motion
    box_margin_rad: float = 1e-3  # the NLP keeps this far inside the joint box (the plant's lag can carry past it)
    w_motion: float = 1e-4  # per (rad/s)^2 s: mm of clearance are worth far more than motion
    w_smooth: float = 1e-4  # per (rad/s)^2 of change between steps
    max_iter: int = 1500
    max_cpu_time_s: float = 300.0
    guesses: tuple[str, ...] = GUESSES  # tried in this order until one replays without collision
    seed: int = 0  # of the random guess
    # Keep the arm at rest until the first measurement of the obstacles reaches the controller (the sensor's latency
    # after its first sample at t = 0), as a controller that waits for the sensor must: the oracle then knows the
    # obstacles' paths no earlier than such a controller could see them. Off: perfect foresight from t = 0.
    hold_until_seen: bool = False
    # What is kept clear and judged: "body", the link capsules in the search and the collision meshes in the replay;
    # "points", the paper's seven barrier points in both (spheres only).
    robot_model: str = "body"
    sphere_excess_m: float = 0.0005  # how far the spheres standing in for a capsule obstacle may reach beyond it

    def __post_init__(self) -> None:
        unknown = [g for g in self.guesses if g not in GUESSES]
        if unknown or not self.guesses:
            raise ConfigError(f"guesses={self.guesses!r}: choose from {', '.join(GUESSES)}")
        if self.robot_model not in ROBOT_MODELS:
            raise ConfigError(f"robot_model={self.robot_model!r}: choose one of {', '.join(ROBOT_MODELS)}")
        if not (self.clearance_cap_m > 0 and self.box_margin_rad >= 0 and self.max_cpu_time_s > 0
                and self.sphere_excess_m > 0):
            raise ConfigError(f"clearance_cap_m={self.clearance_cap_m}, box_margin_rad={self.box_margin_rad}, "
                              f"max_cpu_time_s={self.max_cpu_time_s}, sphere_excess_m={self.sphere_excess_m}: "
                              "expected positive values")


@dataclass(frozen=True)
class PlantModel:
    """The plant (`fasm.plant.JointVelocityPlant`) over one control period, as a linear map: command k acts on substeps n_delay + k n_sub ...
    n_delay + (k + 1) n_sub - 1 (the arm rests before); over them qd' = alpha qd + (1 - alpha) u and
    q' = q + A qd + B u (midpoint: A_mid, B_mid). Exact while |u - qd| <= accel_gap (the cap does not clip)."""

    n_sub: int
    n_delay: int
    dt_s: float
    alpha: float
    A: float
    B: float
    A_mid: float
    B_mid: float
    accel_gap_rad_s: float | None  # the largest |u - qd| at which the acceleration cap stays idle

    @staticmethod
    def of(plant: PlantSettings, ts_s: float) -> "PlantModel":
        dt = plant.substep_s
        n_sub = max(1, int(round(ts_s / dt)))
        # The plant activates a command due at t_s + delay on the substep whose start is within dt/2 of it.
        n_delay = max(0, math.ceil(plant.delay_s / dt - 0.5 - 1e-9))
        if plant.lag_s == 0 and plant.accel_limit_rad_s2 is None:  # qd = u at once, q integrates it exactly
            return PlantModel(n_sub, n_delay, dt, 0.0, 0.0, n_sub * dt, 0.0, (n_sub // 2) * dt, None)
        c = dt / max(plant.lag_s, dt)  # the plant's Euler step of the lag
        # The trapezoid rule over substeps with qd_n = u + (qd_0 - u)(1 - c)^n: q moves by a(n) qd_0 + (n dt - a(n)) u.
        decay = (1.0 - c) ** np.arange(n_sub + 1)
        a = np.concatenate([[0.0], np.cumsum(0.5 * dt * (decay[:-1] + decay[1:]))])
        half = n_sub // 2
        gap = None if plant.accel_limit_rad_s2 is None else plant.accel_limit_rad_s2 * max(plant.lag_s, dt)
        return PlantModel(n_sub, n_delay, dt, float(decay[-1]), float(a[-1]), n_sub * dt - float(a[-1]),
                          float(a[half]), half * dt - float(a[half]), gap)


@dataclass(frozen=True)
class Replay:
    """The commands driven through the plant and judged at every substep, as `simulate` judges a run."""

    admissible: bool  # |u| <= u_max and the controller's acceleration limit
    collided: bool  # a link's mesh (body) or a barrier point (points) within an obstacle at some substep
    joint_box_kept: bool
    min_clearance_m: float  # min over substeps, links (or points) and obstacles of the signed distance
    worst_part: str  # the link of that minimum, or "point p" (0: end effector, 1..6 the critical points)
    worst_obstacle: int
    worst_time_s: float

    @property
    def escapes(self) -> bool:
        return self.admissible and not self.collided and self.joint_box_kept


@dataclass(frozen=True)
class EscapeResult:
    """The oracle's verdict on one run: ESCAPE_SHOWN (a replay proves it), NOT_ESCAPABLE (an obstacle enters a
    fixed link: `reason`) or UNDECIDED."""

    run: int | None
    verdict: str
    found: bool  # some IPOPT solution had model clearance s >= 0
    verified: bool  # its replay (and `simulate`'s judge) saw no collision, the joint box kept, the commands admissible
    min_clearance_m: float | None  # over the replay of the best candidate
    worst_part: str | None
    worst_obstacle: int | None
    worst_time_s: float | None
    guess: str | None  # the initial guess that gave the candidate
    model_clearance_m: float | None  # s of the NLP
    ipopt_status: str
    solve_time_s: float
    attempts: int
    commands_rad_s: np.ndarray | None  # (n_steps, 6), the command issued at t = k ts
    held_s: float = 0.0  # the commands before this time were zero (EscapeSettings.hold_until_seen)
    robot_model: str = "body"  # what was kept clear and judged (EscapeSettings.robot_model)
    reason: str | None = None  # why it is not escapable

    def to_json(self, with_commands: bool = True) -> dict:
        out = {k: v for k, v in dataclasses.asdict(self).items() if k != "commands_rad_s"}
        if with_commands and self.commands_rad_s is not None:
            out["commands_rad_s"] = np.round(self.commands_rad_s, 9).tolist()
        return out

    def line(self) -> str:
        """One line for the terminal."""
        if self.verdict == NOT_ESCAPABLE:
            return f"run {self.run}: {self.verdict:12s} {self.reason}; {self.solve_time_s:.1f} s"
        where = "" if self.worst_part is None else (f", closest: {self.worst_part} to obstacle {self.worst_obstacle} "
                                                    f"at {self.worst_time_s:.2f} s")
        clear = "-" if self.min_clearance_m is None else f"{self.min_clearance_m * 100:.2f} cm"
        held = f", at rest until {self.held_s:.2f} s" if self.held_s else ""
        return (f"run {self.run}: {self.verdict:12s} min clearance {clear} ({self.robot_model}){where}{held}; guess "
                f"{self.guess or '-'}, {self.attempts} solve(s), {self.solve_time_s:.1f} s, IPOPT {self.ipopt_status}")


# -- the replay: the proof ------------------------------------------------------------------------------------

def _steps(scenario: Scenario) -> tuple[int, int]:
    ts = scenario.cell.controller.ts_s
    return int(round(scenario.task.duration_s / ts)), max(1, int(round(ts / scenario.plant.substep_s)))


def replay(scenario: Scenario, u_rad_s: np.ndarray, robot: RobotModel | None = None, robot_model: str = "body") -> Replay:
    """Issue u[k] at t = k ts to the scenario's plant from the run's start, as `simulate` does, and judge
    every substep: a collision is a link's collision mesh within an obstacle (body, MuJoCo's distance, as the
    sweep's `collided`) or a barrier point strictly inside a true obstacle sphere (points)."""
    robot = robot or ur5()
    c = scenario.cell.controller
    n_steps, substeps = _steps(scenario)
    u = np.asarray(u_rad_s, dtype=float)
    if u.shape != (n_steps, robot.nq):
        raise ConfigError(f"commands of shape {u.shape}: expected ({n_steps}, {robot.nq}), one row per control step")
    admissible = bool(np.all(np.abs(u) <= c.u_max_rad_s + 1e-9))
    if c.accel_limit_rad_s2 is not None:
        steps = np.diff(np.vstack([np.zeros(robot.nq), u]), axis=0)  # the controller starts from rest
        admissible &= bool(np.all(np.abs(steps) <= c.accel_limit_rad_s2 * c.ts_s + 1e-9))
    plant = JointVelocityPlant(scenario.plant, initial_configuration(scenario, robot))
    q = np.empty((n_steps * substeps, robot.nq))
    t = np.empty(n_steps * substeps)
    for k in range(n_steps):
        plant.command(k * c.ts_s, u[k])
        for i in range(substeps):
            plant.substep()
            q[k * substeps + i], t[k * substeps + i] = plant.q, plant.t_s
    lo, hi = np.array(c.joint_min_rad), np.array(c.joint_max_rad)
    box_kept = not bool(np.any(q < lo - JOINT_BOX_TOL_RAD) or np.any(q > hi + JOINT_BOX_TOL_RAD))
    if not scenario.obstacles:
        return Replay(admissible, False, box_kept, math.inf, "", -1, math.nan)
    centres = np.stack([o.positions_at(t) for o in scenario.obstacles], axis=1)  # (S, M, 3)
    if robot_model == "body":
        from fasm.sim.body_clearance import BodyClearanceMeter  # MuJoCo, only where the body is judged

        body = BodyClearanceMeter.for_obstacles(scenario.obstacles).measure(q, centres)
        m = int(np.argmin(body.distance_m))
        worst = float(body.distance_m[m])
        return Replay(admissible, worst < 0.0, box_kept, worst, body.link[m], m, float(t[body.substep[m]]))
    points = np.stack([robot.point_positions(qi) for qi in q])  # (S, P, 3)
    radii = np.array([o.radius_m for o in scenario.obstacles])
    clearance = np.linalg.norm(points[:, None] - centres[:, :, None], axis=-1) - radii[None, :, None]  # (S, M, P)
    s, m, p = np.unravel_index(int(np.argmin(clearance)), clearance.shape)
    worst = float(clearance[s, m, p])
    return Replay(admissible, worst < 0.0, box_kept, worst, f"point {p}", int(m), float(t[s]))


class Playback:
    """A 'controller' that issues a fixed command sequence, so that `simulate` (the sweep's judge) can replay it
    through the supervisor."""

    def __init__(self, u_rad_s: np.ndarray, config: MPCConfig, n_barriers: int) -> None:
        self.u = np.asarray(u_rad_s, dtype=float)
        self.config = config
        self.n_barriers = n_barriers  # the diagnostics' width: the robot's barrier points
        self.k = 0
        self.u_prev = np.zeros(self.u.shape[1])

    def reset(self, u_prev: np.ndarray | None = None) -> None:
        self.u_prev = np.zeros_like(self.u_prev) if u_prev is None else np.asarray(u_prev, dtype=float).copy()

    def step(self, q, reference, estimates, t_s: float, expected_obstacles: int | None = None) -> ControlStep:
        u = self.u[min(self.k, len(self.u) - 1)]
        self.k += 1
        self.u_prev = u.copy()
        n = len(estimates)
        d = StepDiagnostics(np.full((n, self.n_barriers), np.inf), np.full((n, self.n_barriers), np.nan),
                            StepStatus.SOLVED, "playback", True, False, 0, 0.0, 0.0, 0.0, n)
        return ControlStep(u.copy(), d)


def judged_by_simulate(scenario: Scenario, u_rad_s: np.ndarray, robot: RobotModel | None = None,
                       robot_model: str = "body") -> tuple[bool, bool]:
    """(collided, joint box violated) as `simulate`, hence the sweep, judges the commands played back: the body's
    verdict (`collided`, on the collision meshes) or the points' (`collided_points`), the one the replay's is
    checked against."""
    robot = robot or ur5()
    body = robot_model == "body"
    trace = simulate(scenario, robot, controller_factory=lambda cfg, rob: Playback(u_rad_s, cfg, rob.n_points),
                     measure_body=body)
    return bool(trace.collided if body else trace.collided_points), trace.joint_limits_violated


def hold_steps(scenario: Scenario, settings: EscapeSettings) -> int:
    """Control steps at the start whose command is zero: those before the first measurement arrives."""
    if not settings.hold_until_seen:
        return 0
    return max(0, math.ceil(scenario.sensor.latency_s / scenario.cell.controller.ts_s - 1e-9))


# -- the search -----------------------------------------------------------------------------------------------

def _check_times(model: PlantModel, n_intervals: int) -> tuple[np.ndarray, np.ndarray]:
    """Times [s] of the nodes (K+1) and interval midpoints (K) of the transcription."""
    nodes = (model.n_delay + model.n_sub * np.arange(n_intervals + 1)) * model.dt_s
    return nodes, nodes[:-1] + (model.n_sub // 2) * model.dt_s


def _rollout(model: PlantModel, q0: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States q (K+1, 6) and qd (K+1, 6) at the nodes under commands u (K, 6), by the plant model."""
    q, qd = [q0], [np.zeros_like(q0)]
    for uk in u:
        q.append(q[-1] + model.A * qd[-1] + model.B * uk)
        qd.append(model.alpha * qd[-1] + (1.0 - model.alpha) * uk)
    return np.array(q), np.array(qd)


def _feasible_commands(model: PlantModel, config: MPCConfig, q0: np.ndarray, wish: Callable[[int, np.ndarray, np.ndarray], np.ndarray],
                       n_intervals: int, box_margin_rad: float) -> np.ndarray:
    """A command sequence that follows wish(k, q, qd) as closely as the NLP's constraints allow: |u| <= u_max, the
    acceleration limits, and no joint driven out of the box (it stops on the boundary instead)."""
    lo = np.array(config.joint_min_rad) + box_margin_rad
    hi = np.array(config.joint_max_rad) - box_margin_rad
    q, qd, u_prev = q0.copy(), np.zeros_like(q0), np.zeros_like(q0)
    out = []
    for k in range(n_intervals):
        u = np.clip(wish(k, q, qd), -config.u_max_rad_s, config.u_max_rad_s)
        if config.accel_limit_rad_s2 is not None:
            u = np.clip(u, u_prev - config.accel_limit_rad_s2 * config.ts_s, u_prev + config.accel_limit_rad_s2 * config.ts_s)
        if model.accel_gap_rad_s is not None:
            u = np.clip(u, qd - model.accel_gap_rad_s, qd + model.accel_gap_rad_s)
        q_next = q + model.A * qd + model.B * u
        over = (q_next > hi) | (q_next < lo)
        u[over] = 0.0 if model.accel_gap_rad_s is None else np.clip(0.0, qd - model.accel_gap_rad_s, qd + model.accel_gap_rad_s)[over]
        q, qd, u_prev = q + model.A * qd + model.B * u, model.alpha * qd + (1.0 - model.alpha) * u, u
        out.append(u)
    return np.array(out)


def _repulsive_wish(scenario: Scenario, elements: Elements, model: PlantModel, excess_m: float, lookahead_s: float = 0.3):
    """Joint velocities pushing every element away from where each obstacle (its spheres) will be lookahead_s
    later, weighted by closeness (a potential field with foresight): a heuristic start for IPOPT."""
    spheres = [obstacle_spheres(o, excess_m) for o in scenario.obstacles]
    u_max = scenario.cell.controller.u_max_rad_s
    robot, start, end = elements.robot, elements.start, elements.end

    def wish(k: int, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        kin = robot.kinematics(q)
        a, b = kin.points_W[start], kin.points_W[end]  # (E, 3)
        Ja, Jb = kin.J_points[start], kin.J_points[end]  # (E, 3, 6)
        t = (model.n_delay + model.n_sub * k) * model.dt_s + lookahead_s
        push = np.zeros(robot.nq)
        for o, (offsets, r) in zip(scenario.obstacles, spheres):
            for centre in o.position_at(t) + offsets:
                axis = b - a
                length2 = np.sum(axis * axis, axis=1)
                along = np.clip(np.sum((centre - a) * axis, axis=1) / np.maximum(length2, 1e-12), 0.0, 1.0)
                along[length2 <= 1e-12] = 0.0
                nearest = a + along[:, None] * axis
                J = (1.0 - along)[:, None, None] * Ja + along[:, None, None] * Jb
                d = nearest - centre
                dist = np.linalg.norm(d, axis=1)
                weight = np.exp(-np.maximum(dist - r - elements.radius_m, 0.0) / 0.05)
                push += np.einsum("p,pi,pij->j", weight, d / np.maximum(dist, 1e-9)[:, None], J)
        norm = np.max(np.abs(push))
        return np.zeros(robot.nq) if norm < 1e-6 else u_max * push / norm

    return wish


class EscapeProblem:
    """The transcription of one run, built once (CasADi Opti) and solved from several initial guesses."""

    def __init__(self, scenario: Scenario, robot: RobotModel, settings: EscapeSettings) -> None:
        import casadi as ca

        from fasm.evaluation.nmpc import forward_kinematics_function
        from fasm.evaluation.escapability import point_speed_bounds

        self.scenario, self.robot, self.settings = scenario, robot, settings
        c = scenario.cell.controller
        self.config = c
        self.q0 = initial_configuration(scenario, robot)
        self.n_steps, _ = _steps(scenario)
        self.model = model = PlantModel.of(scenario.plant, c.ts_s)
        n_total = self.n_steps * model.n_sub
        # Intervals until the run's last substep; the commands after them act only after the run ends.
        self.K = K = max(1, min(self.n_steps, math.ceil((n_total - model.n_delay) / model.n_sub)))
        nodes, mids = _check_times(model, K)
        nq = robot.nq

        opti = ca.Opti()
        U = opti.variable(nq, K)
        Q = opti.variable(nq, K)  # q at nodes 1..K (node 0 is q0, the arm at rest until the first command acts)
        s = opti.variable()
        q_nodes = ca.horzcat(ca.DM(self.q0), Q)
        if model.alpha == 0.0 and model.A == 0.0:  # ideal plant: qd = u
            QD = None
            opti.subject_to(Q - q_nodes[:, :-1] - model.B * U == 0)
            q_mids = q_nodes[:, :-1] + model.B_mid * U
        else:
            QD = opti.variable(nq, K)  # qd at nodes 1..K
            qd_nodes = ca.horzcat(ca.DM.zeros(nq), QD)
            opti.subject_to(Q - q_nodes[:, :-1] - model.A * qd_nodes[:, :-1] - model.B * U == 0)
            opti.subject_to(QD - model.alpha * qd_nodes[:, :-1] - (1.0 - model.alpha) * U == 0)
            q_mids = q_nodes[:, :-1] + model.A_mid * qd_nodes[:, :-1] + model.B_mid * U
            if model.accel_gap_rad_s is not None:
                opti.subject_to(opti.bounded(-model.accel_gap_rad_s, U - qd_nodes[:, :-1], model.accel_gap_rad_s))
        opti.subject_to(opti.bounded(-c.u_max_rad_s, ca.vec(U), c.u_max_rad_s))
        self.k_hold = min(hold_steps(scenario, settings), K)
        if self.k_hold:
            opti.subject_to(ca.vec(U[:, : self.k_hold]) == 0)
        lo = np.array(c.joint_min_rad) + settings.box_margin_rad
        hi = np.array(c.joint_max_rad) - settings.box_margin_rad
        for qs in (Q, q_mids[:, 1:]):  # node 0 and the first midpoint are q0 (at rest through the delay) or near it
            opti.subject_to(opti.bounded(np.tile(lo[:, None], (1, qs.shape[1])), qs, np.tile(hi[:, None], (1, qs.shape[1]))))
        dU = ca.horzcat(U[:, :1], U[:, 1:] - U[:, :-1])  # the controller starts from rest
        if c.accel_limit_rad_s2 is not None:
            step = c.accel_limit_rad_s2 * c.ts_s
            opti.subject_to(opti.bounded(-step, ca.vec(dU), step))

        # Clearance rows, only where an element could come within the cap of an obstacle: every point of it moves
        # at most V_e t (its ends' speed bound) from where it starts, so the row can bind only where that reaches.
        self.elements = el = search_elements(robot, settings.robot_model, c.d_min_m)
        fk = forward_kinematics_function(el.robot)
        P = el.robot.n_points
        points0 = el.robot.point_positions(self.q0)  # (P, 3)
        a0, b0 = points0[el.start], points0[el.end]  # (E, 3)
        bounds = point_speed_bounds(el.robot, c.u_max_rad_s)  # (P,)
        reach = np.maximum(bounds[el.start], bounds[el.end])  # (E,)
        length2 = np.sum((b0 - a0) ** 2, axis=1)
        inv_length2 = np.where(length2 > 1e-12, 1.0 / np.maximum(length2, 1e-12), 0.0)
        times = np.concatenate([nodes[1:], mids])  # nodes 1..K then midpoints 0..K-1
        configs = ca.horzcat(Q, q_mids)
        rows = []  # (column in configs, element, centre (3,), obstacle sphere radius + element radius + margin)
        for o in scenario.obstacles:
            offsets, radius = obstacle_spheres(o, settings.sphere_excess_m)
            centres = o.positions_at(times)[:, None] + offsets[None]  # (T, n, 3)
            reached = radius + el.radius_m + el.margin_m  # (E,)
            gap = segment_distance(centres[:, :, None], a0, b0) - reached - reach * times[:, None, None]  # (T, n, E)
            rows += [(j, e, centres[j, i], reached[e]) for j, i, e in np.argwhere(gap < settings.clearance_cap_m + 0.02)]
        self.n_rows = len(rows)
        if rows:
            cols = sorted({j for j, _, _, _ in rows})
            where = {j: i for i, j in enumerate(cols)}
            pts = fk.map(len(cols))(configs[:, cols])[0]  # (3, P * len(cols)), column-major by config
            A = pts[:, [where[j] * P + el.start[e] for j, e, _, _ in rows]]
            B = pts[:, [where[j] * P + el.end[e] for j, e, _, _ in rows]]
            centre = np.array([x for _, _, x, _ in rows]).T  # (3, L)
            dist = segment_point_distance(A, B, ca.DM(centre), inv_length2[[e for _, e, _, _ in rows]])
            opti.subject_to(dist.T - ca.DM([r for _, _, _, r in rows]) >= s)
        opti.subject_to(s <= settings.clearance_cap_m)
        cost = -s + settings.w_motion * c.ts_s * ca.sumsqr(U) + settings.w_smooth * ca.sumsqr(dU)
        opti.minimize(100.0 * cost)  # in cm: IPOPT's tolerances then sit well below a millimetre
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "max_iter": settings.max_iter, "tol": 1e-6,
                                                     "max_cpu_time": settings.max_cpu_time_s, "sb": "yes"})
        self.opti, self.U, self.Q, self.QD, self.s = opti, U, Q, QD, s

    def guess(self, name: str, rng: np.random.Generator) -> np.ndarray:
        """Initial commands (K, 6) for IPOPT."""
        if name == "rest":
            return np.zeros((self.K, self.robot.nq))
        if name == "repulse":
            wish = _repulsive_wish(self.scenario, self.elements, self.model, self.settings.sphere_excess_m)
        else:  # a random direction held, switched every second: a different basin from the two above
            dirs = rng.uniform(-1.0, 1.0, size=(self.K // 25 + 1, self.robot.nq)) * self.config.u_max_rad_s

            def wish(k, q, qd):
                return dirs[k // 25]

        def held(k, q, qd):
            return np.zeros(self.robot.nq) if k < self.k_hold else wish(k, q, qd)

        return _feasible_commands(self.model, self.config, self.q0, held, self.K, self.settings.box_margin_rad)

    def solve(self, u_guess: np.ndarray) -> tuple[np.ndarray, float, str]:
        """Commands (n_steps, 6) to issue, the model clearance s [m] and IPOPT's status, from the guess (K, 6)."""
        q, qd = _rollout(self.model, self.q0, u_guess)
        opti = self.opti
        opti.set_initial(self.U, u_guess.T)
        opti.set_initial(self.Q, q[1:].T)
        if self.QD is not None:
            opti.set_initial(self.QD, qd[1:].T)
        opti.set_initial(self.s, -0.1)
        try:
            sol = opti.solve()
            value, status = sol.value, sol.stats()["return_status"]
        except RuntimeError:  # IPOPT stopped short (iterations, time, infeasible): its last iterate may still escape
            value, status = opti.debug.value, opti.debug.stats()["return_status"]
        u = np.asarray(value(self.U), dtype=float).reshape(self.robot.nq, self.K).T
        u = np.clip(u, -self.config.u_max_rad_s, self.config.u_max_rad_s)  # IPOPT may sit a hair past a bound
        commands = np.zeros((self.n_steps, self.robot.nq))
        commands[: self.K] = u
        commands[: self.k_hold] = 0.0  # held exactly (IPOPT meets the equality to its tolerance); the replay checks the rest
        commands[self.K:] = u[-1] if self.config.accel_limit_rad_s2 is not None else 0.0
        return commands, float(value(self.s)), str(status)


def find_escape(scenario: Scenario, robot: RobotModel | None = None, settings: EscapeSettings = EscapeSettings(),
                run: int | None = None) -> EscapeResult:
    """Search for commands that escape every obstacle of the scenario; ESCAPE_SHOWN only on a clean replay,
    NOT_ESCAPABLE (body only) when an obstacle enters a fixed link, which no command moves."""
    from fasm.evaluation.escapability import fixed_link_reason

    robot = robot or ur5()
    t0 = time.perf_counter()
    kind = settings.robot_model
    if not scenario.obstacles:
        raise ConfigError(f"{scenario.name}: no obstacles, nothing to escape")
    if kind == "points" and any(o.shape != "sphere" for o in scenario.obstacles):
        raise ConfigError(f"{scenario.name}: the points' escape oracle knows spheres only; this scenario has a capsule "
                          "(the body's, robot_model = \"body\", knows both)")
    if kind == "body":
        reason = fixed_link_reason(scenario, initial_configuration(scenario, robot))
        if reason is not None:
            return EscapeResult(run, NOT_ESCAPABLE, False, False, None, None, None, None, None, None, "not run",
                                time.perf_counter() - t0, 0, None, 0.0, kind, reason)
    problem = EscapeProblem(scenario, robot, settings)
    rng = np.random.default_rng(settings.seed)
    best: tuple | None = None  # (replay, commands, guess, s, status)
    attempts = 0
    found = False
    for name in settings.guesses:
        commands, s, status = problem.solve(problem.guess(name, rng))
        attempts += 1
        found |= s >= 0.0
        result = replay(scenario, commands, robot, kind)
        if result.escapes:
            collided, box_violated = judged_by_simulate(scenario, commands, robot, kind)
            if collided or box_violated:  # the two judges must agree; a disagreement is a bug to see, not a proof
                raise RunError(f"{scenario.name}: replay and simulate disagree on guess {name!r}")
        if best is None or (result.escapes, result.min_clearance_m) > (best[0].escapes, best[0].min_clearance_m):
            best = (result, commands, name, s, status)
        if result.escapes:
            break
    rep, commands, name, s, status = best
    return EscapeResult(run, ESCAPE_SHOWN if rep.escapes else UNDECIDED, found, rep.escapes, rep.min_clearance_m,
                        rep.worst_part, rep.worst_obstacle, rep.worst_time_s, name, s, status,
                        time.perf_counter() - t0, attempts, commands, problem.k_hold * scenario.cell.controller.ts_s, kind)


def collided_runs(table: Path, labels: list[str], robot_model: str = "body") -> list[int]:
    """The runs of a sweep's runs.csv that were not proven inescapable and where a controller of `labels` collided:
    its body (column collided), or with robot_model "points" a barrier point (collided_points; a table without it
    holds the points' verdict in collided)."""
    from fasm.evaluation.sweep import read_csv

    if not table.is_file():
        raise ConfigError(f"{table} does not exist: run the sweep first (fasm sweep NAME)")
    rows = read_csv(table)
    known = {r["controller"] for r in rows}
    unknown = [label for label in labels if label not in known]
    if unknown:
        raise ConfigError(f"controller {', '.join(unknown)} is not in {table}; it has: {', '.join(sorted(known))}")
    column = "collided_points" if robot_model == "points" and "collided_points" in rows[0] else "collided"
    return sorted({int(r["run"]) for r in rows if r["controller"] in labels and r[column] == "1" and r["escapable"] == "1"})


def escape_runs(spec, runs: list[int], settings: EscapeSettings = EscapeSettings(),
                on_result: Callable[[EscapeResult], None] | None = None) -> list[EscapeResult]:
    """The oracle on runs of a sweep (SweepSpec), each scenario drawn as the sweep draws it. The controller
    settings that bind the oracle (u_max, joint box, ts, acceleration limit) are the sweep's base controller's."""
    from fasm.evaluation.sweep import draw_run, nominal_motion

    robot = ur5()
    nominal = nominal_motion(spec, robot)
    results = []
    for index in runs:
        if not 0 <= index < spec.runs:
            raise ConfigError(f"run {index} is not in sweep {spec.name} (runs 0 to {spec.runs - 1})")
        result = find_escape(draw_run(spec, nominal, index).scenario, robot, settings, run=index)
        results.append(result)
        if on_result is not None:
            on_result(result)
    return results
