"""The figures of a short run, with and without obstacles: the files, and the plotted data against the metrics."""

from __future__ import annotations

import dataclasses

import matplotlib
import numpy as np
import pytest

from fasm.cli.common import summary_text
from fasm.cell import observer_gains
from fasm.gpio_bound import gpio_bound
from fasm.metrics import compute_metrics
from fasm.scenario import ObstacleSettings, load_scenario
from fasm.evaluation.experiment import run_experiment
from fasm.recorder.figures import altitude_series, safety_series, tracking_series, write_figures

FIGURES = ("safety_H.png", "decay_rates.png", "obstacle_velocity.png", "tracking_errors.png", "joint_velocities.png",
           "trajectory.png", "altitude.png")
MIN_BYTES = 5_000


def short(duration_s: float = 2.0):
    sc = load_scenario("exp1-small-fast")
    return sc.replace(task=dataclasses.replace(sc.task, legs=(dataclasses.replace(sc.task.legs[0], duration_s=duration_s),)))


def check_pngs(paths, names):
    assert [p.name for p in paths] == list(names)
    for path in paths:
        assert path.is_file()
        data = path.read_bytes()
        assert data.startswith(b"\x89PNG"), path
        assert len(data) > MIN_BYTES, path


def open_figures() -> list[int]:
    import matplotlib.pyplot as plt

    return plt.get_fignums()


def test_run_with_obstacle_writes_every_figure(tmp_path):
    result = run_experiment(short())
    assert result.baseline is not None
    paths = write_figures(result, tmp_path / "figs")
    check_pngs(paths, FIGURES)
    assert matplotlib.get_backend().lower() == "agg"
    assert open_figures() == []


def test_run_without_obstacle_still_draws(tmp_path):
    result = run_experiment(short().replace(obstacles=()))
    assert result.baseline is None
    paths = write_figures(result, tmp_path)
    check_pngs(paths, FIGURES)
    assert open_figures() == []


def test_two_obstacles_and_no_baseline(tmp_path):
    sc = short(1.0)
    second = ObstacleSettings(radius_m=0.05, waypoints=((0.0, 0.9, 0.3, 0.5), (1.0, 0.8, 0.3, 0.4)))
    result = run_experiment(sc.replace(obstacles=sc.obstacles + (second,)), with_baseline=False)
    assert result.trace.H_m.shape[1] == 2
    check_pngs(write_figures(result, tmp_path), FIGURES)
    assert open_figures() == []


def test_figures_are_closed_when_drawing_fails(tmp_path):
    result = run_experiment(short(0.5), with_baseline=False)
    broken = dataclasses.replace(result, metrics={**result.metrics, "controller": {"p_gamma": "not a number"}})
    with pytest.raises(ValueError):
        write_figures(broken, tmp_path)
    assert open_figures() == []


@pytest.fixture(scope="module")
def encounter():
    """The first 10 s of the fast large obstacle: the arm's closest approach, 8 cm, is near t = 3 s."""
    sc = load_scenario("exp1-large-fast")
    return run_experiment(sc.replace(task=sc.task.cut(10.0)))


def test_the_safety_figure_marks_the_runs_minima_in_cm_and_zooms_on_them(encounter):
    s = safety_series(encounter)
    m = encounter.metrics
    assert s is not None
    assert s.min_h_cm == pytest.approx(m["min_h_m"] * 100) and s.min_H_cm == pytest.approx(m["min_H_m"] * 100)
    assert s.r_d_cm == pytest.approx(gpio_bound(observer_gains(encounter.scenario.cell)).r_d_m * 100)
    # The plotted h is the trace's, min over obstacles and points; the metrics' minimum is over every 2 ms plant step,
    # so at most the control steps' and within a step's motion of it.
    np.testing.assert_allclose(s.h_cm, encounter.trace.h_true_m.min(axis=(1, 2)) * 100)
    assert m["min_h_m"] * 100 - 1e-9 <= s.h_cm.min() <= m["min_h_m"] * 100 + 0.5
    assert s.h_cm[np.searchsorted(s.t_s, s.t_min_s)] == s.h_cm.min()
    assert s.window_s[0] <= s.t_min_s <= s.window_s[1]
    assert s.window_s[1] - s.window_s[0] < s.t_s[-1] - s.t_s[0]  # a zoom, not the whole run
    lo, hi = s.ylim_cm
    assert lo < min(s.min_H_cm, 0.0) and hi > max(s.min_h_cm, s.r_d_cm)
    assert hi - lo < 40.0  # centimetres around the encounter, not metres
    assert s.closest == "end effector"


def test_the_tracking_figure_plots_the_orientation_error_as_the_metrics_angle(encounter):
    s = tracking_series(encounter)
    m = encounter.metrics
    assert s.orientation_error_rad.shape == s.t_s.shape
    assert s.orientation_error_rad[-1] == pytest.approx(m["final_orientation_error_rad"], abs=1e-12)
    assert s.position_error_norm_m[-1] == pytest.approx(m["final_position_error_m"], abs=1e-12)
    assert np.all((s.orientation_error_rad >= 0.0) & (s.orientation_error_rad <= np.pi))


def test_the_altitude_figure_shows_the_baseline_and_the_trigger_of_the_metrics(encounter):
    s = altitude_series(encounter)
    m = encounter.metrics
    assert s.altitude_m.max() == pytest.approx(m["max_ee_altitude_m"])
    assert s.trigger_time_s == m["trigger_time_s"] is not None and s.trigger_note is None
    assert s.baseline_altitude_m is not None and encounter.baseline is not None
    np.testing.assert_array_equal(s.baseline_altitude_m, encounter.baseline.ee_pos_W[:, 2])


def test_without_a_twin_run_the_altitude_figure_and_the_metrics_say_why_there_is_no_trigger(encounter, tmp_path):
    metrics = compute_metrics(encounter.scenario, encounter.trace, None)
    assert metrics["trigger_time_s"] is None
    assert "no obstacle-free twin run" in metrics["trigger_time_note"]
    alone = dataclasses.replace(encounter, metrics=metrics, baseline=None)
    s = altitude_series(alone)
    assert s.baseline_altitude_m is None and s.trigger_note == metrics["trigger_time_note"]
    assert "altitude.png" in [p.name for p in write_figures(alone, tmp_path)]
    assert f"no trigger moment: {metrics['trigger_time_note']}" in summary_text(metrics)  # what `fasm up` prints
    assert "no trigger moment" not in summary_text(encounter.metrics)
