"""The QP boundary (services/controller/qp.py): known-solution problems, infeasibility and validation."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from fasm.controller.mpc import FasmController
from fasm.controller.qp import DenseQP, ProxQPSolver
from fasm.controller_config import SolverSettings
from fasm.errors import SolverError
from fasm.status import StepStatus
from sweep_helpers import run_case

INF = np.inf
# Known solutions are checked to 1e-6 with a tight tolerance (and the duality gap, the default: ProxQP's residuals
# do not test complementarity, SolverSettings.check_duality_gap).
TIGHT = SolverSettings(eps_abs=1e-9)


def distance_qp(c: np.ndarray, C: np.ndarray, l: np.ndarray, u: np.ndarray, l_box: np.ndarray, u_box: np.ndarray) -> DenseQP:
    """min ||z - c||^2 = 1/2 z^T (2I) z - 2 c^T z + const."""
    n = len(c)
    return DenseQP(2.0 * np.eye(n), -2.0 * c, C, l, u, l_box, u_box)


def test_box_only_gives_the_clipped_point(rng):
    n, m = 5, 2
    solver = ProxQPSolver(n, m, TIGHT)
    for _ in range(5):
        c = rng.normal(scale=2.0, size=n)
        lo, hi = -np.ones(n), np.ones(n)
        qp = distance_qp(c, rng.normal(size=(m, n)), np.full(m, -INF), np.full(m, INF), lo, hi)  # free rows
        sol = solver.solve(qp)
        assert sol.found and sol.status == "PROXQP_SOLVED"
        np.testing.assert_allclose(sol.z, np.clip(c, lo, hi), atol=1e-6)
        assert sol.max_violation <= 1e-6
        assert sol.iterations >= 0 and 0 < sol.library_time_ms <= sol.solve_time_ms  # ProxQP's calls, within ours


@pytest.mark.parametrize("seed", range(30))
def test_default_settings_are_accurate_enough_for_control(seed):
    """The controller's defaults (eps_abs = 1e-5, warm start): within 1e-4 of the solution, feasible to eps_abs, in
    20 warm-started solves from each of 30 seeds. Without the duality-gap check 44 of these 600 solves (63 with the
    objective's normalisation alone) stopped "solved" at points up to 0.22 from the solution, inside a bound that
    kept its previous multiplier (SolverSettings.check_duality_gap)."""
    rng = np.random.default_rng(seed)
    n, m = 5, 2
    solver = ProxQPSolver(n, m)
    for _ in range(20):
        c = rng.normal(scale=2.0, size=n)
        qp = distance_qp(c, rng.normal(size=(m, n)), np.full(m, -INF), np.full(m, INF), -np.ones(n), np.ones(n))
        sol = solver.solve(qp)
        assert sol.found
        np.testing.assert_allclose(sol.z, np.clip(c, -1, 1), atol=1e-4)
        assert sol.max_violation <= solver.settings.eps_abs


def test_active_inequality_gives_the_projection_onto_the_half_space(rng):
    """min ||z - c||^2 s.t. a^T z >= b with a^T c < b: z = c + (b - a^T c) a / ||a||^2."""
    n = 4
    solver = ProxQPSolver(n, 1, TIGHT)
    for _ in range(5):
        a = rng.normal(size=n)
        c = rng.normal(size=n)
        b = float(a @ c) + rng.uniform(0.5, 2.0)
        qp = distance_qp(c, a[None, :], np.array([b]), np.array([INF]), np.full(n, -INF), np.full(n, INF))
        sol = solver.solve(qp)
        assert sol.found
        np.testing.assert_allclose(sol.z, c + (b - a @ c) * a / (a @ a), atol=1e-6)
        assert a @ sol.z == pytest.approx(b, abs=1e-6 * np.linalg.norm(a, 1))


def test_inactive_inequality_leaves_the_unconstrained_minimum(rng):
    n = 3
    a, c = rng.normal(size=n), rng.normal(size=n)
    qp = distance_qp(c, a[None, :], np.array([a @ c - 1.0]), np.array([INF]), np.full(n, -10.0), np.full(n, 10.0))
    sol = ProxQPSolver(n, 1, TIGHT).solve(qp)
    assert sol.found
    np.testing.assert_allclose(sol.z, c, atol=1e-6)


def test_upper_row_bound_and_box_together():
    """min ||z - (2, 2)||^2 s.t. z1 + z2 <= 1, z1 <= 0.2: the projection is (0.2, 0.8)."""
    qp = distance_qp(
        np.array([2.0, 2.0]), np.array([[1.0, 1.0]]), np.array([-INF]), np.array([1.0]), np.array([-INF, -INF]), np.array([0.2, INF])
    )
    sol = ProxQPSolver(2, 1, TIGHT).solve(qp)
    assert sol.found
    np.testing.assert_allclose(sol.z, [0.2, 0.8], atol=1e-6)


def infeasible_qp() -> DenseQP:
    """z_0 >= 2 but the box says z_0 <= 1."""
    n = 3
    C = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]])
    return DenseQP(np.eye(n), np.zeros(n), C, np.array([2.0, -INF]), np.array([INF, INF]), -np.ones(n), np.ones(n))


def test_infeasible_problem_returns_not_found_quickly():
    solver = ProxQPSolver(3, 2, SolverSettings(max_iter=200))
    t0 = time.perf_counter()
    sol = solver.solve(infeasible_qp())
    elapsed = time.perf_counter() - t0
    assert not sol.found
    assert sol.status != "PROXQP_SOLVED" or sol.max_violation > 1e-5
    assert sol.iterations <= 200
    assert elapsed < 1.0


def test_solver_recovers_after_a_failed_solve(rng):
    """A failed solve must not poison the next (warm-started) one."""
    solver = ProxQPSolver(3, 2, TIGHT)
    assert not solver.solve(infeasible_qp()).found
    c = np.array([0.3, -2.0, 0.1])
    qp = distance_qp(c, np.zeros((2, 3)), np.full(2, -INF), np.full(2, INF), -np.ones(3), np.ones(3))
    sol = solver.solve(qp)
    assert sol.found
    np.testing.assert_allclose(sol.z, [0.3, -1.0, 0.1], atol=1e-6)


def test_wrong_problem_size_is_refused():
    solver = ProxQPSolver(3, 2)
    qp = distance_qp(np.zeros(2), np.zeros((1, 2)), np.zeros(1), np.zeros(1), -np.ones(2), np.ones(2))
    with pytest.raises(SolverError, match="n=2, m=1.*n=3, m=2"):
        solver.solve(qp)


def test_the_objective_is_normalised_by_its_smallest_diagonal_entry_and_never_scaled_up():
    from fasm.controller.kernels import normalised_objective

    H_out, g_out = np.zeros((2, 2)), np.zeros(2)
    assert normalised_objective(np.array([[4.0, 1.0], [1.0, 2.0]]), np.array([2.0, -6.0]), H_out, g_out)
    np.testing.assert_array_equal(H_out, [[2.0, 0.5], [0.5, 1.0]])
    np.testing.assert_array_equal(g_out, [1.0, -3.0])
    H_out[:] = 7.0
    assert not normalised_objective(np.diag([1e-3, 2e6]), np.zeros(2), H_out, g_out)  # the fallback's objective
    assert (H_out == 7.0).all()


def test_row_bounds_implied_by_the_box_are_dropped_and_no_others():
    from fasm.controller.kernels import rows_left_to_the_box

    # Over the box [-1, 1] x [0, 2]: z0 + z1 lies in [-1, 3], z0 - z1 in [-3, 1].
    C = np.array([[1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [1.0, -1.0], [0.0, 0.0]])
    l = np.array([-1.0, -0.5, -INF, -3.0, -INF])
    u = np.array([3.0, 2.0, 1.0, 0.5, INF])
    l_out, u_out = np.zeros(5), np.zeros(5)
    dropped = rows_left_to_the_box(C, l, u, np.array([-1.0, 0.0]), np.array([1.0, 2.0]), l_out, u_out)
    np.testing.assert_array_equal(l_out, [-INF, -0.5, -INF, -INF, -INF])  # -1 and -3 met at the box's corner: implied
    np.testing.assert_array_equal(u_out, [INF, 2.0, INF, 0.5, INF])
    assert dropped == 4  # sides already infinite are not counted
    # An unbounded variable, or a NaN anywhere, drops nothing.
    for l_box, u_box in [(np.array([-INF, 0.0]), np.array([1.0, 2.0])), (np.array([np.nan, 0.0]), np.array([1.0, 2.0]))]:
        assert rows_left_to_the_box(C, l, u, l_box, u_box, l_out, u_out) == 0
        np.testing.assert_array_equal(l_out, l)
        np.testing.assert_array_equal(u_out, u)


def test_dropping_the_implied_rows_leaves_the_solution_and_the_checks_on_every_row(rng):
    """100 random QPs whose rows are partly implied by the box: the same minimiser with and without dropping them
    (among them solutions on kept rows), and the reported violation measured on the rows as given."""
    from fasm.controller.kernels import rows_left_to_the_box

    n, m = 6, 8
    solvers = {drop: ProxQPSolver(n, m, dataclasses.replace(TIGHT, drop_rows_implied_by_the_box=drop)) for drop in (True, False)}
    dropped = on_a_kept_row = 0
    for _ in range(100):
        C = rng.normal(size=(m, n))
        reach = np.abs(C).sum(axis=1)  # |C z| <= reach over the box [-1, 1]^n
        l = -reach * rng.uniform(0.05, 1.5, size=m)  # implied where the factor is above 1
        qp = DenseQP(2.0 * np.eye(n) + 0.1, rng.normal(scale=20.0, size=n), C, l, np.full(m, INF), -np.ones(n), np.ones(n))
        with_drop, without = solvers[True].solve(qp), solvers[False].solve(qp)
        assert with_drop.found and without.found
        np.testing.assert_allclose(with_drop.z, without.z, atol=1e-6)
        assert with_drop.max_violation == qp.max_violation(with_drop.z)
        dropped += rows_left_to_the_box(C, l, qp.u, qp.l_box, qp.u_box, np.empty(m), np.empty(m))
        on_a_kept_row += int((np.abs(C @ without.z - l) < 1e-6).sum())
    assert dropped > 200 and on_a_kept_row > 10


def test_a_box_of_the_wrong_shape_is_refused_before_the_rows_are_checked_against_it():
    """The rows are tested against the box in compiled code, which checks no index."""
    fields = valid_qp()._asdict()
    fields["l_box"] = -np.ones(2)
    with pytest.raises(SolverError, match="do not fit"):
        ProxQPSolver(3, 2).solve(DenseQP(**fields))


@pytest.mark.parametrize("name, value", [("g", np.zeros(1)), ("H", 2.0 * np.ones((3, 1)))])
def test_a_cost_array_of_the_wrong_shape_is_refused_not_broadcast(name, value):
    """The objective is normalised into the solver's own arrays; a g of shape (1,) must not be spread over all."""
    fields = valid_qp()._asdict()
    fields[name] = value
    with pytest.raises(SolverError, match="do not fit"):
        ProxQPSolver(3, 2).solve(DenseQP(**fields))


def valid_qp() -> DenseQP:
    return distance_qp(np.zeros(3), np.ones((2, 3)), np.full(2, -1.0), np.full(2, 1.0), -np.ones(3), np.ones(3))


def test_validate_accepts_a_valid_problem_with_infinite_bounds():
    qp = valid_qp()
    qp.validate()
    DenseQP(qp.H, qp.g, qp.C, np.full(2, -INF), np.full(2, INF), np.full(3, -INF), np.full(3, INF)).validate()


@pytest.mark.parametrize(
    "name, value, expected",
    [
        ("g", np.zeros(4), r"QP array g has shape \(4,\), expected \(3,\)"),
        ("C", np.ones((2, 4)), r"QP array C has shape \(2, 4\), expected \(2, 3\)"),
        ("u_box", np.ones(2), r"QP array u_box has shape \(2,\), expected \(3,\)"),
        ("l", np.array([0.0, np.nan]), r"QP array l holds NaN at \[\[1\]\]"),
        ("H", np.array([[2.0, 0, 0], [0, np.nan, 0], [0, 0, 2.0]]), r"QP array H holds NaN at \[\[1, 1\]\]"),
    ],
)
def test_validate_names_the_bad_array(name, value, expected):
    fields = {k: getattr(valid_qp(), k) for k in ("H", "g", "C", "l", "u", "l_box", "u_box")}
    fields[name] = value
    with pytest.raises(SolverError, match=expected):
        DenseQP(**fields).validate()


def test_validate_refuses_infinite_cost_or_rows():
    qp = valid_qp()
    with pytest.raises(SolverError, match="finite"):
        DenseQP(qp.H, np.array([0.0, INF, 0.0]), qp.C, qp.l, qp.u, qp.l_box, qp.u_box).validate()


def test_max_violation_measures_rows_and_box():
    qp = valid_qp()  # rows: -1 <= z0 + z1 + z2 <= 1, box [-1, 1]
    assert qp.max_violation(np.zeros(3)) == 0.0
    assert qp.max_violation(np.array([1.0, 1.0, 0.0])) == pytest.approx(1.0)
    assert qp.max_violation(np.array([-1.5, 0.0, 0.0])) == pytest.approx(0.5)


def test_a_solve_restarted_with_reset_proximal_parameters_still_finds_the_solution(rng):
    """With the reset after every solve (threshold 0) each solve starts from the previous solution with mu reset;
    with the duality gap checked it lands on the projection to 1e-6, and the restarts keep the solver usable solve
    after solve."""
    n = 4
    solver = ProxQPSolver(n, 1, SolverSettings(eps_abs=1e-9, check_duality_gap=True, reset_after_inner_iterations=0))
    for _ in range(10):
        a, c = rng.normal(size=n), rng.normal(size=n)
        b = float(a @ c) + rng.uniform(0.5, 2.0)
        sol = solver.solve(distance_qp(c, a[None, :], np.array([b]), np.array([INF]), np.full(n, -INF), np.full(n, INF)))
        assert sol.found and sol.iterations > 0
        np.testing.assert_allclose(sol.z, c + (b - a @ c) * a / (a @ a), atol=1e-6)


def test_a_hard_stretch_does_not_slow_every_later_solve():
    """tests/cases/three-obstacles-hard-stretch.toml (three obstacles, N = 5, the safety options): with a plain warm start, which keeps the
    previous proximal parameters, mu_in sat at its floor after the first hard steps and later solves took up to
    308 iterations (60 ms); resetting them after a hard solve keeps every step under 60. (ProxQP on the hard QPs:
    without the look-ahead, which changes these QPs, and without the soft barrier rows.)"""
    _, scenario, trace = run_case("three-obstacles-hard-stretch", "controller.obstacle_lookahead_s=0.0",
                                  'controller.qp_solver="proxqp"', 'controller.fallback="brake"')
    assert len(scenario.obstacles) == 3 and not trace.collided_points
    assert trace.iterations.max() < 60


@pytest.mark.parametrize("scenario_name, backend", [("exp1-small-fast", "proxqp"), ("exp1-large-fast", "proxqp"),
                                                    ("exp1-small-fast", "daqp"), ("exp1-large-fast", "daqp")])
def test_the_paper_runs_at_horizon_10_solve_every_step_at_its_minimiser(scenario_name, backend):
    """FASM at N = 10 on the paper's fast obstacles: every step has a solution. With ProxQP's default penalty to
    reset to (mu_in 0.1), each hard step of the first second, the arm accelerating at its limits, spent its outer
    iterations driving mu_in down again, and one of them ran to the cap: a braking step with the obstacle 25 cm
    away (SolverSettings.reset_mu_in). Their iterations' p99 is 18 (ProxQP 0.8.0): it was 22-24 with the reset after
    20 inner iterations instead of 10 (SolverSettings.reset_after_inner_iterations), and it sets the step's p99.
    DAQP, an active-set solver, finds each step's minimiser from the previous working set.

    And a step reported solved applies the QP's minimiser. Without the duality-gap check and the objective's
    normalisation, 111 steps of exp1-small-fast (one of exp1-large-fast) applied a first-stage command 5e-3 rad/s or
    more, at worst 0.26 rad/s, from the minimiser (SolverSettings.check_duality_gap, normalise_objective)."""
    from proxsuite import proxqp
    from fasm.scenario import flag_settings, load_scenario
    from fasm.evaluation.experiment import simulate

    solved: list[tuple[DenseQP, np.ndarray]] = []

    def recording_controller(config, robot):
        controller = FasmController(config, robot)
        solve = controller.solver.solve

        def record(qp: DenseQP):
            solution = solve(qp)
            if solution.found:  # the build overwrites its arrays at the next step: keep copies
                solved.append((DenseQP(*(np.array(a) for a in qp)), solution.z[:6].copy()))
            return solution

        controller.solver.solve = record
        return controller

    settings = [*flag_settings(controller="fasm", horizon=10), f'controller.qp_solver="{backend}"']
    trace = simulate(load_scenario(scenario_name, settings), controller_factory=recording_controller)
    assert not trace.braking.any(), [trace.qp_status[i] for i in np.flatnonzero(trace.braking)]
    assert set(trace.qp_status) == {"PROXQP_SOLVED" if backend == "proxqp" else "DAQP_OPTIMAL"}
    assert set(trace.status) == {StepStatus.SOLVED}
    if backend == "proxqp":
        assert np.percentile(trace.iterations, 99) <= 20
    assert len(solved) == len(trace.t_s)
    errors = []
    for qp, u0 in solved:
        exact = proxqp.dense.QP(qp.n, 0, qp.m, True)
        exact.settings.eps_abs, exact.settings.eps_rel, exact.settings.max_iter = 1e-11, 0.0, 100000
        exact.settings.check_duality_gap, exact.settings.eps_duality_gap_abs = True, 1e-9
        exact.init(qp.H, qp.g, None, None, qp.C, qp.l, qp.u, qp.l_box, qp.u_box)
        exact.solve()
        assert exact.results.info.status == proxqp.PROXQP_SOLVED
        errors.append(np.abs(u0 - exact.results.x[:6]).max())
    worst = int(np.argmax(errors))
    off = int(np.sum(np.asarray(errors) >= 5e-3))
    assert errors[worst] < 5e-3, f"{off} solved steps 5e-3 rad/s or more from the minimiser, the worst ({worst}) {errors[worst]:.3g}"
