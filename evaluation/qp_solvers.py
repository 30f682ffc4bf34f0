"""Adapters that solve a DenseQP with ProxQP, DAQP, PIQP or OSQP through each solver's own Python package, from a
warm start as far as the solver takes one, for the comparison on the QP corpus (`solver_comparison`).

    minimise 1/2 z^T H z + g^T z   subject to   l <= C z <= u,   l_box <= z <= u_box

Each solve sets a solver up afresh (the corpus's QPs are single steps of different runs); the time of the set-up
and of the solve are kept apart. The duals follow ProxQP's and OSQP's sign: positive where an upper bound holds,
negative where a lower one does. What each solver takes as a warm start, and how its status words map onto
solved / infeasible / failed, is data in each adapter (`warm_start`, the status tables).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np

from fasm.controller.kernels import normalised_objective, rows_left_to_the_box
from fasm.controller.qp import DenseQP
from fasm.controller_config import SolverSettings

SOLVED, INFEASIBLE, FAILED = "solved", "infeasible", "failed"


class Start(NamedTuple):
    """A warm start: x (n,), the duals of the rows (m,) and of the bounds (n,) of the QP as given (not scaled), and
    ProxQP's penalty mu_in [-] at the time (NaN: the solver's own)."""

    x: np.ndarray
    y: np.ndarray
    z_box: np.ndarray
    mu_in: float = float("nan")


class Outcome(NamedTuple):
    """A solve: the point (NaN when the solver gave none), the solver's status word, its verdict (SOLVED,
    INFEASIBLE: the solver says no point meets the constraints, FAILED: anything else), its iterations (in the
    solver's own unit) and the wall time of its set-up and of its solve [ms]."""

    x: np.ndarray
    status: str
    verdict: str
    iterations: int
    setup_ms: float
    solve_ms: float

    @property
    def total_ms(self) -> float:
        return self.setup_ms + self.solve_ms


class QPAdapter(Protocol):
    """One solver with its settings."""

    name: str
    warm_start: str  # what of a Start it uses

    def solve(self, qp: DenseQP, start: Start | None = None) -> Outcome:
        """The QP solved from `start` (cold when None)."""
        ...


def _ms(t0: float) -> float:
    return 1e3 * (time.perf_counter() - t0)


@dataclass(frozen=True)
class ProxQPAdapter:
    """ProxQP dense. With `settings` it is FASM's solve (ProxQPSolver): those tolerances and caps, the objective
    normalised and the rows the box implies dropped, started from x and the duals with the recorded mu_in. Without,
    ProxQP's own defaults (`overrides` aside), started from x and the duals."""

    name: str
    settings: SolverSettings | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    warm_start: str = "x, the rows' and the bounds' duals (and mu_in with FASM's settings)"

    def solve(self, qp: DenseQP, start: Start | None = None) -> Outcome:
        from proxsuite import proxqp

        n, m = qp.n, qp.m
        H, g, l, u, scale = qp.H, qp.g, qp.l, qp.u, 1.0
        s = self.settings
        t0 = time.perf_counter()
        solver = proxqp.dense.QP(n, 0, m, True)
        if s is not None:
            H_scaled, g_scaled = np.empty((n, n)), np.empty(n)
            if s.normalise_objective and normalised_objective(qp.H, qp.g, H_scaled, g_scaled):
                H, g, scale = H_scaled, g_scaled, float(np.min(np.diag(qp.H)))
            if s.drop_rows_implied_by_the_box:
                l, u = np.empty(m), np.empty(m)
                rows_left_to_the_box(qp.C, qp.l, qp.u, qp.l_box, qp.u_box, l, u)
            ps = solver.settings
            ps.eps_abs, ps.eps_rel, ps.max_iter, ps.max_iter_in = s.eps_abs, s.eps_rel, s.max_iter, s.max_iter_in
            ps.check_duality_gap = s.check_duality_gap
            ps.eps_duality_gap_abs, ps.eps_duality_gap_rel = s.eps_abs, 0.0
            ps.default_mu_in = s.reset_mu_in
        for key, value in self.overrides.items():
            setattr(solver.settings, key, value)
        solver.settings.verbose = False
        warm = start is not None
        if warm or s is not None:
            # The controller's start. ProxQP's solve(x, y, z) takes no duals of the bounds (with box constraints
            # proxsuite 0.8 keeps only the rows' part of z and then stalls to its cap), so a warm start is written
            # into its results and taken from there.
            solver.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        mu_in = start.mu_in if warm and s is not None and np.isfinite(start.mu_in) else None
        solver.init(H=H, g=g, A=None, b=None, C=qp.C, l=l, u=u, l_box=qp.l_box, u_box=qp.u_box, mu_in=mu_in)
        if warm:
            solver.results.x = np.array(start.x, dtype=float)
            solver.results.y = np.zeros(0)
            solver.results.z = np.concatenate([start.y, start.z_box]) / scale
        setup_ms = _ms(t0)
        t1 = time.perf_counter()
        solver.solve()
        solve_ms = _ms(t1)
        info = solver.results.info
        status = str(info.status).rsplit(".", 1)[-1]
        verdict = {"PROXQP_SOLVED": SOLVED, "PROXQP_PRIMAL_INFEASIBLE": INFEASIBLE}.get(status, FAILED)
        return Outcome(np.array(solver.results.x, dtype=float), status, verdict, int(info.iter), setup_ms, solve_ms)


# DAQP's exit flags (its documentation's "exitflag" table).
DAQP_EXIT = {1: "OPTIMAL", 2: "SOFT_OPTIMAL", -1: "INFEASIBLE", -2: "CYCLING", -3: "UNBOUNDED", -4: "ITERLIMIT",
             -5: "NONCONVEX", -6: "OVERDETERMINED_INITIAL", -7: "TIME_LIMIT"}
DAQP_VERDICT = {1: SOLVED, 2: SOLVED, -1: INFEASIBLE}


@dataclass(frozen=True)
class DaqpAdapter:
    """DAQP, a dual active-set solver: the bounds as its simple bounds, the rows as its general constraints. Its warm
    start is an active set, taken from the signs of the duals (`dual_start`); duals under `dual_floor` times the
    largest count as zero, so that a nearly inactive row does not enter the working set, and so do duals of a side
    without a bound."""

    name: str = "daqp"
    settings: dict[str, Any] = field(default_factory=dict)
    dual_floor: float = 1e-9
    warm_start: str = "active set from the duals' signs"

    def solve(self, qp: DenseQP, start: Start | None = None) -> Outcome:
        import daqp

        t0 = time.perf_counter()
        upper = np.concatenate([qp.u_box, qp.u])
        lower = np.concatenate([qp.l_box, qp.l])
        kwargs = dict(self.settings)
        if start is not None:
            duals = np.concatenate([start.z_box, start.y])
            large = np.abs(duals) > self.dual_floor * max(1.0, float(np.max(np.abs(duals))))
            # A side without a bound cannot be active: DAQP would put it at its infinity and answer "optimal" with
            # a point of infinities (it did on 12 corpus QPs).
            bounded = np.where(duals > 0, np.isfinite(upper), np.isfinite(lower))
            kwargs["dual_start"] = np.where(large & bounded, duals, 0.0)
        setup_ms = _ms(t0)
        t1 = time.perf_counter()
        x, _, exitflag, info = daqp.solve(qp.H, qp.g, qp.C, upper, lower, np.zeros(upper.size, dtype=np.int32),
                                          **kwargs)
        solve_ms = _ms(t1)
        flag = int(exitflag)
        x = np.asarray(x, dtype=float) if x is not None else np.full(qp.n, np.nan)
        return Outcome(x, f"DAQP_{DAQP_EXIT.get(flag, flag)}", DAQP_VERDICT.get(flag, FAILED),
                       int(info.get("iterations", -1)), setup_ms, solve_ms)


@dataclass(frozen=True)
class PiqpAdapter:
    """PIQP's dense interface (a proximal interior-point solver): the rows as two-sided inequalities G, the bounds
    as x_l, x_u. An interior-point method takes no warm start."""

    name: str = "piqp"
    settings: dict[str, Any] = field(default_factory=dict)
    warm_start: str = "none (interior point)"

    def solve(self, qp: DenseQP, start: Start | None = None) -> Outcome:
        import piqp

        t0 = time.perf_counter()
        solver = piqp.DenseSolver()
        solver.settings.verbose = False
        for key, value in self.settings.items():
            setattr(solver.settings, key, value)
        rows = np.isfinite(qp.l) | np.isfinite(qp.u)  # PIQP asks for rows without a bound to be left out
        solver.setup(np.asfortranarray(qp.H), qp.g, None, None, np.asfortranarray(qp.C[rows]), qp.l[rows], qp.u[rows],
                     qp.l_box, qp.u_box)
        setup_ms = _ms(t0)
        t1 = time.perf_counter()
        status = solver.solve()
        solve_ms = _ms(t1)
        name = status.name
        verdict = {"PIQP_SOLVED": SOLVED, "PIQP_PRIMAL_INFEASIBLE": INFEASIBLE}.get(name, FAILED)
        return Outcome(np.array(solver.result.x, dtype=float), name, verdict, int(solver.result.info.iter),
                       setup_ms, solve_ms)


@dataclass(frozen=True)
class OsqpAdapter:
    """OSQP (ADMM, sparse): P the upper triangle of H, A the rows with an identity below for the bounds. Its warm
    start is x and the duals (`warm_start(x, y)`)."""

    name: str = "osqp"
    settings: dict[str, Any] = field(default_factory=dict)
    warm_start: str = "x, duals"

    def solve(self, qp: DenseQP, start: Start | None = None) -> Outcome:
        import osqp
        from scipy import sparse

        t0 = time.perf_counter()
        P = sparse.triu(sparse.csc_matrix(qp.H), format="csc")
        A = sparse.vstack([sparse.csc_matrix(qp.C), sparse.identity(qp.n, format="csc")], format="csc")
        solver = osqp.OSQP()
        solver.setup(P, qp.g, A, np.concatenate([qp.l, qp.l_box]), np.concatenate([qp.u, qp.u_box]), verbose=False,
                     **self.settings)
        if start is not None:
            solver.warm_start(x=start.x, y=np.concatenate([start.y, start.z_box]))
        setup_ms = _ms(t0)
        t1 = time.perf_counter()
        result = solver.solve(raise_error=False)
        solve_ms = _ms(t1)
        status = str(result.info.status)
        verdict = {"solved": SOLVED, "primal infeasible": INFEASIBLE}.get(status, FAILED)
        x = np.array(result.x, dtype=float) if result.x is not None else np.full(qp.n, np.nan)
        name = f"OSQP_{status.upper().replace(' ', '_')}"
        return Outcome(x, name, verdict, int(result.info.iter), setup_ms, solve_ms)


def default_adapters(settings: SolverSettings | None = None) -> list[QPAdapter]:
    """The solvers compared: ProxQP with FASM's settings and with its own defaults (capped), DAQP, PIQP and OSQP. The
    iterative ones are asked for FASM's accuracy (eps_abs of SolverSettings, no relative tolerance); DAQP, an
    active-set method, stops at the exact minimiser of its working set."""
    s = settings or SolverSettings()
    return [
        ProxQPAdapter("proxqp-fasm", s),
        # ProxQP's defaults but its caps (10000 outer iterations of up to 1500 inner ones): with them, infeasible
        # QPs of the corpus ran for 3 to 28 s, one for more than five minutes.
        ProxQPAdapter("proxqp-default", overrides={"max_iter": 100, "max_iter_in": 100}),
        DaqpAdapter(),  # its default primal tolerance, 1e-6: within FASM's feasibility_tol, 1e-4
        DaqpAdapter("daqp-tight", settings={"primal_tol": 1e-9}),
        PiqpAdapter(settings={"eps_abs": s.eps_abs, "eps_rel": 0.0}),
        OsqpAdapter(settings={"eps_abs": s.eps_abs, "eps_rel": 0.0, "polishing": True}),
    ]
