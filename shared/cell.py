"""The deployment configuration of a cell: robot, limits, controller, obstacle slots, observer and perception.

A cell file (TOML, `fasm.scenarios/cells` or a path) holds what a real cell has and every service of it reads; a
scenario is an experiment on a cell (:mod:`fasm.scenario`). Units are SI.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple, Sequence

import numpy as np

from fasm.config import from_table
from fasm.controller_config import MPCConfig
from fasm.errors import ConfigError, ObserverError
from fasm.gpio_bound import GpioGains, gpio_bound
from fasm.messages import NAME, PHANTOM_SENSOR

if TYPE_CHECKING:
    from fasm.scenario import Scenario

CLOCKS = ("host", "sim")  # the stack clock: Unix time of the cell's hosts, or the simulation's time
# The UR gateway's caps when neither a flag nor a cell's [limits] gives one: speedJ's acceleration and the largest
# joint speed it passes on.
GATEWAY_DEFAULT_ACCEL_RAD_S2 = 1.4
GATEWAY_DEFAULT_MAX_SPEED_RAD_S = 0.6
ROS_TOPIC = re.compile(r"(/[A-Za-z_][A-Za-z0-9_]*)+")  # a fully qualified ROS 2 topic name
ROS_NODE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


@dataclass(frozen=True)
class ObserverSettings:
    """The GPIO observer's gains alpha, decay bound eta, initial error bound delta [cm] and its options."""

    alpha: tuple[float, ...] = (5.0, 10.0, 2.0)  # the GPIO's gains (alpha_1, alpha_2, alpha_3), per sample
    eta: float = 0.9999  # the bound on the spectral radius of the error matrix that the error bound uses
    delta_cm: float = 0.8  # the bound on the initial estimation error, in the paper's cm
    use_margin: bool = True  # add r_d to r_safe (the paper does); false sets r_d = 0
    start_at_rest: bool = False  # start from the first measurement at zero velocity (not the paper's: docs/SAFETY.md)


@dataclass(frozen=True)
class Limits:
    """The cell's caps, one value each for the controller's QP and the UR gateway's speedJ (None: not set here)."""

    accel_limit_rad_s2: float | None = None  # the joints' acceleration cap: the QP's rows and speedJ's acceleration
    max_speed_rad_s: float | None = None  # the joint speed cap: the QP's |u| bound and the gateway's largest speed

    def __post_init__(self) -> None:
        for name in ("accel_limit_rad_s2", "max_speed_rad_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name}={value!r}: expected a positive finite limit, or leave it out")


@dataclass(frozen=True)
class PerceptionSensor:
    """A source of obstacle measurements (docs/PERCEPTION.md): its clock's offset from the stack clock, the frame it
    reports in and where that frame is in W, and the radius of obstacles it gives none for.

    t_stack = t_sensor - clock_offset_s; a position p in `frame` is R(quat_W_wxyz) p + position_W_m in W.
    """

    sensor_id: str  # the id its measurements carry
    clock_offset_s: float = 0.0  # its clock minus the stack clock: t_stack = t_sensor - clock_offset_s
    description: str = ""  # what the sensor is
    frame: str = "W"  # the frame it reports in: "W", or a frame of its own placed in W below
    position_W_m: tuple[float, ...] = (0.0, 0.0, 0.0)  # the origin of its frame in W
    quat_W_wxyz: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0)  # the orientation of its frame in W (w, x, y, z)
    default_radius_m: float | None = None  # for measurements that carry no radius (radius_m = 0)

    def __post_init__(self) -> None:
        for name in ("sensor_id", "frame"):
            if not NAME.match(getattr(self, name)):
                raise ConfigError(f"{name}={getattr(self, name)!r}: expected 1-64 letters, digits, '-', '_' or '.' "
                                  "(the name measurements carry)")
        if len(self.position_W_m) != 3 or len(self.quat_W_wxyz) != 4 or not 0.9 < math.hypot(*self.quat_W_wxyz) < 1.1:
            raise ConfigError(f"sensor {self.sensor_id!r}: position_W_m needs 3 numbers [m] and quat_W_wxyz a unit "
                              f"quaternion (w, x, y, z), got {list(self.position_W_m)} and {list(self.quat_W_wxyz)}")
        if self.default_radius_m is not None and not self.default_radius_m > 0:
            raise ConfigError(f"sensor {self.sensor_id!r}: default_radius_m={self.default_radius_m}: expected a radius > 0 [m]")

    def to_world(self, frame: str, position: np.ndarray) -> np.ndarray:
        """A position [m] reported in `frame` ("W" or this sensor's frame), in W."""
        from fasm.rotations import rotation_matrix_from_quat_wxyz

        if frame == "W":
            return np.asarray(position, dtype=float)
        return rotation_matrix_from_quat_wxyz(np.asarray(self.quat_W_wxyz)) @ np.asarray(position, dtype=float) \
            + np.asarray(self.position_W_m)


@dataclass(frozen=True)
class Ros2Settings:
    """The ROS 2 bridge's side of the cell (`fasm ros2`, docs/ROS2.md): its ROS domain, node and topic names, and
    the sensor id of the obstacles it hears when a marker's namespace names none."""

    domain_id: int = 0  # the ROS_DOMAIN_ID of the cell's ROS 2 nodes, the first chunk of every rmw_zenoh key
    node_name: str = "fasm_bridge"  # the bridge's ROS 2 node name, as `ros2 node list` shows it
    joint_states_topic: str = "/joint_states"  # in: sensor_msgs/JointState of the arm, matched by joint name
    obstacles_topic: str = "/fasm/obstacles"  # in: visualization_msgs/MarkerArray of obstacle measurements
    goal_pose_topic: str = "/fasm/goal_pose"  # in: geometry_msgs/PoseStamped, the operator's reference pose
    command_topic: str = "/forward_velocity_controller/commands"  # out: std_msgs/Float64MultiArray joint velocities
    markers_topic: str = "/fasm/markers"  # out: visualization_msgs/MarkerArray of the estimates and their margins
    diagnostics_topic: str = "/fasm/diagnostics"  # out: diagnostic_msgs/DiagnosticArray of every control step
    world_frame: str = "base_link"  # the ROS frame that is FASM's world frame W (URDF base_link)
    sensor_id: str = "ros2"  # the sensor id of a marker whose ns is empty (the cell's [[perception]] lists it)
    state_timeout_s: float = 0.05  # a zero command when no joint state came this long [s]

    def __post_init__(self) -> None:
        if isinstance(self.domain_id, bool) or not 0 <= self.domain_id <= 232:
            raise ConfigError(f"domain_id={self.domain_id!r}: expected a ROS domain id from 0 to 232")
        topics = [f.name for f in dataclasses.fields(self) if f.name.endswith("_topic")]
        for name in topics:
            value = getattr(self, name)
            if not ROS_TOPIC.fullmatch(value):
                raise ConfigError(f"{name}={value!r}: expected a fully qualified ROS 2 topic such as /fasm/markers")
        if not ROS_NODE_NAME.fullmatch(self.node_name):
            raise ConfigError(f"node_name={self.node_name!r}: expected a ROS 2 node name (letters, digits, _)")
        if not NAME.match(self.sensor_id):
            raise ConfigError(f"sensor_id={self.sensor_id!r}: expected 1-64 letters, digits, '-', '_' or '.'")
        if not (math.isfinite(self.state_timeout_s) and self.state_timeout_s > 0):
            raise ConfigError(f"state_timeout_s={self.state_timeout_s!r}: expected a positive time [s]")


# The simulator's obstacle sensor and the phantom player (`fasm obstacles`): what a scenario's cell listens to.
SCENARIO_SENSORS = (PerceptionSensor("sim", description="the simulator's obstacle sensor"),
                    PerceptionSensor(PHANTOM_SENSOR, description="fasm obstacles: the scenario's obstacles played as measurements"))


@dataclass(frozen=True)
class Cell:
    """What a cell's services share. `controller` is the MPCConfig as the cell runs it: a [limits] value is its
    accel_limit_rad_s2 and u_max_rad_s. `sources` says which file each section came from (for messages). A cell is
    checked whole when made: its observer must give an error bound at its measurement rate."""

    name: str  # the cell's name (default: the file's name without .toml)
    robot: str = "ur5"  # the robot's key namespace: its keys are fasm/<robot>/...
    description: str = ""  # what the cell is
    limits: Limits = field(default_factory=Limits)
    controller: MPCConfig = field(default_factory=MPCConfig)
    obstacle_slots: int = 1  # the QP's obstacle rows: the obstacles nearest the arm take them, re-chosen every step
    observer: ObserverSettings = field(default_factory=ObserverSettings)
    measurement_rate_hz: float = 25.0  # the rate measurements arrive at: the observer's GPIO steps at its period
    perception: tuple[PerceptionSensor, ...] = ()
    track_timeout_s: float = 0.5  # a track without a measurement for this long ends
    # How far ahead of the host clock a sensor's measurements may come (or that plus track_timeout_s behind)
    # before the observer refuses the sensor.
    clock_tolerance_s: float = 0.1
    clock: str = "host"
    ros2: Ros2Settings = field(default_factory=Ros2Settings)
    sources: tuple[tuple[str, str], ...] = field(default=(), compare=False, repr=False)

    def __post_init__(self) -> None:
        if not self.robot or any(c in self.robot for c in "/*$# "):
            raise ConfigError(f"robot={self.robot!r}: expected a key namespace without / * $ # or spaces, e.g. \"ur5\"")
        if isinstance(self.obstacle_slots, bool) or not isinstance(self.obstacle_slots, int) or self.obstacle_slots < 1:
            raise ConfigError(f"obstacle_slots={self.obstacle_slots!r}: expected a whole number >= 1 (the QP's "
                              "obstacle rows; the nearest obstacles take them)")
        for name in ("measurement_rate_hz", "track_timeout_s", "clock_tolerance_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name}={value!r}: expected a positive finite number")
        if self.clock not in CLOCKS:
            raise ConfigError(f"clock={self.clock!r}: choose one of {', '.join(CLOCKS)}")
        ids = [s.sensor_id for s in self.perception]
        twice = sorted({i for i in ids if ids.count(i) > 1})
        if twice:
            raise ConfigError(f"perception sensor_id {', '.join(twice)} given more than once: each sensor once")
        _check_limits(self.limits, vars(self.controller))
        if not self.track_timeout_s > self.controller.estimate_max_age_s:
            raise ConfigError(
                f"track_timeout_s = {self.track_timeout_s} s does not exceed the controller's estimate_max_age_s = "
                f"{self.controller.estimate_max_age_s} s: a sensor that stops would end its track before the "
                "controller brakes on the stale estimate, and the obstacle would vanish from the QP instead; set "
                "track_timeout_s above estimate_max_age_s (or [controller] estimate_max_age_s below track_timeout_s)")
        try:
            gpio_bound(observer_gains(self))
        except ObserverError as e:
            raise ConfigError(f"[observer] gives no error bound at {self.measurement_rate_hz:g} Hz measurements (the "
                              f"GPIO steps at their period): {e}") from e

    def where(self, section: str, key: str = "") -> str:
        """Where a section (or one key of it) came from, e.g. "ur5-cell.toml [limits]"."""
        sources = dict(self.sources)
        return f"{sources.get(f'{section}.{key}', sources.get(section, self.name))} [{section}]"


def _check_limits(lim: Limits, controller: dict[str, Any]) -> None:
    """A [controller] (its keys and values) that plans with the [limits], or ConfigError naming the disagreement."""
    if lim.accel_limit_rad_s2 is not None:
        if controller.get("accel_limit_from_plant", False):
            raise ConfigError(f"[controller] accel_limit_from_plant = true and [limits] accel_limit_rad_s2 = "
                              f"{lim.accel_limit_rad_s2}: the QP plans with one cap; set accel_limit_from_plant = "
                              "false (a real arm's cap is the [limits] one)")
        if controller.get("accel_limit_rad_s2", lim.accel_limit_rad_s2) != lim.accel_limit_rad_s2:
            raise ConfigError(f"[controller] accel_limit_rad_s2 = {controller['accel_limit_rad_s2']} and [limits] "
                              f"accel_limit_rad_s2 = {lim.accel_limit_rad_s2} disagree: the controller and the "
                              "gateway share one cap; give it in [limits] only")
    if lim.max_speed_rad_s is not None and controller.get("u_max_rad_s", lim.max_speed_rad_s) != lim.max_speed_rad_s:
        raise ConfigError(f"[controller] u_max_rad_s = {controller['u_max_rad_s']} and [limits] max_speed_rad_s = "
                          f"{lim.max_speed_rad_s} disagree: the controller and the gateway share one speed cap; give "
                          "it in [limits] only")


class Cap(NamedTuple):
    """A cap [rad/s^2 or rad/s] (None: none) and where it came from."""

    value: float | None
    source: str


class Caps(NamedTuple):
    """The acceleration and speed caps the controller plans with (or the gateway applies), each with its source."""

    accel: Cap
    max_speed: Cap

    def to_json(self) -> dict[str, Any]:
        return {"accel_limit_rad_s2": self.accel.value, "accel_limit_source": self.accel.source,
                "max_speed_rad_s": self.max_speed.value, "max_speed_source": self.max_speed.source}

    def describe(self) -> str:
        return (f"acceleration {_cap_text(self.accel.value, 'rad/s^2')} ({self.accel.source}), "
                f"speed {_cap_text(self.max_speed.value, 'rad/s')} ({self.max_speed.source})")


def _cap_text(value: float | None, unit: str) -> str:
    return "none" if value is None else f"{value} {unit}"


def controller_caps(cell: Cell, plant_accel_rad_s2: float | None = None, plant_source: str = "",
                    accel: Cap | None = None, max_speed: Cap | None = None) -> Caps:
    """The caps the controller's QP plans with: `accel` / `max_speed` (a flag) if given, else the cell's [limits],
    else its [controller] (accel_limit_from_plant: the simulated plant's cap, `plant_accel_rad_s2`)."""
    c = cell.controller
    if accel is None:
        if cell.limits.accel_limit_rad_s2 is not None:
            accel = Cap(cell.limits.accel_limit_rad_s2, cell.where("limits", "accel_limit_rad_s2"))
        elif c.accel_limit_from_plant:
            if not plant_source:
                raise ConfigError(f"{cell.where('controller')}: accel_limit_from_plant = true, but a cell has no "
                                  "simulated plant: set [limits] accel_limit_rad_s2 (the arm's cap) and "
                                  "accel_limit_from_plant = false")
            accel = Cap(plant_accel_rad_s2, f"{plant_source} [plant] via accel_limit_from_plant")
        else:
            accel = Cap(c.accel_limit_rad_s2, cell.where("controller", "accel_limit_rad_s2"))
    if max_speed is None:
        if cell.limits.max_speed_rad_s is not None:
            max_speed = Cap(cell.limits.max_speed_rad_s, cell.where("limits", "max_speed_rad_s"))
        else:
            max_speed = Cap(c.u_max_rad_s, f"{cell.where('controller', 'u_max_rad_s')} u_max_rad_s")
    return Caps(accel, max_speed)


def gateway_caps(cell: Cell | None, accel: Cap | None = None, max_speed: Cap | None = None) -> Caps:
    """The caps the UR gateway drives speedJ with: a flag if given, else the cell's [limits], else its defaults."""
    lim = cell.limits if cell is not None else Limits()
    if accel is None:
        accel = (Cap(lim.accel_limit_rad_s2, cell.where("limits", "accel_limit_rad_s2"))
                 if cell is not None and lim.accel_limit_rad_s2 is not None
                 else Cap(GATEWAY_DEFAULT_ACCEL_RAD_S2, "the UR gateway's default"))
    if max_speed is None:
        max_speed = (Cap(lim.max_speed_rad_s, cell.where("limits", "max_speed_rad_s"))
                     if cell is not None and lim.max_speed_rad_s is not None
                     else Cap(GATEWAY_DEFAULT_MAX_SPEED_RAD_S, "the UR gateway's default"))
    return Caps(accel, max_speed)


def with_caps(config: MPCConfig, caps: Caps) -> MPCConfig:
    """`config` planning with `caps`: its acceleration rows at caps.accel (none: no rows), |u| <= caps.max_speed."""
    if caps.max_speed.value is None:
        raise ConfigError(f"the controller needs a speed cap; {caps.max_speed.source} gives none")
    return dataclasses.replace(config, accel_limit_rad_s2=caps.accel.value, accel_limit_from_plant=False,
                               u_max_rad_s=caps.max_speed.value)


CELL_KEYS = ("name", "robot", "description", "limits", "controller", "obstacle_slots", "observer",
             "measurement_rate_hz", "perception", "track_timeout_s", "clock_tolerance_s", "ros2")
CONTROLLER_NOT_IN_FILES = ("solver", "max_obstacles")  # controller settings no file sets: defaults, and the slots


def cell_from_dict(data: dict[str, Any], source: str, sources: dict[str, str] | None = None, clock: str = "host") -> Cell:
    """A Cell from a cell file's table; `sources` names the file of each section (default: `source`)."""
    unknown = sorted(set(data) - set(CELL_KEYS))
    if unknown:
        raise ConfigError(f"{source}: unknown key(s) {', '.join(unknown)}; a cell has: {', '.join(CELL_KEYS)}")
    file_name = source.rsplit("/", 1)[-1]
    sources = {s: file_name for s in ("limits", "controller", "observer", "perception")} | dict(sources or {})
    try:
        limits = from_table(Limits, data.get("limits", {}), "limits")
        table = data.get("controller", {})
        if not isinstance(table, dict):
            raise ConfigError(f"[controller] must be a table, got {table!r}")
        _check_limits(limits, table)  # the keys the file gives; then the [limits] are the controller's caps
        table = {**table, **{k: v for k, v in (("accel_limit_rad_s2", limits.accel_limit_rad_s2),
                                               ("u_max_rad_s", limits.max_speed_rad_s)) if v is not None}}
        controller = from_table(MPCConfig, table, "controller", skip=CONTROLLER_NOT_IN_FILES)
        perception = data.get("perception", [])
        if not isinstance(perception, list):
            raise ConfigError("perception must be an array of tables [[perception]] with sensor_id and clock_offset_s")
        sensors = tuple(from_table(PerceptionSensor, t, f"perception[{i}]") for i, t in enumerate(perception))
        scalars: dict[str, Any] = {k: data[k] for k in ("robot", "description", "obstacle_slots", "measurement_rate_hz",
                                        "track_timeout_s", "clock_tolerance_s") if k in data}
        scalars["name"] = data.get("name", file_name.removesuffix(".toml"))
        return from_table(Cell, scalars, "cell", limits=limits, controller=controller, perception=sensors,
                          observer=from_table(ObserverSettings, data.get("observer", {}), "observer"), clock=clock,
                          ros2=from_table(Ros2Settings, data.get("ros2", {}), "ros2"),
                          sources=tuple(sorted(sources.items())))
    except (ConfigError, TypeError, ValueError) as e:
        raise ConfigError(f"{source}: {e}") from e


def observer_gains(cell: Cell) -> GpioGains:
    """The GPIO gains of the cell's [observer] at its measurement period: the one place they are computed (a
    scenario's are its cell's, `Scenario.cell`, whose measurements come at the sensor's rate)."""
    o = cell.observer
    return GpioGains(tuple(o.alpha), 1.0 / cell.measurement_rate_hz, o.eta, o.delta_cm)


def observer_margin_m(cell: Cell) -> float:
    """The radius r_d [m] the cell's observer adds to every obstacle's margin (0 with use_margin = false)."""
    return gpio_bound(observer_gains(cell)).r_d_m if cell.observer.use_margin else 0.0


CAPS_KEYS = ("accel_limit_rad_s2", "accel_limit_source", "max_speed_rad_s", "max_speed_source")


def caps_from_table(table: Any, source: str) -> Caps:
    """The caps of a run file's [caps] (the keys of `Caps.to_json`, as the controller announces them; no
    accel_limit_rad_s2: no acceleration cap), or ConfigError naming the bad key."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [caps] must be a table with {', '.join(CAPS_KEYS)}, got {table!r}")
    unknown = sorted(set(table) - set(CAPS_KEYS))
    if unknown:
        raise ConfigError(f"{source}: [caps] unknown key(s) {', '.join(unknown)}; valid keys are: {', '.join(CAPS_KEYS)}")
    caps = []
    for value_key, source_key, unit in (("accel_limit_rad_s2", "accel_limit_source", "rad/s^2"),
                                        ("max_speed_rad_s", "max_speed_source", "rad/s")):
        value, where = table.get(value_key), table.get(source_key)
        if not isinstance(where, str) or not where:
            raise ConfigError(f"{source}: [caps] {source_key} = {where!r}: expected where {value_key} came from, "
                              "e.g. \"ur5-cell.toml [limits]\"")
        if value is None and value_key == "accel_limit_rad_s2":  # no acceleration cap
            caps.append(Cap(None, where))
        elif isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
            raise ConfigError(f"{source}: [caps] {value_key} = {value!r}: expected a positive finite cap [{unit}]")
        else:
            caps.append(Cap(float(value), where))
    return Caps(*caps)


def split_caps(data: dict[str, Any], source: str) -> tuple[dict[str, Any], Caps | None]:
    """A cell or scenario file's table without its [caps] (a run file's, which `fasm up` writes) and those caps
    (None: the file has none)."""
    if "caps" not in data:
        return data, None
    return {k: v for k, v in data.items() if k != "caps"}, caps_from_table(data["caps"], source)


class Run(NamedTuple):
    """A configuration as a service is given it: the cell, the scenario (None: a cell alone) and the caps in force
    (a run file's [caps], resolved once by `fasm up`; None: a file without them, whose caps each service resolves)."""

    cell: Cell
    scenario: Scenario | None
    caps: Caps | None


def caps_in_force(own: Caps, accel: Cap | None = None, max_speed: Cap | None = None) -> Caps:
    """`own` with a flag's cap where one is given."""
    return Caps(own.accel if accel is None else accel, own.max_speed if max_speed is None else max_speed)


def load_cell(name_or_path: str) -> Cell:
    """A cell: a built-in cell (`fasm scenarios list` lists them) or a cell file by path, or the cell of a scenario
    (built-in name or path)."""
    return load_cell_or_scenario(name_or_path)[0]


def load_cell_or_scenario(name_or_path: str, settings: Sequence[str] = ()):
    """(cell, scenario or None) of a cell or scenario name or path: what a service's positional argument names,
    with `settings` ("section.key=value", as `--set` takes them) applied to its file. A file is a cell file when it
    has no [task] (a scenario always has one)."""
    return load_run(name_or_path, settings)[:2]


def load_run(name_or_path: str, settings: Sequence[str] = ()) -> Run:
    """The cell, scenario or None and [caps] or None of a cell or scenario name or path (a run file `fasm up` wrote,
    or any cell or scenario file), with `settings` ("section.key=value") applied as `load_cell_or_scenario` does."""
    from fasm.scenario import apply_settings, builtin_names, read_toml, scenario_from_file

    def cell(data: dict[str, Any], source: str) -> Cell:
        if not settings:
            return cell_from_dict(data, source)
        try:
            return cell_from_dict(apply_settings(data, settings), source)
        except ConfigError as e:
            raise ConfigError(f"{e} (with --set {' '.join(settings)})") from e

    if name_or_path in builtin_names("cells"):
        data, source = read_toml(name_or_path, "cells", what="cell")
        data, caps = split_caps(data, source)
        return Run(cell(data, source), None, caps)
    data, source = read_toml(name_or_path)
    data, caps = split_caps(data, source)
    if name_or_path.endswith(".toml") and "task" not in data:
        return Run(cell(data, source), None, caps)
    scenario = scenario_from_file(data, source, settings)
    return Run(scenario.cell, scenario, caps)


MAX_CONTROL_RATE_HZ = 500.0  # the plant's joint state rate (the sim's, a UR e-Series's): no faster plan is news


def control_rate_hz(rate_hz: float | None, ts_s: float) -> float:
    """The controller's planning rate [Hz]: `rate_hz`, or by default 1 / ts_s (one MPC step per prediction step, the
    paper's 25 Hz at ts_s = 0.04); from 1 / ts_s (a slower plan would hold each command longer than the model's
    step, and a lockstep sim waits for every step) to the plant's 500 Hz."""
    floor = 1.0 / ts_s
    if rate_hz is None:
        return floor
    if not (math.isfinite(rate_hz) and floor - 1e-9 <= rate_hz <= MAX_CONTROL_RATE_HZ):
        raise ConfigError(f"--rate-hz {rate_hz}: expected a control rate from 1 / ts_s = {floor:g} Hz (ts_s = {ts_s} s) "
                          f"to the plant's {MAX_CONTROL_RATE_HZ:g} Hz")
    return float(rate_hz)
