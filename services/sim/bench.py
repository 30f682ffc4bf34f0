"""`fasm bench controller`: the full controller step (kinematics, QP build, ProxQP solve) timed in closed loop."""

from __future__ import annotations

import numpy as np

from fasm.machine import cpu_ticks, machine_report
from fasm.scenario import load_scenario
from fasm.sim.experiment import simulate, with_overrides


def _stats(values: np.ndarray) -> dict:
    return {"median": float(np.median(values)), "p99": float(np.percentile(values, 99)), "max": float(np.max(values))}


def bench_controller(scenario_name: str, horizon: int, kind: str = "fasm", repeat: int = 3) -> dict:
    """Timings [ms] of every controller step over `repeat` closed-loop runs of a paper scenario."""
    scenario = with_overrides(load_scenario(scenario_name), controller=kind, horizon=horizon)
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
        "step_time_ms": _stats(step),
        "solve_time_ms": _stats(solve),
        "proxqp_time_ms": _stats(inside_proxqp),  # of the solve, the time inside ProxQP's own calls
        "qp_iterations": {"median": float(np.median(iterations)), "p99": float(np.percentile(iterations, 99)), "max": int(iterations.max())},
        "infeasible_steps": int(sum(int(t.braking.sum()) for t in traces)),
        "machine": {**machine_report(since), "proxsuite": proxsuite.__version__},
    }
