"""`fasm controller`: joint state, obstacle estimates and the reference in; commands and diagnostics out.

The node wires `fasm.controller.supervisor.ControllerSupervisor` (the rules: stale inputs, restarts, rate,
reference, obstacle slots) to the keys. The QP is the cell's [controller] with one obstacle row set per obstacle
slot of the cell, planning with the caps given (a flag's) or the cell's (`fasm.cell.controller_caps`); the status's
`config_json` announces them and where each came from, for the UR gateway to check against its own.
"""

from __future__ import annotations

import dataclasses
import json
import time

from fasm import logs
from fasm.cell import Caps, Cell, controller_caps, with_caps
from fasm.controller.mpc import FasmController, compile_kernels
from fasm.controller.supervisor import ControllerNodeSettings, ControllerSupervisor
from fasm.keys import Keys
from fasm.messages import JointState, ObstacleEstimateMessage, ReferencePose
from fasm.node import ServiceNode
from fasm.robot import ur5
from fasm.scenario import Task
from fasm.transport import Connection

__all__ = ["ControllerNodeSettings", "main"]


def _key_id(sample) -> str:
    """The last part of a sample's key: an obstacle id on the estimate and measurement keys."""
    return str(sample.key_expr).rsplit("/", 1)[-1]


def _subscribe(node: ServiceNode, keys: Keys, sup: ControllerSupervisor, lockstep: bool):
    """The supervisor's inputs on their keys; in lockstep each stored estimate is echoed for the sim. In realtime
    the joint state goes to a ring of one (latest value, kept by Zenoh without the interpreter: no callback per
    500 Hz state), which the loop empties each period; the subscriber is returned for it, else None."""
    held_pub = node.publisher(keys.estimate_held, realtime=True) if lockstep else None
    put, delete = node.zenoh.SampleKind.PUT, node.zenoh.SampleKind.DELETE

    def on_state(sample) -> None:
        msg = node.decode(JointState, sample)
        if msg is not None:
            sup.joint_state(msg)

    def on_estimate(sample) -> None:
        if sample.kind == delete:  # the observer ended the track
            if _key_id(sample).isdigit():
                sup.track_ended(int(_key_id(sample)))
            return
        msg = node.decode(ObstacleEstimateMessage, sample)
        if msg is None:
            return
        refused = sup.estimate(msg)
        if refused:
            node.count_drop(refused, f"id {msg.obstacle_id}")
        elif held_pub is not None:  # lockstep: tell the sim this estimate is in place before its next state
            held_pub.put(sample.payload)

    def on_reference(sample) -> None:
        msg = node.decode(ReferencePose, sample)
        if msg is not None:
            sup.reference(msg)

    def on_measurement(sample) -> None:
        if _key_id(sample).isdigit() and sample.kind == put:
            sup.measured(int(_key_id(sample)))

    def on_observer_token(sample) -> None:
        message = sup.observer(sample.kind == put)
        if message:
            node.log.info(message)

    ring = None
    if lockstep:
        node.session.declare_subscriber(keys.joint_state, on_state)
    else:
        ring = node.session.declare_subscriber(keys.joint_state, node.zenoh.handlers.RingChannel(1))
    node.session.declare_subscriber(keys.estimate("*"), on_estimate)
    node.session.declare_subscriber(keys.reference, on_reference)
    if sup.config.wait_for_obstacles:
        node.session.declare_subscriber(keys.measurement("*"), on_measurement)
    node.session.liveliness().declare_subscriber(keys.alive("observer"), on_observer_token, history=True)
    return ring


def _take_newest_state(node: ServiceNode, ring, sup: ControllerSupervisor) -> bool:
    """Hand the newest joint state in the ring to the supervisor; whether there was one."""
    sample = ring.try_recv()
    if sample is None:
        return False
    msg = node.decode(JointState, sample)
    if msg is None:
        return False
    sup.joint_state(msg)
    return True


def main(conn: Connection, keys: Keys, cell: Cell, settings: ControllerNodeSettings, task: Task | None = None,
         caps: Caps | None = None, expected_obstacles: int = 0) -> int:
    """Run until stopped. `expected_obstacles`: how many obstacles wait_for_obstacles waits for at least (a
    scenario's); it also waits for every obstacle the perception has reported."""
    log = logs.configure("controller")
    robot = ur5()
    caps = caps if caps is not None else controller_caps(cell)
    config = with_caps(dataclasses.replace(cell.controller, max_obstacles=cell.obstacle_slots), caps)
    controller = FasmController(config, robot)
    compile_kernels(config, robot)  # not in the first step of the loop
    log.info("%s, %s N=%d, %d obstacle slot(s), plans with %s", cell.name, config.kind, config.horizon,
             cell.obstacle_slots, caps.describe())
    sup = ControllerSupervisor(controller, robot, settings, task, expected_obstacles)
    with ServiceNode("controller", conn, keys) as node:
        node.config_json = json.dumps(caps.to_json())
        ring = _subscribe(node, keys, sup, lockstep=not settings.realtime)
        cmd_pub = node.publisher(keys.command, realtime=True)
        diag_pub = node.publisher(keys.diagnostics)
        node.announce()
        node.publish_status("running", force=True)
        due = time.perf_counter()
        while not node.stop.is_set():
            if ring is None:  # lockstep: one step per state, when it comes
                fresh = sup.wait_for_state()
            else:  # realtime: one step per period of the wall clock, on the newest state
                node.stop.wait(max(0.0, due - time.perf_counter()))
                fresh = _take_newest_state(node, ring, sup)
            tick = sup.tick(fresh)
            for line in tick.log:
                log.info(line)
            if tick.command is not None:
                cmd_pub.put(tick.command.encode())
            if tick.diagnostics is not None:
                diag_pub.put(sup.answered(tick).encode())
            if tick.status is not None:
                node.publish_status(tick.status, tick.t_s, **sup.counts)
            if ring is not None:
                due = sup.next_period(due, time.perf_counter())
        logs.report("controller", sup.report())
    return 0
