"""The UR gateway's core: command filter, watchdog, resume checks, the host clock, RtdeLink over fake ur_rtde objects,
the supervised link process over a fake child, base frames."""

from __future__ import annotations

import math
import os
import signal
import threading
import time

import numpy as np
import pytest

from fasm.errors import ConfigError
from fasm.ur_gateway.gateway import (
    HARD_SPEED_LIMIT_RAD_S,
    HostClockMap,
    RobotState,
    RtdeLink,
    SafeCommandFilter,
    T_base_link_base,
    Watchdog,
    base_link_from_ur_base,
    drift_allowance_rad,
    resume_check,
    rotation_matrix_from_rotvec,
    rotvec_from_rotation_matrix,
    ur_base_from_base_link,
)
from fasm.ur_gateway.link_process import LinkOptions, SupervisedLink
from link_fakes import fake_child


@pytest.fixture(autouse=True)
def hard_timeout():
    def on_alarm(signum, frame):
        raise TimeoutError("test exceeded its hard timeout of 10 s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(10)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


def state(**kw) -> RobotState:
    base = dict(timestamp_s=10.0, q_rad=np.zeros(6), qd_rad_s=np.zeros(6), safety_mode=1, robot_mode=7,
                runtime_state=2)
    base.update(kw)
    return RobotState(**base)


# ----------------------------------------------------------------------------------------------- the filter
def test_filter_passes_commands_within_limits_unchanged():
    f = SafeCommandFilter(max_speed_rad_s=1.0)
    qd = np.array([0.5, -0.2, 0.0, 1.0, -1.0, 0.3])
    out = f.filter(qd, state())
    assert out is not None and np.array_equal(out, qd)
    assert f.counts()["passed"] == 1 and f.counts()["limited"] == 0


def test_filter_scales_fast_commands_keeping_their_direction():
    f = SafeCommandFilter(max_speed_rad_s=[1.0, 1.0, 1.0, 2.0, 2.0, 2.0])
    out = f.filter([3.0, 0.0, -1.5, 2.0, 0.0, 0.0], state())
    assert out == pytest.approx([1.0, 0.0, -0.5, 2.0 / 3.0, 0.0, 0.0])
    assert np.all(np.abs(out) <= f.limits_rad_s + 1e-12) and f.limited == 1


def test_filter_clip_mode_clips_each_joint():
    f = SafeCommandFilter(max_speed_rad_s=1.0, mode="clip")
    assert f.filter([3.0, 0.5, -2.0, 0, 0, 0], state()) == pytest.approx([1.0, 0.5, -1.0, 0, 0, 0])


@pytest.mark.parametrize("bad, reason", [
    ([math.nan, 0, 0, 0, 0, 0], "non_finite"),
    ([0, 0, math.inf, 0, 0, 0], "non_finite"),
    ([0, 0, 0, 0, 0], "shape"),
    ([[0] * 6], "shape"),
    (np.zeros((2, 3)), "shape"),
    ("fast please", "shape"),
    ([None] * 6, "non_finite"),
    (object(), "shape"),
])
def test_filter_refuses_malformed_commands_and_counts_why(bad, reason):
    f = SafeCommandFilter()
    assert f.filter(bad, state()) is None
    assert f.last_reason == reason and f.rejected[reason] == 1 and f.passed == 0
    assert f.last_message  # a message naming the value and what was expected


@pytest.mark.parametrize("kw, reason", [
    (dict(safety_mode=3), "safety_mode"),
    (dict(safety_mode=2), "safety_mode"),  # reduced mode: refused too, only normal (1) moves
    (dict(safety_mode=7), "safety_mode"),
    (dict(robot_mode=5), "robot_mode"),
    (dict(runtime_state=1), "runtime_state"),
    (dict(runtime_state=4), "runtime_state"),
    (dict(connected=False), "disconnected"),
])
def test_filter_refuses_motion_unless_normal_running_playing(kw, reason):
    f = SafeCommandFilter()
    assert f.filter([0.1] * 6, state(**kw)) is None
    assert f.last_reason == reason and f.counts()[reason] == 1
    assert f.filter([0.1] * 6, state()) is not None and f.last_reason is None


def test_filter_refuses_without_state_and_dry_run_needs_no_program():
    f = SafeCommandFilter()
    assert f.filter([0.1] * 6, None) is None and f.last_reason == "no_state"
    dry = SafeCommandFilter(require_playing=False)
    assert dry.filter([0.1] * 6, state(runtime_state=1)) is not None
    assert dry.filter([0.1] * 6, state(runtime_state=1, safety_mode=3)) is None


@pytest.mark.parametrize("limits", [0.0, -1.0, math.nan, [1.0] * 5, 4.0, "x"])
def test_filter_rejects_bad_limits(limits):
    with pytest.raises((ConfigError, ValueError)):
        SafeCommandFilter(max_speed_rad_s=limits)


# ----------------------------------------------------------------------------------------------- the watchdog
def test_watchdog_needs_fresh_commands_and_an_advancing_robot_clock():
    now = [0.0]
    wd = Watchdog(command_timeout_s=0.1, state_timeout_s=0.05, clock=lambda: now[0])
    assert wd.check().reasons == ("no_command", "no_state")
    wd.feed_command()
    wd.feed_state(100.0)
    assert wd.check().ok
    now[0] = 0.04
    assert wd.feed_state(100.002)  # advanced
    assert wd.check().ok
    now[0] = 0.08
    assert not wd.feed_state(100.002)  # the same timestamp again: the robot's clock is stuck
    assert wd.check().ok  # only 0.04 s since it last advanced
    now[0] = 0.095
    v = wd.check()
    assert v.reasons == ("state_stale",) and v.state_age_s == pytest.approx(0.055)
    assert "not advancing" in v.describe()
    now[0] = 0.2
    v = wd.check()
    assert set(v.reasons) == {"command_stale", "state_stale"} and wd.trips == 1
    wd.feed_command()
    wd.feed_state(100.004)
    assert wd.check().ok
    now[0] = 0.31
    assert wd.check().reasons == ("command_stale", "state_stale") and wd.trips == 2


def test_watchdog_treats_a_restarted_controller_as_fresh_and_ignores_nan():
    now = [0.0]
    wd = Watchdog(command_timeout_s=1.0, state_timeout_s=0.05, clock=lambda: now[0])
    wd.feed_command()
    wd.feed_state(500.0)
    now[0] = 0.04
    assert wd.feed_state(3.0)  # the controller rebooted: its clock restarts
    assert not wd.feed_state(math.nan)
    now[0] = 0.08
    assert wd.check().ok


@pytest.mark.parametrize("kw", [dict(command_timeout_s=0.0), dict(state_timeout_s=-1.0),
                                dict(state_timeout_s=math.inf)])
def test_watchdog_rejects_bad_timeouts(kw):
    with pytest.raises(ConfigError):
        Watchdog(**kw)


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


def make_link(fakes: Fakes, **kw) -> RtdeLink:
    kw.setdefault("probe", None)
    kw.setdefault("hang_guard_s", None)
    return RtdeLink("robot.invalid", receive_factory=fakes.receive, control_factory=fakes.control, **kw)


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
    assert link.event_kinds() == ["connected"]
    s = link.read_state()
    assert s.safety_mode == 1 and s.q_rad.shape == (6,) and link.state_fresh()
    assert link.kick_watchdog() and fakes.controls[0].kicks == 1


def test_dry_run_streams_state_and_logs_commands_without_speedj():
    fakes = Fakes()
    link = make_link(fakes, dry_run=True)
    assert link.connect()
    assert fakes.controls == []  # no control interface at all: speedJ cannot be called
    assert link.read_state() is not None
    assert link.speed_j([0.2, 0, 0, 0, 0, 0], 1.0) and link.stop() and link.speed_stop()
    assert [cmd for _, cmd, _ in link.dry_run_log] == [(0.2, 0, 0, 0, 0, 0), (0.0,) * 6, (0.0,) * 6]
    assert link.counters["dry_run_commands"] == 1 and "dry run" in link.events[0].message


def test_a_silent_robot_is_reported_and_ur_rtde_is_not_called():
    fakes = Fakes()
    link = make_link(fakes, probe=lambda host, timeout, control: "RTDE robot.invalid:30004: TimeoutError")
    assert link.connect() is False and link.connect() is False
    assert fakes.receives == [] and fakes.controls == []
    assert link.event_kinds() == ["connect_failed"]  # reported once, counted twice
    assert link.counters["connect_failed"] == 2 and "not called" in link.events[0].message
    assert link.read_state() is None and link.speed_j([0.0] * 6) is False


def test_a_hanging_constructor_times_out_and_is_reported():
    release = threading.Event()
    fakes = Fakes()

    def slow_receive(*args):
        release.wait(5.0)  # a constructor stuck on a socket (with the GIL released)
        return fakes.receive(*args)

    link = RtdeLink("robot.invalid", receive_factory=slow_receive, control_factory=fakes.control, probe=None,
                    hang_guard_s=None)
    t = time.monotonic()
    assert link.connect(timeout_s=0.2) is False
    assert time.monotonic() - t < 1.0
    assert link.event_kinds() == ["connect_timeout"]
    assert link.connect(timeout_s=0.2) is False and "still running" in link.events[-1].message
    release.set()
    deadline = time.monotonic() + 2.0
    while link.receive is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert link.connect(timeout_s=1.0)  # the late build is used, then control is built


def test_a_lost_link_is_reported_and_reconnected():
    fakes = Fakes()
    link = make_link(fakes, watchdog_min_frequency_hz=10.0)
    assert link.connect()
    r, c = fakes.receives[0], fakes.controls[0]
    r.connected = c.connected = False
    assert link.speed_j([0.1] * 6) is False and c.speedj_calls == []  # no speedJ into a dead link
    link.supervise_once()
    assert link.event_kinds() == ["connected", "lost", "reconnected"]
    assert "receive and control" in link.events[1].message
    assert r.reconnects == 1 and c.reconnects == 1 and c.watchdog_calls == [10.0, 10.0]
    assert len(fakes.receives) == 1 and len(fakes.controls) == 1  # reused, not rebuilt
    assert link.speed_j([0.1] * 6) and len(c.speedj_calls) == 1


def test_a_control_interface_that_cannot_reconnect_is_replaced_and_kept():
    fakes = Fakes()
    link = make_link(fakes)
    assert link.connect()
    old = fakes.controls[0]
    old.connected = False
    old.reconnect_error = RuntimeError("Failed to execute: stop")
    link.supervise_once()
    assert len(fakes.controls) == 2 and link.control is fakes.controls[1]
    assert old.disconnects == 1 and old in link._graveyard  # its destructor would hold the GIL for 0.5 s
    assert "reconnected" in link.event_kinds()


def test_speed_stop_on_a_stale_link_only_sends_speedj_zero():
    now = [0.0]
    fakes = Fakes()
    link = make_link(fakes, clock=lambda: now[0], state_timeout_s=0.05)
    assert link.connect()
    r, c = fakes.receives[0], fakes.controls[0]
    link.read_state()
    r.advance = False  # frozen controller: ur_rtde still says connected
    now[0] = 1.0
    assert link.speed_stop(timeout_s=0.5) is False
    assert c.speedstop_calls == [] and c.speedj_calls == [([0.0] * 6, 10.0)]
    assert link.event_kinds()[-1] == "speed_stop_skipped"
    r.advance = True
    now[0] = 1.01
    assert link.speed_stop(timeout_s=0.5) and c.speedstop_calls == [10.0]


def test_supervisor_reports_a_stuck_clock_and_rearms_a_stopped_program():
    now = [0.0]
    fakes = Fakes()
    link = make_link(fakes, clock=lambda: now[0], watchdog_min_frequency_hz=10.0)
    assert link.connect()
    r, c = fakes.receives[0], fakes.controls[0]
    link.supervise_once()
    r.advance = False
    now[0] = 0.5
    link.supervise_once()
    link.supervise_once()
    assert link.event_kinds() == ["connected", "stale"]
    r.advance = True
    # a protective stop ended the control script: nothing is re-uploaded while the robot is not normal
    r.safety_mode, r.runtime_state, c.running = 3, 1, False
    now[0] = 3.0
    link.supervise_once()
    assert link.event_kinds() == ["connected", "stale", "fresh"] and c.uploads == 0
    r.safety_mode = 1  # the operator unlocked the protective stop
    link.supervise_once()
    assert c.uploads == 1 and link.event_kinds()[-1] == "rearmed" and c.watchdog_calls == [10.0, 10.0]


def test_close_stops_the_arm_and_disconnects():
    fakes = Fakes()
    link = make_link(fakes)
    assert link.connect()
    link.read_state()
    link.close()
    r, c = fakes.receives[0], fakes.controls[0]
    assert c.speedstop_calls == [10.0] and r.disconnects == 1 and c.disconnects == 1
    assert link.event_kinds()[-1] == "closed"


def test_supervisor_thread_reconnects_in_the_background():
    fakes = Fakes()
    link = make_link(fakes)
    link.start(period_s=0.01)
    try:
        deadline = time.monotonic() + 2.0
        while "connected" not in link.event_kinds() and time.monotonic() < deadline:
            time.sleep(0.01)
        fakes.receives[0].connected = False
        while "reconnected" not in link.event_kinds() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert link.event_kinds()[:3] == ["connected", "lost", "reconnected"]
    finally:
        link.close()


@pytest.mark.parametrize("kw", [dict(watchdog_min_frequency_hz=0.0), dict(stop_deceleration_rad_s2=-1.0)])
def test_rtdelink_rejects_bad_settings(kw):
    with pytest.raises(ConfigError):
        RtdeLink("robot.invalid", **kw)


# ----------------------------------------------------------------------------------------------- frames
def test_T_base_link_base_is_a_half_turn_about_z():
    T = T_base_link_base()
    assert T == pytest.approx(np.array([[-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
    p, r = base_link_from_ur_base([0.4, -0.1, 0.3], [0.0, 0.0, 0.0])
    assert p == pytest.approx([-0.4, 0.1, 0.3])
    assert rotation_matrix_from_rotvec(r) == pytest.approx(T[:3, :3])  # base axes seen from base_link


def test_frame_conversion_round_trips_and_matches_the_matrices(rng):
    T = T_base_link_base()
    for _ in range(200):
        p = rng.uniform(-1, 1, 3)
        axis = rng.normal(size=3)
        r = axis / np.linalg.norm(axis) * rng.uniform(0, math.pi)
        p2, r2 = base_link_from_ur_base(p, r)
        pose_base = np.eye(4)
        pose_base[:3, :3], pose_base[:3, 3] = rotation_matrix_from_rotvec(r), p
        expected = T @ pose_base
        assert p2 == pytest.approx(expected[:3, 3])
        assert rotation_matrix_from_rotvec(r2) == pytest.approx(expected[:3, :3], abs=1e-9)
        p3, r3 = ur_base_from_base_link(p2, r2)
        assert p3 == pytest.approx(p)
        assert rotation_matrix_from_rotvec(r3) == pytest.approx(rotation_matrix_from_rotvec(r), abs=1e-9)


@pytest.mark.parametrize("rotvec", [[0, 0, 0], [1e-9, 0, 0], [math.pi, 0, 0], [0, 0, -math.pi],
                                    [math.pi / math.sqrt(2), math.pi / math.sqrt(2), 0], [0, 0, math.pi - 1e-7]])
def test_rotvec_conversions_are_stable_at_zero_and_pi(rotvec):
    R = rotation_matrix_from_rotvec(rotvec)
    assert rotation_matrix_from_rotvec(rotvec_from_rotation_matrix(R)) == pytest.approx(R, abs=1e-9)
    assert np.linalg.norm(rotvec_from_rotation_matrix(R)) <= math.pi + 1e-12


@pytest.mark.parametrize("p, r", [([0, 0], [0, 0, 0]), ([0, 0, math.nan], [0, 0, 0]), ([0, 0, 0], [0, 1])])
def test_frame_conversion_rejects_bad_input(p, r):
    with pytest.raises(ValueError):
        base_link_from_ur_base(p, r)


# ----------------------------------------------------------------------------------------------- resuming


def test_drift_allowance_is_coasting_until_the_watchdog_then_braking():
    a = drift_allowance_rad([0.6, -0.3, 0.0, 0, 0, 0], 0.06, 1.5)
    assert a == pytest.approx([0.6 * 0.06 + 0.36 / 3.0, 0.3 * 0.06 + 0.09 / 3.0, 0, 0, 0, 0])


@pytest.mark.parametrize("kw, fresh, reason", [
    (dict(connected=False), True, "disconnected"),
    ({}, False, "state_stale"),
    (dict(safety_mode=3), True, "safety_mode"),
    (dict(robot_mode=5), True, "robot_mode"),
    (dict(runtime_state=1), True, "runtime_state"),
    (dict(q_rad=np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0])), True, "pose_moved"),
])
def test_resume_check_refuses_until_every_condition_holds(kw, fresh, reason):
    v = resume_check(state(**kw), state_fresh=fresh, expected_q_rad=np.zeros(6), tolerance_rad=0.1)
    assert not v.ok and v.reason == reason and v.message


def test_resume_check_passes_and_names_what_it_checked():
    v = resume_check(state(q_rad=np.full(6, 0.09)), state_fresh=True, expected_q_rad=np.zeros(6), tolerance_rad=0.1)
    assert v.ok and "program running" in v.message and "pose as expected" in v.message
    assert resume_check(None, state_fresh=True, expected_q_rad=None, tolerance_rad=0.1).reason == "no_state"
    # without a pose to compare (the first link without a start pose) only the robot's own checks apply
    assert resume_check(state(q_rad=np.full(6, 3.0)), state_fresh=True, expected_q_rad=None, tolerance_rad=None).ok


def test_resume_check_pose_tolerance_is_per_joint_and_the_message_names_the_joint():
    tol = np.array([0.05, 0.05, 0.05, 0.05, 0.05, 0.3])
    assert resume_check(state(q_rad=np.array([0, 0, 0, 0, 0, 0.25])), state_fresh=True, expected_q_rad=np.zeros(6),
                        tolerance_rad=tol).ok
    v = resume_check(state(q_rad=np.array([0, 0, 0, 0.06, 0, 0.25])), state_fresh=True, expected_q_rad=np.zeros(6),
                     tolerance_rad=tol)
    assert v.reason == "pose_moved" and "joint 3 differs by 0.060 rad > 0.050 rad" in v.message
    nan = resume_check(state(q_rad=np.array([np.nan, 0, 0, 0, 0, 0])), state_fresh=True,
                       expected_q_rad=np.zeros(6), tolerance_rad=0.05)
    assert nan.reason == "pose_moved"  # a pose that cannot be compared is not "within tolerance"


def test_resume_check_dry_run_needs_no_program_and_the_controller_must_be_alive():
    s = state(runtime_state=1)
    assert resume_check(s, state_fresh=True, expected_q_rad=None, tolerance_rad=None, require_playing=False).ok
    v = resume_check(state(), state_fresh=True, expected_q_rad=None, tolerance_rad=None, controller_alive=False)
    assert v.reason == "controller_gone"


# ----------------------------------------------------------------------------------------------- the clock
def test_host_clock_map_fixes_the_offset_at_the_first_sample_of_a_link():
    m = HostClockMap()
    host0 = 1.7e9
    assert m.map(554.0, host0, link_epoch=1) == host0
    # later samples follow the robot's clock exactly, whatever their (jittery) arrival times
    assert m.map(554.002, host0 + 0.009, 1) == pytest.approx(host0 + 0.002, abs=1e-6)
    assert m.map(554.004, host0 + 0.0031, 1) == pytest.approx(host0 + 0.004, abs=1e-6)
    assert m.offset_s == host0 - 554.0 and m.estimates == 1


def test_host_clock_map_reestimates_on_a_new_link_and_never_goes_back():
    m = HostClockMap()
    m.map(100.0, 2000.0, 1)
    t1 = m.map(100.5, 2000.6, 1)
    assert t1 == pytest.approx(2000.5)
    # the link drops for 2 s; the new link's first sample arrives 0.004 s after the robot took it
    t2 = m.map(102.5, 2002.504, 2)
    assert m.estimates == 2 and t2 == pytest.approx(2002.504) and m.offset_s == pytest.approx(1900.004)
    # a new link whose estimate would put a sample before the last one published: just after it instead
    t3 = m.map(102.6, 2002.0, 3)
    assert t3 > t2 and t3 == pytest.approx(t2 + HostClockMap.MIN_STEP_S) and m.estimates == 3
    # a restarted controller (its clock goes back) on the same link: re-estimated too, still increasing
    t4 = m.map(0.5, 2003.7, 3)
    assert m.estimates == 4 and t4 == pytest.approx(2003.7) and t4 > t3


# ----------------------------------------------------------------------------------------------- the link process


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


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
        assert link.connect(timeout_s=8.0)
        first = link.child_pid
        assert link.epoch == 1 and link.event_kinds() == ["connected"]
        link.start(period_s=0.01)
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


def test_a_link_process_that_cannot_connect_is_retried_with_backoff_and_reported_once():
    link = SupervisedLink(LinkOptions("fail"), backoff_s=0.1, max_backoff_s=0.4, child_target=fake_child)
    try:
        assert not link.connect(timeout_s=8.0)
        assert link.event_kinds() == ["connect_failed"] and "fake" in link.events[0].message
        link.start(period_s=0.01)
        t0 = time.monotonic()
        _wait(lambda: link.counters["children_started"] >= 5, 8.0, "four retries")
        # backoff 0.1, 0.2, 0.4, 0.4 s: the fifth child no sooner than 1.1 s after the first failure
        assert time.monotonic() - t0 >= 1.0
        assert link.event_kinds() == ["connect_failed"]  # the same failure is not repeated
        assert not link.speed_j([0.1] * 6, 1.0) and link.counters["speed_j_no_link"] == 1
        assert not link.is_connected() and link.read_state() is None
    finally:
        link.close(1.0)


def test_the_link_process_returns_the_speedj_latency_and_bad_commands_never_reach_it():
    link = SupervisedLink(LinkOptions("ok"), child_target=fake_child)
    try:
        assert link.connect(timeout_s=8.0)
        for _ in range(20):
            assert link.speed_j([0.1, 0, 0, 0, 0, 0], 1.4, t_arrival=time.perf_counter())
            time.sleep(0.002)
        _wait(lambda: len(link.latencies_s) == 20, 2.0, "20 latencies")
        assert all(0 < x < 1.0 for x in link.latencies_s)
        assert not link.speed_j([math.nan] * 6, 1.4) and not link.speed_j([4.0] * 6, 1.4)
        assert not link.speed_j([0.1] * 5, 1.4) and link.counters["speed_j_refused"] == 3
        assert link.speed_stop(1.0)
    finally:
        link.close(1.0)
    assert "closed" in link.event_kinds() and link.counters["fake_closed"] == 1


def test_a_dry_run_link_sends_nothing_to_its_process():
    link = SupervisedLink(LinkOptions("ok", dry_run=True), child_target=fake_child)
    try:
        assert link.connect(timeout_s=8.0)
        assert link.speed_j([0.1] * 6, 1.4) and link.stop() and link.kick_watchdog()
        assert link.counters["dry_run_commands"] == 1 and len(link.dry_run_log) == 2 and link.control is None
        assert not link.latencies_s
    finally:
        link.close(1.0)
