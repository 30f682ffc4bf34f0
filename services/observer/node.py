"""`fasm observer`: obstacle measurements in, one GPIO estimate per obstacle id out."""

from __future__ import annotations

import threading

from fasm.errors import ObserverError
from fasm.keys import Keys
from fasm.messages import ObstacleEstimateMessage, ObstacleMeasurement
from fasm.node import ServiceNode
from fasm.observer.gpio import GpioGains, GpioObserver
from fasm.transport import Connection


def main(conn: Connection, keys: Keys, gains: GpioGains, use_margin: bool = True, max_obstacles: int = 16,
         start_at_rest: bool = False) -> int:
    with ServiceNode("observer", conn, keys) as node:
        observers: dict[int, GpioObserver] = {}
        lock = threading.Lock()
        publishers: dict[int, object] = {}
        seq = [0]

        def on_measurement(sample) -> None:
            msg = node.decode(ObstacleMeasurement, sample)
            if msg is None:
                return
            if str(sample.key_expr).rsplit("/", 1)[-1] != str(msg.obstacle_id):
                node.count_drop("measurement whose obstacle id differs from its key", f"id {msg.obstacle_id} on {sample.key_expr}")
                return
            with lock:
                if msg.obstacle_id not in observers:
                    if len(observers) >= max_obstacles:
                        node.count_drop("measurement of an obstacle beyond max_obstacles", f"id {msg.obstacle_id}")
                        return
                    observers[msg.obstacle_id] = GpioObserver(msg.obstacle_id, msg.radius_m, gains, use_margin, start_at_rest)
                    # The control path's priority: a joint state (real-time) must not overtake the estimate it
                    # follows, or a lockstep run would see the estimate of one step or the other.
                    publishers[msg.obstacle_id] = node.publisher(keys.estimate(msg.obstacle_id), realtime=True)
                try:
                    estimate = observers[msg.obstacle_id].update(msg.t_s, msg.position_W)
                except ObserverError as e:
                    node.count_drop("measurement refused by the observer", str(e))
                    return
                if estimate is None:
                    return
                seq[0] += 1
                out = ObstacleEstimateMessage(seq[0], estimate.t_s, estimate.obstacle_id, msg.t_s, estimate.ts_s,
                                              estimate.radius_m, estimate.r_d_m, estimate.D.reshape(-1))
                publishers[msg.obstacle_id].put(out.encode())
            node.publish_status("running", msg.t_s, obstacles=len(observers))

        node.session.declare_subscriber(keys.measurement("*"), on_measurement)
        node.announce()
        node.publish_status("running", force=True)
        while not node.stop.wait(0.2):
            node.publish_status("running", obstacles=len(observers))
    return 0
