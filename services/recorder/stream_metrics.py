"""The distributed run judged like `fasm experiment`: a Trace and the same metrics from the recorded messages.

Every time of the judgement is the run's own: seconds since its first joint state. The stack clock the messages
carry starts at 0 with the simulator but is Unix time with a real arm (about 1.7e9 s), so the task's reference, the
scenario's obstacles, the trace and the duration are all taken relative to the first state (`t_start_s` in the
metrics says where that was on the stack clock). With a UR the arm's holds come from the gateway's statuses
(`holds` in the metrics), and phantom obstacles are judged where the phantom player put them: on its clock, which
stands still while the arm is held (`phantoms_waited_s`).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

from fasm.errors import InputError
from fasm.holds import Hold, HoldLog
from fasm.messages import ControllerDiagnostics, JointState, ObstacleEstimateMessage, PlantTruth
from fasm.robot import RobotModel
from fasm.scenario import Scenario
from fasm.metrics import JOINT_BOX_TOL_RAD, RunResult, Trace, compute_metrics, true_clearance
from fasm.statistics import median_p99_max


@dataclass
class StreamLog:
    """Everything the recorder heard, in arrival order."""

    states: dict[int, JointState] = field(default_factory=dict)
    diagnostics: list[ControllerDiagnostics] = field(default_factory=list)
    truths: list[PlantTruth] = field(default_factory=list)
    estimates: list[ObstacleEstimateMessage] = field(default_factory=list)
    gateway_holds: list[dict] | None = None  # the run's holds in the gateway's latest status (stack clock), None: no UR
    phantom_clock: dict | None = None  # the phantom player's latest clock (PhantomObstacles.clock), None: no player


def phantom_time(clock: dict | None, t0_s: float):
    """Stack time -> the time the scenario's obstacles have moved for: the phantom player's clock (its start and the
    holds it stood still through), or the time since the first state without one."""
    if clock is None:
        return lambda t_s: t_s - t0_s
    start = float(clock["t0_s"])
    log = HoldLog([Hold.from_dict(h, start) for h in clock["holds"]])
    return lambda t_s: log.free_time_s(start, t_s)


def _latest_estimates(estimates: list[ObstacleEstimateMessage], M: int):
    """latest(k, t_s) -> obstacle k's last estimate stamped at or before `t_s` (None before its first): a
    bisection in each obstacle's time-ordered estimates, so a run's rows cost O(K log E), not O(K E)."""
    by_id: list[list[ObstacleEstimateMessage]] = [[] for _ in range(M)]
    for e in sorted(estimates, key=lambda e: e.t_s):
        if e.obstacle_id < M:
            by_id[e.obstacle_id].append(e)
    times = [[e.t_s for e in es] for es in by_id]

    def latest(k: int, t_s: float) -> ObstacleEstimateMessage | None:
        i = bisect.bisect_right(times[k], t_s)
        return by_id[k][i - 1] if i else None

    return latest


def _body_rows(t_rows_s: np.ndarray, truths: list[PlantTruth], M: int
               ) -> tuple[np.ndarray | None, np.ndarray | None, str | None]:
    """The sim's body clearances as Trace rows: row k holds the minimum per obstacle over the truths from its state's
    time to the next row's (the first row also those before it; NaN where none came), and the run's minimum over
    the deepest fixed link that entered an obstacle ("": none). All None without truths (a real arm: nothing measures
    its body)."""
    if not truths:
        return None, None, None
    K = len(t_rows_s)
    body = np.full((K, M), np.nan)
    link = np.full((K, M), "", dtype=object)
    fixed, fixed_link = 0.0, ""
    rows = np.clip(np.searchsorted(t_rows_s, [t.t_s for t in truths], side="right") - 1, 0, K - 1)
    for k, t in zip(rows, truths):
        for i, (d, name) in enumerate(zip(t.min_distance_m, t.links)):
            if not d >= body[k, i]:  # NaN (nothing yet) or a smaller distance
                body[k, i], link[k, i] = float(d), name
        if M and float(t.fixed_min_distance_m.min()) < fixed:
            i = int(np.argmin(t.fixed_min_distance_m))
            fixed, fixed_link = float(t.fixed_min_distance_m[i]), t.fixed_link_names[i]
    return body, link, fixed_link


def build_result(scenario: Scenario, robot: RobotModel, log: StreamLog) -> RunResult:
    """One Trace row per controller step (the state it answered); h and the joint box on every state sample, the
    body's clearance on every PlantTruth (the sim's MuJoCo measure of the link shapes).

    Times are relative to the first state: the task is evaluated at ``t_s - t0``, the scenario's obstacles there
    too, or on the phantom player's clock when one played them (:func:`phantom_time`).
    """
    c = scenario.cell.controller
    states = sorted(log.states.values(), key=lambda s: s.seq)
    diags = sorted((d for d in log.diagnostics if d.state_seq in log.states), key=lambda d: d.seq)
    if not states or not diags:
        raise InputError("the recording holds no joint state answered by a controller step: nothing to judge")
    t0 = states[0].t_s
    obstacle_time = phantom_time(log.phantom_clock, t0)
    # H and gamma per barrier element of the controller (its points, or the body's capsules), h per point
    M, P = len(scenario.obstacles), diags[0].n_points or robot.n_points
    lo, hi = np.array(c.joint_min_rad), np.array(c.joint_max_rad)

    def centres(t_s: float) -> np.ndarray:  # at `t_s` on the stack clock
        t = obstacle_time(t_s)
        return np.array([o.position_at(t) for o in scenario.obstacles]).reshape(M, 3)

    # Every state sample at once (a UR streams 500 a second: one kernel call, not one per state).
    q_all = np.array([s.q_rad for s in states])
    box = bool(np.any(q_all < lo - JOINT_BOX_TOL_RAD) or np.any(q_all > hi + JOINT_BOX_TOL_RAD))
    min_h, collided = np.inf, False
    if M:
        h_all = true_clearance(robot.point_positions(q_all), np.array([centres(s.t_s) for s in states]),
                               scenario.obstacles, c.d_min_m)
        min_h, collided = float(h_all.min()), bool(np.any(h_all + c.d_min_m < 0))
    truths = sorted((t for t in log.truths if t.min_distance_m.size == M), key=lambda t: t.t_s)

    latest_estimate = _latest_estimates(log.estimates, M)
    rows: dict[str, list] = {k: [] for k in ("t", "q", "u", "ee", "quat", "ref", "refq", "H", "h", "gamma", "obs", "est", "vel")}
    for d in diags:
        s = log.states[d.state_seq]
        kin = robot.kinematics(s.q_rad)
        ref_pos, ref_quat = scenario.task.target_at(s.t_s - t0)
        H = np.full((M, P), np.inf)
        gamma = np.full((M, P), np.nan)
        if d.n_obstacles:
            H[: d.n_obstacles] = d.H_m.reshape(d.n_obstacles, P)
            g = d.gamma.reshape(d.n_obstacles, P)
            gamma[: d.n_obstacles] = np.where(g < 0, np.nan, g)
        est = np.full((M, 3), np.nan)
        vel = np.full((M, 3), np.nan)
        for k in range(M):
            if (e := latest_estimate(k, s.t_s + c.ts_s)) is not None:
                D = e.D.reshape(-1, 3)
                est[k], vel[k] = D[0] + (s.t_s - e.t_s) * D[1], D[1]
        o = centres(s.t_s)
        h = true_clearance(kin.points_W, o, scenario.obstacles, c.d_min_m)
        for key, value in (("t", s.t_s - t0), ("q", s.q_rad), ("u", d.u_rad_s), ("ee", kin.ee_pos_W), ("quat", kin.ee_quat_wxyz),
                           ("ref", ref_pos), ("refq", ref_quat), ("H", H), ("h", h), ("gamma", gamma), ("obs", o),
                           ("est", est), ("vel", vel)):
            rows[key].append(value)
    a = {k: np.asarray(v) for k, v in rows.items()}
    K = len(diags)
    body, link, fixed_link = _body_rows(a["t"] + t0, truths, M)
    trace = Trace(
        t_s=a["t"], q_rad=a["q"], u_rad_s=a["u"], ee_pos_W=a["ee"], ee_quat_wxyz=a["quat"], ref_pos_W=a["ref"],
        ref_quat_wxyz=a["refq"], H_m=a["H"].reshape(K, M, P), h_true_m=a["h"].reshape(K, M, -1 if M else 0),
        gamma=a["gamma"].reshape(K, M, P), obstacle_W=a["obs"].reshape(K, M, 3), obstacle_est_W=a["est"].reshape(K, M, 3),
        obstacle_vel_est=a["vel"].reshape(K, M, 3), braking=np.array([d.braking for d in diags]),
        status=[d.status for d in diags], qp_status=[d.qp_status for d in diags], iterations=np.array([d.iterations for d in diags]),
        solve_time_ms=np.array([d.solve_time_ms for d in diags]), step_time_ms=np.array([d.step_time_ms for d in diags]),
        min_h_fine_m=float(min_h), collided_points=collided, joint_limits_violated=box,
        body_clearance_m=body, body_link=link, fixed_link_hit=fixed_link,
    )
    metrics = compute_metrics(scenario, trace, None)
    # The run lasted from its first state to its last controller step, plus that step: with a simulator (a step
    # every ts_s from the first state) the same number as steps x ts_s, which a wall-clock run need not match
    # (a controller that stalled, or stepped on more states than one per ts_s).
    metrics["duration_s"] = float(trace.t_s[-1] + c.ts_s)
    metrics["t_start_s"] = float(t0)
    metrics["state_to_command_latency_ms"] = median_p99_max([d.latency_ms for d in diags])
    metrics["states"] = len(states)
    metrics.update(_hold_metrics(log, t0, states[-1].t_s, obstacle_time))
    return RunResult(scenario, trace, metrics, None)


def _hold_metrics(log: StreamLog, t0_s: float, t_last_s: float, obstacle_time) -> dict:
    """With a UR, every interval the arm was held on the run's time base (`holds`, `held_s`), and with phantoms how
    long they waited (`phantoms_waited_s`); nothing for the sim."""
    m: dict = {}
    if log.gateway_holds is not None:  # from the gateway's first state: a hold before the recording's starts before 0
        holds = [Hold.from_dict(h) for h in log.gateway_holds]
        m["holds"] = [h.to_dict(t0_s) for h in holds]
        m["held_s"] = round(sum(h.held_s(t_last_s) for h in holds), 4)
    if log.phantom_clock is not None:  # on the player's own clock, from its first state
        start = float(log.phantom_clock["t0_s"])
        m["phantom_time_s"] = round(obstacle_time(t_last_s), 4)
        m["phantoms_waited_s"] = round((t_last_s - start) - obstacle_time(t_last_s), 4)
    return m
