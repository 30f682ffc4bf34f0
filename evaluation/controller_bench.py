"""`fasm bench controller`: the full controller step (kinematics, QP build, ProxQP solve) timed in closed loop."""

from __future__ import annotations

import numpy as np

from fasm.machine import cpu_ticks, machine_report
from fasm.scenario import flag_settings, load_scenario
from fasm.evaluation.experiment import simulate
from fasm.statistics import median_p99_max


def bench_controller(scenario_name: str, horizon: int, kind: str = "fasm", repeat: int = 3) -> dict:
    """Timings [ms] of every controller step over `repeat` closed-loop runs of a paper scenario."""
    scenario = load_scenario(scenario_name, flag_settings(controller=kind, horizon=horizon))
    since = cpu_ticks()
    traces = [simulate(scenario) for _ in range(max(1, repeat))]
    step = np.concatenate([t.step_time_ms for t in traces])
    solve = np.concatenate([t.solve_time_ms for t in traces])
    iterations = np.concatenate([t.iterations for t in traces])
    inside_proxqp = np.concatenate([t.proxqp_time_ms for t in traces])
    import proxsuite

    return {
        "scenario": scenario.name,
        "controller": {"kind": kind, "horizon": horizon, "p_gamma": scenario.controller.p_gamma},
        "steps": int(len(step)),
        "step_time_ms": median_p99_max(step),
        "solve_time_ms": median_p99_max(solve),
        "proxqp_time_ms": median_p99_max(inside_proxqp),  # of the solve, the time inside ProxQP's own calls
        "qp_iterations": median_p99_max(iterations),
        "infeasible_steps": int(sum(int(t.braking.sum()) for t in traces)),
        "machine": {**machine_report(since), "proxsuite": proxsuite.__version__},
    }
