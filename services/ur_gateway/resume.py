"""May motion resume on a new link? Every condition of a first start checked again, and how far the arm may have
drifted on its own while the link was down."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fasm.ur_gateway.robot import RobotState

POSE_TOLERANCE_RAD = 0.05  # the arm must stand within this of the expected pose (start pose, or where the link left it)


def drift_allowance_rad(qd_rad_s, robot_watchdog_s: float, deceleration_rad_s2: float) -> np.ndarray:
    """How far each joint may have moved on its own after the link went down while it moved at `qd_rad_s`: it
    coasts until the robot-side watchdog fires (`robot_watchdog_s` after the last input), then brakes at no less
    than `deceleration_rad_s2` [rad]."""
    qd = np.abs(np.asarray(qd_rad_s, dtype=float))
    return qd * robot_watchdog_s + qd ** 2 / (2.0 * deceleration_rad_s2)


@dataclass(frozen=True)
class ResumeCheck:
    """The verdict on resuming motion after the link came back: `reason` None when every check passed."""

    reason: str | None  # no_state, state_stale, disconnected, safety_mode, robot_mode, runtime_state, pose_moved,
    #                     controller_gone
    message: str

    @property
    def ok(self) -> bool:
        return self.reason is None


def resume_check(state: RobotState | None, *, state_fresh: bool, expected_q_rad, tolerance_rad,
                 require_playing: bool = True, controller_alive: bool = True) -> ResumeCheck:
    """May motion resume after a (re)connection? Every condition of a first start, checked again on a new link:
    the robot's clock advancing, safety mode normal, robot mode running, the control program playing (not in a dry
    run), the arm within `tolerance_rad` (per joint, or one value) of `expected_q_rad` (where the link left it, or
    the start pose), and the controller alive."""
    if state is None:
        return ResumeCheck("no_state", "no robot state on the new link yet")
    if not state.connected:
        return ResumeCheck("disconnected", "the new link is down again")
    if not state_fresh:
        return ResumeCheck("state_stale", f"the robot's clock does not advance (stuck at {state.timestamp_s:.3f} s)")
    reason = state.motion_refusal()
    if reason == "runtime_state" and not require_playing:
        reason = None
    if reason is not None:
        return ResumeCheck(reason, f"robot not ready for motion ({state.describe()})")
    if expected_q_rad is not None:
        err = np.abs(np.asarray(state.q_rad, dtype=float) - np.asarray(expected_q_rad, dtype=float))
        tol = np.broadcast_to(np.asarray(tolerance_rad, dtype=float), err.shape)
        bad = np.flatnonzero(~(err <= tol))
        if bad.size:
            j = int(bad[np.argmax(err[bad] - tol[bad])])
            return ResumeCheck("pose_moved", f"the arm is at q={np.round(state.q_rad, 4).tolist()} rad, expected "
                               f"q={np.round(np.asarray(expected_q_rad, dtype=float), 4).tolist()} rad (joint {j} "
                               f"differs by {err[j]:.3f} rad > {tol[j]:.3f} rad): was it moved while the link was "
                               "down? Check the cell, move it back or restart the gateway")
    if not controller_alive:
        return ResumeCheck("controller_gone", "the controller's liveliness token is gone")
    return ResumeCheck(None, "robot state fresh, safety mode normal, robot mode running"
                       + (", program running" if require_playing else "") + ", pose as expected, controller alive")
