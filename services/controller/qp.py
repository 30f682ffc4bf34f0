"""The boundary to the QP solver: a validated dense problem, a solution record, and two backends that start each
solve from the previous one: DAQP (the default, a dual active-set solver) and ProxQP (ProxSuite's dense solver).

    minimise 1/2 z^T H z + g^T z   subject to   l <= C z <= u,   l_box <= z <= u_box

Rows without a bound carry +-inf, so the problem keeps one size and one solver object lives for the whole run.
DAQP is the default because on the corpus of the hardest steps (docs/BENCHMARKS.md, "QP solvers on the hard steps")
it finds the same minimisers 25 times faster at the median and 200 times at the maximum, and it detects an
infeasible QP where ProxQP runs to its iteration cap. `make_solver` picks the backend (MPCConfig.qp_solver).
"""

from __future__ import annotations

import functools
import time
from typing import NamedTuple, Protocol

import numpy as np

from fasm.errors import InputError, SolverError
from fasm.controller_config import QP_SOLVERS, SolverSettings
from fasm.controller.kernels import all_finite, any_nan, normalised_objective, qp_max_violation, rows_left_to_the_box


class DenseQP(NamedTuple):
    """Immutable like a frozen dataclass; a NamedTuple because it is built every control step, in 0.5 us not 6."""

    H: np.ndarray  # (n, n), symmetric positive definite
    g: np.ndarray  # (n,)
    C: np.ndarray  # (m, n)
    l: np.ndarray  # (m,)
    u: np.ndarray  # (m,)
    l_box: np.ndarray  # (n,)
    u_box: np.ndarray  # (n,)

    @property
    def n(self) -> int:
        return self.H.shape[0]

    @property
    def m(self) -> int:
        return self.C.shape[0]

    def validate(self) -> None:
        """Raise SolverError naming the first array with a wrong shape or a NaN."""
        n, m = self.n, self.m
        expected = {"H": (n, n), "g": (n,), "C": (m, n), "l": (m,), "u": (m,), "l_box": (n,), "u_box": (n,)}
        for name, shape in expected.items():
            value = getattr(self, name)
            if value.shape != shape:
                raise SolverError(f"QP array {name} has shape {value.shape}, expected {shape}")
            if np.isnan(value).any():
                raise SolverError(f"QP array {name} holds NaN at {np.argwhere(np.isnan(value))[:3].tolist()}")
        if not (np.isfinite(self.H).all() and np.isfinite(self.g).all() and np.isfinite(self.C).all()):
            raise SolverError("QP arrays H, g and C must be finite")

    def is_finite(self) -> bool:
        """No NaN anywhere and no infinity outside the bounds (where it means "no bound")."""
        return (
            all_finite(self.H) and all_finite(self.g) and all_finite(self.C)
            and not (any_nan(self.l) or any_nan(self.u) or any_nan(self.l_box) or any_nan(self.u_box))
        )

    def max_violation(self, z: np.ndarray) -> float:
        """Largest amount by which z breaks a constraint or a bound (0 when feasible, inf when z is not finite)."""
        return float(qp_max_violation(self.C, self.l, self.u, self.l_box, self.u_box, np.asarray(z, dtype=float)))


class QPSolution(NamedTuple):
    """A solve's outcome: the point z, whether it counts as solved, the solver's status and its cost."""

    z: np.ndarray
    found: bool  # solved to tolerance and checked feasible
    status: str  # the solver's own exit word ("DAQP_OPTIMAL", "PROXQP_SOLVED", ...); "" when it was not called
    iterations: int
    solve_time_ms: float
    max_violation: float
    # Of solve_time_ms, the time inside the solver library's own calls (set-up or update, and solve): what no code
    # of ours around them can take off (docs/BENCHMARKS.md, "Against the nonlinear reference").
    library_time_ms: float = 0.0
    # The solve stopped at its budget (time or iterations) without an answer: the step applies a safe command
    # (FasmController.step), not the braking of an infeasible QP.
    over_budget: bool = False
    # Why the problem's numbers were refused before any solve ("": they were not): a failed step, not a crash.
    invalid_input: str = ""


class QPSolver(Protocol):
    """What the controller needs of a backend: one problem size, `solve`, whether the next solve starts warm, and
    the time a solve may take [ms] (None: none)."""

    n: int
    m: int
    time_budget_ms: float | None

    @property
    def starts_warm(self) -> bool:
        """The next solve starts from the previous one."""
        ...

    def solve(self, qp: DenseQP) -> QPSolution:
        """The minimiser of `qp` (found) or the reason there is none."""
        ...


def make_solver(backend: str, n: int, m: int, settings: SolverSettings | None = None,
                time_budget_ms: float | None = None) -> QPSolver:
    """The backend of MPCConfig.qp_solver for problems of n variables and m rows; DAQP stops a solve at
    `time_budget_ms` (ProxQP has no time limit of its own: its iteration caps bound it)."""
    if backend == "daqp":
        return DaqpSolver(n, m, settings, time_budget_ms)
    if backend == "proxqp":
        return ProxQPSolver(n, m, settings)
    raise SolverError(f"QP solver {backend!r} is unknown; choose one of {', '.join(QP_SOLVERS)}")


# DAQP's exit flags (its documentation's "exitflag" table); 1 and 2 are solutions.
DAQP_EXIT = {1: "OPTIMAL", 2: "SOFT_OPTIMAL", -1: "INFEASIBLE", -2: "CYCLING", -3: "UNBOUNDED", -4: "ITERLIMIT",
             -5: "NONCONVEX", -6: "OVERDETERMINED_INITIAL", -7: "TIME_LIMIT"}
DAQP_OVER_BUDGET = (-4, -7)


class DaqpSolver:
    """One DAQP workspace of fixed size (daqp.Model): set up at the first solve, updated at every later one, which
    starts from the previous solve's working set (its active rows) -- a warm start that costs nothing. After a failed
    solve the next one starts from an empty working set. The bounds are DAQP's simple bounds, the rows its general
    constraints; a side at +-inf binds nothing."""

    def __init__(self, n: int, m: int, settings: SolverSettings | None = None,
                 time_budget_ms: float | None = None) -> None:
        import daqp

        self._daqp = daqp
        self.settings = SolverSettings() if settings is None else settings
        self.n, self.m = n, m
        self.time_budget_ms = time_budget_ms
        self._model = self._new_model()
        self._model_budget_ms = time_budget_ms
        self._initialised = False
        self._upper, self._lower = np.empty(n + m), np.empty(n + m)
        self._cold_sense = np.zeros(n + m, dtype=np.int32)

    @property
    def starts_warm(self) -> bool:
        """The next solve starts from the previous solve's working set."""
        return self._initialised

    def solve(self, qp: DenseQP) -> QPSolution:
        t0 = time.perf_counter()
        invalid = _invalid(qp, self.n, self.m, t0)
        if invalid is not None:
            return invalid
        n = self.n
        self._upper[:n], self._upper[n:] = qp.u_box, qp.u
        self._lower[:n], self._lower[n:] = qp.l_box, qp.l
        if self.time_budget_ms != self._model_budget_ms:  # the caller moved the budget (what a step has left)
            self._model.settings = {"time_limit": 0.0 if self.time_budget_ms is None else 1e-3 * self.time_budget_ms}
            self._model_budget_ms = self.time_budget_ms
        t_library = time.perf_counter()
        if not self._initialised:
            flag = self._model.setup(qp.H, qp.g, qp.C, self._upper, self._lower, self._cold_sense)
            flag = flag[0] if isinstance(flag, tuple) else flag
            if flag < 0:  # the problem itself was refused (H not positive definite)
                self._model = self._new_model()
                return QPSolution(np.zeros(n), False, f"DAQP_SETUP_{flag}", 0, _ms(t0), float("inf"))
            self._initialised = True
        else:
            self._model.update(H=qp.H, f=qp.g, A=qp.C, bupper=self._upper, blower=self._lower)
        x, _, exitflag, info = self._model.solve()
        library_time_ms = _ms(t_library)
        flag = int(exitflag)
        z = np.array(x, dtype=float) if x is not None else np.full(n, np.nan)
        violation = qp.max_violation(z)
        found = flag in (1, 2) and violation <= self.settings.feasibility_tol
        if not found:
            # A failed solve's working set must not seed the next one.
            self._initialised = False
            self._model = self._new_model()
            self._model_budget_ms = self.time_budget_ms
        return QPSolution(z, found, f"DAQP_{DAQP_EXIT.get(flag, flag)}", int(info.get("iterations", 0)), _ms(t0),
                          violation, library_time_ms, flag in DAQP_OVER_BUDGET)

    def _new_model(self):
        """A DAQP workspace with the iteration cap and the time budget (0: none, DAQP's convention)."""
        model = self._daqp.Model()
        budget_s = 0.0 if self.time_budget_ms is None else 1e-3 * self.time_budget_ms
        model.settings = {"iter_limit": self.settings.daqp_iter_limit, "primal_tol": self.settings.daqp_primal_tol,
                          "time_limit": budget_s}
        return model


def _ms(t0: float) -> float:
    return 1e3 * (time.perf_counter() - t0)


def _invalid(qp: DenseQP, n: int, m: int, t0: float) -> QPSolution | None:
    """None for a problem of the solver's size with finite numbers; a failed solution for bad numbers (a NaN state
    or estimate is a failed step, not a crash: the caller brakes); SolverError for the wrong size."""
    if (qp.n, qp.m) != (n, m):
        raise SolverError(f"QP of size n={qp.n}, m={qp.m} given to a solver built for n={n}, m={m}")
    shapes = tuple(a.shape for a in qp)
    if shapes != ((n, n), (n,), (m, n), (m,), (m,), (n,), (n,)):
        raise SolverError(f"QP arrays do not fit the solver built for n={n}, m={m}: H, g, C, l, u, l_box and u_box "
                          f"have shapes {shapes}")
    if qp.is_finite():
        return None
    try:
        qp.validate()
        reason = "non-finite bounds"
    except SolverError as e:
        reason = str(e)
    return QPSolution(np.zeros(n), False, "", 0, _ms(t0), float("inf"), invalid_input=reason)


class ProxQPSolver:
    """One dense ProxQP problem of fixed size, started from the previous solution at every solve: warm, or with the
    proximal parameters reset after a hard solve (SolverSettings.reset_after_inner_iterations)."""

    def __init__(self, n: int, m: int, settings: SolverSettings | None = None) -> None:
        from proxsuite import proxqp

        self._proxqp = proxqp
        self.settings = SolverSettings() if settings is None else settings
        self.n, self.m = n, m
        self.time_budget_ms: float | None = None  # ProxQP has no time limit: its iteration caps bound a solve
        self._qp = self._new_qp()
        self._initialised = False
        self._H_scaled, self._g_scaled = np.empty((n, n)), np.empty(n)  # the objective ProxQP sees, written per solve
        self._l_kept, self._u_kept = np.empty(m), np.empty(m)  # the row bounds ProxQP sees, written per solve

    @property
    def starts_warm(self) -> bool:
        """The next solve starts from the previous solution (False at first and after a failed solve: a cold start
        that also computes the problem's scaling afresh)."""
        return self._initialised

    def solve(self, qp: DenseQP) -> QPSolution:
        if (qp.n, qp.m) != (self.n, self.m):
            raise SolverError(f"QP of size n={qp.n}, m={qp.m} given to a solver built for n={self.n}, m={self.m}")
        t0 = time.perf_counter()
        if not qp.is_finite():
            # Bad numbers (a NaN state or estimate) are a failed step, not a crash: the caller brakes.
            try:
                qp.validate()
                reason = "non-finite bounds"
            except SolverError as e:
                reason = str(e)
            return QPSolution(np.zeros(self.n), False, "", 0, 1e3 * (time.perf_counter() - t0), float("inf"),
                              invalid_input=reason)
        try:
            # Before the compiled calls below write into our arrays: numba checks no index and would broadcast nothing.
            shapes = tuple(a.shape for a in qp)
            n, m = self.n, self.m
            if shapes != ((n, n), (n,), (m, n), (m,), (m,), (n,), (n,)):
                raise InputError(f"H, g, C, l, u, l_box and u_box have shapes {shapes}")
            H, g, l, u = qp.H, qp.g, qp.l, qp.u
            if self.settings.normalise_objective and normalised_objective(qp.H, qp.g, self._H_scaled, self._g_scaled):
                H, g = self._H_scaled, self._g_scaled
            if self.settings.drop_rows_implied_by_the_box:
                rows_left_to_the_box(qp.C, l, u, qp.l_box, qp.u_box, self._l_kept, self._u_kept)
                l, u = self._l_kept, self._u_kept
            t_proxqp = time.perf_counter()
            if not self._initialised:
                self._qp.init(H=H, g=g, A=None, b=None, C=qp.C, l=l, u=u, l_box=qp.l_box, u_box=qp.u_box)
                self._initialised = True
            else:
                # The scaling found at the first solve is kept: recomputing it costs more than the solve itself.
                self._qp.update(H=H, g=g, C=qp.C, l=l, u=u, l_box=qp.l_box, u_box=qp.u_box,
                                update_preconditioner=False)
        except ValueError as e:  # ours or proxsuite's message for arrays of the wrong size
            raise SolverError(f"QP arrays do not fit the solver built for n={self.n}, m={self.m}: {e}") from e
        self._qp.solve()
        library_time_ms = 1e3 * (time.perf_counter() - t_proxqp)
        results = self._qp.results
        guess = self._proxqp.InitialGuess
        hard = results.info.iter > self.settings.reset_after_inner_iterations
        self._qp.settings.initial_guess = guess.COLD_START_WITH_PREVIOUS_RESULT if hard else guess.WARM_START_WITH_PREVIOUS_RESULT
        z = np.array(results.x, dtype=float)
        status = results.info.status
        solve_time_ms = 1e3 * (time.perf_counter() - t0)
        violation = qp.max_violation(z)  # inf when z is not finite
        found = status == self._proxqp.QPSolverOutput.PROXQP_SOLVED and violation <= self.settings.feasibility_tol
        if not found:
            # A failed solve must not seed the next one.
            self._initialised = False
            self._qp = self._new_qp()
        return QPSolution(z, found, _status_name(status), int(results.info.iter), solve_time_ms, violation, library_time_ms)

    def _new_qp(self):
        """A ProxQP object with explicit tolerances and an iteration cap (the defaults are loose and unbounded)."""
        qp = self._proxqp.dense.QP(self.n, 0, self.m, True)
        s = qp.settings
        s.eps_abs = self.settings.eps_abs
        s.eps_rel = self.settings.eps_rel
        s.max_iter = self.settings.max_iter
        s.max_iter_in = self.settings.max_iter_in
        s.verbose = False
        s.check_duality_gap = self.settings.check_duality_gap
        s.eps_duality_gap_abs = self.settings.eps_abs
        s.eps_duality_gap_rel = 0.0
        s.initial_guess = self._proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        s.default_mu_in = self.settings.reset_mu_in  # what COLD_START_WITH_PREVIOUS_RESULT resets mu_in to
        return qp


@functools.lru_cache(maxsize=None)
def _status_name(status) -> str:
    """"PROXQP_SOLVED" for QPSolverOutput.PROXQP_SOLVED (cached: str() of a nanobind enum takes microseconds)."""
    return str(status).rsplit(".", 1)[-1]
