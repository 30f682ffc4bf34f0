"""`fasm reproduce`: the paper's Experiments 1-3 in the simulator, written as tables for docs/RESULTS.md."""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Callable

from fasm.scenario import flag_settings, load_scenario
from fasm.evaluation.experiment import run_experiment
from fasm.provenance import write_metrics

# (experiment, scenario, controller, horizon, p_gamma or None for the scenario's)
RUNS = {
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


def run_one(job: tuple[str, str, int, float | None, str | None]) -> dict:
    """Metrics of one run; with an output folder, also its metrics.json and figures there."""
    scenario_name, kind, horizon, p_gamma, out = job
    scenario = load_scenario(scenario_name, flag_settings(controller=kind, horizon=horizon, p_gamma=p_gamma))
    result = run_experiment(scenario)
    if out is not None:
        from fasm.recorder.figures import write_figures

        folder = Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        write_metrics(folder / "metrics.json", result.metrics, result.scenario)
        write_figures(result, folder)
    return result.metrics


def run_many(jobs: list[tuple[str, str, int, float | None, str | None]], progress: Callable[[int, int], None] | None = None) -> list[dict]:
    """`run_one` over every core, results in the order of `jobs`."""
    with ProcessPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        futures = [pool.submit(run_one, job) for job in jobs]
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
        lines += ["## Experiment 1", "", "| scenario | controller | N | collided | min h [cm] | min H [cm] | infeasible steps | final error [mm] |",
                  "|---|---|---|---|---|---|---|---|"]
        for m in results["exp1"]:
            c = m["controller"]
            lines.append(f"| {m['scenario']} | {c['kind']} | {c['horizon']} | {'yes' if m['collided'] else 'no'} | "
                         f"{m['min_h_m'] * 100:.2f} | {m['min_H_m'] * 100:.2f} | {m['infeasible_steps']} | {m['final_position_error_m'] * 1e3:.2f} |")
        lines.append("")
    for exp in ("exp2", "exp3"):
        if exp not in results:
            continue
        runs = results[exp]
        lines += [f"## Experiment {exp[-1]} ({runs[0]['scenario']})", "",
                  "| | " + " | ".join(f"P_gamma = {m['controller']['p_gamma']:g}" for m in runs) + " |",
                  "|---|" + "---|" * len(runs)]
        rows = [("highest altitude [m]", "max_ee_altitude_m", ".4f"), ("trigger moment [s]", "trigger_time_s", ".2f"),
                ("maximum gamma_e", "max_gamma_e", ".4f"), ("min h [cm]", "min_h_m", None),
                ("collided", "collided", None), ("final error [mm]", "final_position_error_m", None),
                ("final orientation error [rad]", "final_orientation_error_rad", ".4f"), ("max abs u [rad/s]", "max_abs_joint_velocity", ".3f")]
        for label, key, spec in rows:
            cells = []
            for m in runs:
                v = m[key]
                if key == "min_h_m":
                    cells.append(f"{v * 100:.2f}")
                elif key == "final_position_error_m":
                    cells.append(f"{v * 1e3:.2f}")
                elif key == "collided":
                    cells.append("yes" if v else "no")
                else:
                    cells.append(_fmt(v, spec))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def reproduce(out: Path, which: list[str], progress_factory: Callable | None = None) -> dict[str, list[dict]]:
    """Run the chosen experiments over all cores; write per-run folders, summary.json and summary.md."""
    which = which or list(RUNS)
    jobs = [(exp, (s, k, n, p, str(out / exp / run_name(s, k, n, p)))) for exp in which for (s, k, n, p) in RUNS[exp]]
    metrics = run_many([job for _, job in jobs], progress_factory("reproduce") if progress_factory else None)
    results: dict[str, list[dict]] = {exp: [] for exp in which}
    for (exp, _), m in zip(jobs, metrics):
        results[exp].append(m)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(results, indent=2) + "\n")
    text = summary_markdown(results)
    (out / "summary.md").write_text(text + "\n")
    print(text)
    print(f"wrote {out / 'summary.json'}, {out / 'summary.md'} and one folder per run in {out}/")
    return results
