"""Replays of single sweep runs for the tests that pin a known case."""

from __future__ import annotations

import dataclasses

import numpy as np


def replay_slow_remedies(run: int, **controller_changes):
    """Run `run` of the slow-remedies sweep with FASM N = 5 and the safety options, the controller's settings
    changed by `controller_changes`: (robot, scenario, trace)."""
    from fasm.robot import ur5
    from fasm.evaluation.experiment import simulate
    from fasm.evaluation.sweep import controller_scenario, draw_run, load_sweep, nominal_motion

    spec = load_sweep("slow-remedies")
    robot = ur5()
    choice = next(c for c in spec.controllers if c.label == "fasm-N5-P1000-options")
    scenario = controller_scenario(draw_run(spec, nominal_motion(spec, robot), run), choice)
    scenario = scenario.replace(controller=dataclasses.replace(scenario.controller, **controller_changes))
    return robot, scenario, simulate(scenario, robot, controller_factory=choice.factory())


def replay_run(sweep: str, label: str, run: int):
    """Run `run` of a built-in sweep with its controller `label`, as the sweep does: (scenario, trace)."""
    from fasm.evaluation.experiment import simulate
    from fasm.evaluation.sweep import load_sweep, run_scenario

    scenario, choice = run_scenario(load_sweep(sweep), run, label)
    return scenario, simulate(scenario, controller_factory=choice.factory())


def assert_same_draws(a, b, indices=(0, 41, 999)) -> None:
    """Sweep specs `a` and `b` draw the same runs: the same nominal motion (options that do not act without
    obstacles leave it), and run i's obstacles, sensor and plant the same in both."""
    from fasm.evaluation.sweep import draw_run, nominal_motion

    na, nb = nominal_motion(a), nominal_motion(b)
    np.testing.assert_array_equal(na.points_W, nb.points_W)
    for index in indices:
        ra, rb = draw_run(a, na, index), draw_run(b, nb, index)
        assert (ra.scenario.obstacles, ra.scenario.sensor, ra.scenario.plant) == (rb.scenario.obstacles, rb.scenario.sensor, rb.scenario.plant)
