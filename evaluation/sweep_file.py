"""The sweep file: its sections as types (SweepFile and the types of its tables), the sweep it describes
(SweepSpec) and its loader.

A sweep file (TOML, built-in ones in `fasm.scenarios/sweeps`) names a base scenario (task, observer, controller
defaults), a run length, the number of runs, a seed, the distributions of the obstacles, sensor and plant, and
the controllers to compare. Its tables are read as a scenario's and a cell's are (`fasm.config.from_table`), and its
controllers and sensor rates are checked by making what a run makes of them: the base scenario's MPCConfig with the
controller's keys, the base scenario's cell at each end of the rate range.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from fasm.config import from_table
from fasm.controller_config import MPCConfig
from fasm.errors import ConfigError
from fasm.scenario import builtin_names, load_scenario, read_toml

PLANT_KINDS = ("ideal", "ur")  # ideal: the command acts at once; ur: the base scenario's lag and acceleration cap
SOLVERS = ("qp", "nonlinear")


def _numbers(value: Any, where: str, kind: type | tuple[type, ...], what: str) -> list:
    """A number or a list [low, high] of them as a list of one or two, or ConfigError."""
    values = value if isinstance(value, list) else [value]
    if len(values) not in (1, 2) or any(isinstance(v, bool) or not isinstance(v, kind) for v in values):
        raise ConfigError(f"{where} = {value!r}: expected {what} or a range [low, high]")
    return values


@dataclass(frozen=True)
class Range:
    """A uniform distribution on [lo, hi]; lo == hi is a fixed value. A file gives a number or a range [low, high]."""

    lo: float
    hi: float

    @classmethod
    def from_toml(cls, value: Any, where: str) -> "Range":
        values = _numbers(value, where, (int, float), "a number")
        return cls(float(values[0]), float(values[-1]))

    def toml(self) -> str:
        """As a file gives it: the number, or [low, high]."""
        return repr(self.lo) if self.lo == self.hi else f"[{self.lo!r}, {self.hi!r}]"

    def draw(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(self.lo, self.hi))


@dataclass(frozen=True)
class Count:
    """A whole number, or whole numbers drawn uniformly from [lo, hi]."""

    lo: int
    hi: int

    @classmethod
    def from_toml(cls, value: Any, where: str) -> "Count":
        values = _numbers(value, where, int, "a whole number")
        return cls(values[0], values[-1])

    def toml(self) -> str:
        return str(self.lo) if self.lo == self.hi else f"[{self.lo}, {self.hi}]"


def _check_bounds(section: Any) -> None:
    """Every range of a section within the bounds its type gives (BOUNDS; from 0 without), low <= high."""
    for f in dataclasses.fields(section):
        value = getattr(section, f.name)
        if not isinstance(value, (Range, Count)):
            continue
        lo_limit, hi_limit = section.BOUNDS.get(f.name, (0.0, math.inf))
        if not (math.isfinite(value.lo) and math.isfinite(value.hi) and lo_limit <= value.lo <= value.hi <= hi_limit):
            raise ConfigError(f"{f.name} = {value.toml()}: expected {lo_limit:g} <= low <= high"
                              + ("" if hi_limit == math.inf else f" <= {hi_limit:g}"))


@dataclass(frozen=True)
class ObstacleDraws:
    """The obstacles' distributions: how many, how fast, how large, when and how near each crosses the arm's path."""

    count: Count = Count(1, 3)  # the number of obstacles of a run
    speed_m_s: Range = Range(0.0, 0.5)  # each obstacle's speed
    radius_m: Range = Range(0.03, 0.2)  # each obstacle's radius
    # When an obstacle crosses the nominal path of the barrier point it is aimed at (within the run).
    approach_time_s: Range = Range(1.0, 6.0)
    miss_distance_m: Range = Range(0.0, 0.1)  # by how much its centre misses that point
    BOUNDS: ClassVar[dict[str, tuple[float, float]]] = {"count": (1, 8), "speed_m_s": (0.0, 5.0),
                                                        "radius_m": (1e-3, 1.0)}

    def __post_init__(self) -> None:
        _check_bounds(self)


@dataclass(frozen=True)
class SensorDraws:
    """The obstacle sensor's distributions."""

    # The sensor's sample rate (the observer's gains must give an error bound at both ends).
    rate_hz: Range = Range(25.0, 25.0)
    noise_std_m: Range = Range(0.0, 0.0)  # Gaussian noise per axis of a measurement
    latency_s: Range = Range(0.0, 0.0)  # the time until a sample is seen
    BOUNDS: ClassVar[dict[str, tuple[float, float]]] = {"rate_hz": (1.0, 1000.0), "noise_std_m": (0.0, 0.1),
                                                        "latency_s": (0.0, 1.0)}

    def __post_init__(self) -> None:
        _check_bounds(self)


@dataclass(frozen=True)
class PlantDraws:
    """The plant's distributions."""

    delay_s: Range = Range(0.0, 0.0)  # the plant's actuation delay
    # The plants a run is drawn from: "ideal" (the command acts at once), "ur" (the base scenario's lag and
    # acceleration cap).
    kinds: tuple[str, ...] = PLANT_KINDS
    BOUNDS: ClassVar[dict[str, tuple[float, float]]] = {"delay_s": (0.0, 1.0)}

    def __post_init__(self) -> None:
        _check_bounds(self)
        if not self.kinds or any(k not in PLANT_KINDS for k in self.kinds):
            raise ConfigError(f"kinds = {list(self.kinds)}: expected a list of {', '.join(PLANT_KINDS)}")


@dataclass(frozen=True)
class ControllerChoice:
    """One controller every run is run with: its label in the tables, its kind, horizon, P_gamma and robot model
    (the [controller] keys of those names, over the base scenario's) and its solver."""

    # The controller's name in the tables (default: made of kind, horizon, p_gamma, solver and robot_model, e.g.
    # "fasm-N5-P1000"); labels must differ.
    label: str = ""
    kind: str = "fasm"  # the controller (as [controller] kind)
    horizon: int = 1  # the MPC horizon N (as [controller] horizon)
    p_gamma: float | None = None  # P_gamma (as [controller] p_gamma; default: the base scenario's)
    # "qp": the FASM controller, one QP a step; "nonlinear": the CasADi/IPOPT reference.
    solver: str = "qp"
    # What the barriers keep clear (as [controller] robot_model; default: the base scenario's).
    robot_model: str | None = None

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ConfigError(f"solver = {self.solver!r}: choose one of {', '.join(SOLVERS)}")
        if not self.label:
            object.__setattr__(self, "label", f"{self.kind}-N{self.horizon}"
                               + (f"-P{self.p_gamma:g}" if self.p_gamma is not None else "")
                               + ("-nonlinear" if self.solver == "nonlinear" else "")
                               + (f"-{self.robot_model}" if self.robot_model else ""))

    def config(self, base: MPCConfig) -> MPCConfig:
        """The base scenario's controller as this choice runs it: its kind and horizon, and its P_gamma and robot
        model if it gives them (MPCConfig checks them)."""
        own = {k: v for k, v in (("p_gamma", self.p_gamma), ("robot_model", self.robot_model)) if v is not None}
        return dataclasses.replace(base, kind=self.kind, horizon=self.horizon, **own)

    def factory(self):
        if self.solver == "nonlinear":
            from fasm.evaluation.nmpc import NonlinearReference

            return NonlinearReference
        from fasm.controller.mpc import FasmController

        return FasmController


@dataclass(frozen=True)
class SweepFile:
    """A sweep file as its loader reads it: the top level's keys and the tables below."""

    name: str | None = None  # the sweep's name (default: the file's name without .toml)
    description: str = ""  # what the sweep measures, for its report
    # Another sweep (a built-in name, or a file beside this one): its base, duration, seed and distributions, with
    # this file's runs and controllers (a table given here changes only the keys it names), so that run i is the same
    # scenario in both.
    distributions_from: str | None = None
    # The scenario (name or path) the runs are drawn around: its task, observer and controller defaults.
    base: str = "exp1-large-fast"
    duration_s: float = 10.0  # the length of every run
    runs: int = 100  # the number of runs, 1 or more
    seed: int = 0  # run i draws its scenario from numpy.random.default_rng([seed, i]) alone
    # "reached the goal": the position error stays below this to the end of the run.
    goal_tolerance_m: float = 0.1
    # Run the controllers on the escapable runs only (the rates are taken over those anyway).
    escapable_only: bool = False
    obstacles: ObstacleDraws = field(default_factory=ObstacleDraws)
    sensor: SensorDraws = field(default_factory=SensorDraws)
    plant: PlantDraws = field(default_factory=PlantDraws)
    controllers: tuple[ControllerChoice, ...] = ()
    BOUNDS: ClassVar[dict[str, tuple[float, float]]] = {"goal_tolerance_m": (1e-4, 1.0)}

    def __post_init__(self) -> None:
        if self.runs < 1:
            raise ConfigError(f"runs = {self.runs!r}: expected a whole number >= 1")
        if self.seed < 0:
            raise ConfigError(f"seed = {self.seed!r}: expected a whole number >= 0")
        if not self.duration_s > 0:
            raise ConfigError(f"duration_s = {self.duration_s!r}: expected a positive time [s]")
        lo, hi = self.BOUNDS["goal_tolerance_m"]
        if not lo <= self.goal_tolerance_m <= hi:
            raise ConfigError(f"goal_tolerance_m = {self.goal_tolerance_m!r}: expected {lo:g} <= value <= {hi:g}")
        if not self.controllers:
            raise ConfigError("no [[controllers]]: name at least one controller to run (kind, horizon, p_gamma)")
        labels = [c.label for c in self.controllers]
        if len(set(labels)) != len(labels):
            raise ConfigError(f"controller labels must differ: {labels}")
        if self.obstacles.approach_time_s.hi > self.duration_s:
            raise ConfigError(f"obstacles.approach_time_s reaches {self.obstacles.approach_time_s.hi} s, after the run "
                              f"ends at {self.duration_s} s")


TABLES = {"obstacles": ObstacleDraws, "sensor": SensorDraws, "plant": PlantDraws}  # a sweep file's tables
SWEEP_KEYS = tuple(f.name for f in dataclasses.fields(SweepFile))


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

    @classmethod
    def of(cls, file: SweepFile, name: str) -> "SweepSpec":
        """The sweep a file describes; `name` when the file gives none."""
        o, s, p = file.obstacles, file.sensor, file.plant
        return cls(name=file.name or name, description=file.description, base=file.base, duration_s=file.duration_s,
                   runs=file.runs, seed=file.seed, obstacle_count=(o.count.lo, o.count.hi), speed_m_s=o.speed_m_s,
                   radius_m=o.radius_m, approach_time_s=o.approach_time_s, miss_distance_m=o.miss_distance_m,
                   sensor_rate_hz=s.rate_hz, sensor_noise_m=s.noise_std_m, sensor_latency_s=s.latency_s,
                   delay_s=p.delay_s, plants=p.kinds, controllers=file.controllers,
                   goal_tolerance_m=file.goal_tolerance_m, escapable_only=file.escapable_only)

    def fingerprint(self) -> str:
        """Changes whenever anything that decides the scenarios changes (a resumed sweep must match it). The
        controllers are not in it: each record carries its own, and a changed or added controller is simply run;
        nor is `escapable_only`, which picks runs without changing any."""
        drawn = dataclasses.replace(self, runs=0, controllers=(), name="", description="", escapable_only=False)
        return hashlib.sha256(repr(drawn).encode()).hexdigest()[:16]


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


def sweep_from_dict(data: dict[str, Any], source: str) -> SweepSpec:
    """The sweep of a sweep file's table; every problem is a ConfigError naming `source`, the key and what to fix."""
    try:
        unknown = sorted(set(data) - set(SWEEP_KEYS))
        if unknown:
            raise ConfigError(f"unknown key(s) {', '.join(unknown)}; a sweep has: {', '.join(SWEEP_KEYS)}")
        entries = data.get("controllers", [])
        if not isinstance(entries, list):
            raise ConfigError("controllers must be an array of tables [[controllers]] with kind and horizon")
        controllers = tuple(from_table(ControllerChoice, t, f"controllers[{i}]") for i, t in enumerate(entries))
        tables = {key: from_table(cls, data.get(key, {}), key) for key, cls in TABLES.items()}
        scalars = {k: v for k, v in data.items() if k not in (*TABLES, "controllers")}
        file = from_table(SweepFile, scalars, "sweep", controllers=controllers, **tables)
        base = load_scenario(file.base)
        for i, choice in enumerate(file.controllers):  # as the runs make them
            try:
                choice.config(base.cell.controller)
            except ConfigError as e:
                raise ConfigError(f"[controllers[{i}]] {e}") from e
        for rate in (file.sensor.rate_hz.lo, file.sensor.rate_hz.hi):  # the cell checks its observer at each rate
            dataclasses.replace(base.cell, measurement_rate_hz=rate)
        return SweepSpec.of(file, Path(source).stem)
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from e
