"""`fasm recorder`: subscribes to everything; writes the rerun recording, and at the end metrics.json and figures.

The recorder never takes the control path's CPU: it runs niced (`RECORDER_NICE`, every thread, Zenoh's and
rerun's included), its samples wait in Zenoh's own rings (no interpreter work in the transport's threads), and one
loop decodes and writes them in batches every BATCH_PERIOD_S. Nothing is lost silently: a ring that overflows
drops its oldest samples, and every message lost on the way (a gap in a stream's sequence numbers: joint states,
commands, truth) is counted with the drops the recorder prints when it stops.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np

from fasm import logs
from fasm.keys import Keys
from fasm.messages import (ControllerDiagnostics, JointState, JointVelocityCommand, ObstacleEstimateMessage, ObstacleMeasurement,
                           PHANTOM_SENSOR, PlantTruth, ServiceStatus)
from fasm.node import ServiceNode
from fasm.recorder.live_view import LiveView
from fasm.obstacle import predict_positions
from fasm.robot import ur5
from fasm.rotations import rotation_angle_between
from fasm.scenario import Scenario, scenario_to_toml
from fasm.transport import Connection
from fasm.provenance import provenance, write_metrics
from fasm.realtime import lower_priority

PLANTS = ("sim", "ur-gateway", "ros2")  # the services whose "done" status ends a recording
HELD = ("ur-gateway", "obstacles")  # the statuses that say when the arm was held and how the phantoms waited
STATE_LOG_PERIOD_S = 0.02  # rerun gets at most 50 joint states a second of plant time; metrics get all of them
RECORDER_NICE = 10  # the recorder's nice value: the control path's processes (nice 0) take the CPU first
BATCH_PERIOD_S = 0.05  # the recorder decodes and writes what arrived every 50 ms
RING_CAPACITY = 20_000  # samples a subscription holds between batches (40 s of 500 Hz joint state)
SEQUENCED = {JointState: "joint state", JointVelocityCommand: "command", PlantTruth: "truth"}  # one sequence each


class SequenceGaps:
    """Messages lost on the way, from the gaps in each stream's sequence numbers (a sequence that goes back is a
    restarted sender: no gap)."""

    def __init__(self) -> None:
        self._last: dict[str, int] = {}

    def seen(self, stream: str, seq: int) -> int:
        """The messages of `stream` missing between the last one seen and `seq`."""
        last = self._last.get(stream)
        self._last[stream] = seq
        return seq - last - 1 if last is not None and seq > last + 1 else 0


def _take_status(st: ServiceStatus, log, done: threading.Event) -> None:
    """A service's status: the gateway's holds and the phantom player's clock into the log (taken before "done"
    ends the run), a plant's "done" ends the recording."""
    if st.service in HELD and (entry := _status_entry(st)) is not None:
        if st.service == "ur-gateway":
            log.gateway_holds = entry
        else:
            log.phantom_clock = entry
    if st.service in PLANTS and st.state == "done":
        done.set()


def _status_entry(st: ServiceStatus):
    """What the judgement takes from a status: the gateway's holds of the run, the phantom player's clock; None when
    the status does not carry it (the last status of a service, a service of another version)."""
    try:
        entry = json.loads(st.dropped_json).get("holds" if st.service == "ur-gateway" else "clock")
    except (ValueError, AttributeError):
        return None
    return entry if isinstance(entry, (list if st.service == "ur-gateway" else dict)) else None


class _Writer:
    """Turns messages into rerun calls and keeps what the metrics need."""

    def __init__(self, scenario: Scenario, robot, rec, log) -> None:
        self.scenario, self.robot, self.rec, self.log = scenario, robot, rec, log
        self.t0: float | None = None
        self.t_last_state = -np.inf
        # a sensor's timestamps are on its own clock: its cell's clock offset maps them to the stack clock
        self.clock_offset_s = {p.sensor_id: p.clock_offset_s for p in scenario.cell.perception}

    def rel(self, t: float) -> float:
        return t - (self.t0 if self.t0 is not None else t)

    def handle(self, msg) -> None:
        sc, rec = self.scenario, self.rec
        if isinstance(msg, JointState):
            if self.t0 is None:
                self.t0 = msg.t_s
            self.log.states[msg.seq] = msg
            if msg.t_s - self.t_last_state >= STATE_LOG_PERIOD_S:
                self.t_last_state = msg.t_s
                rec.log_joint_state(self.rel(msg.t_s), msg.q_rad, msg.qd_rad_s)
        elif isinstance(msg, JointVelocityCommand):
            rec.log_command(self.rel(msg.t_s), msg.u_rad_s)
        elif isinstance(msg, ControllerDiagnostics):
            self.log.diagnostics.append(msg)
            s = self.log.states.get(msg.state_seq)
            pos_err = rot_err = None
            if s is not None:
                kin = self.robot.kinematics(s.q_rad)
                ref_pos, ref_quat = sc.task.target_at(self.rel(s.t_s))
                pos_err = float(np.linalg.norm(kin.ee_pos_W - ref_pos))
                rot_err = rotation_angle_between(kin.ee_quat_wxyz, ref_quat)
            P = msg.n_points or self.robot.n_points  # the controller's barrier elements: points, or body capsules
            if msg.n_obstacles:
                H = msg.H_m.reshape(msg.n_obstacles, P)
                g = np.where(msg.gamma < 0, np.nan, msg.gamma).reshape(msg.n_obstacles, P)
            else:
                H, g = np.full((1, P), np.inf), np.full((1, P), np.nan)
            rec.log_diagnostics(self.rel(msg.t_s), H, g, msg.solve_time_ms, msg.step_time_ms, msg.status, msg.braking,
                                pos_err, rot_err, qp_status=msg.qp_status, detail=msg.detail, stale=msg.stale)
            rec.log_latency(self.rel(msg.t_s), "state_to_command", msg.latency_ms)
        elif isinstance(msg, ObstacleEstimateMessage):
            self.log.estimates.append(msg)
            est = msg.to_estimate()
            times = est.t_s + sc.cell.controller.ts_s * np.arange(sc.cell.controller.horizon + 1)
            rec.log_obstacle(self.rel(msg.t_s), msg.obstacle_id, est.position_W, msg.radius_m,
                             predict_positions(est, times), msg.r_d_m, d_min_m=sc.cell.controller.d_min_m)
        elif isinstance(msg, ObstacleMeasurement):
            if msg.frame == "W" and self.t0 is not None:  # a sensor's own frame is placed in W by the observer's cell
                t_stack = msg.t_s - self.clock_offset_s.get(msg.sensor_id, 0.0)
                rec.log_measurement(self.rel(t_stack), msg.sensor_id, msg.obstacle_id, msg.position_W, msg.radius_m,
                                    phantom=msg.sensor_id.startswith(PHANTOM_SENSOR))
        elif isinstance(msg, PlantTruth):
            self.log.truths.append(msg)
            if msg.min_distance_m.size:
                rec.log_body_clearance(self.rel(msg.t_s), msg.min_distance_m, msg.links)


def main(conn: Connection, keys: Keys, scenario: Scenario, out: Path, view: LiveView | None = None,
         figures: bool = True) -> int:
    """Record until a plant says "done" or the recorder is stopped; 1 when a finished run recorded no step.
    With `view` the recording also streams to a live viewer while it runs (fasm.recorder.live_view); without
    `figures` it writes the recording and metrics.json only (the figures take seconds after the run)."""
    from fasm.recorder.rerun_log import RerunRecorder
    from fasm.recorder.stream_metrics import StreamLog, build_result

    say = logs.configure("recorder")
    lower_priority(RECORDER_NICE)  # before the session and the recording start their threads: they inherit it
    robot = ur5()
    out.mkdir(parents=True, exist_ok=True)
    log = StreamLog()
    done = threading.Event()
    gaps = SequenceGaps()
    with ServiceNode("recorder", conn, keys) as node, RerunRecorder(out / "recording.rrd", robot, view=view) as rec:
        if view is not None:
            say.info(view.describe())
        rec.log_provenance(provenance(scenario_to_toml(scenario)))  # the same block as metrics.json's
        writer = _Writer(scenario, robot, rec, log)

        def on_status(sample) -> None:
            st = node.decode(ServiceStatus, sample)
            if st is not None:
                _take_status(st, log, done)

        ring = node.zenoh.handlers.RingChannel
        subs = [(cls, node.session.declare_subscriber(key, ring(RING_CAPACITY))) for key, cls in (
            (keys.joint_state, JointState), (keys.command, JointVelocityCommand), (keys.diagnostics, ControllerDiagnostics),
            (keys.estimate("*"), ObstacleEstimateMessage), (keys.measurement("*"), ObstacleMeasurement), (keys.truth, PlantTruth))]
        status_sub = node.session.declare_subscriber(keys.status("*"), on_status)
        node.announce()
        node.publish_status("recording", force=True)

        def drain() -> int:
            """Decode and write everything the rings hold; how many samples that was."""
            n = 0
            for cls, sub in subs:
                while (sample := sub.try_recv()) is not None:
                    n += 1
                    msg = node.decode(cls, sample)
                    if msg is None:
                        continue
                    if isinstance(msg, (JointState, JointVelocityCommand, PlantTruth)) and \
                            (lost := gaps.seen(SEQUENCED[type(msg)], msg.seq)):
                        node.count_drop(f"{SEQUENCED[type(msg)]} lost before the recorder (sequence gap)", n=lost)
                    try:
                        writer.handle(msg)
                    except (ValueError, IndexError) as e:  # a message valid alone but not with the rest (its shapes)
                        node.count_drop(f"inconsistent {type(msg).__name__}", str(e))
            return n

        while not node.stop.is_set() and not done.is_set():
            batch = drain()
            node.publish_status("recording", states=len(log.states), batch=batch)
            node.stop.wait(BATCH_PERIOD_S)
        done.wait(0.5)  # the last messages sent after "done"
        drain()
        status_sub.undeclare()
        for _, sub in subs:
            sub.undeclare()
        code = 0
        try:
            result = build_result(scenario, robot, log)
        except ValueError as e:
            # Stopped before any controller step: a finished plant run with nothing recorded is a failure,
            # a recorder stopped on purpose is not.
            (say.error if done.is_set() else say.info)(e)
            code = 1 if done.is_set() else 0
        else:
            write_metrics(out / "metrics.json", result.metrics, scenario)
            if figures:
                from fasm.recorder.figures import write_figures

                write_figures(result, out)
            say.info("wrote %s, %s%s", out / "recording.rrd", out / "metrics.json", " and figures" if figures else "")
    if view is not None and rec.view_error is not None:
        say.warning("the live view at %s did not get the whole run: %s", view.viewer_url, rec.view_error)
    return code
