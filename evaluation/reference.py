"""FASM's one-QP-per-step controller against the nonlinear reference (CasADi + IPOPT) on the same closed-loop runs."""

from __future__ import annotations

import collections
import time
from typing import Callable, Sequence

import numpy as np

from fasm.controller.mpc import FasmController
from fasm.errors import ConfigError
from fasm.robot import ur5
from fasm.scenario import Scenario, flag_settings, load_scenario
from fasm.metrics import compute_metrics
from fasm.evaluation.experiment import simulate
from fasm.statistics import median_p99_max

CONTROLLERS = ("ours", "reference")
RUN_KEYS = ("collided", "min_h_m", "min_H_m", "final_position_error_m", "final_orientation_error_rad", "max_gamma_e", "infeasible_steps", "steps")


def shortened(scenario: Scenario, duration_s: float | None) -> Scenario:
    """The scenario cut to its first `duration_s` seconds (legs past it dropped, the last one cut); None: unchanged."""
    if duration_s is None:
        return scenario
    if not duration_s > 0:
        raise ConfigError(f"duration_s={duration_s!r}: expected a positive duration [s] or None for the full scenario")
    return scenario.replace(task=scenario.task.cut(duration_s))


def _summary(scenario: Scenario, factory: Callable, robot) -> dict:
    t0 = time.perf_counter()
    trace = simulate(scenario, robot, controller_factory=factory)
    wall_s = time.perf_counter() - t0
    metrics = compute_metrics(scenario, trace, None)
    statuses = collections.Counter(f"{s.value} ({word})" if word else s.value
                                   for s, word, braking in zip(trace.status, trace.qp_status, trace.braking) if braking)
    out = {key: metrics[key] for key in RUN_KEYS}
    step = median_p99_max(trace.step_time_ms)
    out.update(
        failed_statuses=dict(statuses),
        step_time_ms_median=step["median"],
        step_time_ms_p99=step["p99"],
        step_time_ms_max=step["max"],
        iterations_median=median_p99_max(trace.iterations)["median"],
        run_wall_s=wall_s,
    )
    if trace.library_time_ms is not None and np.any(trace.library_time_ms > 0):  # ours: the part no code of ours can cut
        inside = median_p99_max(trace.library_time_ms)
        out.update(library_time_ms_median=inside["median"], library_time_ms_p99=inside["p99"])
    return out


def compare_with_reference(
    scenario_names: Sequence[str] = ("exp1-large-fast", "exp1-small-fast"),
    horizons: Sequence[int] = (1, 5, 10),
    duration_s: float | None = None,
    progress: Callable[[str], None] | None = None,
    obstacles: int = 1,
) -> dict:
    """Run our controller, then the nonlinear reference, on each scenario (kind "fasm") at each horizon; with
    `obstacles` = 3 on the hard three-obstacle runs instead (controller_bench.HARD_RUNS, horizons 5 and 10 of
    `horizons`, each run as its sweep runs it).

    Returns {"runs": [{"scenario", "horizon", "duration_s", "ours": {...}, "reference": {...}, "step_time_ratio_median",
    "step_time_ratio_p99", "step_time_ratio_max", "step_time_ms_for_50x"}, ...]}; each controller's entry has the
    safety and tracking metrics of compute_metrics (min_h_m, min_H_m, collided, final errors, infeasible_steps =
    braking steps), the statuses of the failed steps (each a StepStatus and the solver's own word), step-time
    median, p99 and max [ms], the median iteration count and the wall time of the whole run [s]; ours also the
    median and p99 of the time inside the QP solver's own calls. The ratios are reference over ours;
    step_time_ms_for_50x is the step time of ours (median, p99) at which they would be 50.
    """
    from fasm.evaluation.nmpc import NonlinearReference

    robot = ur5()
    runs = []
    for name, horizon, scenario in _scenarios(scenario_names, horizons, obstacles):
        scenario = shortened(scenario, duration_s)
        run = {"scenario": name, "horizon": horizon, "obstacles": len(scenario.obstacles),
               "duration_s": scenario.task.duration_s}
        for label, factory in zip(CONTROLLERS, (FasmController, NonlinearReference)):
            if progress is not None:
                progress(f"{name} N={horizon} {label}")
            run[label] = _summary(scenario, factory, robot)
        ours, ref = run["ours"], run["reference"]
        for stat in ("median", "p99", "max"):
            run[f"step_time_ratio_{stat}"] = ref[f"step_time_ms_{stat}"] / ours[f"step_time_ms_{stat}"]
        # The step time of ours that a ratio of 50 would need, to set beside the solver's own share of ours.
        run["step_time_ms_for_50x"] = {"median": ref["step_time_ms_median"] / 50, "p99": ref["step_time_ms_p99"] / 50}
        runs.append(run)
    return {"runs": runs}


def _scenarios(names: Sequence[str], horizons: Sequence[int], obstacles: int):
    """(name, horizon, scenario) of each comparison run."""
    if obstacles == 1:
        for name in names:
            for horizon in horizons:
                yield name, horizon, load_scenario(name, flag_settings(controller="fasm", horizon=horizon))
        return
    from fasm.evaluation.controller_bench import HARD_RUNS, hard_run_scenarios

    chosen = [h for h in horizons if h in HARD_RUNS]
    if obstacles != 3 or not chosen:
        raise ConfigError(f"--obstacles {obstacles} with horizons {list(horizons)}: the hard three-obstacle runs "
                          f"are at horizons {', '.join(map(str, HARD_RUNS))}")
    for horizon in chosen:
        for name, scenario in hard_run_scenarios(horizon):
            yield name, horizon, scenario


def _number(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_comparison(result: dict) -> str:
    """A markdown table of `compare_with_reference`'s result: one row per run and controller."""
    header = (
        "| scenario | N | controller | collided | min h [m] | min H [m] | final pos. err. [m] | final rot. err. [rad] "
        "| failed steps | step median [ms] | step p99 [ms] | step max [ms] | ratio median | ratio p99 | ratio max "
        "| ours: inside the QP solver, median / p99 [ms] | ours for a ratio of 50, median / p99 [ms] | run [s] |"
    )
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for run in result["runs"]:
        for label in CONTROLLERS:
            r = run[label]
            ratios = tuple(f"{run[f'step_time_ratio_{stat}']:.1f}" if label == "reference" else ""
                           for stat in ("median", "p99", "max"))
            inside = f"{r['library_time_ms_median']:.3f} / {r['library_time_ms_p99']:.3f}" if "library_time_ms_median" in r else ""
            need = run["step_time_ms_for_50x"]
            for_50x = f"{need['median']:.3f} / {need['p99']:.3f}" if label == "reference" else ""
            failed = f"{r['infeasible_steps']}/{r['steps']}"
            if r["failed_statuses"]:
                failed += " (" + ", ".join(f"{s}: {n}" for s, n in sorted(r["failed_statuses"].items())) + ")"
            lines.append(
                f"| {run['scenario']} | {run['horizon']} | {label} | {'yes' if r['collided'] else 'no'} "
                f"| {_number(r['min_h_m'], 4)} | {_number(r['min_H_m'], 4)} | {r['final_position_error_m']:.2e} "
                f"| {r['final_orientation_error_rad']:.2e} | {failed} | {r['step_time_ms_median']:.2f} "
                f"| {r['step_time_ms_p99']:.2f} | {r['step_time_ms_max']:.2f} | {ratios[0]} | {ratios[1]} | {ratios[2]} "
                f"| {inside} | {for_50x} | {r['run_wall_s']:.1f} |"
            )
    return "\n".join(lines)
