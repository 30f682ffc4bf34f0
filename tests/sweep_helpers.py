"""Replays of single sweep runs for the tests that pin a known case."""

from __future__ import annotations

import dataclasses


def replay_slow_remedies(run: int, **controller_changes):
    """Run `run` of the slow-remedies sweep with FASM N = 5 and the safety options, the controller's settings
    changed by `controller_changes`: (robot, scenario, trace)."""
    from fasm.robot import ur5
    from fasm.sim.experiment import simulate
    from fasm.sim.sweep import controller_scenario, draw_run, load_sweep, nominal_motion

    spec = load_sweep("slow-remedies")
    robot = ur5()
    choice = next(c for c in spec.controllers if c.label == "fasm-N5-P1000-options")
    scenario = controller_scenario(draw_run(spec, nominal_motion(spec, robot), run), choice)
    scenario = scenario.replace(controller=dataclasses.replace(scenario.controller, **controller_changes))
    return robot, scenario, simulate(scenario, robot, controller_factory=choice.factory())
