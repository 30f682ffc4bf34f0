"""`fasm obstacles`: a scenario's obstacles as phantom measurements on the host clock, for commissioning a real arm.

The player waits for the plant's first joint state (its time is the task's t = 0 for the controller too), then
puts each obstacle's sensed position on `fasm/<robot>/obstacles/measurement/<id>` at the scenario's sensor rate,
stamped on the host clock (the stack clock of a real cell) plus an optional offset, until stopped or `duration_s`.
The obstacles move only while the plant's status (the UR gateway's or the ROS 2 bridge's, ``HOLDING_PLANTS``) says
the arm is ready (its ``"hold"`` is null: its commands move the arm); from the first joint state until then, and
during every hold, they wait where they are (:class:`~fasm.perception.phantom.PhantomObstacles`). The player's
status carries that clock (``"clock"``), which the recorder judges the run on.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

from fasm import logs
from fasm.holds import HoldCause, hold_of_status
from fasm.keys import Keys
from fasm.messages import PHANTOM_SENSOR, JointState, ServiceStatus
from fasm.node import ServiceNode
from fasm.perception.phantom import PhantomObstacles
from fasm.scenario import Scenario
from fasm.transport import Connection

HOLDING_PLANTS = ("ur-gateway", "ros2")  # the plants of a real arm, whose statuses say its holds alike


@dataclass(frozen=True)
class PhantomSettings:
    """How the phantoms are played: their sensor's id and clock offset, for how long, how long to wait to start."""

    clock_offset_s: float = 0.0  # added to every timestamp: a sensor whose clock runs this far ahead of the host's
    sensor_id: str = PHANTOM_SENSOR
    duration_s: float | None = None  # None: until stopped
    start_timeout_s: float = 60.0  # give up when no joint state came this long


def main(conn: Connection, keys: Keys, scenario: Scenario, settings: PhantomSettings) -> int:
    """Play until stopped or `duration_s`; 1 when no joint state came within `start_timeout_s`."""
    log = logs.configure("obstacles")
    with ServiceNode("obstacles", conn, keys) as node:
        first_state: list[float] = []
        started = threading.Event()

        def on_state(sample) -> None:
            if started.is_set():
                return
            msg = node.decode(JointState, sample)
            if msg is not None:
                first_state.append(msg.t_s)
                started.set()

        # the gateway's holds as they arrive, stamped on the host clock (the stack clock of a real cell)
        holds: deque[tuple[float, HoldCause | None]] = deque()
        latest: list[HoldCause | None] = [HoldCause.NOT_STARTED]
        wake = threading.Event()

        def on_gateway_status(sample) -> None:
            msg = node.decode(ServiceStatus, sample)
            if msg is None or msg.service not in HOLDING_PLANTS:
                return
            try:
                cause = hold_of_status(msg.dropped_json, msg.state)
            except ValueError as e:
                node.count_drop("gateway status without a hold", str(e))
                return
            if cause != latest[0]:
                latest[0] = cause
                holds.append((time.time(), cause))
                wake.set()

        sub = node.session.declare_subscriber(keys.joint_state, on_state)
        gateway_sub = node.session.declare_subscriber(keys.status("*"), on_gateway_status)
        publishers = [node.publisher(keys.measurement(i)) for i in range(len(scenario.obstacles))]
        node.announce()
        node.publish_status("waiting for the plant's first joint state", force=True)
        deadline = time.monotonic() + settings.start_timeout_s
        while not started.wait(0.05):
            if node.stop.is_set():
                return 0
            if time.monotonic() > deadline:
                log.error(f"no joint state on {keys.joint_state} within {settings.start_timeout_s} s; "
                          "is the plant (fasm ur-gateway or fasm sim) running?")
                return 1
        sub.undeclare()
        t0, skew = first_state[0], time.time() - first_state[0]  # skew: the host's clock less the plant's
        if abs(skew) > 1.0:
            log.warning(f"the plant's first joint state is stamped {t0:.3f} s, {skew:+.3f} s from this host's "
                        "clock: phantoms are played on the host clock, which only a real cell's stack clock is")
        holds.clear()  # the player starts from the latest hold; the changes after it come in order
        player = PhantomObstacles(scenario, t0, settings.clock_offset_s, settings.sensor_id, latest[0])
        log.info(f"playing {len(scenario.obstacles)} phantom obstacle(s) of {scenario.name} from "
                 f"t0 = {t0:.3f} s (host clock), sensor {settings.sensor_id!r}, clock offset {settings.clock_offset_s} s; "
                 "they move while the gateway says the arm is ready")
        sent = 0
        while not node.stop.is_set():
            changed = False
            while holds:
                t_s, cause = holds.popleft()
                if player.hold(t_s, cause):
                    changed = True
                    log.info(f"t = {t_s - t0:.3f} s: " + (
                             f"the arm is ready: the phantoms move (their clock at {player.obstacle_time_s(t_s):.3f} s)"
                             if cause is None else f"the arm is held ({cause.message}): the phantoms wait"))
            now = time.time()
            if settings.duration_s is not None and now - t0 > settings.duration_s:
                break
            for m in player.due(now):
                publishers[m.obstacle_id].put(m.encode())
                sent += 1
            node.publish_status("playing" if player.holds.held is None else "waiting for the arm", now - t0,
                                force=changed, measurements=sent, clock=player.clock())
            wake.wait(max(0.0, min(0.05, player.next_due_s() - time.time())))
            wake.clear()
        gateway_sub.undeclare()
        node.publish_status("done", time.time() - t0, force=True, measurements=sent, clock=player.clock())
    return 0
