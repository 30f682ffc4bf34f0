"""The command policy's state machine: every event in every state the UR gateway reaches, against a table written
out by hand (not derived from the transition table), and what each state refuses, is named and reports; the speed
refusal and the start pose check."""

from __future__ import annotations

import numpy as np
import pytest

from fasm.command_policy import (
    MOVING, POSE_TOLERANCE_RAD, Event, Hold, cause, check_start_pose, first, refusal, speed_refusal, transition,
)
from fasm.errors import FasmError
from fasm.holds import HoldCause
from fasm.ur_gateway.command_path import INITIAL
from fasm.ur_gateway.command_path import state_name as name

# one letter per hold, in their order: E run ended, D link down, S state stale, F not ready (a fault), R link
# recheck, G controller gone, N not started, C no command; "-" nothing holds the arm; "!" the arm is stopped
LETTERS = dict(zip("EDSFRGNC", Hold))
EVENTS = (Event.RUN_STARTED, Event.SHUTDOWN, Event.LINK_LOST, Event.LINK_UP, Event.NEW_LINK, Event.CHECKS_PASSED,
          Event.STATE_STALE, Event.STATE_FRESH, Event.FAULT, Event.READY, Event.CONTROLLER_GONE,
          Event.CONTROLLER_BACK, Event.COMMAND_SENT, Event.COMMAND_STALE)
TABLE = """
state  start  shut    lost  up    newlink  passed stale   fresh fault   ready gone    back  sent  cmdstale
-      -      EC!     D     -     RC!      -      SC!     -     FC!     -     GC!     -     -     C!
C      C      EC!     DC    C     RC!      C      SC!     C     FC!     C     GC!     C     -     C
D      D      EDC!    D     -     DRC!     D      DSC!    D     DFC!    D     DGC!    D     D     DC!
DC     DC     EDC!    DC    C     DRC!     DC     DSC!    DC    DFC!    DC    DGC!    DC    DC    DC
SC     SC     ESC!    DSC   SC    SRC!     SC     SC!     C     SFC!    SC    SGC!    SC    SC    SC
FC     FC     EFC!    DFC   FC    FRC!     FC     SFC!    FC    FC!     C     FGC!    FC    FC    FC
RC     RC     ERC!    DRC   RC    RC!      C      SRC!    RC    FRC!    RC    RGC!    RC    RC    RC
GC     GC     EGC!    DGC   GC    RGC!     GC     SGC!    GC    FGC!    GC    GC!     C     GC    GC
NC     C      ENC!    DNC   NC    RNC!     NC     SNC!    NC    FNC!    NC    GNC!    NC    NC    NC
EC     EC     EC!     EDC   EC    ERC!     EC     ESC!    EC    EFC!    EC    EGC!    EC    EC    EC
DSNC   DSC    EDSNC!  DSNC  SNC   DSRNC!   DSNC   DSNC!   DNC   DSFNC!  DSNC  DSGNC!  DSNC  DSNC  DSNC
"""


def _state(letters: str) -> Hold:
    return MOVING if letters == "-" else Hold(sum(LETTERS[x].value for x in letters))


def _rows():
    lines = [ln.split() for ln in TABLE.strip().splitlines()]
    assert len(lines[0]) == len(EVENTS) + 1
    for row in lines[1:]:
        for event, cell in zip(EVENTS, row[1:], strict=True):
            yield pytest.param(_state(row[0]), event, _state(cell.rstrip("!")), cell.endswith("!"),
                               id=f"{row[0]}-{event.name}")


@pytest.mark.parametrize("state, event, after, stops", list(_rows()))
def test_every_event_in_every_state(state, event, after, stops):
    assert transition(state, event) == (after, stops)


def test_the_table_covers_the_initial_state_and_every_event():
    assert INITIAL == _state("DSNC") and set(EVENTS) == set(Event)


@pytest.mark.parametrize("state", [Hold(v) for v in range(2 ** len(Hold))], ids=str)
def test_only_a_command_frees_the_arm_and_only_when_nothing_else_holds_it(state):
    for event in Event:
        after, stops = transition(state, event)
        if event is Event.COMMAND_SENT:
            assert (after == MOVING) == (state in (MOVING, Hold.NO_COMMAND)) and not stops
        if stops:  # a stop leaves the arm held until the next command
            assert after & Hold.NO_COMMAND
        if state & Hold.NO_COMMAND and not after & Hold.NO_COMMAND:  # only a command sent clears "no command"
            assert event is Event.COMMAND_SENT


@pytest.mark.parametrize("letters, refused, named, reported", [
    ("EC", "shutdown", "stopping", HoldCause.RUN_ENDED),
    ("DSNC", "not_started", "link down", HoldCause.LINK_DOWN),
    ("SC", "state_stale", "robot state stale", HoldCause.STATE_STALE),
    ("FC", None, "robot not ready (safety_mode)", HoldCause.SAFETY_STOP),
    ("RC", "link_recheck", "new link: checking the robot (pose_moved)", HoldCause.LINK_RECHECK),
    ("GC", "controller_gone", "controller gone", HoldCause.CONTROLLER_GONE),
    ("NC", "not_started", "waiting for the controller", HoldCause.NOT_STARTED),
    ("C", None, "holding", HoldCause.NO_COMMAND),
    ("-", None, "commanding", None),
    ("GNC", "not_started", "controller gone", HoldCause.CONTROLLER_GONE),  # refusals and names differ in order
    ("SGC", "state_stale", "robot state stale", HoldCause.STATE_STALE),
])
def test_what_each_state_refuses_is_named_and_reports(letters, refused, named, reported):
    state = _state(letters)
    assert refusal(state) == refused
    assert name(state, True, fault="safety_mode", resume="pose_moved") == named
    assert cause(state, True, fault="safety_mode") is reported


def test_a_dry_run_is_named_so_and_nothing_holds_it_but_the_robot_and_the_run():
    assert name(Hold.NO_COMMAND, moves_arm=False) == "dry run" and cause(Hold.NO_COMMAND, False) is None
    assert name(_state("SC"), moves_arm=False) == "robot state stale"
    assert cause(_state("FC"), False, fault="runtime_state") is HoldCause.PROGRAM_STOPPED
    assert [first(s) for s in (MOVING, INITIAL)] == [None, Hold.LINK_DOWN]


@pytest.mark.parametrize("u, reason, message", [
    ([0.1] * 6, None, None),
    ([0.1] * 5, "shape", "command [0.1, 0.1, 0.1, 0.1, 0.1] is not 6 finite joint velocities [rad/s]"),
    ("fast", "shape", "command 'fast' is not 6 finite joint velocities [rad/s]"),
    ([0.1] * 5 + [float("inf")], "non_finite", "command [0.1, 0.1, 0.1, 0.1, 0.1, inf] is not 6 finite joint"),
    ([0, 0, -0.61, 0, 0, 0], "too_fast", "command [0.0, 0.0, -0.61, 0.0, 0.0, 0.0] rad/s: joint 2 at 0.6100 rad/s "
     "is above the cap 0.6 rad/s"),
])
def test_the_speed_refusal_names_the_reason_and_the_joint(u, reason, message):
    refused = speed_refusal(u, 0.6, 6, "the cap")
    assert (refused is None) == (reason is None)
    if refused is not None:
        assert refused.reason == reason and refused.message.startswith(message)


def test_check_start_pose_says_where_the_arm_stands_and_refuses_another_pose():
    q_start = np.array([0.1, -1.5, 1.5, -1.5, -1.5, 0.0])
    at = q_start + 0.01
    assert check_start_pose(q_start, at, dry_run=False) == (
        "the arm stands at the scenario's start pose (largest difference 0.0100 rad)")
    off = q_start + np.array([0, 0, 0.2, 0, 0, 0])
    with pytest.raises(FasmError, match=r"joint 2 differs by 0.200 rad > 0.050 rad\): move the arm to the start pose"):
        check_start_pose(q_start, off, dry_run=False)
    assert check_start_pose(q_start, off, dry_run=True).endswith("(dry run: nothing moves, going on)")
    assert POSE_TOLERANCE_RAD == 0.05
