"""The bridge's pure core: ROS 2 messages to FASM's and back, and the gate every command to the arm passes.

No Zenoh. In: sensor_msgs/JointState (matched to the UR5's joints by name) to :class:`fasm.messages.JointState`,
visualization_msgs/MarkerArray to :class:`fasm.messages.ObstacleMeasurement` (SPHERE: a sphere, its radius half of
scale.x; CYLINDER: a capsule whose segment runs along the marker's z axis, scale.z long, its radius half of
scale.x), geometry_msgs/PoseStamped to :class:`fasm.messages.ReferencePose` after :func:`fasm.goal.check_goal`. Out:
joint velocities as std_msgs/Float64MultiArray in ur_robot_driver's joint order, the observer's estimates and the
barrier points as a MarkerArray, each control step as a diagnostic_msgs/DiagnosticArray.

:class:`CommandGate` applies the UR gateway's command policy (:mod:`fasm.command_policy`) for a controller that
cannot refuse a command itself (forward_velocity_controller holds the last command it got, for ever): no motion
command before a fresh joint state and a live controller; a zero command when the joint states go stale, when the
controller's liveliness goes, when a command exceeds the speed cap (refused, counted, said once) and at the end.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from fasm.command_policy import CAUSES, Event, Hold, Watchdog, refusing, speed_refusal, transition
from fasm.errors import WireError
from fasm.holds import HoldCause
from fasm.messages import (ControllerDiagnostics, JointState, MessageError, ObstacleEstimateMessage,
                           ObstacleMeasurement, ReferencePose)
from fasm.robot import JOINT_NAMES
from fasm.rotations import rotation_matrix_from_quat_wxyz

if TYPE_CHECKING:
    from fasm.ros2.messages import Codec

SPHERE, CYLINDER, LINE_LIST, SPHERE_LIST = 2, 3, 5, 7  # visualization_msgs/Marker types
ADD, DELETE, DELETEALL = 0, 2, 3  # visualization_msgs/Marker actions
DIAGNOSTIC_OK, DIAGNOSTIC_WARN, DIAGNOSTIC_ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels
ZERO_REPEAT_S = 0.1  # while commands are held, the zero command is sent again this often (one may be lost)


def stamp_ns(header: Any) -> int:
    """A std_msgs/Header's stamp [ns since the Unix epoch]."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def joint_order(names: Sequence[str], joints: Sequence[str] = JOINT_NAMES) -> np.ndarray:
    """The index in `names` of each of `joints`: the name itself, else the one name ending in `_<joint>` (a driver's
    tf_prefix, `ur5_shoulder_pan_joint`); WireError naming the joints missing or matched twice."""
    index = {n: i for i, n in enumerate(names)}
    order, missing = [], []
    for joint in joints:
        if joint in index:
            order.append(index[joint])
            continue
        found = [i for i, n in enumerate(names) if n.endswith("_" + joint)]
        if len(found) == 1:
            order.append(found[0])
        else:
            missing.append(f"{joint} ({'none' if not found else 'several'} of {list(names)})")
    if missing:
        raise WireError(f"JointState names do not give the UR5's joints: {', '.join(missing)}")
    return np.asarray(order)


class JointMatcher:
    """:func:`joint_order` of the names a driver sends, worked out again only when they change (they do not, from
    one sample to the next: the match is most of the cost of a joint state)."""

    def __init__(self) -> None:
        self.names: tuple[str, ...] | None = None
        self.order = np.zeros(0, dtype=int)

    def __call__(self, names: Sequence[str]) -> np.ndarray:
        key = tuple(names)
        if key != self.names:
            self.order, self.names = joint_order(key), key
        return self.order


def fasm_joint_state(msg: Any, seq: int, t_s: float, order: np.ndarray | None = None) -> JointState:
    """The FASM joint state of a sensor_msgs/JointState: angles [rad] and velocities [rad/s] in the UR5's joint order
    (`order`: the index of each joint in msg.name, else :func:`joint_order` of them); WireError when a joint is
    missing or the message has no velocities."""
    order = joint_order(list(msg.name)) if order is None else order
    position, velocity = np.asarray(msg.position, dtype=float), np.asarray(msg.velocity, dtype=float)
    if position.size != len(msg.name) or velocity.size != len(msg.name):
        raise WireError(f"JointState of {len(msg.name)} names has {position.size} positions and {velocity.size} "
                        "velocities: the bridge needs both for every joint (ur_robot_driver publishes them)")
    q, qd = position[order], velocity[order]
    if not (np.isfinite(q).all() and np.isfinite(qd).all()):
        raise WireError(f"JointState holds a non-finite value: q={q.tolist()}, qd={qd.tolist()}")
    return JointState(seq, t_s, q, qd)


def measurements(msg: Any, world_frame: str, default_sensor: str, seq: int) -> tuple[list[ObstacleMeasurement],
                                                                                       list[str]]:
    """The obstacle measurements of a visualization_msgs/MarkerArray, and why each other marker was left out.

    A marker's id is the obstacle's id, its ns the sensor id (empty: `default_sensor`), its header the measurement's
    time (the sensor's clock, [s]) and frame (`world_frame` is W; another frame is the sensor's own, which the
    cell's [[perception]] places). SPHERE: centre and radius scale.x / 2. CYLINDER: a capsule, the segment of length
    scale.z along the marker's z axis through its centre, radius scale.x / 2. DELETE and DELETEALL are left to the
    observer's track timeout."""
    out: list[ObstacleMeasurement] = []
    refused: list[str] = []
    for m in msg.markers:
        what = f"marker {m.ns!r}/{m.id}"
        if m.action != ADD:
            refused.append(f"{what}: action {m.action} (only ADD is a measurement; tracks end by timeout)")
            continue
        if m.type not in (SPHERE, CYLINDER):
            refused.append(f"{what}: type {m.type} (SPHERE {SPHERE} or CYLINDER {CYLINDER} for a capsule)")
            continue
        if m.id < 0:
            refused.append(f"{what}: a negative id is no obstacle id")
            continue
        p, o = m.pose.position, m.pose.orientation
        centre = np.array([p.x, p.y, p.z], dtype=float)
        radius_m = 0.5 * float(m.scale.x)
        if not (np.isfinite(centre).all() and math.isfinite(radius_m) and radius_m > 0):
            refused.append(f"{what}: centre {centre.tolist()}, scale.x {m.scale.x}: expected finite, scale.x > 0")
            continue
        frame = "W" if m.header.frame_id in (world_frame, "W") else m.header.frame_id
        half_axis: np.ndarray | tuple = ()
        if m.type == CYLINDER:
            quat = np.array([o.w, o.x, o.y, o.z], dtype=float)
            norm = float(np.linalg.norm(quat))
            if not 0.9 < norm < 1.1 or frame != "W":
                refused.append(f"{what}: a capsule needs a unit orientation and the frame {world_frame!r}")
                continue
            half_axis = rotation_matrix_from_quat_wxyz(quat / norm) @ np.array([0.0, 0.0, 0.5 * float(m.scale.z)])
        measurement = ObstacleMeasurement(seq, stamp_ns(m.header) * 1e-9, int(m.id), radius_m, centre,
                                          m.ns or default_sensor, frame, half_axis)
        try:
            measurement.check()
        except MessageError as e:
            refused.append(f"{what}: {e}")
            continue
        out.append(measurement)
    return out, refused


def pose_goal(msg: Any, world_frame: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The position [m] and quaternion (w, x, y, z) of a geometry_msgs/PoseStamped in W; WireError in another frame."""
    if msg.header.frame_id not in (world_frame, "W", ""):
        raise WireError(f"goal pose in frame {msg.header.frame_id!r}: give it in {world_frame!r} (FASM's world frame)")
    p, o = msg.pose.position, msg.pose.orientation
    return (float(p.x), float(p.y), float(p.z)), (float(o.w), float(o.x), float(o.y), float(o.z))


# what the gate says of the hold that refuses commands (in fasm.command_policy.REFUSALS's order)
HOLD_MESSAGES = {Hold.RUN_ENDED: "the run is over", Hold.NOT_STARTED: "the run has not started",
                 Hold.STATE_STALE: "the joint states went stale", Hold.CONTROLLER_GONE: "the controller is not alive"}
NO_STATE_MESSAGE = "no joint state yet"


@dataclass(frozen=True)
class Verdict:
    """What the gate does with a command: the velocities to send [rad/s] (zeros when held) and the hold that
    refuses commands (None when they pass)."""

    u_rad_s: np.ndarray
    hold: Hold | None
    refused: str = ""  # a command refused though the arm may move: why (above the speed cap, not finite)
    refusal: str = ""  # its fasm.command_policy reason ("too_fast", "non_finite", "shape"): said once per reason


class CommandGate:
    """The command policy (:mod:`fasm.command_policy`) between the controller's commands and the arm; a hold's zero
    is sent at once when the hold changes and repeated while it lasts (the controller holds the last command it got).
    Times are given, on the host clock [s] (the stack clock, which the driver's stamps are on too): a joint state's
    time is its stamp, so a state that arrives late is as old as its stamp says."""

    def __init__(self, max_speed_rad_s: float, state_timeout_s: float, n_joints: int = len(JOINT_NAMES)) -> None:
        self.max_speed_rad_s, self.n = max_speed_rad_s, n_joints
        self.freshness = Watchdog(state_timeout_s=state_timeout_s)
        self.holds = Hold.NOT_STARTED | Hold.STATE_STALE | Hold.CONTROLLER_GONE | Hold.NO_COMMAND
        self.counts: Counter[str] = Counter()
        self.refused_total = 0  # commands refused by the speed or shape check, as /fasm/diagnostics reports them
        self._held: Hold | None = None  # the hold whose zero went out last (None: none yet, or a command passed since)
        self._last_zero_s = -math.inf

    def _fire(self, event: Event) -> None:
        self.holds = transition(self.holds, event)[0]

    @property
    def started(self) -> bool:
        return not self.holds & Hold.NOT_STARTED

    @property
    def finished(self) -> bool:
        return bool(self.holds & Hold.RUN_ENDED)

    def start(self) -> None:
        self._fire(Event.RUN_STARTED)

    def finish(self) -> None:
        self._fire(Event.SHUTDOWN)

    def controller(self, alive: bool) -> None:
        """The controller's liveliness token came (`alive`) or went."""
        self._fire(Event.CONTROLLER_BACK if alive else Event.CONTROLLER_GONE)

    def state(self, stamp_s: float) -> None:
        """A joint state stamped `stamp_s`."""
        self.freshness.feed_state(stamp_s, now=stamp_s)

    def hold(self, now_s: float) -> Hold | None:
        """The hold that refuses commands now, or None."""
        fresh = self.freshness.state_fresh(now_s)
        if fresh == bool(self.holds & Hold.STATE_STALE):
            self._fire(Event.STATE_FRESH if fresh else Event.STATE_STALE)
        return refusing(self.holds)

    def message(self, hold: Hold | None) -> str:
        """What the gate says of `hold`."""
        if hold is None:
            return "commands pass"
        no_state = hold is Hold.STATE_STALE and self.freshness.last_advance_at is None
        return NO_STATE_MESSAGE if no_state else HOLD_MESSAGES[hold]

    def cause(self, now_s: float) -> HoldCause | None:
        """The hold's cause in fasm.holds's terms (which the phantom player waits on): None once a command has moved
        the arm since the last hold, NO_COMMAND before."""
        hold = self.hold(now_s)
        return CAUSES[hold] if hold is not None else CAUSES.get(self.holds & Hold.NO_COMMAND)

    def command(self, u_rad_s: Any, now_s: float) -> Verdict:
        """The controller's command through the gate: itself, or zeros with the reason (counted)."""
        zero = np.zeros(self.n)
        hold = self.hold(now_s)
        if hold is not None:
            self.counts[f"held: {self.message(hold)}"] += 1
            return Verdict(zero, hold)
        refused = speed_refusal(u_rad_s, self.max_speed_rad_s, self.n, "the cell's speed cap")
        if refused is not None:
            key = "above the speed cap" if refused.reason == "too_fast" else f"not {self.n} finite velocities"
            self.counts[f"refused: {key}"] += 1
            self.refused_total += 1
            return Verdict(zero, hold, refused.message + ("; sent zero" if refused.reason == "too_fast" else ""),
                           refused.reason)
        self.counts["sent"] += 1
        self._held = None
        self._fire(Event.COMMAND_SENT)
        return Verdict(np.asarray(u_rad_s, dtype=float), hold)

    def poll(self, now_s: float) -> Verdict | None:
        """A zero command to send now, or None: at once when the hold changes (the state goes stale, the controller
        goes, the run ends), then every ZERO_REPEAT_S while it lasts."""
        hold = self.hold(now_s)
        if hold is None:
            return None
        changed = hold is not self._held
        if changed or now_s - self._last_zero_s >= ZERO_REPEAT_S:
            if changed:
                self.counts[f"zero: {self.message(hold)}"] += 1
            self._held, self._last_zero_s = hold, now_s
            return Verdict(np.zeros(self.n), hold)
        return None


# ---------------------------------------------------------------------------------------------- out: ROS messages
def command_message(codec: Codec, u_rad_s: np.ndarray) -> Any:
    """The std_msgs/Float64MultiArray forward_velocity_controller reads: the velocities [rad/s] in the driver's joint
    order (shoulder_pan, shoulder_lift, elbow, wrist_1, wrist_2, wrist_3: FASM's own)."""
    return codec.float64_multi_array(np.asarray(u_rad_s, dtype=float))


def _marker(codec: Codec, header: Any, ns: str, marker_id: int, kind: int, rgba: tuple[float, ...],
            position: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0), scale: Sequence[float] = (1.0, 1.0, 1.0),
            quat_wxyz: Sequence[float] = (1.0, 0.0, 0.0, 0.0), points: Sequence[Any] | np.ndarray = ()) -> Any:
    t = codec.types
    Point = t["geometry_msgs/msg/Point"]
    return t["visualization_msgs/msg/Marker"](
        header=header, ns=ns, id=marker_id, type=kind, action=ADD,
        pose=t["geometry_msgs/msg/Pose"](position=Point(x=float(position[0]), y=float(position[1]), z=float(position[2])),
                                         orientation=t["geometry_msgs/msg/Quaternion"](
                                             x=float(quat_wxyz[1]), y=float(quat_wxyz[2]), z=float(quat_wxyz[3]),
                                             w=float(quat_wxyz[0]))),
        scale=t["geometry_msgs/msg/Vector3"](x=float(scale[0]), y=float(scale[1]), z=float(scale[2])),
        color=t["std_msgs/msg/ColorRGBA"](r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]),
        lifetime=t["builtin_interfaces/msg/Duration"](sec=1, nanosec=0), frame_locked=False,
        points=[Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points], colors=[], texture_resource="",
        texture=t["sensor_msgs/msg/CompressedImage"](header=header, format="", data=np.zeros(0, dtype=np.uint8)),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=t["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, dtype=np.uint8)),
        mesh_use_embedded_materials=False)


def _capsule_pose(half_axis_W: np.ndarray) -> tuple[tuple[float, ...], float]:
    """The quaternion (w, x, y, z) turning z onto the capsule's axis, and the segment's length [m]."""
    length = 2.0 * float(np.linalg.norm(half_axis_W))
    if length == 0.0:
        return (1.0, 0.0, 0.0, 0.0), 0.0
    a = np.asarray(half_axis_W, dtype=float) / (0.5 * length)
    w = 1.0 + a[2]
    if w < 1e-9:  # the axis is -z: half a turn about x
        return (0.0, 1.0, 0.0, 0.0), length
    q = np.array([w, -a[1], a[0], 0.0])
    return tuple((q / np.linalg.norm(q)).tolist()), length


def markers_message(codec: Codec, stamp: int, frame: str, estimates: Sequence[ObstacleEstimateMessage],
                    points_W: np.ndarray | None) -> Any:
    """A visualization_msgs/MarkerArray for rviz2 in `frame` (W): each estimate at its centre with its radius
    (ns `fasm/obstacle`) and its margin r_d (ns `fasm/margin`, translucent), a sphere or a capsule (a CYLINDER as
    long as the segment: the caps are left out); the barrier points (ns `fasm/points`, a SPHERE_LIST) and a line
    from each obstacle's centre to the barrier point nearest it (ns `fasm/nearest`)."""
    header = codec.header(stamp, frame)
    out = []
    for e in estimates:
        centre = e.D[:3]
        axis = np.asarray(e.half_axis_W, dtype=float)
        quat, length = _capsule_pose(axis) if axis.size else ((1.0, 0.0, 0.0, 0.0), 0.0)
        kind = CYLINDER if axis.size else SPHERE
        for ns, radius, rgba in (("fasm/obstacle", e.radius_m, (0.9, 0.3, 0.1, 0.8)),
                                 ("fasm/margin", e.radius_m + e.r_d_m, (0.9, 0.6, 0.1, 0.25))):
            d = 2.0 * radius
            out.append(_marker(codec, header, ns, e.obstacle_id, kind, rgba, centre,
                               (d, d, length + d if axis.size else d), quat))
        if points_W is not None and len(points_W):
            nearest = points_W[int(np.argmin(np.linalg.norm(points_W - centre, axis=1)))]
            out.append(_marker(codec, header, "fasm/nearest", e.obstacle_id, LINE_LIST, (1.0, 1.0, 0.0, 1.0),
                               scale=(0.005, 0.0, 0.0), points=[centre, nearest]))
    if points_W is not None and len(points_W):
        out.append(_marker(codec, header, "fasm/points", 0, SPHERE_LIST, (0.2, 0.6, 1.0, 0.9),
                           scale=(0.02, 0.02, 0.02), points=points_W))
    return codec.types["visualization_msgs/msg/MarkerArray"](markers=out)


def diagnostics_message(codec: Codec, stamp: int, d: ControllerDiagnostics, refused: int) -> Any:
    """A diagnostic_msgs/DiagnosticArray of one control step: level OK, WARN when braking or stale, ERROR when the QP
    failed; values: the QP status, min H [m], the decay rates gamma, braking, the solver and step time [ms], the
    commands the bridge refused so far."""
    t = codec.types
    KeyValue = t["diagnostic_msgs/msg/KeyValue"]
    h = np.asarray(d.H_m, dtype=float)
    solved = any(word in d.qp_status.upper() for word in ("SOLVED", "OPTIMAL"))
    level = DIAGNOSTIC_ERROR if not solved and not d.braking else DIAGNOSTIC_WARN if d.braking or d.stale else \
        DIAGNOSTIC_OK
    message = "braking" + (f" ({d.stale} stale)" if d.stale else "") if d.braking else d.qp_status
    values = {"state_seq": d.state_seq, "qp_status": d.qp_status, "min_H_m": float(h.min()) if h.size else math.inf,
              "H_m": np.round(h, 5).tolist(), "gamma": np.round(np.asarray(d.gamma), 5).tolist(),
              "braking": d.braking, "stale": d.stale, "iterations": d.iterations,
              "solve_time_ms": round(d.solve_time_ms, 4), "step_time_ms": round(d.step_time_ms, 4),
              "latency_ms": round(d.latency_ms, 4), "commands_refused": refused}
    status = t["diagnostic_msgs/msg/DiagnosticStatus"](
        level=level, name="fasm: controller", message=message,
        hardware_id="fasm", values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
    return t["diagnostic_msgs/msg/DiagnosticArray"](header=codec.header(stamp, ""), status=[status])


def reference_pose(seq: int, t_s: float, position_W_m: Sequence[float], quat_wxyz: Sequence[float]) -> ReferencePose:
    """The ReferencePose of a checked goal."""
    return ReferencePose(seq, t_s, np.asarray(position_W_m, dtype=float), np.asarray(quat_wxyz, dtype=float))
