"""`fasm controller`: joint state, obstacle estimates and the reference in; commands and diagnostics out.

The latest sample of each input wins. A step runs for each new joint state, at most `rate_hz` times a second of
plant time (up to 500 Hz, independent of the prediction step ts). A state older than `state_max_age_s` of wall time
(realtime only) or an obstacle estimate older than `estimate_max_age_s` of plant time gives a braking command,
counted in the diagnostics.

The QP is the cell's [controller] with one obstacle row set per obstacle slot of the cell, planning with the caps
given (a flag's) or the cell's (`fasm.cell.controller_caps`); the status's `config_json` announces them and where
each came from, for the UR gateway to check against its own. The reference is the latest `ReferencePose`; before
one arrives, the task's pose at the plant time since the first state, or with no task (a cell alone) the end
effector's pose at the first joint state: the arm holds the pose it has (taken again when the plant restarts).
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections import deque

import numpy as np

from fasm.cell import Caps, Cell, controller_caps, with_caps
from fasm.controller.mpc import FasmController, Reference, braking_command, compile_kernels
from fasm.controller.obstacle_slots import ObstacleBook
from fasm.keys import Keys
from fasm.messages import ControllerDiagnostics, JointState, JointVelocityCommand, ObstacleEstimateMessage, ReferencePose
from fasm.node import ServiceNode
from fasm.robot import ur5
from fasm.rotations import normalized
from fasm.scenario import Task
from fasm.transport import Connection
from fasm.statistics import median_p99_max


@dataclasses.dataclass(frozen=True)
class ControllerNodeSettings:
    rate_hz: float = 500.0
    state_max_age_s: float = 0.05
    estimate_max_age_s: float = 0.25
    realtime: bool = True


def main(conn: Connection, keys: Keys, cell: Cell, settings: ControllerNodeSettings, task: Task | None = None,
         caps: Caps | None = None, expected_obstacles: int = 0) -> int:
    """Run until stopped. `expected_obstacles`: how many obstacles wait_for_obstacles waits for at least (a
    scenario's); it also waits for every obstacle the perception has reported."""
    robot = ur5()
    caps = caps if caps is not None else controller_caps(cell)
    config = with_caps(dataclasses.replace(cell.controller, max_obstacles=cell.obstacle_slots), caps)
    controller = FasmController(config, robot)
    compile_kernels(config, robot)  # not in the first step of the loop
    print(f"fasm controller: {cell.name}, {config.kind} N={config.horizon}, {cell.obstacle_slots} obstacle slot(s), "
          f"plans with {caps.describe()}", flush=True)
    held: Reference | None = None  # with no task: the pose at the first joint state
    with ServiceNode("controller", conn, keys) as node:
        node.config_json = json.dumps(caps.to_json())
        latest: dict[str, object] = {}
        book = ObstacleBook(config.max_obstacles, settings.estimate_max_age_s,
                            lookahead_s=max(config.horizon * config.ts_s, config.obstacle_lookahead_s))
        measured_ids: set[int] = set()  # every obstacle the perception has reported: wait_for_obstacles waits for them
        reported_stale: set[str] = set()
        new_state = threading.Event()
        arrival: dict[int, float] = {}
        lock = threading.Lock()  # the callbacks write `book` and `arrival` while the loop reads them
        read_seq = [-1]  # the joint state the loop read last

        def on_state(sample) -> None:
            msg = node.decode(JointState, sample)
            if msg is not None:
                with lock:
                    waiting = latest.get("state")
                    superseded = waiting is not None and waiting.seq != read_seq[0]
                    arrival[msg.seq] = time.perf_counter()
                    latest["state"] = msg
                if superseded:  # latest wins: the state that waited was never read, and that is counted
                    node.count_drop("joint state superseded before a step used it")
                new_state.set()

        held_pub = None if settings.realtime else node.publisher(keys.estimate_held, realtime=True)

        def on_estimate(sample) -> None:
            if sample.kind == node.zenoh.SampleKind.DELETE:  # the observer ended the track
                obstacle_id = str(sample.key_expr).rsplit("/", 1)[-1]
                with lock:
                    forgotten = obstacle_id.isdigit() and book.forget(int(obstacle_id))
                    if forgotten:
                        measured_ids.discard(int(obstacle_id))
                if forgotten:
                    counts["tracks_dropped"] += 1
                return
            msg = node.decode(ObstacleEstimateMessage, sample)
            if msg is None:
                return
            with lock:
                refused = book.store(msg)
            if refused:
                node.count_drop(refused, f"id {msg.obstacle_id}")
                return
            if held_pub is not None:  # lockstep: tell the sim this estimate is in place before its next state
                held_pub.put(sample.payload)

        def on_reference(sample) -> None:
            msg = node.decode(ReferencePose, sample)
            if msg is not None:
                latest["reference"] = msg

        node.session.declare_subscriber(keys.joint_state, on_state)
        node.session.declare_subscriber(keys.estimate("*"), on_estimate)
        node.session.declare_subscriber(keys.reference, on_reference)

        def on_measurement(sample) -> None:
            obstacle_id = str(sample.key_expr).rsplit("/", 1)[-1]
            if obstacle_id.isdigit() and sample.kind == node.zenoh.SampleKind.PUT:
                with lock:
                    measured_ids.add(int(obstacle_id))

        if config.wait_for_obstacles:
            node.session.declare_subscriber(keys.measurement("*"), on_measurement)
        observer = {"seen": False, "lost": False}  # its liveliness: an observer that went away leaves estimates unknown

        def on_observer_token(sample) -> None:
            alive = sample.kind == node.zenoh.SampleKind.PUT
            observer["seen"] |= alive
            observer["lost"] = observer["seen"] and not alive
            if observer["lost"]:
                print("fasm controller: braking: the observer's liveliness token is gone (crashed, stopped or cut off); "
                      "obstacles are unknown until it is back", flush=True)
                with lock:  # its estimates end with it: an observer that comes back sends its own (and no deletes)
                    book.clear()
                    measured_ids.clear()

        node.session.liveliness().declare_subscriber(keys.alive("observer"), on_observer_token, history=True)
        cmd_pub = node.publisher(keys.command, realtime=True)
        diag_pub = node.publisher(keys.diagnostics)
        seq = 0
        t_first: float | None = None
        t_last_step = -np.inf
        period = 1.0 / settings.rate_hz
        counts = {"steps": 0, "braking": 0, "stale_state": 0, "stale_estimate": 0, "plant_restarts": 0,
                  "tracks_dropped": 0, "unconsidered_obstacles_max": 0, "observer_lost": 0}
        # State arrival to command put [ms] over the last steps, for the report at the end (bounded: runs are long)
        latencies_ms: deque[float] = deque(maxlen=200_000)
        node.announce()
        node.publish_status("running", force=True)
        while not node.stop.is_set():
            fresh = new_state.wait(settings.state_max_age_s if settings.realtime else 0.2)
            if fresh:
                new_state.clear()  # before reading: a state arriving now sets it again and is not lost
            with lock:
                state = latest.get("state")
                known = book.snapshot()
                expected = min(config.max_obstacles, max(expected_obstacles, len(measured_ids)))
                if state is not None:
                    read_seq[0] = state.seq
            if not fresh:
                if settings.realtime and state is not None:
                    # No fresh state: brake on what we sent last, and say why.
                    u = braking_command(config, controller.u_prev)
                    controller.reset(u)
                    seq += 1
                    counts["stale_state"] += 1
                    cmd_pub.put(JointVelocityCommand(seq, state.t_s, state.seq, u).encode())
                node.publish_status("waiting for joint state", **counts)
                continue
            if t_first is None or state.t_s < t_last_step:
                if t_first is not None:  # the plant's clock went back: a restarted plant; start the task over
                    print(f"fasm controller: plant time went back to {state.t_s} s from {t_last_step} s; starting over", flush=True)
                    counts["plant_restarts"] += 1
                    controller.reset()
                    t_last_step = -np.inf
                    with lock:  # the old run's estimates say nothing about the new one
                        book.clear()
                    known = book.snapshot()
                t_first = state.t_s
                if task is None:
                    kin = robot.kinematics(state.q_rad)
                    held = Reference(kin.ee_pos_W.copy(), normalized(kin.ee_quat_wxyz))
            if state.t_s - t_last_step < period - 1e-9:
                continue
            t_last_step = state.t_s
            ref_msg = latest.get("reference")
            if ref_msg is not None:
                # decode() accepts a norm within 10 % of 1 (rounding by a sender); the cost needs a unit quaternion
                reference = Reference(ref_msg.position_W, normalized(ref_msg.quat_wxyz))
            elif task is not None:
                reference = Reference(*task.target_at(state.t_s - t_first))
            else:
                reference = held
            # Too old, or from the future of this plant clock (a previous run): either way not to be trusted.
            selection = known.select(state.t_s, lambda: robot.point_positions(state.q_rad))
            stale, obstacles = selection.stale, selection.obstacles
            for name in stale:
                if name not in reported_stale:
                    print(f"fasm controller: {known.clock_message(name, state.t_s)}", flush=True)
            reported_stale = set(stale)  # an obstacle fresh again is reported again when it goes stale
            counts["unconsidered_obstacles_max"] = max(counts["unconsidered_obstacles_max"], selection.n_unconsidered)
            u_sent = controller.u_prev.copy()
            step = controller.step(state.q_rad, reference, obstacles, state.t_s, expected_obstacles=expected)
            d = step.diagnostics
            u = step.u_rad_s
            if observer["lost"]:
                stale.append("observer")
                counts["observer_lost"] += 1
            if stale:
                u = braking_command(config, u_sent)
                controller.reset(u)
                counts["stale_estimate"] += 1
            seq += 1
            cmd_pub.put(JointVelocityCommand(seq, state.t_s, state.seq, u).encode())
            with lock:
                latency_ms = 1e3 * (time.perf_counter() - arrival.pop(state.seq, time.perf_counter()))
                for old in [k for k in arrival if k < state.seq]:
                    del arrival[old]
            latencies_ms.append(latency_ms)
            counts["steps"] += 1
            counts["braking"] += int(d.braking or bool(stale))
            n_obs = len(obstacles)
            diag_pub.put(ControllerDiagnostics(
                seq, state.t_s, state.seq, n_obs, robot.n_points, d.H_m[:n_obs].reshape(-1),
                np.nan_to_num(d.gamma[:n_obs], nan=-1.0).reshape(-1), u, d.qp_status, bool(d.braking or stale),
                ", ".join(stale), d.iterations, d.solve_time_ms, d.step_time_ms, latency_ms,
                selection.n_unconsidered).encode())
            node.publish_status("running", state.t_s, **counts)
        report = dict(counts)
        if latencies_ms:
            report["arrival_to_command_ms"] = {**median_p99_max(latencies_ms), "steps": len(latencies_ms)}
        print("fasm controller: report " + json.dumps(report), flush=True)
    return 0
