"""Phantom obstacles: a scenario's moving obstacles as measurements on the stack clock, from the run's start, moving
only while the arm is free to move.

Pure: no Zenoh. The run's start is the plant's first joint state, the same instant the controller takes as the
task's t = 0. The obstacles' own clock runs only outside the arm's holds (:class:`fasm.holds.HoldLog`, fed from the
gateway's status): held at start-up, a stopped program, a protective stop, the phantoms wait where they are, so
they meet the arm as the scenario times it. A real obstacle does not wait; that is why every hold is reported.
"""

from __future__ import annotations

import numpy as np

from fasm.holds import HoldCause, HoldLog
from fasm.messages import PHANTOM_SENSOR, ObstacleMeasurement
from fasm.obstacle_sensor import ObstacleSensor
from fasm.scenario import Scenario


class PhantomObstacles:
    """The scenario's obstacles through its sensor model (rate, noise, latency), stamped `t0_s + t` on the stack
    clock plus `clock_offset_s` (a sensor whose clock is offset, to commission the clock contract), at the positions
    of the time the arm was not held since `t0_s`.

    While the arm is held the samples keep their rate and fresh stamps at the held positions: the observer's tracks
    and the controller's estimates stay fresh (both drop an obstacle whose measurements stop, and the controller
    brakes on it), and they see what a waiting obstacle is, one at rest. Held from the start until :meth:`hold`
    says the arm is ready.
    """

    def __init__(self, scenario: Scenario, t0_s: float, clock_offset_s: float = 0.0, sensor_id: str = PHANTOM_SENSOR,
                 cause: HoldCause | None = HoldCause.NOT_STARTED) -> None:
        self.scenario = scenario
        self.t0_s = t0_s
        self.clock_offset_s = clock_offset_s
        self.sensor_id = sensor_id
        self.holds = HoldLog()
        self.holds.update(t0_s, cause)
        self._sensor = ObstacleSensor(scenario.sensor, scenario.obstacles)
        self._seq = 0
        self._polled_s = t0_s  # the latest time the obstacles were placed at: a hold never starts before it

    def hold(self, t_s: float, cause: HoldCause | None) -> bool:
        """The arm is held by `cause` from `t_s` on (None: ready); True when that changed. A `t_s` before the last
        sample placed counts from that sample, so the published clock is the one the samples were played with."""
        return self.holds.update(max(t_s, self._polled_s), cause)

    def obstacle_time_s(self, t_s: float) -> float:
        """The time the obstacles have moved for at `t_s` on the stack clock [s]."""
        return self.holds.free_time_s(self.t0_s, t_s)

    def due(self, now_s: float) -> list[ObstacleMeasurement]:
        """The measurements that have arrived by `now_s` on the stack clock, oldest first."""
        out = []
        self._polled_s = max(self._polled_s, now_s)
        for m in self._sensor.poll(now_s - self.t0_s, lambda t: self.obstacle_time_s(self.t0_s + t)):
            self._seq += 1
            out.append(ObstacleMeasurement(self._seq, self.t0_s + m.t_meas_s + self.clock_offset_s, m.obstacle_id,
                                           self.scenario.obstacles[m.obstacle_id].radius_m,
                                           np.asarray(m.position_W, dtype=float), self.sensor_id, "W"))
        return out

    def next_due_s(self) -> float:
        """When on the stack clock the next sample arrives (taken `latency_s` before)."""
        return self.t0_s + self._sensor.next_sample_s + self.scenario.sensor.latency_s

    def clock(self) -> dict:
        """The phantoms' clock for the player's status (the recorder judges the run on it): its start on the stack
        clock and the holds it stood still through, relative to that start [s]."""
        return {"t0_s": self.t0_s, "holds": [h.to_dict(self.t0_s) for h in self.holds.holds]}
