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
from fasm.recorder.figures import FIGURES as FIGURE_SPECS
from fasm.recorder.figures import Margins, altitude_series, drawn, lay_out, safety_series, tracking_series, write_figures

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


def layout_problems(fig) -> list[str]:
    """What a reader would find clipped or overlapping: the drawn extent of an axes (its tick labels, axis labels,
    title and legend) or the suptitle reaching out of the figure, or two of them overlapping."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    boxes = [(f"axes {i} ({ax.get_ylabel() or ax.get_title()})", ax.get_tightbbox(renderer)) for i, ax in enumerate(fig.axes)]
    boxes += [(f"figure text {t.get_text()!r}", t.get_window_extent(renderer)) for t in fig.texts]  # the suptitle
    inside = fig.bbox.padded(1.0)
    problems = [f"{name} reaches out of the figure" for name, box in boxes
                if not (inside.x0 <= box.x0 and inside.y0 <= box.y0 and box.x1 <= inside.x1 and box.y1 <= inside.y1)]
    return problems + [f"{a} overlaps {b}" for i, (a, box_a) in enumerate(boxes) for b, box_b in boxes[i + 1:]
                       if box_a.overlaps(box_b)]


def test_the_fixed_layout_puts_the_margins_and_gaps_where_asked():
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(9.0, 5.0))
    try:
        top, bottom = fig.subplots(2, 1, height_ratios=(1.0, 2.4))
        lay_out(fig, Margins(left_in=0.8, right_in=0.2, bottom_in=0.5, top_in=0.4, hgap_in=0.6))
        (x0, y0), (x1, y1) = bottom.get_position().get_points() * (9.0, 5.0)
        (_, t0), (_, t1) = top.get_position().get_points() * (9.0, 5.0)
        assert (x0, 9.0 - x1, y0, 5.0 - t1, t0 - y1) == pytest.approx((0.8, 0.2, 0.5, 0.4, 0.6))
        assert (y1 - y0) / (t1 - t0) == pytest.approx(2.4)
    finally:
        plt.close(fig)


@pytest.mark.parametrize("variant", ["encounter", "no twin run", "no obstacle"])
def test_no_label_is_clipped_or_overlaps_another_axes(encounter, variant):
    if variant == "no obstacle":
        result = run_experiment(short(0.5).replace(obstacles=()), with_baseline=False)
    elif variant == "no twin run":  # the altitude figure's title says why there is no trigger moment
        metrics = compute_metrics(encounter.scenario, encounter.trace, None)
        result = dataclasses.replace(encounter, metrics=metrics, baseline=None)
    else:
        result = encounter
    for spec in [s for s in FIGURE_SPECS if variant != "no twin run" or s.name == "altitude.png"]:
        with drawn(spec, result) as fig:
            assert layout_problems(fig) == [], spec.name
