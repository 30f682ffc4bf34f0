"""Solvers compared on the QP corpus (`qp_corpus`): each solver's time (median, p99, max [ms]), its iterations, and
how far its answer is from a high-accuracy reference (objective, constraint violation, and whether it finds the
infeasible QPs infeasible).

The reference of a QP is PIQP (an interior-point method) at a tolerance of 1e-10, cold; DAQP (an active-set
method) at a primal tolerance of 1e-9 is solved beside it, and their difference in the objective is reported as the
reference's own uncertainty. ProxQP at such a tolerance took up to a minute on some corpus QPs. Whether a QP is
feasible is decided apart, by its least violation: the smallest, over the box, of the largest amount by which a row
is broken (`least_violation`, an LP in (z, t) solved by PIQP and by DAQP); above INFEASIBLE_ABOVE the QP counts
as infeasible.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from fasm.controller.qp import DenseQP
from fasm.controller_config import SolverSettings
from fasm.evaluation.qp_corpus import Corpus, SolveRecord, objective_scale, read_corpus
from fasm.evaluation.qp_solvers import (INFEASIBLE, SOLVED, DaqpAdapter, Outcome, PiqpAdapter, QPAdapter, Start,
                                        default_adapters)
from fasm.statistics import median_p99_max

INFEASIBLE_ABOVE = 1e-6  # [the rows' units: m, rad] a least violation above this makes a QP infeasible
REFERENCE_SETTINGS = {"eps_abs": 1e-10, "eps_rel": 0.0, "max_iter": 500}  # PIQP's, for the reference
# DAQP's default primal tolerance, 1e-6, lets a row be broken by that much, which moved corpus minimisers by up to
# 1.4e-3 (a relative 2e-6 in the objective); at 1e-9 it meets PIQP's to 1e-8.
DAQP_REFERENCE_SETTINGS = {"primal_tol": 1e-9}
AGREE_OBJECTIVE = 1e-4  # a solution agrees with the reference within this relative objective difference ...
AGREE_VIOLATION = SolverSettings().feasibility_tol  # ... and this violation (the controller's acceptance test)


def objective(qp: DenseQP, x: np.ndarray) -> float:
    """1/2 x^T H x + g^T x."""
    return float(0.5 * x @ qp.H @ x + qp.g @ x)


def least_violation(qp: DenseQP) -> float:
    """The least violation: the smallest, over l_box <= z <= u_box, of max_r max(l_r - C_r z, C_r z - u_r, 0), as
    the LP in (z, t): minimise t s.t. C z - t <= u, C z + t >= l (the bounded sides), t >= 0. (Minimising t^2
    instead, the solvers stopped at t ~ 1e-5, where t^2 is below their tolerance.)"""
    n, m = qp.n, qp.m
    upper, lower = np.flatnonzero(np.isfinite(qp.u)), np.flatnonzero(np.isfinite(qp.l))
    if m == 0 or upper.size + lower.size == 0:
        return 0.0
    C = np.zeros((upper.size + lower.size, n + 1))
    C[:upper.size, :n], C[:upper.size, n] = qp.C[upper], -1.0
    C[upper.size:, :n], C[upper.size:, n] = qp.C[lower], 1.0
    lo = np.concatenate([np.full(upper.size, -np.inf), qp.l[lower]])
    hi = np.concatenate([qp.u[upper], np.full(lower.size, np.inf)])
    g = np.zeros(n + 1)
    g[n] = 1.0
    phase_one = DenseQP(np.zeros((n + 1, n + 1)), g, C, lo, hi, np.append(qp.l_box, 0.0), np.append(qp.u_box, np.inf))
    # Any point of the box bounds the least violation from above: of the points PIQP and DAQP (which regularises the
    # zero Hessian itself) find, the better one, measured rather than the solvers' t.
    found = [PiqpAdapter("least-violation", settings=REFERENCE_SETTINGS).solve(phase_one).x[:n],
             DaqpAdapter("least-violation", settings=DAQP_REFERENCE_SETTINGS).solve(phase_one).x[:n]]
    return min(float(qp.max_violation(np.clip(x, qp.l_box, qp.u_box))) for x in found)


class Reference(NamedTuple):
    """A QP's reference: feasible or not (by its least violation), the minimiser (NaN when infeasible), its
    objective, and the two high-accuracy solvers' relative difference in the objective (inf if one failed). Their
    minimisers can differ more: the least-violation QP's variables other than the slacks cost only 1e-3, and its
    minimiser is nearly flat along them."""

    feasible: bool
    least_violation: float
    x: np.ndarray
    objective: float
    uncertainty: float


def reference_solution(qp: DenseQP) -> Reference:
    """The QP's reference (module docstring)."""
    violation = least_violation(qp)
    nan = np.full(qp.n, np.nan)
    if violation > INFEASIBLE_ABOVE:
        return Reference(False, violation, nan, float("nan"), float("nan"))
    tight = PiqpAdapter("reference", settings=REFERENCE_SETTINGS).solve(qp)
    other = DaqpAdapter("reference-daqp", settings=DAQP_REFERENCE_SETTINGS).solve(qp)
    x = tight.x if tight.verdict == SOLVED else other.x if other.verdict == SOLVED else nan
    f = objective(qp, x) if np.isfinite(x).all() else float("nan")
    uncertainty = (abs(objective(qp, other.x) - f) / max(1.0, abs(f)) if SOLVED == tight.verdict == other.verdict
                   else float("inf"))
    return Reference(True, violation, x, f, uncertainty)


class Agreement(NamedTuple):
    """A solver's answer against the reference: the relative objective difference (f - f_ref) / max(1, |f_ref|)
    (NaN without both), its largest violation of the QP's rows and bounds, and its distance to the reference
    minimiser (inf-norm; NaN when there is none)."""

    objective_gap: float
    max_violation: float
    distance: float


def agreement(qp: DenseQP, x: np.ndarray, reference: Reference) -> Agreement:
    """How `x` compares with the reference of `qp`."""
    finite = bool(np.isfinite(x).all())
    violation = qp.max_violation(x) if finite else float("inf")
    if not (finite and reference.feasible and np.isfinite(reference.objective)):
        return Agreement(float("nan"), violation, float("nan"))
    gap = (objective(qp, x) - reference.objective) / max(1.0, abs(reference.objective))
    return Agreement(gap, violation, float(np.max(np.abs(x - reference.x))))


def start_of(record: SolveRecord, settings: SolverSettings) -> Start | None:
    """The warm start the controller's solver had, in the units of the QP as given (None: it started cold)."""
    if record.guess == "cold":
        return None
    scale = objective_scale(record.qp.H, settings)
    return Start(record.warm.x, record.warm.y * scale, record.warm.z_box * scale, record.warm.mu_in)


class Trial(NamedTuple):
    """One solver on one QP: the first solve's outcome, the fastest of the repeats' times [ms], the agreement."""

    outcome: Outcome
    setup_ms: float
    solve_ms: float
    agreement: Agreement


def run_trials(corpus: Corpus, adapters: Sequence[QPAdapter], repeat: int = 3,
               progress: Callable[[int, int], None] | None = None) -> tuple[list[Reference], dict[str, list[Trial]]]:
    """Every adapter on every solve of the corpus, from the warm start the controller had (`repeat` times; the
    fastest time kept, as the one least disturbed by the machine), and each QP's reference."""
    references: list[Reference] = []
    trials: dict[str, list[Trial]] = {a.name: [] for a in adapters}
    for i, record in enumerate(corpus.solves):
        if progress is not None:
            progress(i, len(corpus.solves))
        qp = record.qp
        ref = reference_solution(qp)
        references.append(ref)
        start = start_of(record, corpus.settings(record))
        for adapter in adapters:
            outcomes = [adapter.solve(qp, start) for _ in range(max(1, repeat))]
            best = min(outcomes, key=lambda o: o.total_ms)
            trials[adapter.name].append(Trial(outcomes[0], best.setup_ms, best.solve_ms,
                                              agreement(qp, outcomes[0].x, ref)))
    return references, trials


def summarise_trials(references: Sequence[Reference], trials: Sequence[Trial]) -> dict[str, Any]:
    """One solver's figures over the corpus: time [ms] (set-up + solve, and the solve alone) and iterations as
    median, p99, max; on the feasible QPs how many it solved, how many agree with the reference (objective within
    AGREE_OBJECTIVE, violation within AGREE_VIOLATION), the objective gap's and the violation's worst; on the
    infeasible QPs how many it reported infeasible, how many it claimed solved."""
    feasible = [t for r, t in zip(references, trials) if r.feasible]
    infeasible = [t for r, t in zip(references, trials) if not r.feasible]
    solved = [t for t in feasible if t.outcome.verdict == SOLVED]
    agree = [t for t in solved if abs(t.agreement.objective_gap) <= AGREE_OBJECTIVE
             and t.agreement.max_violation <= AGREE_VIOLATION]
    gaps = [abs(t.agreement.objective_gap) for t in solved if np.isfinite(t.agreement.objective_gap)]
    out: dict[str, Any] = {
        "qps": len(trials),
        "time_ms": median_p99_max([t.setup_ms + t.solve_ms for t in trials], 4),
        "solve_ms": median_p99_max([t.solve_ms for t in trials], 4),
        "iterations": median_p99_max([t.outcome.iterations for t in trials], 1),
        "feasible": len(feasible), "solved": len(solved), "agree": len(agree),
        "objective_gap_max": max(gaps) if gaps else None,
        "violation_max": max((t.agreement.max_violation for t in solved), default=None),
        "infeasible": len(infeasible),
        "found_infeasible": sum(t.outcome.verdict == INFEASIBLE for t in infeasible),
        "claimed_solved_when_infeasible": sum(t.outcome.verdict == SOLVED for t in infeasible),
    }
    if feasible:
        out["time_ms_feasible"] = median_p99_max([t.setup_ms + t.solve_ms for t in feasible], 4)
    if infeasible:
        out["time_ms_infeasible"] = median_p99_max([t.setup_ms + t.solve_ms for t in infeasible], 4)
    return out


def compare_solvers(corpus_path: Path, adapters: Sequence[QPAdapter] | None = None, repeat: int = 3,
                    progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """The comparison of `adapters` (default: `qp_solvers.default_adapters`) on the corpus file: per solver
    `summarise_trials`, the time by the QPs' size (n x m), and the corpus's counts and the reference's
    uncertainty."""
    corpus = read_corpus(corpus_path)
    adapters = list(adapters) if adapters is not None else default_adapters()
    references, trials = run_trials(corpus, adapters, repeat, progress)
    uncertainty = [r.uncertainty for r in references if r.feasible]
    sizes = sorted({(r.qp.n, r.qp.m) for r in corpus.solves})
    by_size = {f"{n}x{m}": {name: median_p99_max([tr.setup_ms + tr.solve_ms for tr, r in zip(t, corpus.solves)
                                                  if (r.qp.n, r.qp.m) == (n, m)], 4) for name, t in trials.items()}
               for n, m in sizes}
    return {
        "corpus": str(corpus_path),
        "qps": len(corpus.solves),
        "feasible": sum(r.feasible for r in references),
        "reference_uncertainty_max": max(uncertainty, default=None),
        "repeat": repeat,
        "warm_start": {a.name: a.warm_start for a in adapters},
        "solvers": {name: summarise_trials(references, t) for name, t in trials.items()},
        "time_ms_by_size": by_size,  # "n x m": solver -> median, p99, max of set-up + solve [ms]
    }


def format_comparison(result: dict[str, Any]) -> str:
    """The comparison as a Markdown table, times in ms."""
    lines = [f"{result['qps']} QPs of {result['corpus']} ({result['feasible']} feasible), fastest of "
             f"{result['repeat']} runs each; reference uncertainty {result['reference_uncertainty_max']:.1e}", "",
             "| solver | time median / p99 / max [ms] | solve alone p99 [ms] | iterations median / max "
             "| solved (agree) of feasible | max objective gap | max violation | infeasible found (claimed solved) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, s in result["solvers"].items():
        t, it = s["time_ms"], s["iterations"]
        gap = "-" if s["objective_gap_max"] is None else f"{s['objective_gap_max']:.1e}"
        violation = "-" if s["violation_max"] is None else f"{s['violation_max']:.1e}"
        lines.append(f"| {name} | {t['median']:.3f} / {t['p99']:.3f} / {t['max']:.3f} | {s['solve_ms']['p99']:.3f} "
                     f"| {it['median']:g} / {it['max']:g} | {s['solved']} ({s['agree']}) of {s['feasible']} | {gap} "
                     f"| {violation} | {s['found_infeasible']} ({s['claimed_solved_when_infeasible']}) of "
                     f"{s['infeasible']} |")
    sizes = result.get("time_ms_by_size", {})
    if sizes:
        names = list(result["solvers"])
        lines += ["", "Time by QP size n x m, median / p99 / max [ms]:", "",
                  "| n x m | " + " | ".join(names) + " |", "| --- |" + " --- |" * len(names)]
        for size, per in sizes.items():
            cells = [f"{per[k]['median']:.3f} / {per[k]['p99']:.3f} / {per[k]['max']:.3f}" for k in names]
            lines.append(f"| {size} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
