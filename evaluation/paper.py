"""`fasm reproduce`: the paper's Experiments 1-3 in the simulator, written as tables for docs/RESULTS.md and as the
paper's figures side by side (fasm.evaluation.paper_figures)."""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Callable

from fasm.metrics import RunResult
from fasm.scenario import Scenario, flag_settings, load_scenario, scenario_to_toml
from fasm.evaluation.experiment import run_experiment
from fasm.evaluation.paper_figures import RunSeries, draw_exp1, draw_p_gamma, run_series
from fasm.provenance import provenance, write_metrics

# (experiment, scenario, controller, horizon, p_gamma or None for the scenario's)
RUNS: dict[str, list[tuple[str, str, int, float | None]]] = {
    "exp1": [
        (scenario, kind, horizon, None)
        for scenario in ("exp1-small-fast", "exp1-large-fast")
        for kind, horizon in (("fasm", 1), ("mpc-dc", 1), ("mpc-dc", 7), ("cbf-fixed", 1))
    ],
    "exp2": [("exp2-small-slow", "fasm", 1, p) for p in (150.0, 1000.0, 2000.0)],
    "exp3": [("exp3-large-fast", "fasm", 1, p) for p in (200.0, 1000.0, 2000.0)],
}


def run_name(scenario: str, kind: str, horizon: int, p_gamma: float | None) -> str:
    """The folder name of one run, e.g. exp2-small-slow_fasm_N1_P150."""
    return f"{scenario}_{kind}_N{horizon}" + (f"_P{p_gamma:g}" if p_gamma is not None else "")


Job = tuple[str, str, int, float | None, str | None]
# The side-by-side figures reproduce writes in its folder, by experiment.
FIGURES = {"exp1": "exp1_h.png", "exp2": "exp2_altitude_gamma.png", "exp3": "exp3_altitude_gamma.png"}
TITLES = {"exp2": "Experiment 2: FASM, N = 1, slow small obstacle, three $P_\\gamma$",
          "exp3": "Experiment 3: FASM, N = 1, fast large obstacle, three $P_\\gamma$"}


def job_scenario(job: Job) -> Scenario:
    """The resolved scenario of one run."""
    scenario_name, kind, horizon, p_gamma, _ = job
    return load_scenario(scenario_name, flag_settings(controller=kind, horizon=horizon, p_gamma=p_gamma))


def _run(job: Job, with_baseline: bool = True) -> RunResult:
    """One run; with an output folder, also its metrics.json and figures there."""
    result = run_experiment(job_scenario(job), with_baseline)
    if job[4] is not None:
        from fasm.recorder.figures import write_figures

        folder = Path(job[4])
        folder.mkdir(parents=True, exist_ok=True)
        write_metrics(folder / "metrics.json", result.metrics, result.scenario)
        write_figures(result, folder)
    return result


def run_one(job: Job, with_baseline: bool = True) -> dict:
    """Metrics of one run; with an output folder, also its metrics.json and figures there. Without `with_baseline`
    the obstacle-free twin is not run (half the time): the metrics have no trigger moment."""
    return _run(job, with_baseline).metrics


def run_with_series(job: Job) -> tuple[dict, RunSeries]:
    """`run_one`, and the run's curves for the side-by-side figures."""
    result = _run(job)
    return result.metrics, run_series(result)


def run_many(jobs: list[Job], progress: Callable[[int, int], None] | None = None,
             worker: Callable[[Job], Any] = run_one) -> list:
    """`worker` (default `run_one`) over every core, results in the order of `jobs`."""
    with ProcessPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        futures = [pool.submit(worker, job) for job in jobs]
        results = []
        for done, future in enumerate(futures, start=1):
            results.append(future.result())
            if progress:
                progress(done, len(futures))
    return results


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def summary_markdown(results: dict[str, list[dict]]) -> str:
    """The tables of docs/RESULTS.md from each experiment's runs' metrics."""
    lines = []
    if "exp1" in results:
        # The paper's verdict is its points' (min h < 0); the body's clearance (the link shapes, MuJoCo) beside it.
        lines += ["## Experiment 1", "", "| scenario | controller | N | collided (points) | min h [cm] | min H [cm] | "
                  "body clearance [cm] | infeasible steps | final error [mm] |", "|---|---|---|---|---|---|---|---|---|"]
        for m in results["exp1"]:
            c = m["controller"]
            body = m.get("min_body_clearance_m")
            lines.append(f"| {m['scenario']} | {c['kind']} | {c['horizon']} | {'yes' if m['collided_points'] else 'no'} | "
                         f"{m['min_h_m'] * 100:.2f} | {m['min_H_m'] * 100:.2f} | {_fmt(None if body is None else body * 100, '.2f')} | "
                         f"{m['infeasible_steps']} | {m['final_position_error_m'] * 1e3:.2f} |")
        lines.append("")
    for exp in ("exp2", "exp3"):
        if exp not in results:
            continue
        runs = results[exp]
        lines += [f"## Experiment {exp[-1]} ({runs[0]['scenario']})", "",
                  "| | " + " | ".join(f"P_gamma = {m['controller']['p_gamma']:g}" for m in runs) + " |",
                  "|---|" + "---|" * len(runs)]
        rows: list[tuple[str, str, str | None]] = [("highest altitude [m]", "max_ee_altitude_m", ".4f"), ("trigger moment [s]", "trigger_time_s", ".2f"),
                ("maximum gamma_e", "max_gamma_e", ".4f"), ("min h [cm]", "min_h_m", None),
                ("collided (points)", "collided_points", None), ("body clearance [cm]", "min_body_clearance_m", None),
                ("final error [mm]", "final_position_error_m", None),
                ("final orientation error [rad]", "final_orientation_error_rad", ".4f"), ("max abs u [rad/s]", "max_abs_joint_velocity", ".3f")]
        for label, key, spec in rows:
            cells = []
            for m in runs:
                v = m[key]
                if key in ("min_h_m", "min_body_clearance_m"):
                    cells.append(_fmt(None if v is None else v * 100, ".2f"))
                elif key == "final_position_error_m":
                    cells.append(f"{v * 1e3:.2f}")
                elif key == "collided_points":
                    cells.append("yes" if v else "no")
                else:
                    cells.append(_fmt(v, spec or ""))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def summary_json(results: dict[str, list[dict]], scenarios: list[Scenario]) -> dict[str, Any]:
    """summary.json: the provenance of the runs (their resolved scenarios, in order, hashed together) and each
    experiment's runs' metrics under "experiments"."""
    config = "\n".join(scenario_to_toml(s) for s in scenarios)
    return {"provenance": provenance(config), "experiments": results}


def write_figures(out: Path, series: dict[str, list[RunSeries]]) -> list[Path]:
    """The side-by-side figures of the experiments run (FIGURES names them) into out."""
    paths = []
    for exp, runs in series.items():
        path = out / FIGURES[exp]
        paths.append(draw_exp1(runs, path) if exp == "exp1" else draw_p_gamma(runs, TITLES[exp], path))
    return paths


def reproduce(out: Path, which: list[str], progress_factory: Callable | None = None) -> dict[str, list[dict]]:
    """Run the chosen experiments over all cores; write per-run folders, the side-by-side figures, summary.json
    and summary.md."""
    which = which or list(RUNS)
    jobs: list[tuple[str, Job]] = [(exp, (s, k, n, p, str(out / exp / run_name(s, k, n, p))))
                                   for exp in which for (s, k, n, p) in RUNS[exp]]
    done = run_many([job for _, job in jobs], progress_factory("reproduce") if progress_factory else None,
                    worker=run_with_series)
    results: dict[str, list[dict]] = {exp: [] for exp in which}
    series: dict[str, list[RunSeries]] = {exp: [] for exp in which}
    for (exp, _), (m, s) in zip(jobs, done):
        results[exp].append(m)
        series[exp].append(s)
    out.mkdir(parents=True, exist_ok=True)
    summary = summary_json(results, [job_scenario(job) for _, job in jobs])
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    text = summary_markdown(results)
    (out / "summary.md").write_text(text + "\n")
    figures = write_figures(out, series)
    print(text)
    print(f"wrote {out / 'summary.json'}, {out / 'summary.md'}, {', '.join(p.name for p in figures)} and one folder "
          f"per run in {out}/")
    return results
