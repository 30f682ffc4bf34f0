"""The solvers' adapters on known QPs, and the comparison's reference and agreement on constructed cases."""

from __future__ import annotations

import numpy as np
import pytest

from fasm.controller.qp import DenseQP
from fasm.evaluation.qp_solvers import FAILED, INFEASIBLE, SOLVED, Outcome, Start, default_adapters
from fasm.evaluation.solver_comparison import (Agreement, Trial, agreement, least_violation, objective,
                                               reference_solution, summarise_trials)

BOX = (np.full(3, -10.0), np.full(3, 10.0))
TARGET = np.array([2.0, 1.0, 0.5])
# minimise 1/2 |z - TARGET|^2 s.t. z0 + z1 <= 1, z2 <= 0.25 (a bound), one row without a bound:
# the minimiser (1, 0, 0.25), the duals 1 on the first row and 0.25 on z2's upper bound.
KNOWN = DenseQP(np.eye(3), -TARGET, np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), np.array([-np.inf, -np.inf]),
                np.array([1.0, np.inf]), BOX[0], np.array([10.0, 10.0, 0.25]))
MINIMISER = np.array([1.0, 0.0, 0.25])
DUALS = Start(MINIMISER, np.array([1.0, 0.0]), np.array([0.0, 0.0, 0.25]), 1e-3)
# z0 + z1 <= 1 and z0 + z1 >= 2: no point meets both; the least violation is 0.5.
INFEASIBLE_QP = DenseQP(np.eye(3), -TARGET, np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0]]),
                        np.array([-np.inf, 2.0]), np.array([1.0, np.inf]), *BOX)
ADAPTERS = {a.name: a for a in default_adapters()}
# ProxQP does not detect these infeasible QPs: it runs to its iteration cap (docs/BENCHMARKS.md, "Several
# obstacles"); DAQP, PIQP and OSQP say so.
DETECTS_INFEASIBLE = {"proxqp-fasm": False, "proxqp-default": False, "daqp": True, "daqp-tight": True, "piqp": True,
                      "osqp": True}


@pytest.mark.parametrize("name", ADAPTERS)
@pytest.mark.parametrize("start", [None, DUALS], ids=["cold", "warm"])
def test_each_adapter_solves_a_known_qp_to_its_minimiser(name, start):
    out = ADAPTERS[name].solve(KNOWN, start)
    assert out.verdict == SOLVED, out.status
    assert np.max(np.abs(out.x - MINIMISER)) < 1e-4
    assert out.setup_ms >= 0 and out.solve_ms > 0 and out.iterations >= 0


@pytest.mark.parametrize("name", ADAPTERS)
def test_each_adapter_reports_an_infeasible_qp(name):
    adapter = ADAPTERS[name]
    if name == "proxqp-default":  # its default caps let it spin for seconds on an infeasible QP
        adapter = type(adapter)(name, overrides={"max_iter": 30, "max_iter_in": 30})
    out = adapter.solve(INFEASIBLE_QP)
    assert out.verdict == (INFEASIBLE if DETECTS_INFEASIBLE[name] else FAILED), out.status


def test_the_warm_start_at_the_minimiser_takes_proxqp_no_further():
    out = ADAPTERS["proxqp-default"].solve(KNOWN, DUALS)
    assert out.verdict == SOLVED and out.iterations == 0


def test_the_least_violation_and_the_reference():
    assert least_violation(INFEASIBLE_QP) == pytest.approx(0.5, abs=1e-7)
    assert least_violation(KNOWN) < 1e-9
    ref = reference_solution(KNOWN)
    assert ref.feasible and np.max(np.abs(ref.x - MINIMISER)) < 1e-8
    assert ref.objective == pytest.approx(objective(KNOWN, MINIMISER), abs=1e-8) and ref.uncertainty < 1e-6
    bad = reference_solution(INFEASIBLE_QP)
    assert not bad.feasible and bad.least_violation == pytest.approx(0.5, abs=1e-7) and np.isnan(bad.x).all()


def test_the_agreement_metric_on_a_constructed_case():
    ref = reference_solution(KNOWN)
    x = MINIMISER + np.array([0.1, 0.0, -0.05])  # breaks the first row by 0.1, inside z2's bound
    f_ref = 0.5 * (1.0 + 0.0 + 0.0625) - (2.0 + 0.0 + 0.125)  # -1.59375
    f_x = 0.5 * (1.21 + 0.0 + 0.04) - (2.2 + 0.0 + 0.1)  # -1.675
    got = agreement(KNOWN, x, ref)
    assert got.objective_gap == pytest.approx((f_x - f_ref) / abs(f_ref), rel=1e-7)  # the reference to 1e-9
    assert got.max_violation == pytest.approx(0.1, abs=1e-12)
    assert got.distance == pytest.approx(0.1, abs=1e-8)  # the reference to its tolerance
    exact = agreement(KNOWN, MINIMISER, ref)
    assert abs(exact.objective_gap) < 1e-8 and exact.max_violation == 0.0
    nothing = agreement(INFEASIBLE_QP, x, reference_solution(INFEASIBLE_QP))
    assert np.isnan(nothing.objective_gap) and nothing.max_violation == pytest.approx(0.9)


def test_the_summary_counts_agreement_and_infeasibility():
    ref_ok, ref_bad = reference_solution(KNOWN), reference_solution(INFEASIBLE_QP)
    solved = Outcome(MINIMISER, "S", SOLVED, 3, 0.1, 0.2)
    off = Outcome(MINIMISER + 0.1, "S", SOLVED, 5, 0.1, 0.4)
    trials = [Trial(solved, 0.1, 0.2, agreement(KNOWN, solved.x, ref_ok)),
              Trial(off, 0.1, 0.4, agreement(KNOWN, off.x, ref_ok)),
              Trial(Outcome(MINIMISER, "I", INFEASIBLE, 2, 0.0, 0.1), 0.0, 0.1, Agreement(np.nan, 1.0, np.nan)),
              Trial(solved, 0.1, 0.2, agreement(INFEASIBLE_QP, solved.x, ref_bad))]
    s = summarise_trials([ref_ok, ref_ok, ref_bad, ref_bad], trials)
    assert (s["feasible"], s["solved"], s["agree"]) == (2, 2, 1)
    assert (s["infeasible"], s["found_infeasible"], s["claimed_solved_when_infeasible"]) == (2, 1, 1)
    assert s["time_ms"]["max"] == pytest.approx(0.5) and s["iterations"]["median"] == pytest.approx(3.0)


def test_bench_solvers_writes_the_table_of_a_corpus(tmp_path, capsys):
    import json
    from pathlib import Path

    from fasm.cli.qp_corpus import main
    from fasm.evaluation.qp_corpus import Corpus, read_corpus, write_corpus

    corpus = read_corpus(Path(__file__).parent / "corpus" / "hard.npz")
    infeasible = next(r for r in corpus.solves if r.solution.status == "NOT_TRIED")
    small = write_corpus(tmp_path / "small.npz", Corpus(corpus.runs, [corpus.solves[0], infeasible], []))
    assert main(["bench-solvers", str(small), "--solver", "daqp", "--runs", "1", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "solvers.json").read_text())
    daqp = result["solvers"]["daqp"]
    assert (result["qps"], result["feasible"], daqp["found_infeasible"], daqp["agree"]) == (2, 1, 1, 1)
    assert "| daqp |" in capsys.readouterr().out
    assert main(["bench-solvers", str(small), "--solver", "gurobi"]) == 2
    assert "--solver gurobi: unknown; choose from proxqp-fasm" in capsys.readouterr().err
