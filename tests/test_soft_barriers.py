"""The soft barrier rows (fallbacks.SoftBarriers) are an exact penalty: a feasible QP keeps its minimiser, on the
corpus of the hardest steps and on random QPs; an infeasible one gets a solution that breaks the paths' rows before
the spheres'. And the step's budget: a solve stopped at it applies the previous plan or brakes, flagged."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from fasm.controller.fallbacks import SoftBarriers
from fasm.controller.mpc import FasmController, Reference
from fasm.controller.qp import DaqpSolver, DenseQP
from fasm.controller_config import MPCConfig, SolverSettings
from fasm.evaluation.qp_corpus import read_corpus
from fasm.obstacle import ObstacleEstimate
from fasm.status import StepStatus

CORPUS = Path(__file__).parent / "corpus" / "hard.npz"


def soften(qp: DenseQP, n_barrier_rows: int, path_rows: np.ndarray) -> DenseQP:
    """`qp` with the two slack columns the controller adds (SoftBarriers on a layout of its sizes)."""
    n, m = qp.n, qp.m
    H = np.zeros((n + 2, n + 2))
    H[:n, :n] = qp.H
    C = np.zeros((m, n + 2))
    C[:, :n] = qp.C
    soft = DenseQP(H, np.append(qp.g, [0.0, 0.0]), C, qp.l, qp.u, np.append(qp.l_box, [0.0, 0.0]),
                   np.append(qp.u_box, [0.0, 0.0]))
    layout = SimpleNamespace(slack0=n, n_cbf_rows=n_barrier_rows)
    SoftBarriers().constant(layout, soft)
    SoftBarriers().update(layout, path_rows, soft)
    return soft


def objective(qp: DenseQP, z: np.ndarray) -> float:
    return float(0.5 * z @ qp.H @ z + qp.g @ z)


def hard_and_soft(qp: DenseQP, n_barrier_rows: int, path_rows: np.ndarray):
    hard = DaqpSolver(qp.n, qp.m).solve(qp)
    soft_qp = soften(qp, n_barrier_rows, path_rows)
    return hard, soft_qp, DaqpSolver(soft_qp.n, soft_qp.m).solve(soft_qp)


def corpus_steps():
    """The step's own QPs of the corpus, each with its barrier rows (the first rows without an upper bound) and which
    of them are a path's (from the same step's least-violation QP, whose last column marks them)."""
    corpus = read_corpus(CORPUS)
    fallback = {(r.run, r.step): r.qp for r in corpus.solves if r.role == "fallback"}
    for r in corpus.solves:
        if r.role != "main":
            continue
        qp = r.qp
        rows = int(np.argmax(np.isfinite(qp.u)))  # the joint-box rows that follow are two-sided
        path = np.zeros(rows)
        if (r.run, r.step) in fallback:
            path = fallback[(r.run, r.step)].C[:rows, qp.n + 1].copy()
        yield qp, rows, path


def test_a_feasible_corpus_qp_keeps_its_minimiser_with_soft_rows():
    feasible = 0
    for qp, rows, path in corpus_steps():
        hard, soft_qp, soft = hard_and_soft(qp, rows, path)
        assert soft.found  # feasible by construction
        if not hard.found:
            continue
        feasible += 1
        z = soft.z[: qp.n]
        assert max(soft.z[qp.n:]) < 1e-9  # no slack taken
        # The first command (what the arm gets) and the objective agree; later stages of the plan may sit elsewhere
        # on a nearly flat valley of the same objective.
        np.testing.assert_allclose(z[:6], hard.z[:6], atol=1e-4)
        assert objective(qp, z) == pytest.approx(objective(qp, hard.z), rel=1e-5, abs=1e-6)
        assert qp.max_violation(z) <= 1e-6
    assert feasible >= 90


def test_an_infeasible_corpus_qp_breaks_the_rows_least():
    infeasible = 0
    for qp, rows, path in corpus_steps():
        hard, soft_qp, soft = hard_and_soft(qp, rows, path)
        if hard.found:
            continue
        infeasible += 1
        assert soft.found and max(soft.z[qp.n:]) > 1e-6
        # the rows that stay hard (joint box, accelerations) and the bounds hold
        hard_rows = DenseQP(qp.H, qp.g, qp.C[rows:], qp.l[rows:], qp.u[rows:], qp.l_box, qp.u_box)
        assert hard_rows.max_violation(soft.z[: qp.n]) <= 1e-6
    assert infeasible >= 40


def test_a_random_feasible_qp_keeps_its_minimiser_with_soft_rows(rng):
    """QPs of the controller's scale: a positive definite cost with a gradient up to 1e3, lower-bounded rows through
    a known feasible point, some active at the minimiser."""
    for trial in range(60):
        n, m = int(rng.integers(4, 20)), int(rng.integers(2, 30))
        A = rng.normal(size=(n, n))
        H = A @ A.T + 0.1 * np.eye(n)
        g = rng.normal(scale=1e3, size=n)
        C = rng.normal(size=(m, n))
        feasible_point = rng.uniform(-0.5, 0.5, size=n)
        l = C @ feasible_point - rng.uniform(0.0, 0.3, size=m)
        qp = DenseQP(H, g, C, l, np.full(m, np.inf), np.full(n, -1.0), np.full(n, 1.0))
        path = (rng.uniform(size=m) < 0.5).astype(float)
        hard, soft_qp, soft = hard_and_soft(qp, m, path)
        assert hard.found and soft.found, trial
        assert max(soft.z[n:]) < 1e-9, trial
        np.testing.assert_allclose(soft.z[:n], hard.z, atol=1e-6)


def test_the_soft_qp_breaks_a_path_row_before_a_sphere_row():
    """z >= 1 (a path's row) and -z >= 0 (a sphere's row) cannot both hold: the path's gives way."""
    qp = DenseQP(np.eye(1), np.zeros(1), np.array([[1.0], [-1.0]]), np.array([1.0, 0.0]), np.full(2, np.inf),
                 np.full(1, -5.0), np.full(1, 5.0))
    soft_qp = soften(qp, 2, np.array([1.0, 0.0]))
    soft = DaqpSolver(3, 2).solve(soft_qp)
    assert soft.found and soft.z[0] == pytest.approx(0.0, abs=1e-9)
    assert soft.z[1] == pytest.approx(0.0, abs=1e-9) and soft.z[2] == pytest.approx(1.0)


def estimate(centre, radius=0.05, velocity=(0.0, 0.0, 0.0)) -> ObstacleEstimate:
    D = np.vstack([np.asarray(centre, dtype=float), np.asarray(velocity, dtype=float), np.zeros(3)])
    return ObstacleEstimate(0, 0.0, D, 0.04, radius, 0.01)


@pytest.fixture
def reference(exp1_scenario) -> Reference:
    pos, quat = exp1_scenario.task.target_at(1.0)
    return Reference(pos, quat)


def budget_controller(robot, **solver) -> tuple[FasmController, FasmController]:
    """A controller whose solver stops at a budget that (set by the caller) every solve exceeds, and a twin with the
    default budget; both with the real DAQP solver."""
    config = MPCConfig(horizon=5, max_obstacles=1)
    tight = dataclasses.replace(config, solver=dataclasses.replace(SolverSettings(), **solver))
    return FasmController(tight, robot), FasmController(config, robot)


@pytest.mark.parametrize("budget", [{"daqp_iter_limit": 1}])
def test_a_solve_over_its_budget_applies_the_previous_plan(robot, start_q, reference, budget):
    tight, normal = budget_controller(robot, **budget)
    far = estimate(robot.kinematics(start_q).ee_pos_W + np.array([0.0, 0.0, 1.5]))
    first = normal.step(start_q, reference, [far], 0.0)
    assert first.diagnostics.qp_found and not first.diagnostics.over_budget
    tight.memory = normal.memory  # the plan of a solved step
    out = tight.step(start_q, reference, [far], 0.04)
    d = out.diagnostics
    assert d.over_budget and d.status is StepStatus.BUDGET_PLAN and d.qp_found and not d.braking
    np.testing.assert_allclose(out.u_rad_s, normal.memory.u_reference[0], atol=1e-12)  # the plan's next command


def test_a_solve_over_its_budget_brakes_when_the_plan_breaks_a_row(robot, start_q, reference):
    tight, normal = budget_controller(robot, daqp_iter_limit=1)
    kin = robot.kinematics(start_q)
    far = estimate(kin.ee_pos_W + np.array([0.0, 0.0, 1.5]))
    normal.step(start_q, reference, [far], 0.0)
    tight.memory = normal.memory
    # an obstacle on the end effector: the old plan breaks its barrier rows
    close = estimate(kin.ee_pos_W + np.array([0.0, 0.0, 0.02]), velocity=(0.0, 0.0, -0.5))
    out = tight.step(start_q, reference, [close], 0.04)
    d = out.diagnostics
    assert d.over_budget and d.status is StepStatus.BUDGET_BRAKE and not d.qp_found and d.braking
    np.testing.assert_allclose(out.u_rad_s, tight.parts.braking.command(normal.memory.u_prev))


def test_the_time_budget_stops_a_solve(robot, start_q, reference):
    """DAQP's own time limit (MPCConfig.solve_budget_ms), far below one solve's time."""
    config = MPCConfig(horizon=10, max_obstacles=1, solve_budget_ms=1e-6)
    controller = FasmController(config, robot)
    kin = robot.kinematics(start_q)
    out = controller.step(start_q, reference, [estimate(kin.ee_pos_W + np.array([0.0, 0.0, 0.3]))], 0.0)
    assert out.diagnostics.over_budget and out.diagnostics.status in (StepStatus.BUDGET_PLAN, StepStatus.BUDGET_BRAKE)
    assert out.diagnostics.qp_status == "DAQP_TIME_LIMIT"


def test_the_metrics_count_the_steps_over_budget():
    """A closed-loop run whose solves are stopped at a time budget below any solve: each such step is counted
    (the plan or the braking command; a solve of a few iterations ends before DAQP looks at its clock)."""
    from fasm.evaluation.experiment import run_experiment
    from fasm.scenario import load_scenario

    scenario = load_scenario("exp1-large-fast", ["controller.solve_budget_ms=1e-6", "controller.horizon=10"])
    scenario = scenario.replace(task=scenario.task.cut(0.6))
    result = run_experiment(scenario, with_baseline=False)
    trace = result.trace
    over = sum(s in (StepStatus.BUDGET_PLAN, StepStatus.BUDGET_BRAKE) for s in trace.status)
    assert result.metrics["over_budget_steps"] == over > 0
    assert over == sum(word in ("DAQP_TIME_LIMIT", "DAQP_ITERLIMIT") for word in trace.qp_status)  # the solver's word
    assert not trace.collided
