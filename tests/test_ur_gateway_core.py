"""The UR gateway's core values and checks: command filter, watchdog, resume checks, the host clock."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fasm.errors import ConfigError
from fasm.ur_gateway.command_path import HostClockMap
from fasm.ur_gateway.robot import SafeCommandFilter
from fasm.ur_gateway.startup import drift_allowance_rad, resume_check
from fasm.command_policy import Watchdog
from link_fakes import hard_timeout, state  # noqa: F401  (hard_timeout: an autouse fixture)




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
