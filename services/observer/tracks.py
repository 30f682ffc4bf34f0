"""Obstacle tracks: measurements of many sensors to one GPIO per obstacle id, on the stack clock (docs/PERCEPTION.md).

Pure: no Zenoh. The node hands each decoded measurement to `Tracks.measure` and calls `Tracks.expire` on a timer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fasm.cell import PerceptionSensor
from fasm.errors import FasmError, ObserverError
from fasm.obstacle import ObstacleEstimate
from fasm.gpio_bound import GpioGains
from fasm.observer.gpio import GpioObserver


class ClockError(FasmError):
    """A sensor's clock disagrees with the stack clock beyond the tolerance: a configuration error to fix, not a
    sample to drop (dropping would silently hide the obstacle)."""


@dataclass(frozen=True)
class Dropped:
    """A measurement not used, and why (the node counts it under `reason`)."""

    reason: str
    detail: str


@dataclass
class _Track:
    sensor_id: str
    observer: GpioObserver
    t_last_s: float  # stack clock of the newest measurement


@dataclass
class Tracks:
    """One GPIO per obstacle id. `clock` is "host" (the stack clock is the host's Unix time, so a measurement's
    corrected time is checked against `now_s`) or "sim" (simulated time, which no host clock can check)."""

    gains: GpioGains
    sources: tuple[PerceptionSensor, ...]
    clock: str = "sim"
    clock_tolerance_s: float = 0.1
    track_timeout_s: float = 0.5
    max_tracks: int = 64
    use_margin: bool = True
    start_at_rest: bool = False
    _tracks: dict[int, _Track] = field(default_factory=dict)
    _newest_s: float = -np.inf

    def __post_init__(self) -> None:
        if self.clock not in ("host", "sim"):
            raise ObserverError(f"clock = {self.clock!r}: choose 'host' (a real cell) or 'sim' (the simulator)")
        self._by_id = {s.sensor_id: s for s in self.sources}

    @property
    def ids(self) -> list[int]:
        return sorted(self._tracks)

    def stack_time(self, sensor_id: str, t_s: float) -> float:
        """A listed sensor's timestamp on the stack clock."""
        return t_s - self._by_id[sensor_id].clock_offset_s

    def measure(self, obstacle_id: int, sensor_id: str, frame: str, t_s: float, position: np.ndarray,
                radius_m: float, now_s: float, half_axis_W: np.ndarray | None = None) -> ObstacleEstimate | Dropped | None:
        """Feed one measurement; the new estimate, a Dropped saying why it was not used, or None while the GPIO
        starts. `now_s` is the host clock at arrival (used with clock "host"). A capsule's half-axis [m] is given
        in W whatever the position's frame; the track's estimates carry the newest one. Raises ClockError."""
        source = self._by_id.get(sensor_id)
        if source is None:
            known = ", ".join(sorted(self._by_id)) or "none"
            return Dropped("measurement from a sensor the cell does not list",
                           f"sensor {sensor_id!r} (listed: {known}; add it to the cell's [[perception]])")
        if frame not in ("W", source.frame):
            return Dropped("measurement in a frame its sensor does not have",
                           f"sensor {sensor_id!r} reports in {source.frame!r} or 'W', not {frame!r}")
        radius = radius_m if radius_m > 0 else source.default_radius_m
        if radius is None:
            return Dropped("measurement with no radius from a sensor with no default_radius_m",
                           f"sensor {sensor_id!r}, obstacle {obstacle_id}")
        t_stack = self.stack_time(sensor_id, t_s)
        # Ahead of the host beyond the tolerance: the clocks disagree. Behind it by a little more than the
        # tolerance may be a late sample (the controller judges its estimate's age); by more than a track's
        # lifetime it is a clock again.
        if self.clock == "host" and not -(self.clock_tolerance_s + self.track_timeout_s) <= t_stack - now_s <= self.clock_tolerance_s:
            raise ClockError(
                f"sensor {sensor_id!r}: a measurement stamped {t_s:.3f} s on the sensor's clock is {t_stack:.3f} s on "
                f"the stack clock (the host's Unix time, clock_offset_s = {source.clock_offset_s} s) but arrived at "
                f"{now_s:.3f} s host time: {t_stack - now_s:+.3f} s apart, beyond clock_tolerance_s = "
                f"{self.clock_tolerance_s} s ahead or that plus track_timeout_s = {self.track_timeout_s} s behind. Synchronise the sensor's host with NTP or PTP, or set its clock_offset_s "
                "in the cell's [[perception]] to the sensor clock minus the host clock.")
        track = self._tracks.get(obstacle_id)
        if track is not None and track.sensor_id != sensor_id:
            return Dropped("measurement of an obstacle id another sensor tracks",
                           f"obstacle {obstacle_id} is tracked from sensor {track.sensor_id!r}, not {sensor_id!r}")
        if track is None:
            if len(self._tracks) >= self.max_tracks:
                return Dropped("measurement of an obstacle beyond the observer's tracks",
                               f"obstacle {obstacle_id}: {self.max_tracks} tracks in use")
            track = _Track(sensor_id, GpioObserver(obstacle_id, radius, self.gains, self.use_margin, self.start_at_rest),
                           t_stack)
            self._tracks[obstacle_id] = track
        track.observer.half_axis_W = None if half_axis_W is None else np.array(half_axis_W, dtype=float)
        try:
            estimate = track.observer.update(t_stack, source.to_world(frame, position))
        except ObserverError as e:
            return Dropped("measurement refused by the observer", str(e))
        track.t_last_s = t_stack
        self._newest_s = max(self._newest_s, t_stack)
        return estimate

    def expire(self, now_s: float | None = None) -> list[int]:
        """Drop the tracks whose newest measurement is older than track_timeout_s; their ids. The stack clock's
        now is `now_s` (host clock) or, in simulated time, the newest measurement of any track."""
        now = now_s if self.clock == "host" and now_s is not None else self._newest_s
        old = [i for i, track in self._tracks.items() if now - track.t_last_s > self.track_timeout_s]
        for i in old:
            del self._tracks[i]
        return old
