"""`fasm observer`: obstacle measurements in, one GPIO estimate per obstacle id out; ended tracks deleted."""

from __future__ import annotations

import threading
import time
from typing import Any

from fasm import logs
from fasm.keys import Keys
from fasm.messages import ObstacleEstimateMessage, ObstacleMeasurement
from fasm.node import ServiceNode
from fasm.observer.tracks import ClockError, Dropped, Tracks
from fasm.transport import Connection

EXPIRE_PERIOD_S = 0.05


def main(conn: Connection, keys: Keys, tracks: Tracks) -> int:
    """Run until stopped; 2 when a sensor's clock disagrees with the stack clock (the message says how to fix it)."""
    log = logs.configure("observer")
    with ServiceNode("observer", conn, keys) as node:
        lock = threading.Lock()
        publishers: dict[int, Any] = {}  # obstacle id -> its estimate key's zenoh publisher
        seq = [0]
        fatal: list[str] = []
        counts: dict[str, Any] = {"tracks_dropped": 0}

        def drop_ended_tracks(now_s: float | None) -> None:
            """Under `lock`. The controller forgets an obstacle when its estimate key is deleted."""
            for i in tracks.expire(now_s):
                counts["tracks_dropped"] += 1
                node.count_drop("track ended: no measurement for track_timeout_s", f"obstacle {i}")
                publisher = publishers.pop(i, None)
                if publisher is not None:
                    publisher.delete()
                    publisher.undeclare()

        def on_measurement(sample) -> None:
            msg = node.decode(ObstacleMeasurement, sample)
            if msg is None:
                return
            if str(sample.key_expr).rsplit("/", 1)[-1] != str(msg.obstacle_id):
                node.count_drop("measurement whose obstacle id differs from its key", f"id {msg.obstacle_id} on {sample.key_expr}")
                return
            with lock:
                try:
                    result = tracks.measure(msg.obstacle_id, msg.sensor_id, msg.frame, msg.t_s, msg.position_W,
                                            msg.radius_m, time.time(), msg.half_axis)
                except ClockError as e:
                    if not fatal:
                        fatal.append(str(e))
                    node.stop.set()
                    return
                if isinstance(result, Dropped):
                    node.count_drop(result.reason, result.detail)
                    return
                if msg.obstacle_id not in publishers:
                    # The control path's priority: a joint state (real-time) must not overtake the estimate it
                    # follows, or a lockstep run would see the estimate of one step or the other.
                    publishers[msg.obstacle_id] = node.publisher(keys.estimate(msg.obstacle_id), realtime=True)
                if tracks.clock == "sim":
                    drop_ended_tracks(None)
                if result is None:
                    return
                seq[0] += 1
                out = ObstacleEstimateMessage(seq[0], result.t_s, result.obstacle_id, tracks.stack_time(msg.sensor_id, msg.t_s),
                                              result.ts_s, result.radius_m, result.r_d_m, result.D.reshape(-1),
                                              () if result.half_axis_W is None else result.half_axis_W)
                publishers[msg.obstacle_id].put(out.encode())
            node.publish_status("running", msg.t_s, obstacles=len(tracks.ids), **counts)

        node.session.declare_subscriber(keys.measurement("*"), on_measurement)
        node.announce()
        node.publish_status("running", force=True)
        while not node.stop.wait(EXPIRE_PERIOD_S):
            if tracks.clock == "host":
                with lock:
                    drop_ended_tracks(time.time())
            node.publish_status("running", obstacles=len(tracks.ids), **counts)
        if fatal:
            node.publish_status("error: " + fatal[0], force=True, **counts)
    if fatal:  # after the node's own closing line, so that it is the last word a supervisor shows
        log.error(fatal[0])
        return 2
    return 0
