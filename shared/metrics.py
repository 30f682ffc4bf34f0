"""What a run is judged by: its time series (a trace) and the summary of it (metrics), SI units, frame W.

The closed loop (:mod:`fasm.evaluation.experiment`) and the recorder of the distributed stack
(:mod:`fasm.recorder.stream_metrics`) both fill a trace and summarise it here, so their metrics mean the same.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from fasm.cell import observer_margin_m
from fasm.obstacle import obstacle_distance
from fasm.rotations import rotation_angle_between
from fasm.scenario import ObstacleSettings, Scenario
from fasm.statistics import median_p99_max
from fasm.status import StepStatus

TRIGGER_RISE_M = 0.005  # docs/DECISIONS.md, "The trigger moment"
JOINT_BOX_TOL_RAD = 1e-6


def true_clearance(points_W: np.ndarray, centres_W: np.ndarray, obstacles: Sequence[ObstacleSettings],
                   d_min_m: float) -> np.ndarray:
    """The true clearance h (..., M, P) [m]: the distance of points (..., P, 3) to each obstacle's surface less
    d_min, the obstacles' centres (..., M, 3) (a sphere's centre, a capsule's axis: ObstacleSettings.shape)."""
    h = np.empty(points_W.shape[:-2] + (len(obstacles), points_W.shape[-2]))
    for m, o in enumerate(obstacles):
        h[..., m, :] = obstacle_distance(points_W, centres_W[..., m, None, :], o.half_axis_W) - o.radius_m - d_min_m
    return h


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
    status: list[StepStatus]  # (K,) the step's outcome
    qp_status: list[str]  # (K,) the solver's own exit word ("" where no solver ran)
    iterations: np.ndarray
    solve_time_ms: np.ndarray
    step_time_ms: np.ndarray
    min_h_fine_m: float  # minimum of h over every plant substep
    collided_points: bool  # a barrier point entered an obstacle (h + d_min < 0) at some plant substep
    joint_limits_violated: bool
    library_time_ms: np.ndarray | None = None  # (K,) of solve_time_ms, inside the solver library (None: not recorded)
    # The body: the signed distance [m] between the robot's link shapes and each obstacle (negative: penetration),
    # the minimum over the plant substeps each row covers, and the link of it; None: the body was not measured.
    body_clearance_m: np.ndarray | None = None  # (K, M)
    body_link: np.ndarray | None = None  # (K, M) link names
    # The deepest of the links no joint moves away (the base, the shoulder) that entered an obstacle: "" none did,
    # None: not measured.
    fixed_link_hit: str | None = None

    @property
    def min_body_clearance_m(self) -> float | None:
        """The run's smallest body clearance [m] (None: not measured, or no obstacle); NaN rows hold no
        measurement."""
        if self.body_clearance_m is None or not np.isfinite(self.body_clearance_m).any():
            return None
        return float(np.nanmin(self.body_clearance_m))

    @property
    def closest_link(self) -> str | None:
        """The link of the run's smallest body clearance."""
        d, links = self.body_clearance_m, self.body_link
        if d is None or links is None or not np.isfinite(d).any():
            return None
        return str(links.reshape(-1)[int(np.nanargmin(d))])

    @property
    def collided(self) -> bool | None:
        """The body entered an obstacle (None: the body was not measured while there were obstacles)."""
        if self.min_body_clearance_m is None:
            return None if self.h_true_m.shape[1] else False
        return self.min_body_clearance_m < 0.0

    @property
    def collided_fixed_link(self) -> bool | None:
        """A link no joint can move away (the base, the shoulder) entered an obstacle (None: not measured)."""
        if self.fixed_link_hit is None:
            return None if self.collided is None else False
        return bool(self.fixed_link_hit)


@dataclass(frozen=True)
class RunResult:
    """One run: its scenario, its trace, its metrics, and the obstacle-free twin's trace for the trigger moment."""

    scenario: Scenario
    trace: Trace
    metrics: dict
    baseline: Trace | None = None  # the obstacle-free run of the same controller, for the trigger moment


def trigger_time(trace: Trace, baseline: Trace) -> float | None:
    """First time the end-effector altitude exceeds the obstacle-free run's by 5 mm (docs/DECISIONS.md,
    "The trigger moment")."""
    rise = trace.ee_pos_W[:, 2] - baseline.ee_pos_W[: len(trace.t_s), 2]
    above = np.nonzero(rise > TRIGGER_RISE_M)[0]
    return float(trace.t_s[above[0]]) if len(above) else None


def trigger_note(scenario: Scenario, baseline: Trace | None, trigger_s: float | None) -> str | None:
    """Why a run has no trigger moment (None when it has one)."""
    if trigger_s is not None:
        return None
    if not scenario.obstacles:
        return "no obstacle in the scenario"
    if baseline is None:
        return ("no obstacle-free twin run to compare the altitude with: the distributed stack runs the scenario "
                "once (`fasm experiment` runs the twin too)")
    return f"the end effector never rose {TRIGGER_RISE_M * 1e3:g} mm above the obstacle-free run's altitude"


def compute_metrics(scenario: Scenario, trace: Trace, baseline: Trace | None) -> dict:
    """The run's summary, SI units (see docs/RESULTS.md for each definition)."""
    c = scenario.cell.controller
    gamma_e = trace.gamma[:, :, 0] if trace.gamma.shape[1] else np.full((len(trace.t_s), 1), np.nan)
    final_pos_err = float(np.linalg.norm(trace.ee_pos_W[-1] - trace.ref_pos_W[-1]))
    final_rot_err = rotation_angle_between(trace.ee_quat_wxyz[-1], trace.ref_quat_wxyz[-1])
    finite_gamma = gamma_e[np.isfinite(gamma_e)]
    r_d = observer_margin_m(scenario.cell)
    trigger = trigger_time(trace, baseline) if baseline is not None and scenario.obstacles else None
    return {
        "scenario": scenario.name,
        "controller": {"kind": c.kind, "horizon": c.horizon, "p_gamma": c.p_gamma},
        "plant": {"delay_s": scenario.plant.delay_s, "lag_s": scenario.plant.lag_s, "accel_limit_rad_s2": scenario.plant.accel_limit_rad_s2},
        "duration_s": float(len(trace.t_s) * c.ts_s),
        # The body's verdict (the robot's link shapes, measured by MuJoCo) and the barrier points' beside it.
        "collided": trace.collided,
        "min_body_clearance_m": trace.min_body_clearance_m,
        "closest_link": trace.closest_link,
        "collided_fixed_link": trace.collided_fixed_link,
        "fixed_link": trace.fixed_link_hit or None,
        "collided_points": bool(trace.collided_points),
        "min_h_m": float(trace.min_h_fine_m) if np.isfinite(trace.min_h_fine_m) else None,
        # The same distance less the observer margin r_d: below 0 the safety criterion H >= 0 was broken.
        "min_H_m": float(trace.min_h_fine_m - r_d) if np.isfinite(trace.min_h_fine_m) else None,
        "max_ee_altitude_m": float(trace.ee_pos_W[:, 2].max()),
        "trigger_time_s": trigger,
        "trigger_time_note": trigger_note(scenario, baseline, trigger),
        "max_gamma_e": float(finite_gamma.max()) if len(finite_gamma) else None,
        "final_position_error_m": final_pos_err,
        "final_orientation_error_rad": final_rot_err,
        "max_abs_joint_velocity": float(np.abs(trace.u_rad_s).max()),
        "joint_limits_violated": bool(trace.joint_limits_violated),
        "infeasible_steps": int(trace.braking.sum()),
        # Steps whose solve stopped at its budget (the previous plan's next command, or braking).
        "over_budget_steps": sum(status.over_budget for status in trace.status),
        "steps": int(len(trace.t_s)),
        "solve_time_ms": median_p99_max(trace.solve_time_ms),
        "step_time_ms": median_p99_max(trace.step_time_ms),
    }
