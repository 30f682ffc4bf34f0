"""`fasm obstacles`: a scenario's obstacles as phantom measurements on the host clock, for commissioning a real arm.

The player waits for the plant's first joint state (its time is the task's t = 0 for the controller too), then
puts each obstacle's sensed position on `fasm/<robot>/obstacles/measurement/<id>` at the scenario's sensor rate,
stamped on the host clock (the stack clock of a real cell) plus an optional offset, until stopped or `duration_s`.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from fasm.keys import Keys
from fasm.messages import PHANTOM_SENSOR, JointState
from fasm.node import ServiceNode
from fasm.perception.phantom import PhantomObstacles
from fasm.scenario import Scenario
from fasm.transport import Connection


@dataclass(frozen=True)
class PhantomSettings:
    """How the phantoms are played: their sensor's id and clock offset, for how long, how long to wait to start."""

    clock_offset_s: float = 0.0  # added to every timestamp: a sensor whose clock runs this far ahead of the host's
    sensor_id: str = PHANTOM_SENSOR
    duration_s: float | None = None  # None: until stopped
    start_timeout_s: float = 60.0  # give up when no joint state came this long


def main(conn: Connection, keys: Keys, scenario: Scenario, settings: PhantomSettings) -> int:
    """Play until stopped or `duration_s`; 1 when no joint state came within `start_timeout_s`."""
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

        sub = node.session.declare_subscriber(keys.joint_state, on_state)
        publishers = [node.publisher(keys.measurement(i)) for i in range(len(scenario.obstacles))]
        node.announce()
        node.publish_status("waiting for the plant's first joint state", force=True)
        deadline = time.monotonic() + settings.start_timeout_s
        while not started.wait(0.05):
            if node.stop.is_set():
                return 0
            if time.monotonic() > deadline:
                print(f"fasm obstacles: no joint state on {keys.joint_state} within {settings.start_timeout_s} s; "
                      "is the plant (fasm ur-gateway or fasm sim) running?", flush=True)
                return 1
        sub.undeclare()
        t0 = first_state[0]
        skew = time.time() - t0
        if abs(skew) > 1.0:
            print(f"fasm obstacles: the plant's first joint state is stamped {t0:.3f} s, {skew:+.3f} s from this host's "
                  "clock: phantoms are played on the host clock, which only a real cell's stack clock is", flush=True)
        player = PhantomObstacles(scenario, t0, settings.clock_offset_s, settings.sensor_id)
        print(f"fasm obstacles: playing {len(scenario.obstacles)} phantom obstacle(s) of {scenario.name} from "
              f"t0 = {t0:.3f} s (host clock), sensor {settings.sensor_id!r}, clock offset {settings.clock_offset_s} s", flush=True)
        sent = 0
        while not node.stop.is_set():
            now = time.time()
            if settings.duration_s is not None and now - t0 > settings.duration_s:
                break
            for m in player.due(now):
                publishers[m.obstacle_id].put(m.encode())
                sent += 1
            node.publish_status("playing", now - t0, measurements=sent)
            node.stop.wait(max(0.0, min(0.05, player.next_due_s() - time.time())))
        node.publish_status("done", time.time() - t0, force=True, measurements=sent)
    return 0
