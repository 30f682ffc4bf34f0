"""The gateway's link process over a fake robot link (no ur_rtde): its behaviour is chosen by LinkOptions.host.

"ok": connects and streams; "crash": streams 20 samples, then dies of SIGSEGV (what ur_rtde does now and then);
"hang": streams 20 samples, then goes silent for ever; "fail": its connect fails; "connect_hang": its connect never
returns; "rearm_hang": its re-arm never returns; "lost": streams 20 samples,
then reports its link lost; "stopped": streams with the control script stopped (runtime state 1). The robot's
clock reads 1000 s and more (the monotonic clock modulo 100 s on top).
"""

from __future__ import annotations

import os
import signal
import time
from collections import Counter, deque

import numpy as np
import pytest

from fasm.ur_gateway.link import DryRunLink
from fasm.ur_gateway.link_process import child_main
from fasm.ur_gateway.robot import RobotState
from fasm.ur_gateway.link import LinkEvent


class FakeRobotLink:
    """A RobotLink without a robot, served by the real link process code (fasm.ur_gateway.link_process.child_main)."""

    def __init__(self, options, on_event) -> None:
        self.mode = options.host
        self.counters: Counter[str] = Counter()
        self.events: deque[LinkEvent] = deque()
        self.t0 = time.monotonic()
        self.t_robot0 = 1000.0 + (self.t0 % 100.0)
        self.samples = 0

    def connect(self) -> bool:
        if self.mode == "connect_hang":
            time.sleep(3600)
        if self.mode == "fail":
            self.events.append(LinkEvent(time.monotonic(), "connect_failed", "robot does not answer (fake)"))
            return False
        return True

    def read_timestamp(self) -> float:
        return self.t_robot0 + 0.002 * int((time.monotonic() - self.t0) / 0.002)

    def read_state(self) -> RobotState:
        self.samples += 1
        if self.samples == 20 and self.mode == "crash":
            os.kill(os.getpid(), signal.SIGSEGV)
        if self.samples == 20 and self.mode == "hang":
            time.sleep(3600)
        runtime_state = 1 if self.mode == "stopped" else 2  # "stopped": the robot ended the control script
        return RobotState(self.read_timestamp(), np.full(6, 0.1), np.zeros(6), 1, 7, runtime_state)

    def is_connected(self) -> bool:
        return not (self.mode == "lost" and self.samples >= 20)

    def lost_interfaces(self) -> str:
        return "fake link lost"

    def speed_j(self, qd_rad_s, acceleration_rad_s2) -> bool:
        self.counters["fake_speed_j"] += 1
        return True

    def stop(self, deceleration_rad_s2=None) -> bool:
        self.counters["stop"] += 1  # as RtdeLink and DryRunLink count it
        return True

    def kick_watchdog(self) -> bool:
        return True

    def rearm(self) -> bool:
        self.counters["fake_rearm"] += 1
        if self.mode == "rearm_hang":  # ur_rtde's reuploadScript on a link that stopped answering
            time.sleep(3600)
        return True

    def close(self, timeout_s=3.0) -> bool:
        self.counters["fake_closed"] = 1
        return True


def _make_fake(options, on_event):
    link = FakeRobotLink(options, on_event)
    return DryRunLink(link) if options.dry_run else link


def fake_child(sock, options) -> None:
    child_main(sock, options, make=_make_fake)


@pytest.fixture(autouse=True)
def hard_timeout():
    """Every test of a module that imports this fixture fails after 10 s instead of hanging the suite."""
    def on_alarm(signum, frame):
        raise TimeoutError("test exceeded its hard timeout of 10 s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(10)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


def state(**kw) -> RobotState:
    """A robot state at rest, in remote control with the program playing; `kw` overrides any field."""
    base = dict(timestamp_s=10.0, q_rad=np.zeros(6), qd_rad_s=np.zeros(6), safety_mode=1, robot_mode=7,
                runtime_state=2)
    base.update(kw)
    return RobotState(**base)
