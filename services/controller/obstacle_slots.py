"""The obstacles the controller knows and the ones its QP considers: a fixed number of slots, the nearest first.

Pure: no Zenoh. The controller's supervisor (`fasm.controller.supervisor`) stores each estimate as it arrives,
forgets an obstacle when the observer ends its track, and at every step asks `ObstacleBook.select` which estimates
take the QP's slots.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fasm.messages import ObstacleEstimateMessage
from fasm.obstacle import ObstacleEstimate, predict_positions


@dataclass(frozen=True)
class Selection:
    """One step's obstacles: those in the QP's slots (in id order), the ones too old to trust, and the count left
    out because the slots were full."""

    obstacles: list[ObstacleEstimate]
    stale: list[str]  # "obstacle 3" for each estimate older (or newer) than the age limit
    n_unconsidered: int


def clearance_m(estimate: ObstacleEstimate, points_W: np.ndarray, t_s: float, lookahead_s: float = 0.0) -> float:
    """The smallest distance [m] from a barrier point to the obstacle's sphere (grown by r_d) anywhere on its path
    over the next `lookahead_s`: the predicted centre at t_s swept along its velocity, as the QP's path rows see it."""
    centre = predict_positions(estimate, np.array([t_s]))[0]
    sweep = lookahead_s * estimate.velocity_W
    along = np.clip((points_W - centre) @ sweep / max(float(sweep @ sweep), 1e-12), 0.0, 1.0)
    nearest = centre + along[:, None] * sweep
    return float(np.min(np.linalg.norm(points_W - nearest, axis=1))) - estimate.radius_m - estimate.r_d_m


class ObstacleBook:
    """Every obstacle estimate the controller has, by id; `slots` of them, the nearest to the arm, go to the QP."""

    def __init__(self, slots: int, estimate_max_age_s: float, max_tracks: int = 64, lookahead_s: float = 0.0) -> None:
        self.slots = slots
        self.estimate_max_age_s = estimate_max_age_s
        self.max_tracks = max_tracks
        self.lookahead_s = lookahead_s  # how far along its path an obstacle counts as near (the QP's horizon or more)
        self._estimates: dict[int, ObstacleEstimateMessage] = {}

    def __len__(self) -> int:
        return len(self._estimates)

    def store(self, msg: ObstacleEstimateMessage) -> str | None:
        """Keep the estimate as its obstacle's latest; the reason when it is refused."""
        if msg.obstacle_id not in self._estimates and len(self._estimates) >= self.max_tracks:
            return "estimate of an obstacle beyond the controller's tracks"
        self._estimates[msg.obstacle_id] = msg
        return None

    def forget(self, obstacle_id: int) -> bool:
        """The observer ended this obstacle's track; whether it was known."""
        return self._estimates.pop(obstacle_id, None) is not None

    def clear(self) -> None:
        """Forget every estimate (the observer is gone, or the plant restarted)."""
        self._estimates.clear()

    def snapshot(self) -> "ObstacleBook":
        """A copy to select from while new estimates go on arriving."""
        copy = ObstacleBook(self.slots, self.estimate_max_age_s, self.max_tracks, self.lookahead_s)
        copy._estimates = dict(self._estimates)
        return copy

    def select(self, t_s: float, points_W: Callable[[], np.ndarray]) -> Selection:
        """The estimates for a step at stack time t_s. With more obstacles than slots the nearest to the arm's
        barrier points (`points_W()`, computed only then) over their path's next `lookahead_s` take them. Every
        known estimate, considered or not, is checked for age: one too old (or from the future of this clock) says
        the perception is not to be trusted."""
        known = sorted(self._estimates.items())
        stale = [f"obstacle {i}" for i, e in known if not abs(t_s - e.t_meas_s) <= self.estimate_max_age_s]
        estimates = [e.to_estimate() for _, e in known]
        if len(estimates) <= self.slots:
            return Selection(estimates, stale, 0)
        points = points_W()
        nearest = sorted(range(len(estimates)),
                         key=lambda k: (clearance_m(estimates[k], points, t_s, self.lookahead_s), estimates[k].obstacle_id))
        chosen = sorted(nearest[: self.slots])
        return Selection([estimates[k] for k in chosen], stale, len(estimates) - self.slots)

    def clock_message(self, obstacle: str, t_s: float) -> str:
        """Why an estimate is not trusted, naming the two clocks, for the first time an obstacle goes stale."""
        i = int(obstacle.split()[-1])
        e = self._estimates.get(i)
        if e is None:
            return f"{obstacle}: no estimate"
        return (f"braking: {obstacle} was measured at {e.t_meas_s:.3f} s on the stack clock and the joint state is "
                f"at {t_s:.3f} s, {t_s - e.t_meas_s:+.3f} s apart, beyond estimate_max_age_s = {self.estimate_max_age_s} s. "
                "Either the perception stopped, or the sensor's clock (mapped by its clock_offset_s) and the plant's "
                "clock (the host's Unix time through the UR gateway, the simulated time in a simulation) disagree.")
