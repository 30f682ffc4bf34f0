"""Every message of the distributed stack and its binary encoding.

Wire format: two bytes [schema version, message kind] and then the body, a tuple serialised with Zenoh's own
serialisation (`zenoh.ext.z_serialize`). Why that one: it ships inside eclipse-zenoh (no extra dependency), it is
typed (decoding checks the layout), and the Rust, C and C++ bindings read the same bytes, so a non-Python node can
join the stack. Every body starts with the sequence number and the source time [s]. Decoding checks version, kind,
layout, sizes and finiteness and raises MessageError; services drop and count such messages, never crash.
"""

from __future__ import annotations

import enum
import math
import re
import struct
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from fasm.errors import FasmError
from fasm.status import StepStatus

SCHEMA_VERSION = 5
N_JOINTS = 6
NAME = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")  # sensor ids and frame names
PHANTOM_SENSOR = "phantom"  # a sensor id starting so reports phantom obstacles (played to a real arm, not there)


class MessageError(FasmError, ValueError):
    """A payload that is not a valid message of the expected kind and version."""


def _shape_axis(half_axis_W) -> np.ndarray | None:
    """A shape field as ObstacleEstimate.half_axis_W: None for a sphere (empty)."""
    a = np.asarray(half_axis_W, dtype=float)
    return a if a.size else None


def _half_axis(name: str, half_axis_W) -> None:
    """A shape field: empty (a sphere) or a capsule's half-axis, a finite 3-vector [m]."""
    a = np.asarray(half_axis_W, dtype=float)
    if a.size not in (0, 3) or a.ndim != 1:
        raise MessageError(f"{name} has {a.size} values, expected 3 (a capsule's half-axis [m]) or none (a sphere)")
    if not np.isfinite(a).all():
        raise MessageError(f"{name} holds a non-finite value: {a.tolist()}")


def _vector(name: str, values, size: int | None) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    if a.ndim != 1 or (size is not None and a.size != size):
        raise MessageError(f"{name} has {a.size} values, expected {size}")
    if not np.isfinite(a).all():
        raise MessageError(f"{name} holds a non-finite value: {a.tolist()}")
    return a


def _varint(payload: bytes, pos: int) -> tuple[int, int]:
    """A LEB128 length prefix (Zenoh's serialisation of sequence lengths) at pos: (value, next position); one in more
    bytes than its value needs is refused (it is not what encode writes)."""
    value, shift = 0, 0
    while True:
        if pos >= len(payload) or shift > 63:
            raise MessageError("truncated or oversized length prefix")
        byte = payload[pos]
        value |= (byte & 0x7F) << shift
        pos += 1
        if not byte & 0x80:
            if byte == 0 and shift:
                raise MessageError("a length prefix in more bytes than its value needs")
            return value, pos
        shift += 7


def _check_lengths(cls, payload: bytes) -> int:
    """Walk the body's layout and refuse a length prefix that claims more bytes than the payload holds: the
    deserialiser would otherwise try to allocate what a hostile prefix claims (2**40 bytes aborts the process).
    The length of the message the payload holds."""
    pos = 2
    for name, wire in cls.WIRE.items():
        if wire in ("u64", "f64"):
            pos += 8
        elif wire == "bool":
            pos += 1
        else:
            n, pos = _varint(payload, pos)
            pos += n * (1 if wire == "str" or _is_enum(wire) else 8)
        if pos > len(payload):
            raise MessageError(f"{cls.__name__}.{name}: the payload ends before the field does")
    return pos


def _is_enum(wire) -> bool:
    """A wire type that is an Enum class: its value travels as a string."""
    return isinstance(wire, type) and issubclass(wire, enum.Enum)


def _member(cls, name: str, wire: type[enum.Enum], value: str):
    """The member of `wire` whose value is `value`, or MessageError naming the valid ones."""
    try:
        return wire(value)
    except ValueError:
        valid = ", ".join(str(m.value) for m in wire)
        raise MessageError(f"{cls.__name__}.{name} = {value!r} is not a {wire.__name__}; expected one of {valid}") from None


_LAYOUTS: dict = {}  # message class -> the tuple type z_deserialize reads its body as
_PACKED: dict = {}  # message class -> its _Packed, or None when a field has a variable size


@dataclass(frozen=True)
class _Packed:
    """The bytes of a message class whose every field has a fixed size (u64, f64, bool, a vector of a fixed length
    below 128): exactly what z_serialize writes for its tuple (little endian; a vector as its length in one LEB128
    byte and its values), header included, as one struct. The 500 Hz messages take this path: a struct packs and
    unpacks them about ten times faster than z_serialize's typed walk (tests/test_messages.py checks both agree)."""

    layout: struct.Struct
    fields: tuple  # (name, wire, first index, end index into the unpacked values), the length byte before a vector's


def _packed(cls) -> _Packed | None:
    """The struct of `cls`, or None when a field has a variable size (a string, an enum, an unsized vector)."""
    if cls in _PACKED:
        return _PACKED[cls]
    fmt, fields, i = "<BB", [], 2
    for name, wire in cls.WIRE.items():
        if wire in ("u64", "f64", "bool"):
            fmt += {"u64": "Q", "f64": "d", "bool": "B"}[wire]
            fields.append((name, wire, i, i + 1))
            i += 1
        elif isinstance(wire, tuple) and wire[1] < 128:
            fmt += f"B{wire[1]}d"
            fields.append((name, wire, i + 1, i + 1 + wire[1]))
            i += 1 + wire[1]
        else:
            _PACKED[cls] = None
            return None
    packed = _PACKED[cls] = _Packed(struct.Struct(fmt), tuple(fields))
    return packed


@dataclass(frozen=True)
class Message:
    """The base of every message: its kind, its wire layout, and the encoding and decoding they define."""

    KIND: ClassVar[int] = 0
    # field name -> wire type: "u64", "f64", "str", "bool", "vec", ("vec", size), or an Enum class (its value, a str)
    WIRE: ClassVar[dict] = {}

    def encode(self) -> bytes:
        packed = _packed(type(self))
        if packed is not None:
            flat: list = [SCHEMA_VERSION, self.KIND]
            for name, wire, _, _ in packed.fields:
                value = getattr(self, name)
                if isinstance(wire, tuple):
                    values = np.asarray(value, dtype=float).ravel()
                    if values.size != wire[1]:  # z_serialize writes it as it is, and the decoder refuses it
                        return self._encode_serialized()
                    flat += [wire[1], *values.tolist()]
                else:
                    flat.append(int(value) if wire == "u64" else float(value) if wire == "f64" else int(bool(value)))
            return packed.layout.pack(*flat)
        return self._encode_serialized()

    def _encode_serialized(self) -> bytes:
        """The payload through z_serialize (every class; the struct of `_packed` writes the same bytes)."""
        from zenoh.ext import UInt64, z_serialize

        body = []
        for name, wire in self.WIRE.items():
            value = getattr(self, name)
            if wire == "vec" or isinstance(wire, tuple):
                body.append(np.asarray(value, dtype=float).ravel().tolist())
            elif wire == "u64":
                body.append(UInt64(int(value)))
            elif wire == "f64":
                body.append(float(value))
            elif wire == "bool":
                body.append(bool(value))
            elif _is_enum(wire):
                body.append(str(wire(value).value))
            else:
                body.append(str(value))
        return bytes([SCHEMA_VERSION, self.KIND]) + z_serialize(tuple(body)).to_bytes()

    @classmethod
    def decode(cls, payload: bytes):
        """The message in `payload`, or MessageError naming what is wrong."""
        if len(payload) < 2:
            raise MessageError(f"{cls.__name__}: payload of {len(payload)} bytes is too short for a header")
        if payload[0] != SCHEMA_VERSION:
            raise MessageError(f"{cls.__name__}: schema version {payload[0]}, expected {SCHEMA_VERSION}")
        if payload[1] != cls.KIND:
            raise MessageError(f"{cls.__name__}: message kind {payload[1]}, expected {cls.KIND}")
        packed = _packed(cls)
        return cls._decode_serialized(payload) if packed is None else cls._decode_packed(packed, payload)

    @classmethod
    def _decode_serialized(cls, payload: bytes):
        """`decode` through z_deserialize (every class), the header checked."""
        from zenoh import ZBytes
        from zenoh.ext import UInt64, ZDeserializeError, z_deserialize

        # The decoder ignores bytes after the body: a payload must be exactly as long as its message's encoding.
        size = _check_lengths(cls, payload)
        if size != len(payload):
            raise MessageError(f"{cls.__name__}: {len(payload)} bytes where the message takes {size}")
        layout = _LAYOUTS.get(cls)
        if layout is None:
            types = {"u64": UInt64, "f64": float, "str": str, "bool": bool}
            fields = tuple(list[float] if isinstance(w, tuple) else str if _is_enum(w) else types.get(w, list[float])
                           for w in cls.WIRE.values())
            layout = _LAYOUTS[cls] = tuple[fields]  # type: ignore[valid-type]  # built at run time from WIRE
        try:
            body = z_deserialize(layout, ZBytes(bytes(payload[2:])))
        except (ZDeserializeError, ValueError, TypeError) as e:
            raise MessageError(f"{cls.__name__}: malformed body ({e})") from e
        values: dict[str, Any] = {}
        for (name, wire), value in zip(cls.WIRE.items(), body):
            if wire == "vec" or isinstance(wire, tuple):
                values[name] = _vector(f"{cls.__name__}.{name}", value, wire[1] if isinstance(wire, tuple) else None)
            elif wire == "u64":
                values[name] = int(value)
            elif wire == "f64":
                if not np.isfinite(value):
                    raise MessageError(f"{cls.__name__}.{name} = {value} is not finite")
                values[name] = float(value)
            elif _is_enum(wire):
                values[name] = _member(cls, name, wire, value)
            else:
                values[name] = value
        msg = cls(**values)
        msg.check()
        return msg

    @classmethod
    def _decode_packed(cls, packed: _Packed, payload: bytes):
        """`decode` of a class of fixed-size fields, the header checked: the same checks, the same messages."""
        if len(payload) != packed.layout.size:
            raise MessageError(f"{cls.__name__}: {len(payload)} bytes where the message takes {packed.layout.size}")
        flat = packed.layout.unpack(payload)
        values: dict[str, Any] = {}
        for name, wire, start, end in packed.fields:
            if isinstance(wire, tuple):
                if flat[start - 1] != wire[1]:
                    raise MessageError(f"{cls.__name__}.{name} has {flat[start - 1]} values, expected {wire[1]}")
                part = flat[start:end]
                if not all(map(math.isfinite, part)):
                    raise MessageError(f"{cls.__name__}.{name} holds a non-finite value: {list(part)}")
                values[name] = np.array(part)
            elif wire == "f64":
                if not math.isfinite(flat[start]):
                    raise MessageError(f"{cls.__name__}.{name} = {flat[start]} is not finite")
                values[name] = flat[start]
            elif wire == "bool":
                if flat[start] > 1:
                    raise MessageError(f"{cls.__name__}.{name}: byte {flat[start]} is not a bool")
                values[name] = bool(flat[start])
            else:
                values[name] = flat[start]
        msg = cls(**values)
        msg.check()
        return msg

    def check(self) -> None:
        """Checks beyond the layout (shapes that depend on other fields)."""


@dataclass(frozen=True)
class JointState(Message):
    """Measured joint angles [rad] and velocities [rad/s] of the arm at t_s (the plant's clock)."""

    KIND: ClassVar[int] = 1
    WIRE: ClassVar[dict] = {"seq": "u64", "t_s": "f64", "q_rad": ("vec", N_JOINTS), "qd_rad_s": ("vec", N_JOINTS)}
    seq: int
    t_s: float
    q_rad: np.ndarray
    qd_rad_s: np.ndarray


@dataclass(frozen=True)
class JointVelocityCommand(Message):
    """Joint velocities [rad/s] to apply, computed from the joint state numbered `state_seq`."""

    KIND: ClassVar[int] = 2
    WIRE: ClassVar[dict] = {"seq": "u64", "t_s": "f64", "state_seq": "u64", "u_rad_s": ("vec", N_JOINTS)}
    seq: int
    t_s: float
    state_seq: int
    u_rad_s: np.ndarray


@dataclass(frozen=True)
class ReferencePose(Message):
    """Desired end-effector pose in W: position [m] and unit quaternion (w, x, y, z)."""

    KIND: ClassVar[int] = 3
    WIRE: ClassVar[dict] = {"seq": "u64", "t_s": "f64", "position_W": ("vec", 3), "quat_wxyz": ("vec", 4)}
    seq: int
    t_s: float
    position_W: np.ndarray
    quat_wxyz: np.ndarray

    def check(self) -> None:
        if not 0.9 < float(np.linalg.norm(self.quat_wxyz)) < 1.1:
            raise MessageError(f"ReferencePose.quat_wxyz {self.quat_wxyz.tolist()} is not a unit quaternion")


@dataclass(frozen=True)
class ObstacleMeasurement(Message):
    """A sensed obstacle centre [m] in `frame`, sampled at t_s on the sensor `sensor_id`'s clock (docs/PERCEPTION.md).

    `frame` is "W" (the robot's world frame, URDF base_link) or the frame of the sensor, which the deployment
    configuration places in W. `radius_m` 0 means the sensor gives no radius: the sensor's configured one applies.
    `half_axis_W` is a capsule's half-axis a [m] in W (the segment [o - a, o + a] of radius radius_m), or empty for a
    sphere.
    """

    KIND: ClassVar[int] = 4
    WIRE: ClassVar[dict] = {"seq": "u64", "t_s": "f64", "obstacle_id": "u64", "radius_m": "f64", "position_W": ("vec", 3),
                            "sensor_id": "str", "frame": "str", "half_axis_W": "vec"}
    seq: int
    t_s: float
    obstacle_id: int
    radius_m: float
    position_W: np.ndarray  # in `frame`; named for the common case, W
    sensor_id: str = "sim"
    frame: str = "W"
    half_axis_W: np.ndarray | tuple = ()  # (3,) in W for a capsule, empty for a sphere

    @property
    def half_axis(self) -> np.ndarray | None:
        """The capsule's half-axis (3,) [m] in W, or None for a sphere."""
        return _shape_axis(self.half_axis_W)

    def check(self) -> None:
        _half_axis("ObstacleMeasurement.half_axis_W", self.half_axis_W)
        if not self.radius_m >= 0:
            raise MessageError(f"ObstacleMeasurement.radius_m = {self.radius_m}: expected a radius > 0, or 0 for none")
        for name in ("sensor_id", "frame"):
            if not NAME.match(getattr(self, name)):
                raise MessageError(f"ObstacleMeasurement.{name} = {getattr(self, name)!r}: expected 1-64 letters, "
                                   "digits, '-', '_' or '.'")


@dataclass(frozen=True)
class ObstacleEstimateMessage(Message):
    """The GPIO estimate D = [o, l_1, ..] (m x 3, row-major) valid at t_s, with the error bound r_d [m], and the
    shape: a capsule's half-axis [m] in W, or empty for a sphere."""

    KIND: ClassVar[int] = 5
    WIRE: ClassVar[dict] = {"seq": "u64", "t_s": "f64", "obstacle_id": "u64", "t_meas_s": "f64", "ts_s": "f64",
                            "radius_m": "f64", "r_d_m": "f64", "D": "vec", "half_axis_W": "vec"}
    seq: int
    t_s: float
    obstacle_id: int
    t_meas_s: float
    ts_s: float
    radius_m: float
    r_d_m: float
    D: np.ndarray
    half_axis_W: np.ndarray | tuple = ()  # (3,) in W for a capsule, empty for a sphere

    def check(self) -> None:
        _half_axis("ObstacleEstimateMessage.half_axis_W", self.half_axis_W)
        if self.D.size == 0 or self.D.size % 3:
            raise MessageError(f"ObstacleEstimateMessage.D has {self.D.size} values, expected a multiple of 3")
        if not (self.ts_s > 0 and self.radius_m > 0 and self.r_d_m >= 0):
            raise MessageError(f"ObstacleEstimateMessage: ts_s={self.ts_s}, radius_m={self.radius_m}, r_d_m={self.r_d_m} out of range")

    def to_estimate(self):
        from fasm.obstacle import ObstacleEstimate

        return ObstacleEstimate(self.obstacle_id, self.t_s, self.D.reshape(-1, 3), self.ts_s, self.radius_m, self.r_d_m,
                                _shape_axis(self.half_axis_W))


@dataclass(frozen=True)
class ControllerDiagnostics(Message):
    """One control step: H and gamma per (obstacle slot, point), row-major (n_obstacles x n_points), and more."""

    KIND: ClassVar[int] = 6
    WIRE: ClassVar[dict] = {"seq": "u64", "t_s": "f64", "state_seq": "u64", "n_obstacles": "u64", "n_points": "u64",
                            "H_m": "vec", "gamma": "vec", "u_rad_s": ("vec", N_JOINTS), "status": StepStatus,
                            "braking": "bool", "stale": "str", "iterations": "u64", "solve_time_ms": "f64",
                            "step_time_ms": "f64", "latency_ms": "f64", "n_unconsidered": "u64", "qp_status": "str",
                            "detail": "str"}
    seq: int
    t_s: float
    state_seq: int
    n_obstacles: int
    n_points: int
    H_m: np.ndarray
    gamma: np.ndarray
    u_rad_s: np.ndarray
    status: StepStatus  # the step's outcome (StepStatus.message says what it means for the arm)
    braking: bool
    stale: str  # "" or the inputs that were too old ("state", "obstacle 0", ...)
    iterations: int
    solve_time_ms: float
    step_time_ms: float
    latency_ms: float  # state arrival to command publication
    n_unconsidered: int = 0  # obstacles known but left out of the QP's slots (the nearest take them)
    qp_status: str = ""  # the solver's own exit word ("" when no solver ran)
    detail: str = ""  # why, where the status alone does not say (the reason an input was refused)

    def check(self) -> None:
        size = self.n_obstacles * self.n_points
        if self.H_m.size != size or self.gamma.size != size:
            raise MessageError(f"ControllerDiagnostics: H_m and gamma need {size} values, got {self.H_m.size} and {self.gamma.size}")


@dataclass(frozen=True)
class PlantTruth(Message):
    """What only the simulator knows: true obstacle centres (M x 3) and, per obstacle, the true minimum distance [m]
    between the robot's collision geometry and it (negative: penetration), the link of that minimum
    (`closest_links`: M link names joined by commas) and the minimum over the links no joint moves away (the base
    and the shoulder: `fixed_min_distance_m`, its link in `fixed_links`)."""

    KIND: ClassVar[int] = 7
    WIRE: ClassVar[dict] = {"seq": "u64", "t_s": "f64", "obstacles_W": "vec", "radii_m": "vec", "min_distance_m": "vec",
                            "closest_links": "str", "fixed_min_distance_m": "vec", "fixed_links": "str"}
    seq: int
    t_s: float
    obstacles_W: np.ndarray
    radii_m: np.ndarray
    min_distance_m: np.ndarray
    closest_links: str
    fixed_min_distance_m: np.ndarray
    fixed_links: str

    @staticmethod
    def _names(joined: str) -> tuple[str, ...]:
        return tuple(joined.split(",")) if joined else ()

    @property
    def links(self) -> tuple[str, ...]:
        """The closest link of each obstacle."""
        return self._names(self.closest_links)

    @property
    def fixed_link_names(self) -> tuple[str, ...]:
        """The closest of the fixed links to each obstacle."""
        return self._names(self.fixed_links)

    def check(self) -> None:
        m = self.radii_m.size
        if self.obstacles_W.size != 3 * m or self.min_distance_m.size != m or self.fixed_min_distance_m.size != m:
            raise MessageError(f"PlantTruth: {m} radii need {3 * m} centre values, {m} distances and {m} fixed-link "
                               "distances")
        for name, links in (("closest_links", self.links), ("fixed_links", self.fixed_link_names)):
            if len(links) != m or not all(NAME.match(link) for link in links):
                raise MessageError(f"PlantTruth: {name} {getattr(self, name)!r} must be {m} link names joined by commas")


@dataclass(frozen=True)
class ServiceStatus(Message):
    """A service's health: its state and how many messages it dropped, per reason (JSON text), and the configuration
    it runs with that others check (JSON text; "" for none). The controller's: {"accel_limit_rad_s2": ...,
    "accel_limit_source": "...", "max_speed_rad_s": ..., "max_speed_source": "..."}, the caps its QP plans with
    (null: none) and where each came from."""

    KIND: ClassVar[int] = 8
    WIRE: ClassVar[dict] = {"seq": "u64", "t_s": "f64", "service": "str", "state": "str", "dropped_json": "str",
                            "config_json": "str"}
    seq: int
    t_s: float
    service: str
    state: str
    dropped_json: str
    config_json: str = ""


ALL_MESSAGES = (JointState, JointVelocityCommand, ReferencePose, ObstacleMeasurement, ObstacleEstimateMessage,
                ControllerDiagnostics, PlantTruth, ServiceStatus)
