"""Moving obstacles and the sensor that reports their positions at a rate, with noise and latency (the simulator's
sensor, and the phantom obstacles `fasm obstacles` plays to a real arm). A sample is the obstacle's centre; a
capsule's sample carries its half-axis, which the sensor reports exactly (its orientation is constant)."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fasm.scenario import ObstacleSettings, SensorSettings


@dataclass(frozen=True)
class Measurement:
    """One sample of an obstacle's centre, and its shape."""

    obstacle_id: int
    t_meas_s: float  # when the position was sampled
    t_avail_s: float  # when the sample reaches the observer
    position_W: np.ndarray
    half_axis_W: np.ndarray | None = None  # a capsule's half-axis [m] (ObstacleSettings.half_axis_W); None: a sphere


class ObstacleSensor:
    """Samples every obstacle at rate_hz; each sample carries Gaussian noise and arrives latency_s later."""

    def __init__(self, settings: SensorSettings, obstacles: tuple[ObstacleSettings, ...]) -> None:
        self.settings = settings
        self.obstacles = obstacles
        self.period_s = 1.0 / settings.rate_hz
        self._rng = np.random.default_rng(settings.seed)
        self._next_sample = 0
        self._in_flight: deque[Measurement] = deque()

    @property
    def next_sample_s(self) -> float:
        """When the next sample is taken [s]."""
        return self._next_sample * self.period_s

    def poll(self, t_s: float, motion_time: Callable[[float], float] | None = None) -> list[Measurement]:
        """Take the samples due by t_s and return those that have arrived by t_s, oldest first. `motion_time` maps a
        sample's time to the time the obstacles have moved for (default the same: the phantom player's obstacles
        stand still while the arm is held)."""
        while self._next_sample * self.period_s <= t_s + 1e-9:
            t_meas = self._next_sample * self.period_s
            for i, obstacle in enumerate(self.obstacles):
                noise = self._rng.normal(0.0, self.settings.noise_std_m, 3) if self.settings.noise_std_m > 0 else 0.0
                position = obstacle.position_at(t_meas if motion_time is None else motion_time(t_meas)) + noise
                self._in_flight.append(Measurement(i, t_meas, t_meas + self.settings.latency_s, position,
                                                   obstacle.half_axis_W))
            self._next_sample += 1
        arrived = []
        while self._in_flight and self._in_flight[0].t_avail_s <= t_s + 1e-9:
            arrived.append(self._in_flight.popleft())
        return arrived
