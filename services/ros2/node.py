"""`fasm ros2`: the ROS 2 bridge, FASM's stack on a cell's ROS 2 topics in rmw_zenoh's wire contract.

A thin Zenoh shell around the pure core (fasm.ros2.bridge, fasm.ros2.graph). On one session, as identity `ros2`:

- **ROS 2 graph**: the node's liveliness token and one for each publisher and subscription (`@ros2_lv/...`), so
  `ros2 node list` and `ros2 topic list` show the bridge; every sample it puts carries rmw_zenoh's attachment
  (sequence number, source timestamp, GID), and a sample it hears without a positional one is dropped and counted
  (an rmw_zenoh older than 0.2.4 / 0.6.0 is named in the message).
- **in**: `/joint_states` as FASM's ``JointState`` on ``keys.joint_state`` (the plant's key, as the sim and the UR
  gateway put it; ``t_s`` its stamp: the driver's host and this one share one clock, the stack clock),
  `/fasm/obstacles` as ``ObstacleMeasurement`` on ``keys.measurement(id)``, `/fasm/goal_pose` as
  ``ReferencePose`` on ``keys.reference`` once fasm.goal accepts it (as `fasm goto` does).
- **out**: the controller's commands on `/forward_velocity_controller/commands` through the :class:`CommandGate`,
  the observer's estimates and the barrier points on `/fasm/markers` (10 Hz), each control step on
  `/fasm/diagnostics`.
- **sequence**: the first `/joint_states` (the start pose checked with a scenario), then the controller and the
  observer (when there is anything to observe, fasm.command_policy.services_to_wait_for) and up to 3 s for a recorder; then FASM's joint states flow and
  commands pass, for the scenario's task duration (or `duration_s`, or until stopped). A zero command at once when
  the joint states go stale, the controller's liveliness token goes, at the end and on SIGINT / SIGTERM. The status
  (``ServiceStatus``, service ``ros2``) counts everything; "done" at the end ends a recording. The last line on
  stdout is ``fasm ros2: report {...}``.
"""

from __future__ import annotations

import json
import math
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from fasm.command_policy import Hold, check_start_pose, services_to_wait_for
from fasm.errors import FasmError, WireError
from fasm.keys import Keys
from fasm.messages import ControllerDiagnostics, JointVelocityCommand, ObstacleEstimateMessage
from fasm.node import ServiceNode, wait_for_services
from fasm.ros2 import bridge
from fasm.ros2.contract import Attachment, decode_attachment, encode_attachment
from fasm.ros2.graph import Endpoint, Graph, graph
from fasm.ros2.messages import Codec
from fasm.statistics import median_p99_max
from fasm.transport import Connection

if TYPE_CHECKING:
    from fasm.cell import Cell
    from fasm.scenario import Scenario

SERVICE = "ros2"
LOOP_S = 0.002  # the loop's period: the gate's zero commands and the status
MARKERS_PERIOD_S = 0.1
FIRST_STATE_TIMEOUT_S = 30.0
START_TIMEOUT_S = 60.0
OPTIONAL_WAIT_S = 3.0


@dataclass(frozen=True)
class BridgeSettings:
    """The bridge's run: its speed cap [rad/s] and where it came from, the run's length (None: the scenario's task,
    or until stopped) and whether to wait for the stack (a cell's or scenario's run) before commands pass."""

    max_speed_rad_s: float
    max_speed_source: str = "fasm ros2 --max-speed-rad-s"
    duration_s: float | None = None
    wait_for_stack: bool = True
    start_timeout_s: float = START_TIMEOUT_S


class _RosPublisher:
    """A ROS 2 publisher: puts on its endpoint's key with rmw_zenoh's attachment, sequence numbers from 1."""

    def __init__(self, session: Any, endpoint: Endpoint, codec: Codec) -> None:
        import zenoh

        self.endpoint, self.codec, self.seq = endpoint, codec, 0
        self._pub = session.declare_publisher(endpoint.key, congestion_control=zenoh.CongestionControl.DROP,
                                              priority=zenoh.Priority.REAL_TIME)
        self._lock = threading.Lock()

    def put(self, message: Any) -> None:
        payload = self.codec.encode(self.endpoint.ros_type, message)
        with self._lock:
            self.seq += 1
            attachment = encode_attachment(Attachment(self.seq, time.time_ns(), self.endpoint.gid))
            self._pub.put(payload, attachment=attachment)


class _Bridge:
    """The shell: ROS samples in, FASM samples out and back, the gate between the controller and the arm."""

    def __init__(self, node: ServiceNode, cell: Cell, scenario: Scenario | None, settings: BridgeSettings) -> None:
        from fasm.robot import ur5

        self.node, self.cell, self.scenario, self.settings = node, cell, scenario, settings
        self.ros = cell.ros2
        self.codec = Codec()
        self.robot = ur5()
        self.robot.kinematics(np.zeros(6))  # compiles its kernels now, not in the run
        self.graph: Graph = graph(self.ros, str(node.session.zid()))
        self.gate = bridge.CommandGate(settings.max_speed_rad_s, self.ros.state_timeout_s)
        self.lock = threading.Lock()
        self.joints = bridge.JointMatcher()
        self.last_skew_s: float | None = None  # the newest joint state's stamp minus its arrival [s]
        self.q_rad: np.ndarray | None = None  # the newest joint angles from /joint_states
        self.first_state = threading.Event()
        self.state_seq = self.measurement_seq = self.reference_seq = 0
        self.estimates: dict[int, ObstacleEstimateMessage] = {}
        self.latency_ms: list[float] = []  # a command's arrival to the return of its ROS put
        self.last_refusal = ""
        self.said_hold: Hold | None = None
        e = self.graph.endpoints
        self.pubs = {role: _RosPublisher(node.session, e[role], self.codec) for role in ("command", "markers",
                                                                                         "diagnostics")}
        self.state_pub = node.publisher(node.keys.joint_state, realtime=True)
        self.reference_pub = node.publisher(node.keys.reference)
        self.tokens: list[Any] = []
        self.subs: list[Any] = []
        self.newest_state: Any = None  # the newest /joint_states sample not yet taken, and how many were passed over
        self.superseded = 0
        self.state_ready = threading.Event()

    # ------------------------------------------------------------------------------------------ ROS in
    def _ros_message(self, role: str, sample: Any) -> Any | None:
        """The ROS message of a sample on the endpoint `role`, or None (dropped and counted: no attachment, an old
        rmw_zenoh's, a payload that does not decode)."""
        endpoint = self.graph.endpoints[role]
        try:
            if sample.attachment is None:
                raise WireError("no attachment: rmw_zenoh's subscribers drop such samples, and so does the bridge")
            decode_attachment(sample.attachment.to_bytes())
            return self.codec.decode(endpoint.ros_type, sample.payload.to_bytes())
        except WireError as e:
            self.node.count_drop(f"bad {endpoint.topic}", str(e))
            return None

    def on_joint_state_sample(self, sample: Any) -> None:
        """Keep only the newest joint state: when the bridge falls behind, the states it could not take in time are
        passed over (counted), not queued."""
        with self.lock:
            if self.newest_state is not None:
                self.superseded += 1
            self.newest_state = sample
        self.state_ready.set()

    def state_loop(self) -> None:
        """Take the newest joint state as it comes, until the node stops."""
        while not self.node.stop.is_set() and not self.gate.finished:
            if not self.state_ready.wait(0.1):
                continue
            self.state_ready.clear()
            with self.lock:
                sample, self.newest_state = self.newest_state, None
            if sample is not None:
                self.on_joint_state(sample)

    def on_joint_state(self, sample: Any) -> None:
        msg = self._ros_message("joint_states", sample)
        if msg is None:
            return
        t_s, now = bridge.stamp_ns(msg.header) * 1e-9, time.time()
        with self.lock:
            self.last_skew_s = t_s - now
            if t_s - now > self.cell.clock_tolerance_s:
                self.node.count_drop("/joint_states stamped ahead of this host's clock",
                                     f"{t_s - now:+.3f} s, beyond clock_tolerance_s = {self.cell.clock_tolerance_s} s: "
                                     "the driver's host and this one need one clock (NTP or chrony), and no sim time")
                return
            try:
                state = bridge.fasm_joint_state(msg, self.state_seq + 1, t_s, self.joints(msg.name))
            except WireError as e:
                self.node.count_drop("bad /joint_states", str(e))
                return
            self.q_rad = state.q_rad
            self.gate.state(t_s)  # its stamp: a state that comes late is as old as it is
            fresh = now - t_s <= self.ros.state_timeout_s
            started = self.gate.started and not self.gate.finished
            if started:
                self.state_seq += 1
        if fresh:
            self.first_state.set()
        if started:
            self.state_pub.put(state.encode())

    def on_obstacles(self, sample: Any) -> None:
        msg = self._ros_message("obstacles", sample)
        if msg is None:
            return
        with self.lock:
            self.measurement_seq += 1
            seq = self.measurement_seq
        found, refused = bridge.measurements(msg, self.ros.world_frame, self.ros.sensor_id, seq)
        for why in refused:
            self.node.count_drop("marker refused", why)
        for m in found:
            self.node.session.put(self.node.keys.measurement(m.obstacle_id), m.encode())

    def on_goal(self, sample: Any) -> None:
        from fasm.errors import ConfigError
        from fasm.goal import Seed, check_goal, elbow_up_seed

        msg = self._ros_message("goal_pose", sample)
        if msg is None:
            return
        try:
            position, quat = bridge.pose_goal(msg, self.ros.world_frame)
            q_now = self.q_rad
            seeds = [Seed(tuple(q_now.tolist()), "the arm's joints")] if q_now is not None else []
            if self.scenario is not None:
                seeds.append(Seed(tuple(self.scenario.task.ik_seed_rad), f"{self.scenario.source_name} ik_seed_rad"))
            c = self.cell.controller
            goal = check_goal(self.robot, position, quat, c.joint_min_rad, c.joint_max_rad,
                              seeds + [elbow_up_seed(position)], self.cell.where("controller"))
        except (WireError, ConfigError) as e:
            self.node.count_drop("goal refused", str(e))
            self.say(f"goal refused: {e}")
            return
        with self.lock:
            self.reference_seq += 1
            seq = self.reference_seq
        self.reference_pub.put(bridge.reference_pose(seq, time.time(), goal.position_W_m, goal.quat_wxyz).encode())
        self.say(f"goal from {self.ros.goal_pose_topic}: p_W = {np.round(goal.position_W_m, 4).tolist()} m, "
                 f"q_wxyz = {np.round(goal.quat_wxyz, 4).tolist()}, reached from {goal.seed}")

    # ------------------------------------------------------------------------------------------ FASM in
    def on_command(self, sample: Any) -> None:
        t_arrival = time.perf_counter()
        msg = self.node.decode(JointVelocityCommand, sample)
        if msg is None:
            return
        with self.lock:  # held while it puts: a zero of the loop cannot overtake it
            verdict = self.gate.command(msg.u_rad_s, time.time())
            if verdict.hold is not None:
                return  # the loop sends the zero command of a hold
            self.pubs["command"].put(bridge.command_message(self.codec, verdict.u_rad_s))
        if verdict.refusal and verdict.refusal != self.last_refusal:  # once per reason, until a command passes
            self.say(f"command refused: {verdict.refused}")
        self.last_refusal = verdict.refusal
        self.latency_ms.append(1e3 * (time.perf_counter() - t_arrival))

    def on_controller_token(self, sample: Any) -> None:
        alive = sample.kind == self.node.zenoh.SampleKind.PUT
        with self.lock:
            self.gate.controller(alive)
            verdict = self.gate.poll(time.time()) if not alive else None
            if verdict is not None:  # at once, not at the loop's next round
                self.send_zero(verdict)

    def on_estimate(self, sample: Any) -> None:
        obstacle = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == self.node.zenoh.SampleKind.DELETE:
            with self.lock:
                self.estimates.pop(int(obstacle), None) if obstacle.isdigit() else None
            return
        msg = self.node.decode(ObstacleEstimateMessage, sample)
        if msg is not None:
            with self.lock:
                self.estimates[msg.obstacle_id] = msg

    def on_diagnostics(self, sample: Any) -> None:
        msg = self.node.decode(ControllerDiagnostics, sample)
        if msg is None:
            return
        with self.lock:  # never after finish(): the session closes behind it
            if not self.gate.finished:
                self.pubs["diagnostics"].put(bridge.diagnostics_message(self.codec, time.time_ns(), msg,
                                                                        self.gate.refused_total))

    # ------------------------------------------------------------------------------------------ out
    def say(self, text: str) -> None:
        print(f"fasm {SERVICE}: {text}", flush=True)

    def send_zero(self, verdict: bridge.Verdict) -> None:
        """Put a zero command; say why once per hold (it is sent again every ZERO_REPEAT_S while the hold lasts)."""
        self.pubs["command"].put(bridge.command_message(self.codec, verdict.u_rad_s))
        if verdict.hold is not self.said_hold and verdict.hold is not Hold.NOT_STARTED:
            self.say(f"zero command: {self.gate.message(verdict.hold)}")
        self.said_hold = verdict.hold

    def publish_markers(self) -> None:
        with self.lock:
            estimates, q = list(self.estimates.values()), self.q_rad
        points = self.robot.kinematics(q).points_W if q is not None else None
        message = bridge.markers_message(self.codec, time.time_ns(), self.ros.world_frame, estimates, points)
        with self.lock:  # never after finish(): the session closes behind it
            if not self.gate.finished:
                self.pubs["markers"].put(message)

    def hold(self) -> str | None:
        """The key of the cause that holds the arm now (fasm.holds), None when commands move it."""
        with self.lock:
            cause = self.gate.cause(time.time())
        return None if cause is None else cause.key

    def markers_loop(self) -> None:
        """/fasm/markers every MARKERS_PERIOD_S while the run lasts (apart from the loop that sends the zeros)."""
        while not self.node.stop.wait(MARKERS_PERIOD_S) and not self.gate.finished:
            self.publish_markers()

    def status_payload(self) -> dict[str, Any]:
        with self.lock:
            counts = dict(self.gate.counts)
        return {"hold": self.hold(), "commands": counts, "joint_states": self.state_seq,
                "joint_states_passed_over": self.superseded,
                "sent": {r: p.seq for r, p in self.pubs.items()}}

    # ------------------------------------------------------------------------------------------ the sequence
    def declare(self) -> None:
        """The ROS subscriptions and tokens, the FASM subscriptions, then FASM's liveliness token."""
        s, keys, e = self.node.session, self.node.keys, self.graph.endpoints
        threading.Thread(target=self.state_loop, name="ros2-joint-states", daemon=True).start()
        self.subs += [s.declare_subscriber(e["joint_states"].key, self.on_joint_state_sample),
                      s.declare_subscriber(e["obstacles"].key, self.on_obstacles),
                      s.declare_subscriber(e["goal_pose"].key, self.on_goal),
                      s.declare_subscriber(keys.command, self.on_command),
                      s.declare_subscriber(keys.estimate("*"), self.on_estimate),
                      s.declare_subscriber(keys.diagnostics, self.on_diagnostics),
                      s.liveliness().declare_subscriber(keys.alive("controller"), self.on_controller_token,
                                                        history=True)]
        tokens = [self.graph.node_token] + [ep.token for ep in e.values()]
        self.tokens = [s.liveliness().declare_token(t) for t in tokens]
        self.node.announce()

    def start(self) -> int | None:
        """The first joint state and the start pose, then the stack; None when the run may start, else the exit
        status."""
        self.say(f"waiting for {self.ros.joint_states_topic} on {self.graph.endpoints['joint_states'].key}")
        t0 = time.monotonic()
        while not self.first_state.wait(0.1):
            self.node.publish_status("waiting", **self.status_payload())
            if self.node.stop.is_set():
                return 0
            if time.monotonic() - t0 > FIRST_STATE_TIMEOUT_S:
                if self.last_skew_s is not None:
                    return self.fail(f"no fresh {self.ros.joint_states_topic} within {FIRST_STATE_TIMEOUT_S:.0f} s: "
                                     f"the newest is stamped {self.last_skew_s:+.3f} s from this host's clock (fresh: "
                                     f"within {self.ros.state_timeout_s} s behind); the driver's host and this one "
                                     "need one clock (NTP or chrony), and the driver no sim time")
                return self.fail(f"no {self.ros.joint_states_topic} within {FIRST_STATE_TIMEOUT_S:.0f} s: is the "
                                 "driver running with RMW_IMPLEMENTATION=rmw_zenoh_cpp, in domain "
                                 f"{self.ros.domain_id}, on this router?")
        q = np.asarray(self.q_rad)  # set with the first state
        self.say(f"joint states: q = {np.round(q, 4).tolist()} rad")
        if self.scenario is not None:  # FasmError (the run fails) when the arm stands elsewhere
            from fasm.scenario import initial_configuration

            check_start_pose(initial_configuration(self.scenario, self.robot), q)
        if self.settings.wait_for_stack:
            needed = services_to_wait_for(self.scenario, self.cell)
            self.say(f"waiting for {', '.join(needed)}")
            missing = wait_for_services(self.node.session, self.node.keys, needed, self.settings.start_timeout_s,
                                        self.node.stop)
            if self.node.stop.is_set():
                return 0
            if missing:
                return self.fail(f"gave up waiting for {', '.join(missing)} after {self.settings.start_timeout_s:.0f} s")
            wait_for_services(self.node.session, self.node.keys, ["recorder"], OPTIONAL_WAIT_S, self.node.stop)
        return None

    def fail(self, text: str) -> int:
        self.say(f"error: {text}")
        self.node.publish_status("failed", force=True, **self.status_payload())
        return 1

    def run(self, duration_s: float | None) -> bool:
        """Joint states out, commands in, until `duration_s` (True) or a stop (False)."""
        with self.lock:
            self.gate.start()
        self.say(f"running: {self.ros.joint_states_topic} in, {self.ros.command_topic} out (speed cap "
                 f"{self.settings.max_speed_rad_s} rad/s, {self.settings.max_speed_source})"
                 + (f" for {duration_s:.1f} s" if duration_s else ""))
        end = time.monotonic() + duration_s if duration_s else math.inf
        markers = threading.Thread(target=self.markers_loop, name="ros2-markers", daemon=True)
        markers.start()
        said: str | None = ""
        next_status = 0.0
        while not self.node.stop.is_set():
            now = time.monotonic()
            if now >= end:
                return True
            with self.lock:
                verdict = self.gate.poll(time.time())
                if verdict is not None:
                    self.send_zero(verdict)
            hold = self.hold()
            if hold != said or now >= next_status:  # the payload only when a status goes out
                next_status = now + ServiceNode.STATUS_PERIOD_S
                self.node.publish_status("running", force=True, **self.status_payload())
            said = hold
            time.sleep(LOOP_S)
        return False

    def finish(self, finished: bool) -> dict[str, Any]:
        """The zero command, the ROS graph undeclared; the report."""
        with self.lock:
            self.gate.finish()
            verdict = self.gate.poll(time.time())
            if verdict is not None:
                self.send_zero(verdict)
        for item in self.subs + self.tokens:
            try:
                item.undeclare()
            except Exception:  # noqa: BLE001 - a closing session may have dropped it already
                pass
        report = {**self.status_payload(), "command_latency_ms": median_p99_max(np.asarray(self.latency_ms))
                  if self.latency_ms else None, "dropped": dict(self.node.dropped)}
        if finished:
            self.node.publish_status("done", force=True, progress=1.0, hold=self.hold(), report=report)
        return report


def main(conn: Connection, keys: Keys, cell: Cell, scenario: Scenario | None, settings: BridgeSettings,
         stop: threading.Event | None = None) -> int:
    """`fasm ros2`: the bridge of the cell (a scenario's cell, with its task's length and start pose). `stop` (a
    bridge in a thread) ends it as SIGINT does."""
    duration_s = settings.duration_s or (scenario.task.duration_s if scenario is not None else None)
    with ServiceNode(SERVICE, conn, keys) as node:
        if stop is not None:
            node.stop = stop
        b = _Bridge(node, cell, scenario, settings)
        finished = False
        try:
            b.say(f"node /{b.ros.node_name} in ROS domain {b.ros.domain_id}, session {b.graph.node.session_id}")
            b.declare()
            code = b.start()
            if code is not None:
                return code
            finished = b.run(duration_s)
            return 0
        except FasmError as e:
            return b.fail(str(e))
        finally:
            report = b.finish(finished)
            b.say("done: zero command sent" if finished else "stopped: zero command sent")
            b.say("report " + json.dumps(report))
