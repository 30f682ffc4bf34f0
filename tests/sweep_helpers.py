"""The cases the tests pin (scenario files in tests/cases/, exported from sweep runs) and a check of sweep draws."""

from __future__ import annotations

from pathlib import Path

import numpy as np

CASES = Path(__file__).parent / "cases"


def load_case(name: str, *settings: str):
    """The scenario of tests/cases/NAME.toml with `settings` ("section.key=value", as `--set` takes them)."""
    from fasm.scenario import load_scenario

    return load_scenario(str(CASES / f"{name}.toml"), settings)


def run_case(name: str, *settings: str):
    """The case run closed loop as the sweep runs it, `settings` applied: (robot, scenario, trace)."""
    from fasm.robot import ur5
    from fasm.evaluation.experiment import simulate

    robot = ur5()
    scenario = load_case(name, *settings)
    return robot, scenario, simulate(scenario, robot)


def assert_same_draws(a, b, indices=(0, 41, 999)) -> None:
    """Sweep specs `a` and `b` draw the same runs: the same nominal motion (options that do not act without
    obstacles leave it), and run i's obstacles, sensor and plant the same in both."""
    from fasm.evaluation.sweep import draw_run, nominal_motion

    na, nb = nominal_motion(a), nominal_motion(b)
    np.testing.assert_array_equal(na.points_W, nb.points_W)
    for index in indices:
        ra, rb = draw_run(a, na, index), draw_run(b, nb, index)
        assert (ra.scenario.obstacles, ra.scenario.sensor, ra.scenario.plant) == (rb.scenario.obstacles, rb.scenario.sensor, rb.scenario.plant)
