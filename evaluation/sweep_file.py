"""The sweep file: its keys (SWEEP_FILE, which the loader checks against and takes its defaults from), the sweep it
describes (SweepSpec) and its loader.

A sweep file (TOML, built-in ones in `fasm.scenarios/sweeps`) names a base scenario (task, observer, controller
defaults), a run length, the number of runs, a seed, the distributions of the obstacles, sensor and plant, and
the controllers to compare.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from fasm.controller_config import CONTROLLER_KINDS, ROBOT_MODELS
from fasm.errors import ConfigError
from fasm.scenario import builtin_names, load_scenario, read_toml

PLANT_KINDS = ("ideal", "ur")  # ideal: the command acts at once; ur: the base scenario's lag and acceleration cap
SOLVERS = ("qp", "nonlinear")


@dataclass(frozen=True)
class Range:
    """A uniform distribution on [lo, hi]; lo == hi is a fixed value."""

    lo: float
    hi: float

    def draw(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.lo, self.hi))


@dataclass(frozen=True)
class ControllerChoice:
    """One controller a sweep runs: its label in the table, kind, horizon, P_gamma and solver."""

    label: str
    kind: str
    horizon: int = 1
    p_gamma: float | None = None  # None: the base scenario's
    solver: str = "qp"  # "qp": FasmController (one QP per step); "nonlinear": the CasADi/IPOPT reference
    robot_model: str | None = None  # "points" or "body" (MPCConfig.robot_model); None: the base scenario's

    def factory(self):
        if self.solver == "nonlinear":
            from fasm.evaluation.nmpc import NonlinearReference

            return NonlinearReference
        from fasm.controller.mpc import FasmController

        return FasmController


@dataclass(frozen=True)
class SweepSpec:
    """A sweep file: the base scenario, the distributions the runs are drawn from and the controllers."""

    name: str
    base: str
    duration_s: float
    runs: int
    seed: int
    obstacle_count: tuple[int, int]
    speed_m_s: Range
    radius_m: Range
    approach_time_s: Range
    miss_distance_m: Range
    sensor_rate_hz: Range
    sensor_noise_m: Range
    sensor_latency_s: Range
    delay_s: Range
    plants: tuple[str, ...]
    controllers: tuple[ControllerChoice, ...]
    goal_tolerance_m: float = 0.1  # "reached the goal": the position error stays below this to the end of the run
    description: str = ""
    # Run the controllers on the escapable runs only: the rates are taken over those anyway, and the inescapable
    # ones (hopeless QPs, capped solver failures) are the slowest to simulate.
    escapable_only: bool = False

    def fingerprint(self) -> str:
        """Changes whenever anything that decides the scenarios changes (a resumed sweep must match it). The
        controllers are not in it: each record carries its own, and a changed or added controller is simply run;
        nor is `escapable_only`, which picks runs without changing any."""
        drawn = dataclasses.replace(self, runs=0, controllers=(), name="", description="", escapable_only=False)
        return hashlib.sha256(repr(drawn).encode()).hexdigest()[:16]


# -- the sweep file's keys --------------------------------------------------------------------------------------

class SweepKey(NamedTuple):
    """A key of a sweep file: the values it takes, its default (None: none), what it means and, for a number or
    a range [low, high] drawn uniformly per run, the bounds its values must keep (None: from 0, not shown)."""

    name: str
    type: str
    default: Any
    meaning: str
    bounds: tuple[float, float] | None = None


RANGE = "a number or a range [low, high]"
# Every key of a sweep file by section ("" the top level, "controllers" each [[controllers]] entry).
SWEEP_FILE: dict[str, tuple[SweepKey, ...]] = {
    "": (
        SweepKey("name", "a string", None, "the sweep's name (default: the file's name without .toml)"),
        SweepKey("description", "a string", "", "what the sweep measures, for its report"),
        SweepKey("distributions_from", "a string", None, "another sweep (a built-in name, or a file beside this "
                 "one): its base, duration, seed and distributions, with this file's runs and controllers (a table "
                 "given here changes only the keys it names), so that run i is the same scenario in both"),
        SweepKey("base", "a string", "exp1-large-fast", "the scenario (name or path) the runs are drawn around: "
                 "its task, observer and controller defaults"),
        SweepKey("duration_s", "a number", 10.0, "the length of every run"),
        SweepKey("runs", "a whole number", 100, "the number of runs, 1 or more"),
        SweepKey("seed", "a whole number", 0, "run i draws its scenario from numpy.random.default_rng([seed, i]) "
                 "alone"),
        SweepKey("goal_tolerance_m", "a number", 0.1, "\"reached the goal\": the position error stays below this "
                 "to the end of the run", (1e-4, 1.0)),
        SweepKey("escapable_only", "true or false", False, "run the controllers on the escapable runs only (the "
                 "rates are taken over those anyway)"),
        SweepKey("obstacles", "a table", None, "[obstacles]: the obstacles' distributions"),
        SweepKey("sensor", "a table", None, "[sensor]: the obstacle sensor's distributions"),
        SweepKey("plant", "a table", None, "[plant]: the plant's distributions"),
        SweepKey("controllers", "an array of tables", None, "[[controllers]]: the controllers every run is run "
                 "with, at least one"),
    ),
    "obstacles": (
        SweepKey("count", "a whole number or a range [low, high]", [1, 3], "the number of obstacles of a run",
                 (1, 8)),
        SweepKey("speed_m_s", RANGE, [0.0, 0.5], "each obstacle's speed", (0.0, 5.0)),
        SweepKey("radius_m", RANGE, [0.03, 0.2], "each obstacle's radius", (1e-3, 1.0)),
        SweepKey("approach_time_s", RANGE, [1.0, 6.0], "when an obstacle crosses the nominal path of the barrier "
                 "point it is aimed at (within the run)", (0.0, math.inf)),
        SweepKey("miss_distance_m", RANGE, [0.0, 0.1], "by how much its centre misses that point", (0.0, math.inf)),
    ),
    "sensor": (
        SweepKey("rate_hz", RANGE, 25.0, "the sensor's sample rate (the observer's gains must give an error bound "
                 "at both ends)", (1.0, 1000.0)),
        SweepKey("noise_std_m", RANGE, 0.0, "Gaussian noise per axis of a measurement", (0.0, 0.1)),
        SweepKey("latency_s", RANGE, 0.0, "the time until a sample is seen", (0.0, 1.0)),
    ),
    "plant": (
        SweepKey("delay_s", RANGE, 0.0, "the plant's actuation delay", (0.0, 1.0)),
        SweepKey("kinds", "a list of " + " and ".join(map(json.dumps, PLANT_KINDS)), list(PLANT_KINDS), "the plants a run is "
                 "drawn from: \"ideal\" (the command acts at once), \"ur\" (the base scenario's lag and acceleration "
                 "cap)"),
    ),
    "controllers": (
        SweepKey("label", "a string", None, "the controller's name in the tables (default: made of kind, horizon, "
                 "p_gamma, solver and robot_model, e.g. \"fasm-N5-P1000\"); labels must differ"),
        SweepKey("kind", " or ".join(map(json.dumps, CONTROLLER_KINDS)), "fasm", "the controller (as [controller] kind)"),
        SweepKey("horizon", "a whole number", 1, "the MPC horizon N", (1, 50)),
        SweepKey("p_gamma", "a number", None, "P_gamma, positive (default: the base scenario's)"),
        SweepKey("solver", " or ".join(map(json.dumps, SOLVERS)), "qp", "\"qp\": the FASM controller, one QP a step; "
                 "\"nonlinear\": the CasADi/IPOPT reference"),
        SweepKey("robot_model", " or ".join(map(json.dumps, ROBOT_MODELS)), None, "what the barriers keep clear (as "
                 "[controller] robot_model; default: the base scenario's)"),
    ),
}


def _key(section: str, name: str) -> SweepKey:
    return next(k for k in SWEEP_FILE[section] if k.name == name)


def builtin_sweeps() -> list[str]:
    """Names of the sweeps shipped with FASM."""
    return builtin_names("sweeps")


def load_sweep(name_or_path: str) -> SweepSpec:
    """A built-in sweep by name, or a sweep file by path; every problem is a ConfigError that says what to fix."""
    data, source = read_toml(name_or_path, "sweeps", "sweep")
    if "distributions_from" in data:
        # Another sweep's scenarios (base, duration, seed, distributions) with this file's runs and controllers:
        # run i is then the same scenario in both, and the two tables pair up row by row.
        other = str(data.pop("distributions_from"))
        beside = Path(name_or_path).parent / other
        try:
            parent, _ = read_toml(str(beside) if beside.suffix == ".toml" and beside.is_file() else other, "sweeps", "sweep")
        except ConfigError as e:
            raise ConfigError(f"{source}: distributions_from = {other!r}: {e}") from e
        inherited = {k: v for k, v in parent.items() if k not in ("name", "description", "runs", "controllers")}
        data = {**inherited, **{k: ({**inherited[k], **v} if isinstance(v, dict) and isinstance(inherited.get(k), dict) else v)
                                for k, v in data.items()}}  # a table given here changes only the keys it names
    return sweep_from_dict(data, source)


def _unknown(table: dict, section: str, where: str) -> None:
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] must be a table")
    allowed = {k.name for k in SWEEP_FILE[section]}
    extra = sorted(set(table) - allowed)
    if extra:
        raise ConfigError(f"[{where}]: unknown key(s) {', '.join(extra)}; allowed: {', '.join(sorted(allowed))}")


def _range(table: dict, section: str, key: str) -> Range:
    """The range a section's key gives (or its default), checked against the key's bounds."""
    spec = _key(section, key)
    where = section or "sweep"
    value = table.get(key, spec.default)
    values = value if isinstance(value, list) else [value]
    if len(values) not in (1, 2) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in values):
        raise ConfigError(f"{where}.{key} = {value!r}: expected a number or a range [low, high]")
    lo, hi = float(values[0]), float(values[-1])
    lo_limit, hi_limit = spec.bounds or (0.0, math.inf)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo_limit <= lo <= hi <= hi_limit):
        raise ConfigError(f"{where}.{key} = {value!r}: expected {lo_limit:g} <= low <= high"
                          + ("" if hi_limit == math.inf else f" <= {hi_limit:g}"))
    return Range(lo, hi)


def _controller(table: dict, i: int) -> ControllerChoice:
    """The controller a [[controllers]] entry names, checked."""
    _unknown(table, "controllers", f"controllers[{i}]")
    kind = table.get("kind", _key("controllers", "kind").default)
    if kind not in CONTROLLER_KINDS:
        raise ConfigError(f"controllers[{i}].kind = {kind!r}: choose one of {', '.join(CONTROLLER_KINDS)}")
    horizon = table.get("horizon", _key("controllers", "horizon").default)
    if isinstance(horizon, bool) or not isinstance(horizon, int) or not 1 <= horizon <= 50:
        raise ConfigError(f"controllers[{i}].horizon = {horizon!r}: expected a whole number from 1 to 50")
    p_gamma = table.get("p_gamma")
    if p_gamma is not None and (isinstance(p_gamma, bool) or not isinstance(p_gamma, (int, float)) or not p_gamma > 0):
        raise ConfigError(f"controllers[{i}].p_gamma = {p_gamma!r}: expected a positive number")
    solver = table.get("solver", _key("controllers", "solver").default)
    if solver not in SOLVERS:
        raise ConfigError(f"controllers[{i}].solver = {solver!r}: choose one of {', '.join(SOLVERS)}")
    robot_model = table.get("robot_model")
    if robot_model is not None and robot_model not in ROBOT_MODELS:
        raise ConfigError(f"controllers[{i}].robot_model = {robot_model!r}: choose one of {', '.join(ROBOT_MODELS)}")
    label = table.get("label") or (f"{kind}-N{horizon}" + (f"-P{p_gamma:g}" if p_gamma is not None else "")
                                   + ("-nonlinear" if solver == "nonlinear" else "")
                                   + (f"-{robot_model}" if robot_model else ""))
    return ControllerChoice(str(label), kind, horizon, None if p_gamma is None else float(p_gamma), solver, robot_model)


def sweep_from_dict(data: dict[str, Any], source: str) -> SweepSpec:
    """The sweep of a sweep file's table; every problem is a ConfigError naming `source` and what to fix."""
    try:
        _unknown(data, "", "sweep")
        obstacles, sensor, plant = data.get("obstacles", {}), data.get("sensor", {}), data.get("plant", {})
        _unknown(obstacles, "obstacles", "obstacles")
        _unknown(sensor, "sensor", "sensor")
        _unknown(plant, "plant", "plant")
        count = obstacles.get("count", _key("obstacles", "count").default)
        count = count if isinstance(count, list) else [count]
        if len(count) not in (1, 2) or any(isinstance(c, bool) or not isinstance(c, int) for c in count) or not 1 <= count[0] <= count[-1] <= 8:
            raise ConfigError(f"obstacles.count = {obstacles.get('count')!r}: expected a whole number or a range [low, high] within 1..8")
        kinds = plant.get("kinds", _key("plant", "kinds").default)
        if not isinstance(kinds, list) or not kinds or any(k not in PLANT_KINDS for k in kinds):
            raise ConfigError(f"plant.kinds = {kinds!r}: expected a list of {', '.join(PLANT_KINDS)}")
        controllers = [_controller(table, i) for i, table in enumerate(data.get("controllers", []))]
        if not controllers:
            raise ConfigError("no [[controllers]]: name at least one controller to run (kind, horizon, p_gamma)")
        labels = [c.label for c in controllers]
        if len(set(labels)) != len(labels):
            raise ConfigError(f"controller labels must differ: {labels}")
        runs, seed = data.get("runs", _key("", "runs").default), data.get("seed", _key("", "seed").default)
        duration = data.get("duration_s", _key("", "duration_s").default)
        escapable_only = data.get("escapable_only", _key("", "escapable_only").default)
        if not isinstance(escapable_only, bool):
            raise ConfigError(f"escapable_only = {escapable_only!r}: expected true or false")
        if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
            raise ConfigError(f"runs = {runs!r}: expected a whole number >= 1")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"seed = {seed!r}: expected a whole number >= 0")
        if isinstance(duration, bool) or not isinstance(duration, (int, float)) or not duration > 0:
            raise ConfigError(f"duration_s = {duration!r}: expected a positive time [s]")
        spec = SweepSpec(
            name=str(data.get("name", Path(source).stem)), description=str(data.get("description", "")),
            base=str(data.get("base", _key("", "base").default)), duration_s=float(duration), runs=runs, seed=seed,
            obstacle_count=(count[0], count[-1]),
            speed_m_s=_range(obstacles, "obstacles", "speed_m_s"),
            radius_m=_range(obstacles, "obstacles", "radius_m"),
            approach_time_s=_range(obstacles, "obstacles", "approach_time_s"),
            miss_distance_m=_range(obstacles, "obstacles", "miss_distance_m"),
            sensor_rate_hz=_range(sensor, "sensor", "rate_hz"),
            sensor_noise_m=_range(sensor, "sensor", "noise_std_m"),
            sensor_latency_s=_range(sensor, "sensor", "latency_s"),
            delay_s=_range(plant, "plant", "delay_s"),
            plants=tuple(kinds), controllers=tuple(controllers),
            goal_tolerance_m=_range(data, "", "goal_tolerance_m").lo,
            escapable_only=escapable_only,
        )
        if spec.approach_time_s.hi > spec.duration_s:
            raise ConfigError(f"obstacles.approach_time_s reaches {spec.approach_time_s.hi} s, after the run ends at {spec.duration_s} s")
        cell = load_scenario(spec.base).cell
        for rate in (spec.sensor_rate_hz.lo, spec.sensor_rate_hz.hi):  # the cell checks its observer at each rate
            dataclasses.replace(cell, measurement_rate_hz=rate)
        return spec
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from e
