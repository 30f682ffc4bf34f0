"""A corpus of the controller's QPs: every solve of closed-loop runs recorded (the problem, its warm start, the
settings, what the step did with it and where the step's time went), and the hard steps kept, so that solvers and
formulations are compared offline on exactly these problems (`fasm.evaluation.solver_comparison`).

Recording is by composition: `RecordingController` wraps a `FasmController`, puts a `RecordingSolver` in front of
its solver (and of its least-violation fallback's) and a `TimedRobot` in front of its kinematics; the controller's
code is not changed. One read goes past
a public interface, for want of a hook: the warm start ProxQPSolver will use (its ProxQP object's results and
initial guess). The checked-in corpus (tests/corpus/hard.npz) was recorded with ProxQP; its "fallback" QPs are the
least-violation QPs, with the two slack columns.

The corpus file (.npz, `write_corpus`) holds, for each solve, the DenseQP
    minimise 1/2 z^T H z + g^T z   subject to   l <= C z <= u,   l_box <= z <= u_box
as the controller gave it (ProxQPSolver's own normalisation and dropped rows are redone from the settings), the
warm start ProxQP had (its previous x, the duals y of the rows and z_box of the bounds in the units of the objective
ProxQP saw, and its penalty mu_in), the solution and its outcome; and for each step its time split.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from fasm.controller.mpc import ControlStep, FasmController, Reference
from fasm.controller.qp import DenseQP, ProxQPSolver, QPSolution
from fasm.controller_config import MPCConfig, SolverSettings
from fasm.errors import ConfigError
from fasm.evaluation.corpus_runs import DEFAULT_RUNS, SweepRun
from fasm.obstacle import ObstacleEstimate
from fasm.robot import Kinematics, RobotModel

FORMAT = 1
ROLES = ("main", "fallback")  # the step's own QP; the least-violation fallback's QP (two slack columns more)
# How ProxQP started a solve: a fresh object (no guess), the previous solution with its proximal parameters
# (WARM_START_WITH_PREVIOUS_RESULT), or the previous solution with mu_in reset (COLD_START_WITH_PREVIOUS_RESULT).
GUESSES = ("cold", "warm", "warm-reset")
QP_FIELDS = ("H", "g", "C", "l", "u", "l_box", "u_box")
# The per-solve arrays of different sizes, stored flat one after another: their lengths from (n, m).
RAGGED = {"H": lambda n, m: n * n, "g": lambda n, m: n, "C": lambda n, m: m * n, "l": lambda n, m: m,
          "u": lambda n, m: m, "l_box": lambda n, m: n, "u_box": lambda n, m: n, "x": lambda n, m: n,
          "warm_x": lambda n, m: n, "warm_y": lambda n, m: m, "warm_z_box": lambda n, m: n}
SOLVE_COLUMNS = ("run", "step", "role", "n", "m", "guess", "warm_mu_in", "found", "status", "iterations",
                 "solve_ms", "proxqp_ms", "max_violation")
STEP_COLUMNS = ("run", "step", "status", "found", "braking", "fallback_used", "iterations", "n_obstacles",
                "kinematics_ms", "assembly_ms", "main_solve_ms", "fallback_solve_ms", "main_solves", "fallback_solves",
                "solve_ms", "step_ms")


class WarmStart(NamedTuple):
    """ProxQP's starting point: x, the duals of the rows (m,) and of the bounds (n,), in the units of the objective
    ProxQP was given (divided by `objective_scale`, see `objective_scale`); NaN where the solve started cold."""

    x: np.ndarray
    y: np.ndarray
    z_box: np.ndarray
    mu_in: float


class SolveRecord(NamedTuple):
    """One solve: the problem as the controller gave it, how ProxQP started, and what it returned."""

    run: int  # index into Corpus.runs
    step: int
    role: str  # ROLES
    qp: DenseQP
    guess: str  # GUESSES
    warm: WarmStart
    solution: QPSolution


class StepRecord(NamedTuple):
    """One control step's outcome and where its time went [ms] (kinematics + assembly + solves ~ step)."""

    run: int
    step: int
    status: str  # StepStatus's value
    found: bool
    braking: bool
    fallback_used: bool  # the least-violation QP was solved in this step
    iterations: int
    n_obstacles: int
    kinematics_ms: float
    assembly_ms: float
    main_solve_ms: float
    fallback_solve_ms: float
    main_solves: int
    fallback_solves: int
    solve_ms: float  # the controller's own count (StepDiagnostics.solve_time_ms)
    step_ms: float  # StepDiagnostics.step_time_ms: the recording's copies are inside it (~0.1 ms), not in the solves


@dataclass
class Corpus:
    """Solves and steps of one or more runs; `runs[i]` describes run i (its name, its settings per role)."""

    runs: list[dict[str, Any]]
    solves: list[SolveRecord]
    steps: list[StepRecord]

    def settings(self, record: SolveRecord) -> SolverSettings:
        """The SolverSettings the solve ran with."""
        return SolverSettings(**self.runs[record.run]["settings"][record.role])


def objective_scale(H: np.ndarray, settings: SolverSettings) -> float:
    """What ProxQPSolver divides the objective by (its smallest diagonal entry when above 1, with
    normalise_objective; else 1): ProxQP's duals are the true ones divided by it."""
    d = float(np.min(np.diag(H)))
    return d if settings.normalise_objective and d > 1.0 else 1.0


def _warm_start_of(solver: Any) -> tuple[str, WarmStart]:
    """How the solver will start its next solve. For ProxQP its starting point, read from the adapter's ProxQP object
    (private: ProxQPSolver has no public view of its warm start); DAQP starts from its previous working set, recorded
    as "warm" without a point (NaN)."""
    n, m = solver.n, solver.m
    if not solver.starts_warm or not isinstance(solver, ProxQPSolver):
        if solver.starts_warm:
            nan = np.full(n, np.nan)
            return "warm", WarmStart(nan, np.full(m, np.nan), nan.copy(), float("nan"))
        nan = np.full(n, np.nan)
        return "cold", WarmStart(nan, np.full(m, np.nan), nan.copy(), float("nan"))
    proxqp = solver._qp  # the hook ProxQPSolver lacks (the module's docstring)
    results = proxqp.results
    z = np.array(results.z, dtype=float)
    reset = proxqp.settings.initial_guess == solver._proxqp.InitialGuess.COLD_START_WITH_PREVIOUS_RESULT
    mu_in = solver.settings.reset_mu_in if reset else float(results.info.mu_in)
    warm = WarmStart(np.array(results.x, dtype=float), z[:m].copy(), z[m:m + n].copy(), mu_in)
    return ("warm-reset" if reset else "warm"), warm


def _copy(qp: DenseQP) -> DenseQP:
    return DenseQP(*(np.array(a, dtype=float) for a in qp))


class RecordingSolver:
    """A ProxQPSolver's interface (`solve`, `starts_warm`, `settings`, `n`, `m`) that records every solve into
    `sink` (a list of (role, qp, guess, warm, solution)) before returning the inner solver's solution unchanged."""

    def __init__(self, inner: Any, role: str, sink: list) -> None:
        self.inner, self.role, self.sink = inner, role, sink

    @property
    def starts_warm(self) -> bool:
        return self.inner.starts_warm

    @property
    def settings(self) -> SolverSettings:
        return self.inner.settings

    @property
    def n(self) -> int:
        return self.inner.n

    @property
    def time_budget_ms(self) -> float | None:
        return self.inner.time_budget_ms

    @time_budget_ms.setter
    def time_budget_ms(self, value: float | None) -> None:
        self.inner.time_budget_ms = value

    @property
    def m(self) -> int:
        return self.inner.m

    def solve(self, qp: DenseQP) -> QPSolution:
        guess, warm = _warm_start_of(self.inner)
        problem = _copy(qp)
        solution = self.inner.solve(qp)
        self.sink.append((self.role, problem, guess, warm, solution._replace(z=np.array(solution.z, dtype=float))))
        return solution


# The status of a step's own QP that the two-solve fallback of earlier builds judged infeasible before any solve of
# it (the checked-in corpus holds such QPs); a step now makes one solve.
NOT_TRIED = "NOT_TRIED"


class TimedRobot:
    """A RobotModel in front of another, adding up the time of its `kinematics` calls [ms] in `kinematics_ms`."""

    def __init__(self, inner: RobotModel) -> None:
        self.inner = inner
        self.kinematics_ms = 0.0

    def kinematics(self, q: np.ndarray) -> Kinematics:
        t0 = time.perf_counter()
        kin = self.inner.kinematics(q)
        self.kinematics_ms += 1e3 * (time.perf_counter() - t0)
        return kin

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class RecordingController:
    """A FasmController whose every step is recorded: its solves (both roles) and its time split. `step` is the
    controller's; `corpus` grows by one StepRecord per step and one SolveRecord per solve."""

    def __init__(self, controller: FasmController, run: int, corpus: Corpus) -> None:
        self.controller, self.run, self.corpus = controller, run, corpus
        self._sink: list = []
        controller.solver = RecordingSolver(controller.solver, "main", self._sink)
        if controller.least_violation is not None:
            solver, rqp = controller.least_violation.prepare()
            controller.least_violation.rescue = (RecordingSolver(solver, "fallback", self._sink), rqp)
        self.robot = TimedRobot(controller.robot)
        controller.robot = self.robot
        self._k = 0

    @property
    def config(self):
        return self.controller.config

    @property
    def u_prev(self) -> np.ndarray:
        return self.controller.u_prev

    @property
    def n_barriers(self) -> int:
        return self.controller.n_barriers

    def reset(self, u_prev: np.ndarray | None = None) -> None:
        self.controller.reset(u_prev)

    def step(self, q: np.ndarray, reference: Reference, obstacles: Sequence[ObstacleEstimate], t_s: float,
             expected_obstacles: int | None = None) -> ControlStep:
        self._sink.clear()
        self.robot.kinematics_ms = 0.0
        out = self.controller.step(q, reference, obstacles, t_s, expected_obstacles)
        d = out.diagnostics
        times = {role: 0.0 for role in ROLES}
        counts = {role: 0 for role in ROLES}
        for role, qp, guess, warm, solution in self._sink:
            self.corpus.solves.append(SolveRecord(self.run, self._k, role, qp, guess, warm, solution))
            if solution.status != NOT_TRIED:
                times[role] += solution.solve_time_ms
                counts[role] += 1
        self.corpus.steps.append(StepRecord(
            self.run, self._k, d.status.value, d.qp_found, d.braking, counts["fallback"] > 0, d.iterations, d.n_obstacles,
            self.robot.kinematics_ms, d.build_time_ms - self.robot.kinematics_ms, times["main"], times["fallback"],
            counts["main"], counts["fallback"], d.solve_time_ms, d.step_time_ms))
        self._k += 1
        return out


def record_scenario(scenario, name: str, corpus: Corpus, robot: RobotModel | None = None) -> None:
    """Run the scenario in closed loop (`simulate`) with a RecordingController; its steps and solves join
    `corpus` as run `name`."""
    from fasm.evaluation.experiment import simulate

    from fasm.provenance import config_hash
    from fasm.scenario import scenario_to_toml

    run = len(corpus.runs)
    info: dict[str, Any] = {"name": name, "n_obstacles": len(scenario.obstacles),
                            "horizon": scenario.cell.controller.horizon,
                            "scenario_sha256": config_hash(scenario_to_toml(scenario))}

    def factory(config: MPCConfig, robot_model: RobotModel) -> RecordingController:
        recorder = RecordingController(FasmController(config, robot_model), run, corpus)
        info["settings"] = {"main": dataclasses.asdict(config.solver), "fallback": dataclasses.asdict(config.solver)}
        info["fallback"] = config.fallback
        info["qp_solver"] = config.qp_solver
        return recorder

    corpus.runs.append(info)
    simulate(scenario, robot, controller_factory=factory)


def record_sweep_runs(runs: Sequence[SweepRun], robot: RobotModel | None = None,
                      progress: Callable[[str], None] | None = None) -> Corpus:
    """The sweep runs recorded in closed loop, each as its sweep runs it."""
    from fasm.evaluation.sweep import run_scenario
    from fasm.evaluation.sweep_file import load_sweep

    corpus = Corpus([], [], [])
    for run in runs:
        spec = load_sweep(run.sweep)
        scenario, choice = run_scenario(spec, run.index, run.label)
        if choice.solver != "qp":
            raise ConfigError(f"controller {run.label!r} of sweep {spec.name} is not a QP controller; record a QP one")
        if progress is not None:
            progress(str(run))
        record_scenario(scenario, str(run), corpus, robot)
    return corpus


# -- the hard steps ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HardSelection:
    """Which steps of each run a kept corpus holds: the `slowest` by solve time, the `most_iterations`, up to
    `infeasible` whose own QP had no solution (spread over the run), and `ordinary` steps solved at once, spread
    evenly, to compare against."""

    slowest: int = 12
    most_iterations: int = 12
    infeasible: int = 12
    ordinary: int = 12


def _spread(candidates: list[int], count: int) -> list[int]:
    """`count` of the candidates, evenly spaced (all of them when there are fewer)."""
    if len(candidates) <= count:
        return candidates
    return [candidates[i] for i in np.linspace(0, len(candidates) - 1, count).round().astype(int)]


def hard_steps(corpus: Corpus, selection: HardSelection = HardSelection()) -> Corpus:
    """The corpus restricted to the hard steps of each run (HardSelection, counts per run) with all of their
    solves; each solve keeps its own warm start, so a kept step needs none of the steps before it. The `runs`
    entries say why each kept step is in ("kept_steps": step -> reasons)."""
    main_failed = {(r.run, r.step) for r in corpus.solves if r.role == "main" and not r.solution.found}
    reasons: dict[int, list[str]] = {}
    for run in range(len(corpus.runs)):
        for i, why in _hard_of_run(corpus.steps, run, main_failed, selection):
            reasons.setdefault(i, []).append(why)
    kept = sorted(reasons)
    steps = [corpus.steps[i] for i in kept]
    keys = {(s.run, s.step) for s in steps}
    runs = [dict(r, kept_steps={}) for r in corpus.runs]
    for i, s in zip(kept, steps):
        runs[s.run]["kept_steps"][str(s.step)] = reasons[i]
    return Corpus(runs, [r for r in corpus.solves if (r.run, r.step) in keys], steps)


def _hard_of_run(steps: list[StepRecord], run: int, main_failed: set[tuple[int, int]],
                 selection: HardSelection) -> list[tuple[int, str]]:
    """(index into `steps`, reason) of one run's hard steps."""
    mine = [i for i, s in enumerate(steps) if s.run == run]
    solve_ms = np.array([steps[i].main_solve_ms + steps[i].fallback_solve_ms for i in mine])
    iterations = np.array([steps[i].iterations for i in mine])
    out = [(mine[j], "slowest") for j in np.argsort(-solve_ms, kind="stable")[:selection.slowest]]
    out += [(mine[j], "most-iterations") for j in np.argsort(-iterations, kind="stable")[:selection.most_iterations]]
    chosen = {i for i, _ in out}
    failed = [i for i in mine if (run, steps[i].step) in main_failed and i not in chosen]
    out += [(i, "infeasible") for i in _spread(failed, selection.infeasible)]
    ordinary = [i for i in mine if steps[i].found and steps[i].main_solves and not steps[i].fallback_used
                and i not in chosen and (run, steps[i].step) not in main_failed]
    out += [(i, "ordinary") for i in _spread(ordinary, selection.ordinary)]
    return out


# -- the file ----------------------------------------------------------------------------------------------------

def write_corpus(path: Path, corpus: Corpus) -> Path:
    """The corpus as one compressed .npz: a column per SOLVE_COLUMNS ("solve_*") and STEP_COLUMNS ("step_*"), the
    arrays of different sizes flat one after another (RAGGED, lengths from n and m), and "meta" (JSON: the format
    and the runs)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out: dict[str, np.ndarray] = {"meta": np.array(json.dumps({"format": FORMAT, "runs": corpus.runs}))}
    rows = []
    for r in corpus.solves:
        s = r.solution
        rows.append((r.run, r.step, ROLES.index(r.role), r.qp.n, r.qp.m, GUESSES.index(r.guess), r.warm.mu_in,
                     s.found, s.status, s.iterations, s.solve_time_ms, s.library_time_ms, s.max_violation))
    for j, name in enumerate(SOLVE_COLUMNS):
        out[f"solve_{name}"] = np.array([row[j] for row in rows]) if rows else np.empty(0)
    for name in RAGGED:
        parts = [_ragged_value(r, name).ravel() for r in corpus.solves]
        out[name] = np.concatenate(parts) if parts else np.empty(0)
    for j, name in enumerate(STEP_COLUMNS):
        out[f"step_{name}"] = np.array([s[j] for s in corpus.steps]) if corpus.steps else np.empty(0)
    np.savez_compressed(path, **out)
    return path


def _ragged_value(r: SolveRecord, name: str) -> np.ndarray:
    if name in QP_FIELDS:
        return getattr(r.qp, name)
    if name == "x":
        return r.solution.z
    return {"warm_x": r.warm.x, "warm_y": r.warm.y, "warm_z_box": r.warm.z_box}[name]


def read_corpus(path: Path) -> Corpus:
    """The corpus `write_corpus` wrote."""
    if not Path(path).is_file():
        raise ConfigError(f"corpus file {path} not found: `fasm corpus --out DIR` writes DIR/hard.npz, and "
                          "tests/corpus/hard.npz holds the hard steps of the default runs")
    with np.load(Path(path), allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        if meta.get("format") != FORMAT:
            raise ConfigError(f"{path}: corpus format {meta.get('format')!r}, this FASM reads format {FORMAT}")
        columns = {name: data[f"solve_{name}"] for name in SOLVE_COLUMNS}
        flat = {name: data[name] for name in RAGGED}
        steps = [StepRecord(*(_scalar(data[f"step_{name}"][i]) for name in STEP_COLUMNS))
                 for i in range(len(data["step_run"]))]
    offsets = dict.fromkeys(RAGGED, 0)
    solves = []
    for i in range(len(columns["run"])):
        n, m = int(columns["n"][i]), int(columns["m"][i])
        arrays = {}
        for name, size in RAGGED.items():
            k = size(n, m)
            arrays[name] = flat[name][offsets[name]:offsets[name] + k]
            offsets[name] += k
        qp = DenseQP(arrays["H"].reshape(n, n), arrays["g"], arrays["C"].reshape(m, n), arrays["l"], arrays["u"],
                     arrays["l_box"], arrays["u_box"])
        warm = WarmStart(arrays["warm_x"], arrays["warm_y"], arrays["warm_z_box"], float(columns["warm_mu_in"][i]))
        solution = QPSolution(arrays["x"], bool(columns["found"][i]), str(columns["status"][i]),
                              int(columns["iterations"][i]), float(columns["solve_ms"][i]),
                              float(columns["max_violation"][i]), float(columns["proxqp_ms"][i]))
        solves.append(SolveRecord(int(columns["run"][i]), int(columns["step"][i]), ROLES[int(columns["role"][i])], qp,
                                  GUESSES[int(columns["guess"][i])], warm, solution))
    return Corpus(meta["runs"], solves, steps)


def _scalar(value: np.generic) -> Any:
    return value.item() if hasattr(value, "item") else value


# -- what a corpus holds -----------------------------------------------------------------------------------------

def summarise(corpus: Corpus) -> dict[str, Any]:
    """Per run: its steps and solves made, the step's own QPs solved without a solution and not tried (the
    fallback found them infeasible first), the fallback's and the braking steps, the time split of the steps
    (median, p99, max [ms]) and the solves' iterations."""
    from fasm.statistics import median_p99_max

    out: dict[str, Any] = {}
    for i, run in enumerate(corpus.runs):
        steps = [s for s in corpus.steps if s.run == i]
        solves = [r for r in corpus.solves if r.run == i]
        if not steps:
            continue
        split = {name: median_p99_max([getattr(s, name) for s in steps], 3)
                 for name in ("kinematics_ms", "assembly_ms", "main_solve_ms", "fallback_solve_ms", "step_ms")}
        made = [r for r in solves if r.solution.status != NOT_TRIED]
        iterations = {role: median_p99_max([r.solution.iterations for r in made if r.role == role], 1)
                      for role in ROLES if any(r.role == role for r in made)}
        out[run["name"]] = {
            "steps": len(steps), "solves": len(made),
            "main_failed": sum(1 for r in made if r.role == "main" and not r.solution.found),
            "main_not_tried": sum(1 for r in solves if r.solution.status == NOT_TRIED),
            "fallback_steps": sum(1 for s in steps if s.fallback_used),
            "braking_steps": sum(1 for s in steps if s.braking),
            "time_split_ms": split, "iterations": iterations,
        }
    return out


def build_corpus(out: Path, runs: Sequence[SweepRun] = DEFAULT_RUNS, selection: HardSelection = HardSelection(),
                 progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Record the runs, and write the corpus folder (`write_corpus_folder`); returns its summary."""
    return write_corpus_folder(Path(out), record_sweep_runs(runs, progress=progress), selection)


def write_corpus_folder(out: Path, corpus: Corpus, selection: HardSelection = HardSelection()) -> dict[str, Any]:
    """OUT/corpus.npz (every step), OUT/hard.npz (the hard steps) and OUT/summary.json (the QPs, the runs'
    counts and time split, which steps were kept and why, and the provenance: its configuration is the runs'
    resolved scenarios, by their hashes, and the selection); returns the summary."""
    from fasm.provenance import provenance

    hard = hard_steps(corpus, selection)
    config = json.dumps({"runs": [{"name": r["name"], "scenario_sha256": r.get("scenario_sha256")} for r in corpus.runs],
                         "selection": dataclasses.asdict(selection)}, sort_keys=True)
    full_path, hard_path = write_corpus(out / "corpus.npz", corpus), write_corpus(out / "hard.npz", hard)
    summary = {"corpus": str(full_path), "hard": str(hard_path), "qps": len(corpus.solves),
               "hard_steps": len(hard.steps), "hard_qps": len(hard.solves), "hard_bytes": hard_path.stat().st_size,
               "selection": dataclasses.asdict(selection), "runs": summarise(corpus),
               "kept": {r["name"]: r["kept_steps"] for r in hard.runs}, "provenance": provenance(config)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
