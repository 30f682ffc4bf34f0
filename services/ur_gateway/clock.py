"""The robot's clock on the host's: the offset that turns a sample's robot time into the stack's time."""

from __future__ import annotations


class HostClockMap:
    """The robot's clock (``getTimestamp()``: seconds since its controller started) mapped onto the host clock.

    ``t_host = t_robot + offset_s``, the offset fixed at the first sample of every link (a new `link_epoch`) and
    when the robot's clock goes back (a restarted controller): ``offset_s = host time of that sample's arrival -
    t_robot``. It then stays fixed for the link's life, so the published times advance exactly as the robot's
    (freshness is judged on the robot's own timestamp, never on the mapped one). The mapped time never goes back:
    a new offset that would put a sample at or before the last one published is raised to just after it.
    """

    MIN_STEP_S = 1e-6

    def __init__(self) -> None:
        self.offset_s: float | None = None
        self.link_epoch: object = None
        self.estimates = 0  # how often the offset was (re)estimated
        self.last_robot_s: float | None = None
        self.last_host_s: float | None = None

    def map(self, t_robot_s: float, t_host_arrival_s: float, link_epoch: object = 0) -> float:
        """The host time [s] of a robot sample taken at `t_robot_s`, which arrived at host time `t_host_arrival_s`."""
        restarted = self.last_robot_s is not None and t_robot_s < self.last_robot_s
        if self.offset_s is None or link_epoch != self.link_epoch or restarted:
            offset = t_host_arrival_s - t_robot_s
            if self.last_host_s is not None and t_robot_s + offset <= self.last_host_s:
                offset = self.last_host_s + self.MIN_STEP_S - t_robot_s
            self.offset_s = offset
            self.link_epoch = link_epoch
            self.estimates += 1
        self.last_robot_s = t_robot_s
        t = t_robot_s + self.offset_s
        self.last_host_s = t
        return t
