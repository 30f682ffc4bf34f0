"""`fasm reproduce`'s side-by-side figures and summary.json, on shortened runs: the plotted curves against the runs'
metrics, the views holding what they show, and the summary's provenance."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fasm.evaluation.experiment import run_experiment
from fasm.evaluation.paper import FIGURES, Job, job_scenario, summary_json, write_figures
from fasm.evaluation.paper_figures import exp1_panels, p_gamma_view, run_series
from fasm.provenance import config_hash
from fasm.scenario import scenario_to_toml

MAX_PNG_BYTES = 150_000


def short_run(job: Job, duration_s: float):
    scenario = job_scenario(job)
    return run_experiment(scenario.replace(task=scenario.task.cut(duration_s)))


@pytest.fixture(scope="module")
def exp1():
    """The first 7 s of Experiment 1's large fast obstacle: FASM avoids it, MPC-DC N = 1 collides; and cbf-fixed."""
    jobs: list[Job] = [("exp1-large-fast", kind, 1, None, None) for kind in ("fasm", "mpc-dc", "cbf-fixed")]
    return [short_run(job, 7.0) for job in jobs]


@pytest.fixture(scope="module")
def exp3():
    """The first 6 s of Experiment 3 for two P_gamma."""
    return [short_run(("exp3-large-fast", "fasm", 1, p, None), 6.0) for p in (200.0, 2000.0)]


def test_exp1_shows_fasm_and_mpc_dc_at_the_encounter_with_their_minima(exp1):
    series = [run_series(r) for r in exp1]
    (panel,) = exp1_panels(series)
    assert panel.scenario == "exp1-large-fast" and [s.kind for s in panel.runs] == ["fasm", "mpc-dc"]
    for run, result in zip(panel.runs, exp1):
        s, m = run.safety, result.metrics
        assert s is not None
        assert s.min_h_cm == pytest.approx(m["min_h_m"] * 100)
        np.testing.assert_allclose(s.h_cm, result.trace.h_true_m.min(axis=(1, 2)) * 100)
        assert panel.window_s[0] <= s.t_min_s <= panel.window_s[1]
        assert panel.ylim_cm[0] < s.min_h_cm < panel.ylim_cm[1]
    assert panel.runs[1].safety is not None and panel.runs[1].safety.min_h_cm < 0.0  # MPC-DC N = 1 collides
    assert panel.ylim_cm[0] < 0.0 < panel.r_d_cm < panel.ylim_cm[1]


def test_the_p_gamma_curves_are_the_runs_metrics(exp3):
    for result in exp3:
        s, m = run_series(result), result.metrics
        finite = s.gamma_e[np.isfinite(s.gamma_e)]
        assert finite.max() == pytest.approx(m["max_gamma_e"])  # one obstacle: the end effector's gamma
        np.testing.assert_array_equal(s.gamma_e, result.trace.gamma[:, 0, 0])
        assert s.altitude.altitude_m.max() == pytest.approx(m["max_ee_altitude_m"])
        assert s.altitude.trigger_time_s == m["trigger_time_s"] is not None
        H_e = result.trace.H_m[:, 0, 0]
        np.testing.assert_allclose(s.H_e_cm[np.isfinite(H_e)], H_e[np.isfinite(H_e)] * 100)
        assert s.p_gamma == result.scenario.cell.controller.p_gamma


def test_the_p_gamma_view_holds_the_triggers_the_peaks_and_the_encounters(exp3):
    series = [run_series(r) for r in exp3]
    lo, hi = p_gamma_view(series)
    for s in series:
        assert s.safety is not None and s.altitude.trigger_time_s is not None
        assert lo <= s.altitude.trigger_time_s <= hi
        assert lo <= s.altitude.t_s[np.argmax(s.altitude.altitude_m)] <= hi
        assert lo <= s.safety.t_min_s <= s.safety.window_s[1] <= hi


def test_reproduce_writes_the_side_by_side_figures_small(exp1, exp3, tmp_path):
    paths = write_figures(tmp_path, {"exp1": [run_series(r) for r in exp1], "exp3": [run_series(r) for r in exp3]})
    assert [p.name for p in paths] == [FIGURES["exp1"], FIGURES["exp3"]]
    for path in paths:
        data = path.read_bytes()
        assert data.startswith(b"\x89PNG") and 10_000 < len(data) < MAX_PNG_BYTES, (path, len(data))


def test_the_summary_names_its_provenance_and_keeps_each_experiments_runs(exp1, exp3):
    results = {"exp1": [r.metrics for r in exp1], "exp3": [r.metrics for r in exp3]}
    scenarios = [r.scenario for r in exp1 + exp3]
    summary = json.loads(json.dumps(summary_json(results, scenarios)))
    assert set(summary) == {"provenance", "experiments"}
    assert summary["experiments"] == json.loads(json.dumps(results))
    block = summary["provenance"]
    assert set(block) == {"fasm_version", "git_commit", "config_sha256", "machine"}
    assert block["config_sha256"] == config_hash("\n".join(scenario_to_toml(s) for s in scenarios))
    assert summary_json(results, scenarios[:-1])["provenance"]["config_sha256"] != block["config_sha256"]
