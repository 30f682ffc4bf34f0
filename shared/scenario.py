"""Scenarios: a cell (its controller and observer) and an experiment on it (a task, obstacles, plant and sensor).

A scenario is a TOML file; the paper's experiments are built in (`fasm.scenarios`). Its [controller] and [observer]
form its cell (:mod:`fasm.cell`), or `cell = "NAME-OR-PATH"` takes a cell file's, which the scenario's sections
override key by key. Units are SI, frame W.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import numbers
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from fasm.cell import (CONTROLLER_NOT_IN_FILES as NOT_IN_FILES, SCENARIO_SENSORS, Cap, Caps, Cell, ObserverSettings,
                       PerceptionSensor, cell_from_dict, controller_caps, split_caps)
from fasm.config import coerce, from_table
from fasm.controller_config import MPCConfig
from fasm.errors import ConfigError

if TYPE_CHECKING:
    from fasm.robot import RobotModel


@dataclass(frozen=True)
class Leg:
    """Track the pose (position_m, quat_wxyz) for duration_s seconds; quat_wxyz defaults to the task's."""

    position_m: tuple[float, ...]  # the end effector's reference position in W
    duration_s: float  # how long the leg's pose is the reference
    quat_wxyz: tuple[float, ...] | None = None  # its orientation, a unit quaternion (w, x, y, z); none: the task's

    def __post_init__(self) -> None:
        _check_vector("position_m", self.position_m, 3)
        if self.quat_wxyz is not None:
            _check_quat(self.quat_wxyz)
        if not self.duration_s > 0:
            raise ConfigError(f"duration_s={self.duration_s}: a leg must last a positive time [s]")


@dataclass(frozen=True)
class Task:
    """Start at a pose (position, orientation, the IK branch its seed picks), then track each leg's pose in turn."""

    start_position_m: tuple[float, ...]  # the end effector's start position in W
    quat_wxyz: tuple[float, ...]  # the start orientation and every leg's by default, a unit quaternion (w, x, y, z)
    ik_seed_rad: tuple[float, ...]  # picks the inverse-kinematics branch of the start pose (elbow up)
    legs: tuple[Leg, ...] = ()  # [[task.legs]]: the poses tracked in turn, at least one

    def __post_init__(self) -> None:
        _check_vector("start_position_m", self.start_position_m, 3)
        _check_quat(self.quat_wxyz)
        _check_vector("ik_seed_rad", self.ik_seed_rad, 6)
        if not self.legs:
            raise ConfigError("the task needs at least one [[task.legs]] entry with position_m and duration_s")

    @property
    def duration_s(self) -> float:
        return float(sum(leg.duration_s for leg in self.legs))

    def cut(self, duration_s: float) -> "Task":
        """The task's first `duration_s` seconds: legs past it dropped, the last one shortened."""
        legs, start = [], 0.0
        for leg in self.legs:
            if start >= duration_s - 1e-9:
                break
            legs.append(dataclasses.replace(leg, duration_s=min(leg.duration_s, duration_s - start)))
            start += leg.duration_s
        return dataclasses.replace(self, legs=tuple(legs))

    def leg_at(self, t_s: float) -> Leg:
        end = 0.0
        for leg in self.legs:
            end += leg.duration_s
            if t_s < end:
                return leg
        return self.legs[-1]

    def target_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference position [m] and unit quaternion (w, x, y, z) at time t_s."""
        leg = self.leg_at(t_s)
        quat = np.asarray(leg.quat_wxyz if leg.quat_wxyz is not None else self.quat_wxyz, dtype=float)
        return np.asarray(leg.position_m, dtype=float), quat / np.linalg.norm(quat)


@dataclass(frozen=True)
class PlantSettings:
    """Kinematic plant: joint velocities track the command with a delay, a first-order lag and an acceleration cap."""

    substep_s: float = 0.002  # the plant's integration step
    delay_s: float = 0.0  # the actuation delay before a command acts
    lag_s: float = 0.0  # the time constant of the first-order lag of the joint velocities behind the command
    accel_limit_rad_s2: float | None = None  # the joints' acceleration cap; none: no cap

    def __post_init__(self) -> None:
        if not self.substep_s > 0:
            raise ConfigError(f"substep_s={self.substep_s}: expected a positive time step [s]")
        if self.delay_s < 0 or self.lag_s < 0:
            raise ConfigError(f"delay_s={self.delay_s}, lag_s={self.lag_s}: expected times >= 0 s")
        if self.accel_limit_rad_s2 is not None and not self.accel_limit_rad_s2 > 0:
            raise ConfigError(f"accel_limit_rad_s2={self.accel_limit_rad_s2}: expected a positive limit [rad/s^2]")


@dataclass(frozen=True)
class SensorSettings:
    """Obstacle position sensor: sample rate, Gaussian noise per axis, and the latency until a sample is seen."""

    rate_hz: float = 25.0  # the sample rate (the observer's GPIO steps at its period)
    noise_std_m: float = 0.0  # the standard deviation of the Gaussian noise on each axis of a sample
    latency_s: float = 0.0  # the time from a sample to its arrival
    seed: int = 0  # the noise's random seed

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ConfigError(f"rate_hz={self.rate_hz}: expected a positive sample rate [Hz]")
        if self.noise_std_m < 0 or self.latency_s < 0:
            raise ConfigError(f"noise_std_m={self.noise_std_m}, latency_s={self.latency_s}: expected values >= 0")


OBSTACLE_SHAPES = ("sphere", "capsule")


@dataclass(frozen=True)
class ObstacleSettings:
    """An obstacle moving at constant velocity from position_m, or along waypoints [[t_s, x, y, z], ...] (linear
    between them, at rest after the last): a sphere of radius_m around that centre, or with shape = "capsule" the
    points within radius_m of the segment [centre - a, centre + a], a = half_axis_m in W (it translates, it does
    not turn)."""

    radius_m: float  # the sphere's radius, or the capsule's around its segment
    position_m: tuple[float, ...] = ()  # the centre at t = 0 in W (with velocity_m_s; or give waypoints)
    velocity_m_s: tuple[float, ...] = (0.0, 0.0, 0.0)  # the constant velocity of the centre in W
    waypoints: tuple[tuple[float, ...], ...] = ()  # rows [t_s, x, y, z] [s, m] with rising times, instead of position_m
    shape: str = "sphere"  # "capsule": the points within radius_m of a segment (half_axis_m)
    half_axis_m: tuple[float, ...] = ()  # a capsule's half-axis a in W: the segment [centre - a, centre + a]

    def __post_init__(self) -> None:
        if not self.radius_m > 0:
            raise ConfigError(f"radius_m={self.radius_m}: expected a positive radius [m]")
        if self.shape not in OBSTACLE_SHAPES:
            raise ConfigError(f"shape={self.shape!r}: choose one of {', '.join(OBSTACLE_SHAPES)}")
        if self.shape == "capsule":
            _check_vector("half_axis_m", self.half_axis_m, 3)
            if not np.isfinite(self.half_axis_m).all():
                raise ConfigError(f"half_axis_m={list(self.half_axis_m)}: expected finite numbers [m]")
        elif self.half_axis_m:
            raise ConfigError(f"half_axis_m={self.half_axis_m}: only a capsule has an axis (set shape = \"capsule\")")
        if self.waypoints:
            if self.position_m:
                raise ConfigError("give an obstacle either position_m (with velocity_m_s) or waypoints, not both")
            times = [w[0] for w in self.waypoints]
            if any(len(w) != 4 for w in self.waypoints) or times != sorted(times) or len(set(times)) != len(times):
                raise ConfigError(f"waypoints={self.waypoints}: expected rows [t_s, x, y, z] with rising times")
        else:
            _check_vector("position_m", self.position_m, 3)
            _check_vector("velocity_m_s", self.velocity_m_s, 3)

    @property
    def half_axis_W(self) -> np.ndarray | None:
        """The capsule's half-axis a (3,) [m] in W; None for a sphere."""
        return np.asarray(self.half_axis_m, dtype=float) if self.shape == "capsule" else None

    def position_at(self, t_s: float) -> np.ndarray:
        """The centre (3,) [m] at time t_s."""
        if self.waypoints:
            w = np.asarray(self.waypoints)
            return np.array([np.interp(t_s, w[:, 0], w[:, i]) for i in (1, 2, 3)])
        return np.asarray(self.position_m) + t_s * np.asarray(self.velocity_m_s)

    def positions_at(self, times_s: np.ndarray) -> np.ndarray:
        """Centres (len(times_s), 3) [m] at many times: position_at, vectorised."""
        t = np.asarray(times_s, dtype=float)
        if self.waypoints:
            w = np.asarray(self.waypoints)
            return np.stack([np.interp(t, w[:, 0], w[:, i]) for i in (1, 2, 3)], axis=-1)
        return np.asarray(self.position_m) + t[:, None] * np.asarray(self.velocity_m_s)


@dataclass(frozen=True)
class Experiment:
    """What a scenario adds to its cell: the task, the simulated plant, the obstacle sensor and the obstacles."""

    task: Task
    plant: PlantSettings = field(default_factory=PlantSettings)
    sensor: SensorSettings = field(default_factory=SensorSettings)
    obstacles: tuple[ObstacleSettings, ...] = ()


EXPERIMENT_SECTIONS = tuple(f.name for f in dataclasses.fields(Experiment))
CELL_PARTS = ("controller", "observer")  # what `Scenario.replace` replaces inside the cell


@dataclass(frozen=True)
class Scenario:
    """An experiment on a cell: `cell` is the cell it runs (its controller and observer, measurements at the sensor's
    rate, the simulation's clock), `experiment` the task, plant, sensor and obstacles."""

    name: str  # the scenario's name (default: the file's name without .toml)
    cell: Cell
    experiment: Experiment
    description: str = ""  # what the scenario is, one line
    cell_file: str = ""  # the cell file named by `cell = ...` ("": none)
    # True: the scenario's own cell, made of its [controller] and [observer] alone, named as the scenario, with one
    # obstacle slot per obstacle; false: a cell file's or the scenario's cell sections' (obstacle_slots, [limits], ...).
    own_cell: bool = True
    source: str = field(default="", compare=False)  # the file it was read from, for messages

    @property
    def task(self) -> Task:
        return self.experiment.task

    @property
    def plant(self) -> PlantSettings:
        return self.experiment.plant

    @property
    def sensor(self) -> SensorSettings:
        return self.experiment.sensor

    @property
    def obstacles(self) -> tuple[ObstacleSettings, ...]:
        return self.experiment.obstacles

    def replace(self, **sections: Any) -> "Scenario":
        """The scenario with `sections` replaced: controller and observer inside its cell, task, plant, sensor and
        obstacles inside its experiment, the rest (name, description, cell, experiment, ...) as fields. Its cell
        follows: measurements at the sensor's rate, and an own cell's name, description and obstacle slots (a
        `cell` given is taken as a cell file's, as with `cell = ...`)."""
        if "cell" in sections:
            sections.setdefault("own_cell", False)
        parts = {k: sections.pop(k) for k in CELL_PARTS if k in sections}
        changes = {k: sections.pop(k) for k in EXPERIMENT_SECTIONS if k in sections}
        experiment = dataclasses.replace(sections.pop("experiment", self.experiment), **changes)
        scenario = dataclasses.replace(self, experiment=experiment, **sections)
        cell = scenario.cell
        return dataclasses.replace(scenario, cell=run_cell(
            None if scenario.own_cell else cell, experiment, parts.get("controller", cell.controller),
            parts.get("observer", cell.observer), scenario.name, scenario.description, scenario.source_name))

    @property
    def source_name(self) -> str:
        """The scenario's file name, e.g. "exp1-large-fast.toml" (for messages)."""
        return _file_name(self.source, self.name)

    def controller_settings(self, max_obstacles: int | None = None) -> MPCConfig:
        """[controller] as the controller runs it in this scenario: `max_obstacles` obstacle slots (default the
        cell's), and with accel_limit_from_plant the plant's acceleration cap as its own (none for a plant without
        one)."""
        slots = self.cell.obstacle_slots if max_obstacles is None else max_obstacles
        c = dataclasses.replace(self.cell.controller, max_obstacles=slots)
        if c.accel_limit_from_plant:
            c = dataclasses.replace(c, accel_limit_rad_s2=self.plant.accel_limit_rad_s2, accel_limit_from_plant=False)
        return c

    def controller_caps(self, accel: Cap | None = None, max_speed: Cap | None = None) -> Caps:
        """The caps the controller plans with in this scenario and where each came from (a flag's if given)."""
        return controller_caps(self.cell, self.plant.accel_limit_rad_s2, self.source_name, accel, max_speed)


def _file_name(source: str, name: str) -> str:
    return (source or f"{name}.toml").rsplit("/", 1)[-1]


def run_cell(base: Cell | None, experiment: Experiment, controller: MPCConfig, observer: ObserverSettings,
             name: str, description: str, where: str) -> Cell:
    """The cell an experiment runs: `base` (a cell file's or the scenario's cell sections') with `controller`,
    `observer`, the sensor's measurement rate, the simulation's clock and the simulator's sensors beside its own;
    or (None) the scenario's own cell of `controller` and `observer` alone, named `name`, one obstacle slot per
    obstacle, both from file `where`."""
    rate_hz = experiment.sensor.rate_hz
    if base is None:
        return Cell(name=name, description=description, controller=controller,
                    obstacle_slots=max(1, len(experiment.obstacles)), observer=observer, measurement_rate_hz=rate_hz,
                    perception=SCENARIO_SENSORS, clock="sim", sources=(("controller", where), ("observer", where)))
    listed = {p.sensor_id for p in base.perception}
    perception = base.perception + tuple(p for p in SCENARIO_SENSORS if p.sensor_id not in listed)
    return dataclasses.replace(base, controller=controller, observer=observer, measurement_rate_hz=rate_hz,
                               perception=perception, clock="sim")


def listed_perception(cell: Cell) -> tuple[PerceptionSensor, ...]:
    """The sensors a scenario's files list for its cell: the cell's without the simulator's sensors that
    `run_cell` added after them (an own cell lists none)."""
    sensors = cell.perception
    for added in (SCENARIO_SENSORS, SCENARIO_SENSORS[1:], SCENARIO_SENSORS[:1]):
        head, tail = sensors[: len(sensors) - len(added)], sensors[len(sensors) - len(added):]
        if tail == added and not {p.sensor_id for p in added} & {p.sensor_id for p in head}:
            return head
    return sensors


def _check_vector(name: str, value: tuple[float, ...], size: int) -> None:
    if len(value) != size:
        raise ConfigError(f"{name}={list(value)}: expected {size} numbers")


def _check_quat(value: tuple[float, ...]) -> None:
    _check_vector("quat_wxyz", value, 4)
    if not 0.9 < float(np.linalg.norm(value)) < 1.1:
        raise ConfigError(f"quat_wxyz={list(value)}: expected a unit quaternion (w, x, y, z), norm {np.linalg.norm(value):.3f}")


# What a scenario sets of its cell (a cell file's sections and keys; [[perception]] replaces the cell's list).
CELL_SECTIONS = ("controller", "observer", "limits", "obstacle_slots", "perception", "track_timeout_s", "clock_tolerance_s")
SECTIONS = ("name", "description", "cell", "task", *CELL_SECTIONS, "plant", "sensor", "obstacles")


def _scenario_cell(data: dict[str, Any], source: str, n_obstacles: int) -> tuple[str, Cell | None]:
    """The `cell = ...` a scenario names and the cell its sections make of it (None: a scenario with only
    [controller] and [observer] of the cell's sections, whose cell is made of them)."""
    cell_file = data.get("cell", "")
    if not isinstance(cell_file, str):
        raise ConfigError(f"cell = {cell_file!r}: expected the name of a built-in cell or the path of a cell file")
    if not cell_file and not (set(CELL_SECTIONS) - {"controller", "observer"}) & set(data):
        return "", None
    here = Path(source).name
    if cell_file:
        table, cell_source = read_toml(cell_file, "cells", what="cell")
        if "task" in table:
            raise ConfigError(f"cell = {cell_file!r} is a scenario, not a cell file (a cell file has no [task])")
        table = {k: dict(v) if isinstance(v, dict) else v for k, v in table.items()}
        sources = {s: Path(cell_source).name for s in ("limits", "controller", "observer", "perception")}
    else:
        table, cell_source = {"name": data.get("name", Path(source).stem), "obstacle_slots": max(1, n_obstacles)}, source
        sources = {}
    for section in CELL_SECTIONS:
        if section not in data:
            continue
        if isinstance(data[section], dict) and isinstance(table.get(section), dict):
            table[section] = {**table[section], **data[section]}
            sources.update({f"{section}.{key}": here for key in data[section]})
        else:
            table[section] = data[section]
            sources[section] = here
    try:
        return cell_file, cell_from_dict(table, cell_source, sources, clock="sim")
    except ConfigError as e:
        raise ConfigError(f"the cell of the scenario: {e}") from e


def scenario_from_dict(data: dict[str, Any], source: str) -> Scenario:
    """The scenario of a scenario file's table; every problem is a ConfigError naming `source`."""
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {', '.join(unknown)}; a scenario has: {', '.join(SECTIONS)}")
    try:
        if "task" not in data:
            raise ConfigError("the [task] table is missing")
        task_table = dict(data["task"])
        legs = task_table.pop("legs", [])
        if not isinstance(legs, list):
            raise ConfigError("task.legs must be an array of tables [[task.legs]]")
        legs = tuple(from_table(Leg, leg, f"task.legs[{i}]") for i, leg in enumerate(legs))
        task = from_table(Task, task_table, "task", legs=legs)
        obstacles = []
        for i, table in enumerate(data.get("obstacles", [])):
            table = dict(table)
            rows = table.pop("waypoints", [])
            if not isinstance(rows, list) or not all(isinstance(r, list) for r in rows):
                raise ConfigError(f"obstacles[{i}].waypoints must be a list of [t_s, x, y, z] rows")
            rows = tuple(coerce(row, tuple[float, ...], f"obstacles[{i}].waypoints[{j}]") for j, row in enumerate(rows))
            obstacles.append(from_table(ObstacleSettings, table, f"obstacles[{i}]", waypoints=rows))
        experiment = Experiment(task=task, plant=from_table(PlantSettings, data.get("plant", {}), "plant"),
                                sensor=from_table(SensorSettings, data.get("sensor", {}), "sensor"),
                                obstacles=tuple(obstacles))
        name, description = str(data.get("name", Path(source).stem)), str(data.get("description", ""))
        cell_file, base = _scenario_cell(data, source, len(obstacles))
        if base is not None:
            controller, observer = base.controller, base.observer
        else:
            controller = from_table(MPCConfig, data.get("controller", {}), "controller", skip=NOT_IN_FILES)
            observer = from_table(ObserverSettings, data.get("observer", {}), "observer")
        # the cell it runs, made and so checked (the observer's bound at the sensor's rate)
        cell = run_cell(base, experiment, controller, observer, name, description, _file_name(source, name))
        return Scenario(name=name, cell=cell, experiment=experiment, description=description, cell_file=cell_file,
                        own_cell=base is None, source=source)
    except (ConfigError, TypeError, ValueError) as e:
        raise ConfigError(f"{source}: {e}") from e


def builtin_names(folder: str = "") -> list[str]:
    """Names of the TOML files shipped in `fasm.scenarios` (or its sub-folder `folder`, e.g. "sweeps")."""
    files = importlib.resources.files("fasm.scenarios")
    files = files / folder if folder else files
    return sorted(p.name[: -len(".toml")] for p in files.iterdir() if p.name.endswith(".toml"))


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with FASM."""
    return builtin_names()


def read_toml(name_or_path: str, folder: str = "", what: str = "scenario") -> tuple[dict[str, Any], str]:
    """The table of a built-in file by name (in `fasm.scenarios/folder`) or of a .toml file by path, and where it
    came from; a missing file or bad TOML is a ConfigError that lists the built-in ones."""
    path = Path(name_or_path)
    names = ", ".join(builtin_names(folder))
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ConfigError(f"{what} file {path} does not exist; built-in {what}s are: {names}")
        text, source = path.read_text(), str(path)
    else:
        root = importlib.resources.files("fasm.scenarios")
        resource = (root / folder if folder else root) / f"{name_or_path}.toml"
        if not resource.is_file():
            raise ConfigError(f"no built-in {what} named {name_or_path!r}; choose one of {names} or give the path of a .toml file")
        text, source = resource.read_text(), f"{folder}/{name_or_path}.toml" if folder else f"{name_or_path}.toml"
    try:
        return tomllib.loads(text), source
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source} is not valid TOML: {e}") from e


SETTABLE = ("task", "controller", "observer", "plant", "sensor")


def apply_settings(data: dict[str, Any], settings: Sequence[str]) -> dict[str, Any]:
    """`data` (a scenario's TOML table) with every "section.key=value" of `settings` set; the value is TOML
    (0.01, true, [0.0, 0.1, 0.0], "brake"). The scenario built from the result checks keys and values as a file's."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for setting in settings:
        key, sep, text = setting.partition("=")
        key = key.strip()
        section, dot, name = key.partition(".")
        name = name.strip()
        if not sep or not dot or not name or "." in name:
            raise ConfigError(f"--set {setting!r}: expected SECTION.KEY=VALUE, e.g. sensor.noise_std_m=0.002 "
                              "(a scenario's name, description, legs and obstacles are edited in its file)")
        if section not in SETTABLE or (section, name) == ("task", "legs"):
            raise ConfigError(f"--set {setting!r}: {key} cannot be set; set a key of {', '.join(SETTABLE)} "
                              "(edit obstacles and legs in the scenario file: `fasm scenarios show NAME > my.toml`)")
        try:
            parsed = tomllib.loads(f"value = {text.strip()}")
        except tomllib.TOMLDecodeError:
            parsed = {}
        if set(parsed) != {"value"}:  # not a value, or more than one line of TOML
            raise ConfigError(f"--set {setting!r}: {text.strip()!r} is not one TOML value; write a number (0.01), "
                              'true/false, a list ([0.0, 0.1, 0.0]) or a quoted string ("brake")')
        data.setdefault(section, {})[name] = parsed["value"]
    return data


def flag_settings(*, controller: str | None = None, horizon: int | None = None, p_gamma: float | None = None,
                  delay_s: float | None = None) -> tuple[str, ...]:
    """The settings ("section.key=value", as `--set` takes them) that the command line's flags --controller,
    --horizon, --p-gamma and --delay-s stand for; a flag not given (None) sets nothing."""
    if delay_s is not None and delay_s < 0:
        raise ConfigError(f"--delay-s {delay_s}: expected a delay >= 0 s")
    values = (("controller.kind", controller), ("controller.horizon", horizon),
              ("controller.p_gamma", None if p_gamma is None else float(p_gamma)),
              ("plant.delay_s", None if delay_s is None else float(delay_s)))
    return tuple(f"{key}={_toml_value(value)}" for key, value in values if value is not None)


def load_scenario(name_or_path: str, settings: Sequence[str] = ()) -> Scenario:
    """A built-in scenario by name, or a scenario file by path (a run file's [caps] aside: the controller's and the
    gateway's, `fasm.cell.load_run`), with `settings` ("section.key=value") applied."""
    data, source = read_toml(name_or_path)
    return scenario_from_file(split_caps(data, source)[0], source, settings)


def scenario_from_file(data: dict[str, Any], source: str, settings: Sequence[str] = ()) -> Scenario:
    """The scenario of a scenario file's table read from `source`, with `settings` applied."""
    if settings:
        # the name stays the file's: the source named below is not a file
        data = {"name": Path(source).stem} | apply_settings(data, settings)
        source = f"{source} with --set {' '.join(settings)}"
    return scenario_from_dict(data, source)


def _toml_string(text: str) -> str:
    """A TOML basic string: quote, backslash and control characters escaped, everything else as it is."""
    escaped = (c if c not in '"\\' and c >= " " and c != "\x7f" else f"\\u{ord(c):04x}" for c in text)
    return '"' + "".join(escaped) + '"'


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        return repr(float(value))  # repr of a float reads back as the same double
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"{value!r} has no TOML form here")


def _toml_table(obj: Any, skip: tuple[str, ...] = ()) -> list[str]:
    """`key = value` lines of a settings dataclass; None (the default of every optional key) is left out."""
    return [f"{f.name} = {_toml_value(getattr(obj, f.name))}" for f in dataclasses.fields(obj)
            if f.name not in skip and getattr(obj, f.name) is not None]


def scenario_to_toml(scenario: Scenario) -> str:
    """The scenario as a file `load_scenario` reads back to an equal Scenario (the controller's solver settings and
    max_obstacles, which no file sets, excepted), every key written out, defaults included."""
    lines = [f"name = {_toml_value(scenario.name)}", f"description = {_toml_value(scenario.description)}"]
    if scenario.cell_file:
        lines.append(f"cell = {_toml_value(scenario.cell_file)}")
    cell = scenario.cell
    if not scenario.own_cell:
        lines += [f"obstacle_slots = {cell.obstacle_slots}", f"track_timeout_s = {_toml_value(cell.track_timeout_s)}",
                  f"clock_tolerance_s = {_toml_value(cell.clock_tolerance_s)}"]
        limits = _toml_table(cell.limits)
        lines += ["", "[limits]"] + limits if limits else []
    lines += ["", "[task]"] + _toml_table(scenario.task, skip=("legs",))
    for leg in scenario.task.legs:
        lines += ["", "[[task.legs]]"] + _toml_table(leg)
    for section, part in (("controller", cell.controller), ("observer", cell.observer), ("plant", scenario.plant),
                          ("sensor", scenario.sensor)):
        lines += ["", f"[{section}]"] + _toml_table(part, skip=NOT_IN_FILES)
    for obstacle in scenario.obstacles:
        skip: tuple[str, ...] = ("position_m", "velocity_m_s") if obstacle.waypoints else ("waypoints",)
        skip += ("shape", "half_axis_m") if obstacle.shape == "sphere" else ()
        lines += ["", "[[obstacles]]"] + _toml_table(obstacle, skip=skip)
    for sensor in listed_perception(cell):
        lines += ["", "[[perception]]"] + _toml_table(sensor)
    return "\n".join(lines) + "\n"


def caps_to_toml(caps: Caps) -> str:
    """The [caps] table of a run file (`fasm.cell.caps_from_table` reads it back): each cap and where it came from;
    no acceleration cap leaves accel_limit_rad_s2 out."""
    lines = [f"{key} = {_toml_value(value)}" for key, value in caps.to_json().items() if value is not None]
    return "\n".join(["[caps]"] + lines) + "\n"


def cell_to_toml(cell: Cell) -> str:
    """The cell as a cell file `fasm.cell.load_cell` reads back to an equal Cell (its clock, host for every cell
    file, excepted), every key written out: [controller] holds the [limits] values, as a loaded cell's does."""
    lines = [f"{key} = {_toml_value(getattr(cell, key))}" for key in
             ("name", "robot", "description", "obstacle_slots", "measurement_rate_hz", "track_timeout_s",
              "clock_tolerance_s")]
    limits = _toml_table(cell.limits)
    lines += ["", "[limits]"] + limits if limits else []
    for section in ("controller", "observer"):
        lines += ["", f"[{section}]"] + _toml_table(getattr(cell, section), skip=NOT_IN_FILES)
    for sensor in cell.perception:
        lines += ["", "[[perception]]"] + _toml_table(sensor)
    ros2 = _toml_table(cell.ros2)
    lines += ["", "[ros2]"] + ros2 if ros2 else []
    return "\n".join(lines) + "\n"


def initial_configuration(scenario: Scenario, robot: RobotModel) -> np.ndarray:
    """The joint angles [rad] of the task's start pose, on the inverse-kinematics branch that ik_seed_rad picks."""
    task = scenario.task
    q0 = robot.inverse_kinematics(np.array(task.start_position_m), np.array(task.quat_wxyz) / np.linalg.norm(task.quat_wxyz), np.array(task.ik_seed_rad))
    c = scenario.cell.controller
    lo, hi = np.array(c.joint_min_rad), np.array(c.joint_max_rad)
    if np.any(q0 < lo) or np.any(q0 > hi):
        raise ConfigError(
            f"{scenario.name}: the start pose's inverse kinematics from ik_seed_rad gives q={np.round(q0, 3).tolist()}, "
            "outside the joint box; change ik_seed_rad to pick another branch"
        )
    return q0
