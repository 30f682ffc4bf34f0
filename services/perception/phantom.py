"""Phantom obstacles: a scenario's moving obstacles as measurements on the stack clock, from the run's start.

Pure: no Zenoh. The run's start is the plant's first joint state, the same instant the controller takes as the
task's t = 0, so a phantom is where the simulated obstacle would be at that point of the task.
"""

from __future__ import annotations

import numpy as np

from fasm.messages import PHANTOM_SENSOR, ObstacleMeasurement
from fasm.obstacle_sensor import ObstacleSensor
from fasm.scenario import Scenario



class PhantomObstacles:
    """The scenario's obstacles through its sensor model (rate, noise, latency), stamped `t0_s + t` on the stack
    clock plus `clock_offset_s` (a sensor whose clock is offset, to commission the clock contract)."""

    def __init__(self, scenario: Scenario, t0_s: float, clock_offset_s: float = 0.0, sensor_id: str = PHANTOM_SENSOR) -> None:
        self.scenario = scenario
        self.t0_s = t0_s
        self.clock_offset_s = clock_offset_s
        self.sensor_id = sensor_id
        self._sensor = ObstacleSensor(scenario.sensor, scenario.obstacles)
        self._seq = 0

    def due(self, now_s: float) -> list[ObstacleMeasurement]:
        """The measurements that have arrived by `now_s` on the stack clock, oldest first."""
        out = []
        for m in self._sensor.poll(now_s - self.t0_s):
            self._seq += 1
            out.append(ObstacleMeasurement(self._seq, self.t0_s + m.t_meas_s + self.clock_offset_s, m.obstacle_id,
                                           self.scenario.obstacles[m.obstacle_id].radius_m,
                                           np.asarray(m.position_W, dtype=float), self.sensor_id, "W"))
        return out

    def next_due_s(self) -> float:
        """When on the stack clock the next sample arrives (taken `latency_s` before)."""
        return self.t0_s + self._sensor.next_sample_s + self.scenario.sensor.latency_s
