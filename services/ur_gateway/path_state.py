"""The command path's state: the set of what holds the arm (:class:`Hold`, an enum of flags), changed only by
:func:`transition` on an :class:`Event`; what it refuses, how it is named and which hold cause it reports follow from
it. The empty set is the one state in which the controller's commands move the arm."""

from __future__ import annotations

from enum import Enum, Flag, auto
from typing import NamedTuple

from fasm.holds import HoldCause


class Hold(Flag):
    """What holds the arm, the first the most important (the one the status names)."""

    RUN_ENDED = auto()
    LINK_DOWN = auto()
    STATE_STALE = auto()
    NOT_READY = auto()  # the robot not in normal / running / playing (a fault)
    LINK_RECHECK = auto()  # a new link: the robot is checked again before motion resumes
    CONTROLLER_GONE = auto()
    NOT_STARTED = auto()
    NO_COMMAND = auto()  # no command went out since the last stop


MOVING = Hold(0)
INITIAL = Hold.NOT_STARTED | Hold.LINK_DOWN | Hold.STATE_STALE | Hold.NO_COMMAND


class Event(Enum):
    """What the command path observes or is told; each changes its state by one entry of EFFECTS."""

    RUN_STARTED = auto()
    SHUTDOWN = auto()
    LINK_LOST = auto()
    LINK_UP = auto()
    NEW_LINK = auto()
    CHECKS_PASSED = auto()
    STATE_STALE = auto()
    STATE_FRESH = auto()
    FAULT = auto()
    READY = auto()
    CONTROLLER_GONE = auto()
    CONTROLLER_BACK = auto()
    COMMAND_SENT = auto()
    COMMAND_STALE = auto()


class Effect(NamedTuple):
    """What an event does: the holds it adds and clears, and whether it stops the arm (`stops`: "always", or
    "moving": only when no hold kept it at rest)."""

    adds: Hold
    clears: Hold
    stops: str | None


EFFECTS: dict[Event, Effect] = {
    Event.RUN_STARTED: Effect(Hold(0), Hold.NOT_STARTED, None),
    Event.SHUTDOWN: Effect(Hold.RUN_ENDED | Hold.NO_COMMAND, Hold(0), "always"),
    Event.LINK_LOST: Effect(Hold.LINK_DOWN, Hold(0), None),  # nothing crosses it: the new link's first input stops
    Event.LINK_UP: Effect(Hold(0), Hold.LINK_DOWN, None),
    Event.NEW_LINK: Effect(Hold.LINK_RECHECK | Hold.NO_COMMAND, Hold(0), "always"),
    Event.CHECKS_PASSED: Effect(Hold(0), Hold.LINK_RECHECK, None),
    Event.STATE_STALE: Effect(Hold.STATE_STALE | Hold.NO_COMMAND, Hold(0), "always"),
    Event.STATE_FRESH: Effect(Hold(0), Hold.STATE_STALE, None),
    Event.FAULT: Effect(Hold.NOT_READY | Hold.NO_COMMAND, Hold(0), "always"),
    Event.READY: Effect(Hold(0), Hold.NOT_READY, None),
    Event.CONTROLLER_GONE: Effect(Hold.CONTROLLER_GONE | Hold.NO_COMMAND, Hold(0), "always"),
    Event.CONTROLLER_BACK: Effect(Hold(0), Hold.CONTROLLER_GONE, None),
    Event.COMMAND_SENT: Effect(Hold(0), Hold.NO_COMMAND, None),  # only when nothing else holds the arm
    Event.COMMAND_STALE: Effect(Hold.NO_COMMAND, Hold(0), "moving"),
}


def transition(state: Hold, event: Event) -> tuple[Hold, bool]:
    """The state after `event`, and whether the arm must be stopped now. A command moves the arm only from a state
    in which nothing but the lack of a command holds it."""
    if event is Event.COMMAND_SENT and state & ~Hold.NO_COMMAND:
        return state, False
    effect = EFFECTS[event]
    stop = effect.stops == "always" or (effect.stops == "moving" and not state & Hold.NO_COMMAND)
    return (state | effect.adds) & ~effect.clears, stop


def first(state: Hold) -> Hold | None:
    """The most important hold of `state` (None when nothing holds the arm)."""
    return next((h for h in Hold if h & state), None)


# the refusal of a command (a reason key) by the first of these holds; the others are the command filter's to refuse
REFUSALS = ((Hold.RUN_ENDED, "shutdown"), (Hold.NOT_STARTED, "not_started"), (Hold.CONTROLLER_GONE, "controller_gone"),
            (Hold.STATE_STALE, "state_stale"), (Hold.LINK_RECHECK, "link_recheck"))


def refusal(state: Hold) -> str | None:
    """Why no command may reach the filter in `state`, or None."""
    return next((reason for hold, reason in REFUSALS if hold & state), None)


NAMES = {Hold.RUN_ENDED: "stopping", Hold.LINK_DOWN: "link down", Hold.STATE_STALE: "robot state stale",
         Hold.NOT_READY: "robot not ready ({fault})", Hold.LINK_RECHECK: "new link: checking the robot ({resume})",
         Hold.CONTROLLER_GONE: "controller gone", Hold.NOT_STARTED: "waiting for the controller",
         Hold.NO_COMMAND: "holding"}
CAUSES = {Hold.RUN_ENDED: HoldCause.RUN_ENDED, Hold.LINK_DOWN: HoldCause.LINK_DOWN,
          Hold.STATE_STALE: HoldCause.STATE_STALE, Hold.LINK_RECHECK: HoldCause.LINK_RECHECK,
          Hold.CONTROLLER_GONE: HoldCause.CONTROLLER_GONE, Hold.NOT_STARTED: HoldCause.NOT_STARTED,
          Hold.NO_COMMAND: HoldCause.NO_COMMAND}
# the robot's motion refusal (RobotState.motion_refusal) as the cause of a NOT_READY hold
FAULT_CAUSES = {"disconnected": HoldCause.LINK_DOWN, "safety_mode": HoldCause.SAFETY_STOP,
                "robot_mode": HoldCause.ROBOT_MODE, "runtime_state": HoldCause.PROGRAM_STOPPED}


def name(state: Hold, moves_arm: bool, fault: str | None = None, resume: str | None = None) -> str:
    """The state in words, for the status; a link that never moves the arm (a dry run) is "dry run" when only the
    lack of a command (or nothing) holds it."""
    h = first(state)
    if not moves_arm and h in (None, Hold.NO_COMMAND):
        return "dry run"
    return "commanding" if h is None else NAMES[h].format(fault=fault, resume=resume)


def cause(state: Hold, moves_arm: bool, fault: str | None = None) -> HoldCause | None:
    """The hold cause the status reports (None when the controller's commands move the arm, or are logged)."""
    h = first(state)
    if h is None or (h is Hold.NO_COMMAND and not moves_arm):
        return None
    if h is Hold.NOT_READY:
        return FAULT_CAUSES.get(fault or "", HoldCause.ROBOT_MODE)
    return CAUSES[h]
