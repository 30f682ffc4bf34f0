"""The figures of a short run, with and without obstacles."""

from __future__ import annotations

import dataclasses

import matplotlib
import pytest

from fasm.scenario import ObstacleSettings, load_scenario
from fasm.evaluation.experiment import run_experiment
from fasm.recorder.figures import write_figures

FIGURES = ("safety_H.png", "decay_rates.png", "obstacle_velocity.png", "tracking_errors.png", "joint_velocities.png",
           "trajectory.png")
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
    check_pngs(paths, FIGURES + ("altitude.png",))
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
