"""The UR gateway's link to the robot without a robot: RtdeLink and DryRunLink over fake ur_rtde objects, the
supervised link process (its real child code) over a fake robot link."""

from __future__ import annotations

import math
import os
import threading
import time

import numpy as np
import pytest

from fasm.errors import ConfigError
from fasm.ur_gateway.robot import SafeCommandFilter
from fasm.ur_gateway.robot import HARD_SPEED_LIMIT_RAD_S
from fasm.ur_gateway.link import DryRunLink, LinkOptions
from fasm.ur_gateway.link_process import COUNTERS_PERIOD_S, SupervisedLink
from fasm.ur_gateway.rtde_link import RtdeLink
from link_fakes import fake_child
from link_fakes import hard_timeout, state  # noqa: F401  (hard_timeout: an autouse fixture)



# ----------------------------------------------------------------------------------------------- fake ur_rtde
class FakeReceive:
    def __init__(self, *args):
        self.args = args
        self.connected = True
        self.t = 100.0
        self.advance = True
        self.q = [0.0] * 6
        self.safety_mode, self.robot_mode, self.runtime_state = 1, 7, 2
        self.reconnects = 0
        self.disconnects = 0

    def getTimestamp(self):
        if self.advance:
            self.t += 0.002
        return self.t

    def getActualQ(self):
        return list(self.q)

    def getActualQd(self):
        return [0.0] * 6

    def getSafetyMode(self):
        return self.safety_mode

    def getRobotMode(self):
        return self.robot_mode

    def getRuntimeState(self):
        return self.runtime_state

    def getSpeedScaling(self):
        return 1.0

    def getSpeedScalingCombined(self):
        return 1.0

    def isConnected(self):
        return self.connected

    def reconnect(self):
        self.reconnects += 1
        self.connected = True
        return True

    def disconnect(self):
        self.disconnects += 1
        self.connected = False


class FakeControl:
    def __init__(self, *args):
        self.args = args
        self.connected = True
        self.running = True
        self.speedj_calls: list[tuple[list[float], float]] = []
        self.speedstop_calls: list[float] = []
        self.watchdog_calls: list[float] = []
        self.kicks = 0
        self.uploads = 0
        self.reconnects = 0
        self.disconnects = 0
        self.reconnect_error: Exception | None = None

    def speedJ(self, qd, acceleration, time_s):
        assert all(math.isfinite(v) for v in qd), "a non-finite command reached speedJ"
        self.speedj_calls.append((list(qd), acceleration))
        return True

    def speedStop(self, a):
        self.speedstop_calls.append(a)
        return True

    def setWatchdog(self, f):
        self.watchdog_calls.append(f)
        return True

    def kickWatchdog(self):
        self.kicks += 1
        return True

    def isProgramRunning(self):
        return self.running

    def reuploadScript(self):
        self.uploads += 1
        self.running = True
        return True

    def isConnected(self):
        return self.connected

    def reconnect(self):
        self.reconnects += 1
        if self.reconnect_error is not None:
            raise self.reconnect_error
        self.connected = True
        return True

    def disconnect(self):
        self.disconnects += 1
        self.connected = False


class Fakes:
    def __init__(self):
        self.receives: list[FakeReceive] = []
        self.controls: list[FakeControl] = []

    def receive(self, *args):
        self.receives.append(FakeReceive(*args))
        return self.receives[-1]

    def control(self, *args):
        self.controls.append(FakeControl(*args))
        return self.controls[-1]


def make_link(fakes: Fakes, control: bool = True, **options) -> RtdeLink:
    return RtdeLink(LinkOptions("robot.invalid", **options), control=control, receive_factory=fakes.receive,
                    control_factory=fakes.control, probe=None)


# ----------------------------------------------------------------------------------------------- RtdeLink
def test_nan_and_out_of_limit_commands_never_reach_speedj():
    fakes = Fakes()
    link = make_link(fakes)
    assert link.connect()
    control = fakes.controls[0]
    f = SafeCommandFilter(max_speed_rad_s=1.0)
    commands = [[math.nan, 0, 0, 0, 0, 0], [0, -math.inf, 0, 0, 0, 0], [0.1] * 5, [10.0, 0, 0, 0, 0, -5.0],
                [0.5, 0, 0, 0, 0, 0], [1e308, 1e308, 0, 0, 0, 0]]
    for cmd in commands:
        out = f.filter(cmd, link.read_state())
        if out is not None:
            assert link.speed_j(out, 1.4)
    sent = [qd for qd, _ in control.speedj_calls]
    assert sent == [pytest.approx([1.0, 0, 0, 0, 0, -0.5]), [0.5, 0, 0, 0, 0, 0],
                    pytest.approx([1.0, 1.0, 0, 0, 0, 0])]
    assert f.rejected["non_finite"] == 2 and f.rejected["shape"] == 1 and f.limited == 2
    # RtdeLink checks again, whatever reaches it directly
    for bad in ([math.nan] * 6, [0.1] * 7, [HARD_SPEED_LIMIT_RAD_S + 0.1] + [0.0] * 5, "x"):
        assert link.speed_j(bad, 1.4) is False
    assert link.speed_j([0.1] * 6, math.nan) is False and link.speed_j([0.1] * 6, 0.0) is False
    assert len(control.speedj_calls) == 3 and link.counters["speed_j_refused"] == 6


def test_connect_builds_receive_then_control_and_arms_the_robot_watchdog():
    fakes = Fakes()
    link = make_link(fakes, watchdog_min_frequency_hz=25.0)
    assert link.connect()
    assert fakes.receives[0].args[0] == "robot.invalid" and "actual_q" in fakes.receives[0].args[2]
    assert fakes.controls[0].watchdog_calls == [25.0]
    assert link.events.kinds() == ["connected"]
    s = link.read_state()
    assert s.safety_mode == 1 and s.q_rad.shape == (6,)
    assert link.kick_watchdog() and fakes.controls[0].kicks == 1


def test_dry_run_streams_state_and_logs_commands_without_speedj():
    fakes = Fakes()
    link = DryRunLink(make_link(fakes, control=False))
    assert link.connect()
    assert fakes.controls == []  # no control interface at all: speedJ cannot be called
    assert link.read_state() is not None
    assert link.speed_j([0.2, 0, 0, 0, 0, 0], 1.0) and link.stop() and link.close()
    assert link.kick_watchdog() and link.rearm()
    assert [cmd for _, cmd, _ in link.log] == [(0.2, 0, 0, 0, 0, 0), (0.0,) * 6, (0.0,) * 6]
    assert not link.speed_j([math.nan] * 6, 1.0) and link.counters["speed_j_refused"] == 1
    assert link.counters["dry_run_commands"] == 1 and "receive interface only" in link.events[0].message


def test_a_silent_robot_is_reported_and_ur_rtde_is_not_called():
    fakes = Fakes()
    link = RtdeLink(LinkOptions("robot.invalid"), receive_factory=fakes.receive, control_factory=fakes.control,
                    probe=lambda host, timeout, control: "RTDE robot.invalid:30004: TimeoutError")
    assert link.connect() is False
    assert fakes.receives == [] and fakes.controls == []
    assert link.events.kinds() == ["connect_failed"] and link.counters["connect_failed"] == 1
    assert "not called" in link.events[0].message
    assert link.read_state() is None and link.speed_j([0.0] * 6, 1.4) is False


def test_a_failing_constructor_is_reported():
    def refusing_receive(*args):
        raise RuntimeError("One of the RTDE input registers is already in use!")

    link = RtdeLink(LinkOptions("robot.invalid"), receive_factory=refusing_receive, control_factory=Fakes().control,
                    probe=None)
    assert link.connect() is False
    assert link.events.kinds() == ["connect_failed"] and "already in use" in link.events[0].message
    assert link.read_state() is None and link.speed_j([0.0] * 6, 1.4) is False


def test_a_lost_link_gets_no_speedj_and_says_which_interfaces_dropped():
    fakes = Fakes()
    link = make_link(fakes)
    assert link.connect()
    r, c = fakes.receives[0], fakes.controls[0]
    r.connected = False
    assert not link.is_connected() and link.speed_j([0.1] * 6, 1.4) is False and c.speedj_calls == []
    assert link.lost_interfaces() == "receive interface disconnected"
    c.connected = False
    assert link.lost_interfaces() == "receive and control interface disconnected"
    assert link.counters["speed_j_no_link"] == 1 and r.reconnects == 0 and c.reconnects == 0  # never reconnected


def test_speed_stop_on_a_stale_link_only_sends_speedj_zero():
    fakes = Fakes()
    link = make_link(fakes, state_timeout_s=0.05)
    assert link.connect()
    r, c = fakes.receives[0], fakes.controls[0]
    r.advance = False  # frozen controller: ur_rtde still says connected
    assert link.speed_stop(timeout_s=0.5) is False
    assert c.speedstop_calls == [] and c.speedj_calls == [([0.0] * 6, 10.0)]
    assert link.events.kinds()[-1] == "speed_stop_skipped"
    r.advance = True
    assert link.speed_stop(timeout_s=0.5) and c.speedstop_calls == [10.0]


def test_rearm_reuploads_only_a_stopped_script_and_arms_the_robot_watchdog_again():
    fakes = Fakes()
    link = make_link(fakes, watchdog_min_frequency_hz=10.0)
    assert link.connect()
    c = fakes.controls[0]
    assert link.rearm() and c.uploads == 0  # the script runs: nothing to do
    c.running = False  # a protective stop (or the robot-side watchdog) ended it
    assert link.rearm() and c.uploads == 1 and c.watchdog_calls == [10.0, 10.0]
    assert link.events.kinds()[-1] == "rearmed" and link.counters["rearmed"] == 1


def test_close_stops_the_arm_and_disconnects():
    fakes = Fakes()
    link = make_link(fakes)
    assert link.connect()
    link.read_state()
    assert link.close()
    r, c = fakes.receives[0], fakes.controls[0]
    assert c.speedstop_calls == [10.0] and r.disconnects == 1 and c.disconnects == 1
    assert link.events.kinds()[-1] == "closed"


@pytest.mark.parametrize("kw", [dict(watchdog_min_frequency_hz=0.0), dict(stop_deceleration_rad_s2=-1.0)])
def test_link_options_reject_bad_settings(kw):
    with pytest.raises(ConfigError):
        LinkOptions("robot.invalid", **kw)



# ----------------------------------------------------------------------------------------------- the link process


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _started(link: SupervisedLink) -> int:
    """`link` supervised, its first child up; that child's pid (as its "connected" event names it: the child may be
    gone already)."""
    link.start(period_s=0.01)
    _wait(lambda: link.epoch >= 1, 8.0, "the first link process up")
    return int(next(e for e in link.events if e.kind == "connected").message.rsplit("pid ", 1)[1])


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True



@pytest.mark.parametrize("mode, kind, words", [
    ("crash", "child_crashed", "signal 11 (SIGSEGV)"),
    ("hang", "child_hung", "sent nothing for"),
    ("lost", "lost", "fake link lost"),
])
def test_a_link_process_that_crashes_hangs_or_loses_its_link_is_replaced(mode, kind, words):
    link = SupervisedLink(LinkOptions(mode), heartbeat_timeout_s=0.3, child_target=fake_child)
    try:
        first = _started(link)
        _wait(lambda: link.epoch >= 3, 8.0, "two replacements")
        c = link.counters
        assert c["lost"] >= 2 and c["reconnected"] >= 2 and c["children_started"] >= 3
        if kind != "lost":
            assert c[kind] >= 2
        lost = [e.message for e in link.events if e.kind == "lost"]
        assert words in lost[0] and "a new link process follows" in lost[0]
        assert not _pid_alive(first)  # the hung one too: killed by its pid, and reaped
        _wait(lambda: link.read_state() is not None and link.is_connected(), 2.0, "state from the new child")
        assert link.last_state_epoch == link.epoch and link.read_state().q_rad == pytest.approx([0.1] * 6)
    finally:
        link.close(1.0)
    assert link.child_pid is None


def test_a_link_process_whose_connect_hangs_is_killed_and_reported():
    """ur_rtde's constructor hung (holding the GIL, so nothing in the child can time it out): the supervisor kills
    the child that did not come up in time."""
    link = SupervisedLink(LinkOptions("connect_hang", connect_timeout_s=0.3), child_target=fake_child)
    t = time.monotonic()
    try:
        link.start(period_s=0.01)
        _wait(lambda: link.counters["connect_timeout"] >= 1, 8.0, "the hung child killed")
        assert 2.3 <= time.monotonic() - t < 6.0  # connect_timeout_s + 2 s, and the forkserver's first start
        assert link.events.kinds() == ["connect_timeout"] and "(killed)" in link.events[0].message
        assert link.epoch == 0
        _wait(lambda: link.counters["children_started"] >= 2, 2.0, "a new child")
        assert link.close(1.0) is False  # no link up: nothing stood the arm still
    finally:
        link.close(1.0)


def test_a_link_process_that_cannot_connect_is_retried_with_backoff_and_reported_once():
    link = SupervisedLink(LinkOptions("fail"), backoff_s=0.1, max_backoff_s=0.4, child_target=fake_child)
    try:
        link.start(period_s=0.01)
        _wait(lambda: link.events, 8.0, "the first failure")
        t0 = time.monotonic()
        assert link.events.kinds() == ["connect_failed"] and "fake" in link.events[0].message
        _wait(lambda: link.counters["children_started"] >= 5, 8.0, "four retries")
        # backoff 0.1, 0.2, 0.4, 0.4 s: the fifth child no sooner than 1.1 s after the first failure
        assert time.monotonic() - t0 >= 1.0
        assert link.events.kinds() == ["connect_failed"]  # the same failure is not repeated
        assert not link.speed_j([0.1] * 6, 1.0) and link.counters["speed_j_no_link"] == 1
        assert not link.is_connected() and link.read_state() is None
    finally:
        link.close(1.0)


def test_the_link_process_returns_the_speedj_latency_and_bad_commands_never_reach_it():
    link = SupervisedLink(LinkOptions("ok"), child_target=fake_child)
    try:
        _started(link)
        for _ in range(20):
            assert link.speed_j([0.1, 0, 0, 0, 0, 0], 1.4, t_arrival=time.perf_counter())
            time.sleep(0.002)
        _wait(lambda: len(link.latencies_s) == 20, 2.0, "20 latencies")
        assert all(0 < x < 1.0 for x in link.latencies_s)
        assert not link.speed_j([math.nan] * 6, 1.4) and not link.speed_j([4.0] * 6, 1.4)
        assert not link.speed_j([0.1] * 5, 1.4) and link.counters["speed_j_refused"] == 3
        assert link.stop() and link.stop()
        _wait(lambda: link.counters["stop"] >= 2, 2.0, "the stops taken")
        time.sleep(3 * COUNTERS_PERIOD_S)  # the child's counters come in its reports
        assert link.counters["stop"] == 2  # counted once each, where the link takes them
        assert link.close(1.0)  # speedStop in the link process: the arm stood still
    finally:
        link.close(1.0)
    assert "closed" in link.events.kinds() and link.counters["fake_closed"] == 1


def test_a_dry_run_link_process_logs_commands_and_never_hands_them_to_the_robot_link():
    link = SupervisedLink(LinkOptions("ok", dry_run=True), child_target=fake_child)
    try:
        _started(link)
        for _ in range(5):
            assert link.speed_j([0.1] * 6, 1.4, t_arrival=time.perf_counter())
        assert link.stop() and link.kick_watchdog()
        _wait(lambda: link.counters["dry_run_commands"] == 5, 2.0, "5 commands logged")
    finally:
        link.close(1.0)
    assert link.counters["fake_speed_j"] == 0 and link.counters["dry_run_commands"] == 5
    assert len(link.latencies_s) == 5  # measured to the dry run's log, as to a speedJ's return


def test_a_rearm_that_hangs_in_ur_rtde_ends_its_link_process():
    """A re-arm that never returns holds the control interface's lock: the link process ends when asked again,
    and a new one follows."""
    link = SupervisedLink(LinkOptions("rearm_hang", script_start_timeout_s=0.2), child_target=fake_child)
    try:
        first = _started(link)
        assert link.rearm()
        time.sleep(1.4)  # past script_start_timeout_s + 1 s
        assert link.rearm()
        _wait(lambda: link.counters["child_hung"] >= 1 and link.epoch >= 2, 5.0, "a new link process")
        lost = [e.message for e in link.events if e.kind == "lost"]
        assert "the re-arm did not return within 1.2 s" in lost[0] and not _pid_alive(first)
    finally:
        link.close(1.0)


def test_a_rearm_reaches_the_link_process_only_while_a_link_is_up():
    link = SupervisedLink(LinkOptions("stopped"), child_target=fake_child)
    assert not link.rearm() and link.counters["rearm_no_link"] == 1
    try:
        _started(link)
        assert link.rearm()
        _wait(lambda: link.counters["fake_rearm"] == 1, 2.0, "the re-arm in the link process")
    finally:
        link.close(1.0)


# ----------------------------------------------------------------------------------------------- supervision
def test_the_supervisor_keeps_running_after_a_failing_round_and_stops_at_close():
    link = SupervisedLink(LinkOptions("ok"), child_target=fake_child)
    rounds = []

    def round_fn():
        rounds.append(time.monotonic())
        if len(rounds) == 2:
            raise RuntimeError("a bad round")

    link.supervise_once = round_fn
    link.start(0.005)
    link.start(0.005)  # a second start leaves the running thread alone
    _wait(lambda: len(rounds) >= 5, 2.0, "five supervisor rounds")
    link.close(1.0)
    n = len(rounds)
    time.sleep(0.05)
    assert len(rounds) == n
    assert [t.name for t in threading.enumerate()].count("ur-link-supervisor-ok") == 0


def test_the_event_log_keeps_logs_and_passes_on_events_and_survives_a_failing_listener():
    from fasm.ur_gateway.link import EventLog

    seen = []
    log = EventLog(clock=lambda: 7.0, on_event=seen.append, maxlen=2)
    log.emit("connected", "up")
    log.on_event = lambda ev: 1 / 0
    log.emit("lost", "gone")
    log.emit("reconnected", "back")
    assert [e.kind for e in seen] == ["connected"] and seen[0].at_s == 7.0
    assert log.kinds() == ["lost", "reconnected"]  # the last maxlen kept


def test_speedj_arguments_are_six_finite_velocities_within_the_hard_limit_and_a_sane_acceleration():
    from collections import Counter

    from fasm.ur_gateway.robot import speedj_arguments

    refused = Counter()
    assert speedj_arguments(np.full(6, 0.5), 1.4, refused) == (0.5,) * 6
    assert speedj_arguments([HARD_SPEED_LIMIT_RAD_S] * 6, 40.0, refused) == (HARD_SPEED_LIMIT_RAD_S,) * 6
    for qd, acc in (([0.1] * 5, 1.4), ([math.nan] + [0.0] * 5, 1.4), ([HARD_SPEED_LIMIT_RAD_S + 0.01] + [0.0] * 5, 1.4),
                    ([0.0] * 6, 0.0), ([0.0] * 6, 40.1), ([0.0] * 6, math.inf), ("abcdef", 1.4), (None, 1.4)):
        assert speedj_arguments(qd, acc, refused) is None, (qd, acc)
    assert refused == {"speed_j_refused": 8}
