"""Monte-Carlo sweeps: many randomised scenarios from one seed, every controller on every scenario.

A sweep file (`fasm.evaluation.sweep_file`) names a base scenario, the distributions of the runs and the
controllers to compare. Run i draws its scenario from `numpy.random.default_rng([seed, i])` alone, so any run
is reproduced from (seed, i) whatever the order, the number of workers or the runs before it.

Each obstacle is aimed: it crosses the nominal (obstacle-free) path of a barrier point drawn at random, at a
random time, from a random direction, with a random miss distance. Every run is judged like `fasm experiment`
and classified escapable or not (see `inescapable_reason`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable

import numpy as np

from fasm.errors import ConfigError
from fasm.machine import cpu_ticks, steal_share
from fasm.robot import RobotModel, ur5
from fasm.scenario import (ObstacleSettings, PlantSettings, Scenario, SensorSettings, initial_configuration, load_scenario, scenario_to_toml)
from fasm.metrics import compute_metrics
from fasm.evaluation.escapability import fixed_link_reason, inescapable_reason, point_speed_bounds, starts_inside_margin
from fasm.evaluation.experiment import simulate
from fasm.evaluation.sweep_cluster import cluster_client
from fasm.evaluation.sweep_file import ControllerChoice, SweepSpec

TABLE_COLUMNS = ("run", "seed", "controller", "kind", "solver", "horizon", "p_gamma", "n_obstacles", "max_speed_m_s",
                 "max_radius_m", "sensor_rate_hz", "sensor_noise_m", "sensor_latency_s", "delay_s", "plant",
                 "escapable", "starts_inside_margin", "collided", "min_body_clearance_m", "closest_link", "collided_fixed_link",
                 "collided_points", "min_h_m", "min_H_m", "infeasible_steps", "final_position_error_m",
                 "time_to_goal_s", "max_abs_joint_velocity", "joint_box_overshoot")
# collided: a link shape entered an obstacle; collided_points: a barrier point did (min_h_m's verdict);
# collided_fixed_link: the base or the shoulder did; joint_box_overshoot: the arm left the joint box.
# cpu_steal_percent: the machine's CPU time taken by the hypervisor during the run (all cores; empty where unknown),
# which marks the runs a shared machine slowed down.
TIMING_COLUMNS = ("run", "controller", "solve_median_ms", "solve_p99_ms", "step_median_ms", "step_p99_ms", "step_max_ms",
                  "wall_s", "cpu_steal_percent")


# -- drawing the runs -------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Nominal:
    """The base task run without obstacles: where every barrier point is at every control step."""

    t_s: np.ndarray  # (K,)
    points_W: np.ndarray  # (K, P, 3)


@dataclass(frozen=True)
class RunSpec:
    """One drawn run of a sweep: its index, its scenario and the kind of plant drawn."""

    index: int
    scenario: Scenario  # obstacles, sensor and plant drawn; the controller still the base's
    plant: str


@functools.lru_cache(maxsize=8)
def base_scenario(spec: SweepSpec) -> Scenario:
    """The sweep's base scenario without obstacles, its task cut or stretched to the sweep's run length."""
    base = load_scenario(spec.base)
    task = base.task.cut(spec.duration_s)
    short = spec.duration_s - task.duration_s
    if short > 1e-9:  # a base task shorter than the sweep: its last leg lasts to the end
        last = task.legs[-1]
        task = dataclasses.replace(task, legs=task.legs[:-1] + (dataclasses.replace(last, duration_s=last.duration_s + short),))
    return base.replace(name=spec.name, task=task, obstacles=())


NOMINAL_QP_SOLVER = "proxqp"  # the solver the sweeps' runs were first drawn with


def nominal_motion(spec: SweepSpec, robot: RobotModel | None = None) -> Nominal:
    """The base task run on the ideal plant without obstacles, which the obstacles are aimed at. It is run with one
    fixed QP solver, NOMINAL_QP_SOLVER, and the hard barrier rows (without obstacles the fallback never acts): two
    solvers or formulations agree to their tolerances (~1e-5), which moves the drawn positions in their last digits,
    and a sweep keeps its runs, run for run, whatever solver its controllers use."""
    robot = robot or ur5()
    base = base_scenario(spec)
    ideal = base.replace(plant=PlantSettings(substep_s=base.plant.substep_s),
                         controller=dataclasses.replace(base.cell.controller, qp_solver=NOMINAL_QP_SOLVER,
                                                        fallback="brake"))
    trace = simulate(ideal, robot)
    return Nominal(trace.t_s, np.stack([robot.point_positions(q) for q in trace.q_rad]))


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / max(np.linalg.norm(v), 1e-12)


def draw_run(spec: SweepSpec, nominal: Nominal, index: int) -> RunSpec:
    """Run `index` of the sweep, from (seed, index) alone. The draws happen in a fixed order whatever is fixed."""
    rng = np.random.default_rng([spec.seed, index])
    base = base_scenario(spec)
    n = int(rng.integers(spec.obstacle_count[0], spec.obstacle_count[1] + 1))
    obstacles = []
    for _ in range(n):
        speed = spec.speed_m_s.draw(rng)
        radius = spec.radius_m.draw(rng)
        t_cross = spec.approach_time_s.draw(rng)
        point = int(rng.integers(0, nominal.points_W.shape[1]))
        direction = _unit(rng)
        side = _unit(rng)
        side -= side.dot(direction) * direction  # the miss is across the path
        side /= max(np.linalg.norm(side), 1e-12)
        miss = spec.miss_distance_m.draw(rng)
        k = min(int(np.searchsorted(nominal.t_s, t_cross)), len(nominal.t_s) - 1)
        crossing = nominal.points_W[k, point] + miss * side
        start = crossing - speed * direction * t_cross
        obstacles.append(ObstacleSettings(radius_m=round(radius, 6), position_m=tuple(float(x) for x in np.round(start, 6)),
                                          velocity_m_s=tuple(float(x) for x in np.round(speed * direction, 6))))
    sensor = SensorSettings(rate_hz=spec.sensor_rate_hz.draw(rng), noise_std_m=spec.sensor_noise_m.draw(rng),
                            latency_s=spec.sensor_latency_s.draw(rng), seed=int(rng.integers(2**31)))
    delay = spec.delay_s.draw(rng)
    plant_kind = spec.plants[int(rng.integers(len(spec.plants)))]
    if plant_kind == "ideal":
        plant = PlantSettings(substep_s=base.plant.substep_s, delay_s=delay)
    else:
        plant = dataclasses.replace(base.plant, delay_s=delay)
    scenario = base.replace(name=f"{spec.name}-run{index}", obstacles=tuple(obstacles), sensor=sensor, plant=plant)
    return RunSpec(index, scenario, plant_kind)


def controller_scenario(run: RunSpec, choice: ControllerChoice) -> Scenario:
    """The run's scenario with the controller `choice` runs: its kind and horizon, and its P_gamma and robot model if
    it has them."""
    controller = choice.config(run.scenario.cell.controller)
    return run.scenario.replace(controller=controller)


# -- one run ----------------------------------------------------------------------------------------------------

def time_to_goal(trace, tolerance_m: float) -> float | None:
    """The first time from which the end-effector position error stays below `tolerance_m` to the end."""
    err = np.linalg.norm(trace.ee_pos_W - trace.ref_pos_W, axis=1)
    far = np.nonzero(err >= tolerance_m)[0]
    if len(far) == 0:
        return 0.0
    if far[-1] == len(err) - 1:
        return None
    return float(trace.t_s[far[-1] + 1])


def judge(run: RunSpec, choice: ControllerChoice, seed: int, goal_tolerance_m: float,
          robot: RobotModel | None = None) -> tuple[dict, dict]:
    """One controller on one run: its part of the table row (deterministic; run_sweep adds what the scenario alone
    decides: escapable, starts_inside_margin) and the timing row (measured)."""
    robot = robot or ur5()
    scenario = controller_scenario(run, choice)
    ticks = cpu_ticks()
    t0 = time.perf_counter()
    trace = simulate(scenario, robot, controller_factory=choice.factory())
    wall = time.perf_counter() - t0
    steal = steal_share(ticks)
    m = compute_metrics(scenario, trace, None)
    obstacles = scenario.obstacles
    row = {
        "run": run.index, "seed": seed, "controller": choice.label, "kind": choice.kind, "solver": choice.solver,
        "horizon": choice.horizon,
        "p_gamma": scenario.cell.controller.p_gamma, "n_obstacles": len(obstacles),
        "max_speed_m_s": max(float(np.linalg.norm(o.velocity_m_s)) for o in obstacles),
        "max_radius_m": max(o.radius_m for o in obstacles),
        "sensor_rate_hz": scenario.sensor.rate_hz, "sensor_noise_m": scenario.sensor.noise_std_m,
        "sensor_latency_s": scenario.sensor.latency_s, "delay_s": scenario.plant.delay_s, "plant": run.plant,
        **{k: m[k] for k in ("collided", "min_body_clearance_m", "closest_link", "collided_fixed_link", "collided_points",
                             "min_h_m", "min_H_m")},
        "infeasible_steps": m["infeasible_steps"], "final_position_error_m": m["final_position_error_m"],
        "time_to_goal_s": time_to_goal(trace, goal_tolerance_m), "max_abs_joint_velocity": m["max_abs_joint_velocity"],
        "joint_box_overshoot": m["joint_limits_violated"],
    }
    timing = {"run": run.index, "controller": choice.label, "solve_median_ms": m["solve_time_ms"]["median"],
              "solve_p99_ms": m["solve_time_ms"]["p99"], "step_median_ms": m["step_time_ms"]["median"],
              "step_p99_ms": m["step_time_ms"]["p99"], "step_max_ms": m["step_time_ms"]["max"], "wall_s": wall,
              "cpu_steal_percent": None if steal is None else round(100 * steal, 2)}
    return row, timing


def _ignore_sigint() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


# -- the sweep --------------------------------------------------------------------------------------------------

@dataclass
class SweepOutcome:
    """What `run_sweep` wrote: the table's rows, the timing rows, and how much this call computed."""

    rows: list[dict]
    timings: list[dict]
    ran: int  # runs computed by this call (the rest were resumed from the folder)
    complete: bool
    wall_s: float


def _read_jsonl(path: Path) -> list[dict]:
    """The finished records; a last line cut short by an interrupted write is ignored (that run is redone)."""
    if not path.exists():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return records


def _draw_runs(spec: SweepSpec, done: dict) -> tuple[list, dict[int, dict], set[int]]:
    """Every run drawn: the (run, controller) pairs still to compute (not in `done`), what each run's scenario alone
    decides (the same for every controller) and the runs the controllers run on (all, or the escapable ones)."""
    robot = ur5()
    nominal = nominal_motion(spec, robot)
    bounds = point_speed_bounds(robot, load_scenario(spec.base).cell.controller.u_max_rad_s)
    points0 = nominal.points_W[0]
    q0 = initial_configuration(load_scenario(spec.base), robot)
    todo = []
    facts: dict[int, dict] = {}
    included: set[int] = set()
    for i in range(spec.runs):
        run = draw_run(spec, nominal, i)
        # inescapable: an obstacle that swallows all a barrier point can reach, or enters the base (the body's verdict)
        facts[i] = {"escapable": inescapable_reason(run.scenario, points0, bounds) is None
                    and fixed_link_reason(run.scenario, q0) is None,
                    "starts_inside_margin": starts_inside_margin(run.scenario, points0)}
        if facts[i]["escapable"] or not spec.escapable_only:
            included.add(i)
            todo += [(run, c, spec.seed, spec.goal_tolerance_m) for c in spec.controllers if (i, c.label) not in done]
    return todo, facts, included


def _run_pairs(todo: list, workers: int, records_path: Path, choices: dict[str, dict], done: dict,
               recorded: Callable[[int], None], client: Any = None) -> int:
    """The pairs of `todo` judged in `workers` processes or on the Dask cluster of `client` (distributed.Client), each
    appended to `records_path` and entered in `done` as it comes (`recorded(ran)` told after each); how many ran.
    Ctrl-C: the finished pairs are kept (and local ones in progress, which finish), the rest cancelled; it re-raises."""
    ran = 0
    pool = (ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_ignore_sigint) if client is None
            else client.get_executor(pure=False))  # pure=False: every submission is computed
    with records_path.open("a") as sink, pool:
        def record(f) -> None:
            nonlocal ran
            row, timing = f.result()
            entry = {"row": row, "timing": timing, "choice": choices[row["controller"]]}
            sink.write(json.dumps(entry) + "\n")
            sink.flush()
            done[(row["run"], row["controller"])] = entry
            ran += 1
            recorded(ran)

        queue = iter(todo)
        pending = {pool.submit(judge, *task) for _, task in zip(range(4 * workers), queue)}  # a bounded number in flight
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    record(f)
                    nxt = next(queue, None)
                    if nxt is not None:
                        pending.add(pool.submit(judge, *nxt))
        except KeyboardInterrupt:
            # Ctrl-C: local workers ignore it and finish the runs they hold; a cluster's run is cancelled unless done.
            running = [f for f in pending if not f.cancel()]
            sys.stderr.write(f"\nfasm sweep: stopping; keeping the {len(running)} runs finished or in progress\n")
            for f in running:
                record(f)
            raise
    return ran


def run_sweep(spec: SweepSpec, out: Path, workers: int | None = None,
              progress: Callable[[int, int, int, float], None] | None = None, limit: int | None = None,
              scheduler: str | None = None) -> SweepOutcome:
    """Every (run, controller) pair not yet in `out`, in parallel here or on the Dask cluster of `scheduler`'s
    address (`cluster_client`); finished pairs are appended to `out/records.jsonl` as they come, so a stopped sweep
    resumes where it was. `limit` stops after that many new pairs (tests). Writes `out/runs.csv` (deterministic)
    and `out/timing.csv` (measured) at the end."""
    out.mkdir(parents=True, exist_ok=True)
    meta_path, records_path = out / "sweep.json", out / "records.jsonl"
    meta = {"name": spec.name, "fingerprint": spec.fingerprint(), "seed": spec.seed}
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if old.get("fingerprint") != meta["fingerprint"]:
            raise ConfigError(f"{out} holds runs of a different sweep ({old.get('name')}, fingerprint {old.get('fingerprint')}); "
                              "give another --out, or --fresh to discard them")
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    with cluster_client(scheduler) if scheduler else contextlib.nullcontext() as client:  # a bad address fails first
        choices = {c.label: dataclasses.asdict(c) for c in spec.controllers}
        records = _read_jsonl(records_path)
        records_path.write_text("".join(json.dumps(r) + "\n" for r in records))  # drop a cut-short last line
        # A record counts only for the controller it was made with: a label given a new definition is run again (the
        # old record stays in the file). A record without the body's verdict was judged by the barrier points alone:
        # it is run again too.
        done = {(r["row"]["run"], r["row"]["controller"]): r for r in records
                if choices.get(r["row"]["controller"]) == r.get("choice") and "collided_points" in r["row"]}

        todo, facts, included = _draw_runs(spec, done)
        if limit is not None:
            todo = todo[:limit]
        total = len(included) * len(spec.controllers)
        t0 = time.perf_counter()
        workers = max(1, sum(client.nthreads().values()) if client else workers or len(os.sched_getaffinity(0)))

        def recorded(ran: int) -> None:
            if progress is not None:
                progress(len(done), total, ran, time.perf_counter() - t0)

        ran = _run_pairs(todo, workers, records_path, choices, done, recorded, client) if todo else 0
        order = {c.label: k for k, c in enumerate(spec.controllers)}
        keep = sorted((r for r in done.values() if r["row"]["run"] in included and r["row"]["controller"] in order),
                      key=lambda r: (r["row"]["run"], order[r["row"]["controller"]]))
        # Timing columns a record lacks are left empty.
        rows = [{**r["row"], **facts[r["row"]["run"]]} for r in keep]
        timings = [{**dict.fromkeys(TIMING_COLUMNS), **r["timing"]} for r in keep]
        write_csv(out / "runs.csv", rows, TABLE_COLUMNS)
        write_csv(out / "timing.csv", timings, TIMING_COLUMNS)
        return SweepOutcome(rows, timings, ran, len(rows) == total, time.perf_counter() - t0)


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return repr(round(value, 9))
    return str(value)


def write_csv(path: Path, rows: list[dict], columns: tuple[str, ...]) -> None:
    """The rows as CSV with `columns`: floats to 9 decimals, booleans as 1/0, None empty."""
    lines = [",".join(columns)] + [",".join(_cell(r[c]) for c in columns) for r in rows]
    path.write_text("\n".join(lines) + "\n")


def read_csv(path: Path) -> list[dict]:
    """The rows of a table `write_csv` wrote, every value a string."""
    lines = path.read_text().splitlines()
    columns = lines[0].split(",")
    return [dict(zip(columns, line.split(","))) for line in lines[1:]]


def run_scenario(spec: SweepSpec, index: int, label: str) -> tuple[Scenario, ControllerChoice]:
    """The scenario that run `index` of the sweep gives controller `label`, and that controller."""
    choices = {c.label: c for c in spec.controllers}
    if label not in choices:
        raise ConfigError(f"controller {label!r} is not in sweep {spec.name}; it has: {', '.join(choices)}")
    if not 0 <= index < spec.runs:
        raise ConfigError(f"run {index} is not in sweep {spec.name} (runs 0 to {spec.runs - 1})")
    run = draw_run(spec, nominal_motion(spec), index)
    return controller_scenario(run, choices[label]), choices[label]


def replay(spec: SweepSpec, index: int, label: str):
    """Run `index` of the sweep with controller `label`, as `fasm experiment` would (with the obstacle-free twin)."""
    from fasm.evaluation.experiment import run_experiment

    scenario, _ = run_scenario(spec, index, label)
    return run_experiment(scenario)


def export_run(spec: SweepSpec, index: int, label: str, sweep_arg: str | None = None) -> str:
    """Run `index` of the sweep for controller `label` as a scenario file (TOML) that `fasm experiment` runs to the
    same trace as the sweep did, to edit and rerun: its sensor, plant, obstacles and controller drawn and set.
    `sweep_arg` is how the command named the sweep (its name or file; default the name)."""
    scenario, choice = run_scenario(spec, index, label)
    if choice.solver != "qp":
        raise ConfigError(f"controller {label!r} of sweep {spec.name} is the nonlinear reference, which `fasm experiment` "
                          "does not run; export a QP controller's run")
    header = (f"# Run {index} of sweep {spec.name} (seed {spec.seed}) for controller {label}, written by "
              f"`fasm sweep {sweep_arg or spec.name} --export {index} --controller {label}`.\n"
              f"# `fasm experiment FILE` runs it as the sweep did; edit any value (or use --set) to see what changes.\n")
    return header + scenario_to_toml(scenario)
