"""The link process's messages: one frozen dataclass each, one codec (:func:`encode` / :func:`decode`) over a
``SOCK_SEQPACKET`` socket pair (whole messages: a non-blocking send goes out entire or not at all)."""

from __future__ import annotations

import pickle
from dataclasses import dataclass

import numpy as np

from fasm.errors import WireError
from fasm.ur_gateway.link import LinkEvent
from fasm.ur_gateway.robot import RobotState

MAX_MESSAGE = 65536


# ----------------------------------------------------------------------------------------------- gateway -> child
@dataclass(frozen=True)
class SpeedJ:
    """speedJ; `t_arrival` (``perf_counter()`` at the command's arrival) asks for the latency to its return."""

    qd_rad_s: tuple[float, ...]
    acceleration_rad_s2: float
    t_arrival: float | None = None


@dataclass(frozen=True)
class Stop:
    """speedJ(0) at `deceleration_rad_s2` (None: the link's stop deceleration)."""

    deceleration_rad_s2: float | None = None


@dataclass(frozen=True)
class Kick:
    """Feed the robot-side watchdog (skipped when another input went out within the kick gap)."""


@dataclass(frozen=True)
class Rearm:
    """Re-upload the control script if the robot ended it, and re-arm the robot-side watchdog."""


@dataclass(frozen=True)
class Close:
    """Stop the arm (speedStop, waiting for it to stand still), disconnect, send a last Report and Closed, exit."""

    timeout_s: float


# ----------------------------------------------------------------------------------------------- child -> gateway
@dataclass(frozen=True)
class Up:
    """The link is up."""


@dataclass(frozen=True)
class Ended:
    """The link did not come up (`kind` connect_failed) or is down (lost; child_hung: a re-arm hung in ur_rtde):
    the process exits."""

    kind: str
    message: str


@dataclass(frozen=True)
class Sample:
    """A robot state read at host clock (``time.time()``) `host_s`, in plain floats (a fifth of the encoding time of
    arrays): every new one, and every HOUSEKEEPING_S (the heartbeat)."""

    timestamp_s: float
    q_rad: tuple[float, ...]
    qd_rad_s: tuple[float, ...]
    modes: tuple[int, int, int]  # safety mode, robot mode, runtime state
    speed_scaling: float
    connected: bool
    host_s: float

    @classmethod
    def of(cls, s: RobotState, host_s: float) -> Sample:
        return cls(s.timestamp_s, tuple(s.q_rad.tolist()), tuple(s.qd_rad_s.tolist()),
                   (s.safety_mode, s.robot_mode, s.runtime_state), s.speed_scaling, s.connected, host_s)

    def state(self) -> RobotState:
        return RobotState(self.timestamp_s, np.array(self.q_rad), np.array(self.qd_rad_s), *self.modes,
                          self.speed_scaling, self.connected)


@dataclass(frozen=True)
class Report:
    """The link's counters and the latencies [s] (command arrival -> speedJ return) since the last report."""

    counters: dict[str, int]
    latencies_s: tuple[float, ...] = ()


@dataclass(frozen=True)
class Closed:
    """The answer to Close: did the arm stand still before the link closed?"""

    stopped: bool


TO_CHILD = (SpeedJ, Stop, Kick, Rearm, Close)
TO_GATEWAY = (Up, Ended, Sample, Report, LinkEvent, Closed)  # a LinkEvent: the child's


def encode(msg: object) -> bytes:
    """One message as one packet."""
    if not isinstance(msg, TO_CHILD + TO_GATEWAY):
        raise WireError(f"{msg!r} is no link message: expected one of "
                        f"{', '.join(t.__name__ for t in TO_CHILD + TO_GATEWAY)}")
    return pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)


def decode(data: bytes, expected: tuple[type, ...]) -> object:
    """The message of one packet, one of the `expected` types (WireError otherwise)."""
    try:
        msg = pickle.loads(data)
    except Exception as e:  # noqa: BLE001 - any undecodable packet
        raise WireError(f"undecodable link message ({type(e).__name__}: {e})") from e
    if not isinstance(msg, expected):
        raise WireError(f"link message {msg!r}: expected one of {', '.join(t.__name__ for t in expected)}")
    return msg
