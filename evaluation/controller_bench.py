"""`fasm bench controller`: the full controller step (kinematics, QP assembly, solve) timed in closed loop, on a
paper scenario (one obstacle) or on the hard three-obstacle runs of the QP corpus (`--obstacles 3`)."""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from fasm.errors import ConfigError
from fasm.machine import cpu_ticks, machine_report
from fasm.metrics import Trace
from fasm.provenance import machine_line
from fasm.scenario import Scenario, flag_settings, load_scenario
from fasm.evaluation.experiment import simulate
from fasm.statistics import median_p99_max
from fasm.status import StepStatus

# The hard runs of obstacles closing on the arm, three (289, 60) and two (528) (the runs the QP corpus,
# tests/corpus/hard.npz, was recorded from), by horizon: (sweep, run, controller), the recommended options on.
HARD_RUNS = {
    5: (("slow-remedies", 289, "fasm-N5-P1000-options"), ("slow-remedies", 60, "fasm-N5-P1000-options"),
        ("slow-remedies", 528, "fasm-N5-P1000-options")),
    10: (("slow-remedies-n10", 289, "fasm-N10-P1000-options"), ("slow-remedies-n10", 60, "fasm-N10-P1000-options"),
         ("slow-remedies-n10", 528, "fasm-N10-P1000-options")),
}


def hard_run_scenarios(horizon: int) -> list[tuple[str, Scenario]]:
    """The hard three-obstacle runs at this horizon, as their sweep runs them."""
    from fasm.evaluation.sweep import run_scenario
    from fasm.evaluation.sweep_file import load_sweep

    if horizon not in HARD_RUNS:
        raise ConfigError(f"--obstacles 3 replays the hard runs at horizon {' or '.join(map(str, HARD_RUNS))}, "
                          f"not {horizon}; pass --horizon 5 or --horizon 10")
    return [(f"{sweep}:{index}:{label}", run_scenario(load_sweep(sweep), index, label)[0])
            for sweep, index, label in HARD_RUNS[horizon]]


def bench_controller(scenario_name: str, horizon: int, kind: str = "fasm", repeat: int = 3,
                     obstacles: int = 1, robot_model: str | None = None) -> dict:
    """Timings [ms] of every controller step over `repeat` closed-loop runs: of a paper scenario (one obstacle), or
    with `obstacles` = 3 of each hard run (HARD_RUNS, the scenario and kind then the runs' own); `robot_model`
    (None: each scenario's) what the barriers keep clear."""
    if obstacles == 1:
        scenario = load_scenario(scenario_name, flag_settings(controller=kind, horizon=horizon))
        runs = [(scenario.name, scenario)]
    elif obstacles == 3:
        runs = hard_run_scenarios(horizon)
    else:
        raise ConfigError(f"--obstacles {obstacles}: choose 1 (the paper's scenarios) or 3 (the hard runs)")
    if robot_model is not None:
        runs = [(name, sc.replace(controller=dataclasses.replace(sc.cell.controller, robot_model=robot_model)))
                for name, sc in runs]
    since = cpu_ticks()
    traces = {name: [simulate(scenario) for _ in range(max(1, repeat))] for name, scenario in runs}
    first = runs[0][1].cell.controller
    result = {
        "scenario": scenario_name if obstacles == 1 else "hard three-obstacle runs",
        "obstacles": obstacles,
        "controller": {"kind": first.kind, "horizon": horizon, "p_gamma": first.p_gamma, "robot_model": first.robot_model,
                       "qp_solver": first.qp_solver,
                       "fallback": first.fallback, "solve_budget_ms": first.solve_budget_ms},
        **step_summary([t for ts in traces.values() for t in ts]),
    }
    if obstacles > 1:
        result["runs"] = {name: step_summary(ts) for name, ts in traces.items()}
    result["machine"] = {**machine_report(since), "build": machine_line()}
    return result


def step_summary(traces: Sequence[Trace]) -> dict:
    """The steps' times [ms] (median, p99, max), the solver's iterations, and the steps that did not apply a
    solution of their own QP: braking (no solution), least-violation (soft rows broken), over budget."""
    def joined(name: str) -> np.ndarray:
        return np.concatenate([getattr(t, name) for t in traces])

    statuses = [s for t in traces for s in t.status]
    return {
        "steps": len(statuses),
        "step_time_ms": median_p99_max(joined("step_time_ms")),
        "solve_time_ms": median_p99_max(joined("solve_time_ms")),
        "library_time_ms": median_p99_max(joined("library_time_ms")),  # of the solve, inside the solver library
        "qp_iterations": median_p99_max(joined("iterations")),
        "braking_steps": int(sum(int(t.braking.sum()) for t in traces)),
        "least_violation_steps": sum(s is StepStatus.LEAST_VIOLATION for s in statuses),
        "over_budget_steps": sum(s.over_budget for s in statuses),
        "collided_runs": sum(bool(t.collided) for t in traces),
    }
