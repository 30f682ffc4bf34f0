"""The QP corpus: recording changes no command, every step's own QP is kept, the file round-trips, and a recorded QP
solved again by ProxQP from its recorded warm start gives the recorded solution."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fasm.controller.mpc import FasmController
from fasm.controller.qp import DenseQP, QPSolution
from fasm.evaluation.experiment import simulate
from fasm.evaluation.qp_corpus import (DEFAULT_RUNS, NOT_TRIED, Corpus, HardSelection, RecordingController, SolveRecord,
                                       StepRecord, WarmStart, hard_steps, read_corpus, record_scenario, write_corpus,
                                       write_corpus_folder)
from fasm.evaluation.qp_solvers import SOLVED, ProxQPAdapter
from fasm.evaluation.solver_comparison import objective, start_of
from sweep_helpers import load_case
from fasm.provenance import config_hash
from fasm.robot import ur5
from fasm.scenario import scenario_to_toml
from fasm.status import StepStatus

CORPUS = Path(__file__).parent / "corpus" / "hard.npz"


@pytest.fixture(scope="module")
def recorded():
    """The first 0.8 s of tests/cases/joint-box-corner-2.toml (three obstacles, N = 5, the safety options): its steps
    15 to 19 have no QP solution, so the least-violation fallback runs. Plain and recorded."""
    scenario = load_case("joint-box-corner-2")
    scenario = scenario.replace(task=scenario.task.cut(0.8))
    robot = ur5()
    corpus = Corpus([{"name": "528", "settings": {}}], [], [])
    trace = simulate(scenario, robot,
                     controller_factory=lambda c, r: RecordingController(FasmController(c, r), 0, corpus))
    return simulate(scenario, robot), trace, corpus


def test_recording_changes_no_command(recorded):
    plain, trace, _ = recorded
    np.testing.assert_array_equal(plain.u_rad_s, trace.u_rad_s)
    assert list(plain.qp_status) == list(trace.qp_status) and list(plain.status) == list(trace.status)


def test_every_step_keeps_its_own_qp_and_its_time_split(recorded):
    _, trace, corpus = recorded
    assert len(corpus.steps) == len(trace.t_s) == 20
    mains = [r for r in corpus.solves if r.role == "main"]
    waiting = [s.step for s in corpus.steps if s.status == StepStatus.WAITING_FOR_OBSTACLES.value]
    assert waiting == [0]  # the start hold: the first estimates come with the first measurements
    assert [r.step for r in mains] == list(range(1, 20))  # the step's own QP, every step
    assert any(r.role == "fallback" for r in corpus.solves) and any(s.fallback_used for s in corpus.steps)
    assert any(s.status == StepStatus.LEAST_VIOLATION.value for s in corpus.steps)
    for s in corpus.steps:
        assert s.main_solve_ms + s.fallback_solve_ms == pytest.approx(s.solve_ms, rel=1e-9, abs=1e-9)
        assert s.kinematics_ms > 0 and s.assembly_ms > 0
        assert s.kinematics_ms + s.assembly_ms + s.solve_ms <= s.step_ms
    for r in corpus.solves:
        if r.solution.status != NOT_TRIED:
            assert r.qp.max_violation(r.solution.z) == pytest.approx(r.solution.max_violation, abs=1e-12)


def test_the_corpus_file_round_trips(recorded, tmp_path):
    _, _, corpus = recorded
    again = read_corpus(write_corpus(tmp_path / "c.npz", corpus))
    assert again.steps == corpus.steps and again.runs == corpus.runs
    assert len(again.solves) == len(corpus.solves)
    for a, b in zip(again.solves, corpus.solves):
        assert (a.run, a.step, a.role, a.guess) == (b.run, b.step, b.role, b.guess)
        for x, y in zip((*a.qp, *a.warm[:3], a.solution.z), (*b.qp, *b.warm[:3], b.solution.z)):
            np.testing.assert_array_equal(x, y)
        assert a.solution._replace(z=None) == b.solution._replace(z=None)
        assert a.warm.mu_in == b.warm.mu_in or np.isnan(a.warm.mu_in) and np.isnan(b.warm.mu_in)


def test_the_hard_steps_are_the_slowest_the_longest_and_the_infeasible():
    def step(k, ms, iterations, found=True):
        return StepRecord(0, k, "S", found, not found, False, iterations, 3, 0.1, 0.2, ms, 0.0, 1, 0, ms, ms + 1)

    steps = [step(k, 1.0, 5) for k in range(10)] + [step(10, 50.0, 9), step(11, 2.0, 300), step(12, 1.0, 5, False)]
    untried = QPSolution(np.zeros(1), False, NOT_TRIED, 0, 0.0, np.inf)
    qp = DenseQP(np.eye(1), np.zeros(1), np.zeros((0, 1)), np.zeros(0), np.zeros(0), -np.ones(1), np.ones(1))
    warm = WarmStart(*[np.zeros(1)] * 3, np.nan)
    corpus = Corpus([{"name": "r"}], [SolveRecord(0, 12, "main", qp, "cold", warm, untried)], steps)
    kept = hard_steps(corpus, HardSelection(slowest=1, most_iterations=1, infeasible=1, ordinary=2))
    assert kept.runs[0]["kept_steps"] == {"0": ["ordinary"], "9": ["ordinary"], "10": ["slowest"],
                                          "11": ["most-iterations"], "12": ["infeasible"]}


def test_the_checked_in_corpus_holds_the_hard_steps():
    assert CORPUS.stat().st_size < 2_000_000
    corpus = read_corpus(CORPUS)
    assert [r["name"] for r in corpus.runs] == [str(r) for r in DEFAULT_RUNS]
    reasons = {why for r in corpus.runs for whys in r["kept_steps"].values() for why in whys}
    assert reasons == {"slowest", "most-iterations", "infeasible", "ordinary"}
    assert sum(len(r["kept_steps"]) for r in corpus.runs) == len(corpus.steps)
    assert {(s.run, s.step) for s in corpus.steps} == {(r.run, r.step) for r in corpus.solves}
    assert any(r.solution.status == NOT_TRIED for r in corpus.solves)


def test_a_recorded_qp_solved_again_from_its_warm_start_gives_the_recorded_solution():
    """Within what two solves at eps_abs 1e-5 can differ: ProxQP's scaling is computed afresh (the controller keeps
    the first step's), so the iterates differ; both points meet the rows to the feasibility tolerance and their
    objectives agree to 1e-3 (their own distance to the reference's reaches 7e-4 in the least-violation QP, whose
    slacks cost 1e6). The step's own QP, well conditioned, gives the same point to 1e-2 (rad/s); the
    least-violation QP is nearly flat along its other variables (weight 1e-3), which may move further."""
    corpus = read_corpus(CORPUS)
    solved = [r for r in corpus.solves if r.solution.found][::3]
    assert len(solved) >= 40
    for r in solved:
        settings = corpus.settings(r)
        out = ProxQPAdapter("proxqp-fasm", settings).solve(r.qp, start_of(r, settings))
        where = (r.run, r.step, r.role)
        assert out.verdict == SOLVED, (where, out.status)
        assert r.qp.max_violation(out.x) <= settings.feasibility_tol, where
        f, f_recorded = objective(r.qp, out.x), objective(r.qp, r.solution.z)
        assert abs(f - f_recorded) <= 1e-3 * max(1.0, abs(f_recorded)), where
        if r.role == "main":
            assert np.max(np.abs(out.x - r.solution.z)) <= 1e-2, where


def test_the_corpus_summary_names_its_provenance_and_each_runs_scenario(tmp_path):
    import json

    scenario = load_case("joint-box-corner-2")
    scenario = scenario.replace(task=scenario.task.cut(0.2))
    corpus = Corpus([], [], [])
    record_scenario(scenario, "short", corpus)
    assert corpus.runs[0]["scenario_sha256"] == config_hash(scenario_to_toml(scenario))
    write_corpus_folder(tmp_path, corpus, HardSelection(1, 1, 1, 1))
    summary = json.loads((tmp_path / "summary.json").read_text())
    block = summary["provenance"]
    assert set(block) == {"fasm_version", "git_commit", "config_sha256", "machine"} and block["config_sha256"]
    write_corpus_folder(tmp_path / "other", corpus, HardSelection(2, 2, 2, 2))
    other = json.loads((tmp_path / "other" / "summary.json").read_text())["provenance"]
    assert other["config_sha256"] != block["config_sha256"]  # the selection is part of the configuration
    assert read_corpus(tmp_path / "hard.npz").runs[0]["scenario_sha256"] == corpus.runs[0]["scenario_sha256"]
