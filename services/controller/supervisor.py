"""The controller service's supervision without Zenoh: which inputs a step may trust, when to brake, what to publish.

The latest sample of each input wins. The controller plans at its own rate, `rate_hz` (default 1 / ts_s, the
paper's one MPC step per prediction step; at most the plant's 500 Hz): in realtime on the wall clock, each period
taking the newest joint state (`next_period` keeps the grid and counts the periods a late loop skipped); in lockstep
on plant time, one step per state. The plant applies the newest command every cycle of its own rate.

A joint state is stale when it is old, not when the loop was late: its age at planning is the time since the plant
took it, `now - t_s - lag_floor`, against the smallest arrival lag (`arrival - t_s`) seen on this plant's clock, so a
loop that wakes late with a fresh state in hand steps on it. A state older than `state_max_age_s` (realtime only),
or an obstacle estimate older than the controller's `estimate_max_age_s` of plant time, gives a braking command, counted in the
diagnostics; so does an observer whose liveliness token went away (its obstacles are unknown). Newer states that
replaced one before any step read it are counted (`states_superseded`), by design at a rate below the plant's. A
plant whose time goes back has restarted: the task starts over and the old run's estimates are forgotten.

The reference is the latest `ReferencePose`; before one arrives, the task's pose at the plant time since the first
state, or with no task (a cell alone) the end effector's pose at the first joint state: the arm holds the pose it
has (taken again when the plant restarts).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from fasm.errors import InputError
from fasm.controller.mpc import FasmController, Reference, braking_command
from fasm.controller.obstacle_slots import ObstacleBook
from fasm.messages import ControllerDiagnostics, JointState, JointVelocityCommand, ObstacleEstimateMessage, ReferencePose
from fasm.robot import RobotModel
from fasm.rotations import normalized
from fasm.scenario import Task
from fasm.statistics import median_p99_max

LOCKSTEP_WAIT_S = 0.2  # lockstep: how long the loop waits for a state before it publishes its status again


@dataclasses.dataclass(frozen=True)
class ControllerNodeSettings:
    """How the controller service supervises its inputs."""

    rate_hz: float | None = None  # planning steps per second; None: 1 / ts_s of the controller (the paper's 25 Hz)
    state_max_age_s: float = 0.05  # realtime: the age of the newest joint state at planning beyond which it brakes
    realtime: bool = True  # False: lockstep, one step per joint state and no stale-state braking


@dataclasses.dataclass
class Tick:
    """What one pass of the node's loop publishes: a command (a step's or a brake's), lines to log, the status.

    `diagnostics` is a step's, its `latency_ms` filled in by `ControllerSupervisor.answered` once the command is
    out; `status` is None for a state the rate skips (no status then). `library_time_ms` is the step's time inside
    the solver library (not on the wire: the evaluation loop records it)."""

    command: JointVelocityCommand | None = None
    diagnostics: ControllerDiagnostics | None = None
    library_time_ms: float = 0.0
    status: str | None = None
    t_s: float = 0.0
    log: list[str] = dataclasses.field(default_factory=list)


class ControllerSupervisor:
    """The controller's inputs and the policy of its loop; the node only subscribes, waits and publishes.

    The input methods (`joint_state`, `estimate`, `track_ended`, `measured`, `reference`, `observer`) may be called
    from the transport's threads while one loop calls `wait_for_state`, `tick` and `answered`: they share a lock,
    and the QP step runs outside it. `clock` is the monotonic clock [s] of the latency measurements."""

    def __init__(self, controller: FasmController, robot: RobotModel, settings: ControllerNodeSettings,
                 task: Task | None = None, expected_obstacles: int = 0,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        config = controller.config
        self.controller, self.config, self.robot, self.settings, self.task = controller, config, robot, settings, task
        self.expected_obstacles = expected_obstacles  # wait_for_obstacles waits for at least these (a scenario's)
        self.period_s = 1.0 / settings.rate_hz if settings.rate_hz else config.ts_s
        self._clock = clock
        self._lock = threading.Lock()
        self._new_state = threading.Event()
        self._book = ObstacleBook(config.max_obstacles, config.estimate_max_age_s,
                                  lookahead_s=max(config.horizon * config.ts_s, config.obstacle_lookahead_s))
        self._state: JointState | None = None
        self._read_seq = -1  # the joint state the loop read last
        self._arrival: dict[int, float] = {}  # state seq -> clock() at its arrival
        self._lag_floor = np.inf  # the smallest arrival - t_s seen on this plant's clock [s]
        self._reference: ReferencePose | None = None
        self._measured: set[int] = set()  # every obstacle the perception has reported: wait_for_obstacles waits for them
        self._observer_seen = False
        self.observer_lost = False  # its liveliness token went away: obstacles are unknown until it is back
        self._seq = 0
        self._t_first: float | None = None  # the plant time of the task's start
        self._t_last_step = -np.inf
        self._held: Reference | None = None  # with no task: the pose at the first joint state
        self._reported_stale: set[str] = set()
        self.counts: dict[str, Any] = {"steps": 0, "braking": 0, "stale_state": 0, "stale_estimate": 0, "plant_restarts": 0,
                       "tracks_dropped": 0, "unconsidered_obstacles_max": 0, "observer_lost": 0,
                       "states_superseded": 0, "periods_overrun": 0, "periods_without_state": 0}
        # State arrival to command put [ms] over the last steps, for the report at the end (bounded: runs are long)
        self._latencies_ms: deque[float] = deque(maxlen=200_000)

    # --- inputs ------------------------------------------------------------------------------------------------

    def joint_state(self, msg: JointState) -> None:
        """Take the newest joint state (it replaces any a step has not read: counted when a step reads it)."""
        now = self._clock()
        with self._lock:
            if self._state is not None and msg.t_s < self._state.t_s:
                self._lag_floor = np.inf  # a restarted plant: its clock is a new one
            self._lag_floor = min(self._lag_floor, now - msg.t_s)
            self._arrival[msg.seq] = now
            self._state = msg
        self._new_state.set()

    def state_age_s(self, state: JointState, now: float | None = None) -> float:
        """How long ago the plant took this state [s]: now - t_s beyond the smallest arrival lag seen (the
        transport's floor), 0 for the freshest state the link has delivered."""
        now = self._clock() if now is None else now
        return max(0.0, now - state.t_s - self._lag_floor)

    def next_period(self, due: float, now: float) -> float:
        """The next planning time after the period due at `due` (clock [s]); a loop that is late by whole periods
        skips them (counted: `periods_overrun`) rather than stepping them in a burst."""
        nxt = due + self.period_s
        if now >= nxt:
            skipped = int((now - due) // self.period_s)
            self.counts["periods_overrun"] += skipped
            nxt = due + (skipped + 1) * self.period_s
        return nxt

    def reference(self, msg: ReferencePose) -> None:
        """A reference pose: it replaces the task's (or the held) pose from the next step on."""
        self._reference = msg

    def estimate(self, msg: ObstacleEstimateMessage) -> str | None:
        """Keep the estimate as its obstacle's latest; the reason when it is refused."""
        with self._lock:
            return self._book.store(msg)

    def track_ended(self, obstacle_id: int) -> bool:
        """The observer ended this obstacle's track: forget it; whether it was known (then counted)."""
        with self._lock:
            forgotten = self._book.forget(obstacle_id)
            if forgotten:
                self._measured.discard(obstacle_id)
        if forgotten:
            self.counts["tracks_dropped"] += 1
        return forgotten

    def measured(self, obstacle_id: int) -> None:
        """The perception reported this obstacle: wait_for_obstacles waits for its estimate too."""
        with self._lock:
            self._measured.add(obstacle_id)

    def observer(self, alive: bool) -> str | None:
        """The observer's liveliness token came (alive) or went; the message to log when it is lost."""
        self._observer_seen |= alive
        self.observer_lost = self._observer_seen and not alive
        if not self.observer_lost:
            return None
        with self._lock:  # its estimates end with it: an observer that comes back sends its own (and no deletes)
            self._book.clear()
            self._measured.clear()
        return ("braking: the observer's liveliness token is gone (crashed, stopped or cut off); "
                "obstacles are unknown until it is back")

    # --- the loop ----------------------------------------------------------------------------------------------

    def wait_for_state(self) -> bool:
        """Wait for a joint state newer than the last pass's; False after state_max_age_s (realtime) without one."""
        fresh = self._new_state.wait(self.settings.state_max_age_s if self.settings.realtime else LOCKSTEP_WAIT_S)
        if fresh:
            self._new_state.clear()  # before reading: a state arriving now sets it again and is not lost
        return fresh

    def tick(self, fresh: bool) -> Tick:
        """One pass of the loop, `fresh` when a joint state arrived since the last one (`wait_for_state`, or in
        realtime the newest state the loop took this period). Realtime: a state older than state_max_age_s
        brakes, fresh or not; no new state but a recent one: no command this period (counted)."""
        with self._lock:
            state = self._state
            known = self._book.snapshot()
            expected = min(self.config.max_obstacles, max(self.expected_obstacles, len(self._measured)))
            read = self._read_seq
            if state is not None:
                self._read_seq = state.seq
        if state is not None and fresh and state.seq > read + 1 and read >= 0:
            self.counts["states_superseded"] += state.seq - read - 1
        if state is None:
            return Tick(status="waiting for joint state")
        if self.settings.realtime and self.state_age_s(state) > self.settings.state_max_age_s:
            return self._brake_on_stale_state(state)
        if not fresh:
            if self.settings.realtime:  # the state is recent: the plant goes on applying the last command
                self.counts["periods_without_state"] += 1
                return Tick()
            return Tick(status="waiting for joint state")
        tick = Tick()
        if self._t_first is None or state.t_s < self._t_last_step:
            if self._t_first is not None:  # the plant's clock went back: a restarted plant; start the task over
                tick.log.append(f"plant time went back to {state.t_s} s from {self._t_last_step} s; starting over")
                known = self._restart()
            self._start(state)
        if not self.settings.realtime and state.t_s - self._t_last_step < self.period_s - 1e-9:
            return tick  # lockstep: the rate on plant time (realtime: the loop's period on the wall clock is the rate)
        self._t_last_step = state.t_s
        return self._step(state, known, expected, tick)

    def answered(self, tick: Tick) -> ControllerDiagnostics:
        """The step's diagnostics once its command is out, with the latency from its state's arrival."""
        if tick.diagnostics is None:
            raise InputError("answered(): this tick made no step (its diagnostics is None)")
        state_seq = tick.diagnostics.state_seq
        now = self._clock()
        with self._lock:
            latency_ms = 1e3 * (now - self._arrival.pop(state_seq, now))
            for old in [k for k in self._arrival if k < state_seq]:
                del self._arrival[old]
        self._latencies_ms.append(latency_ms)
        return dataclasses.replace(tick.diagnostics, latency_ms=latency_ms)

    def report(self) -> dict:
        """The counts, and the latency from a state's arrival to its command [ms] over the last steps."""
        report: dict = dict(self.counts)
        if self._latencies_ms:
            report["arrival_to_command_ms"] = {**median_p99_max(self._latencies_ms), "steps": len(self._latencies_ms)}
        return report

    def _brake_on_stale_state(self, state: JointState) -> Tick:
        """Realtime, the newest state older than state_max_age_s: brake on what was sent last (no diagnostics)."""
        u = braking_command(self.config, self.controller.u_prev)
        self.controller.reset(u)
        self._seq += 1
        self.counts["stale_state"] += 1
        return Tick(JointVelocityCommand(self._seq, state.t_s, state.seq, u), status="waiting for joint state")

    def _restart(self) -> ObstacleBook:
        self.counts["plant_restarts"] += 1
        self.controller.reset()
        self._t_last_step = -np.inf
        with self._lock:  # the old run's estimates say nothing about the new one
            self._book.clear()
            return self._book.snapshot()

    def _start(self, state: JointState) -> None:
        self._t_first = state.t_s
        if self.task is None:
            kin = self.robot.kinematics(state.q_rad)
            self._held = Reference(kin.ee_pos_W.copy(), normalized(kin.ee_quat_wxyz))

    def reference_at(self, state: JointState) -> Reference:
        """The pose a step at this state tracks: the latest reference pose, else the task's, else the held one."""
        msg = self._reference
        if msg is not None:
            # decode() accepts a norm within 10 % of 1 (rounding by a sender); the cost needs a unit quaternion
            return Reference(msg.position_W, normalized(msg.quat_wxyz))
        if self.task is not None and self._t_first is not None:
            return Reference(*self.task.target_at(state.t_s - self._t_first))
        if self._held is None:
            raise InputError("reference_at(): no task, no reference pose and no first joint state yet")
        return self._held

    def _step(self, state: JointState, known: ObstacleBook, expected: int, tick: Tick) -> Tick:
        """The QP's step on this state; a braking command instead when an input is not to be trusted."""
        reference = self.reference_at(state)
        # Too old, or from the future of this plant clock (a previous run): either way not to be trusted.
        selection = known.select(state.t_s, lambda: self.robot.point_positions(state.q_rad))
        stale, obstacles = list(selection.stale), selection.obstacles
        tick.log += [known.clock_message(name, state.t_s) for name in stale if name not in self._reported_stale]
        self._reported_stale = set(stale)  # an obstacle fresh again is reported again when it goes stale
        self.counts["unconsidered_obstacles_max"] = max(self.counts["unconsidered_obstacles_max"], selection.n_unconsidered)
        u_sent = self.controller.u_prev.copy()
        step = self.controller.step(state.q_rad, reference, obstacles, state.t_s, expected_obstacles=expected)
        d, u = step.diagnostics, step.u_rad_s
        if self.observer_lost:
            stale.append("observer")
            self.counts["observer_lost"] += 1
        if stale:
            u = braking_command(self.config, u_sent)
            self.controller.reset(u)
            self.counts["stale_estimate"] += 1
        braking = bool(d.braking or stale)
        self._seq += 1
        self.counts["steps"] += 1
        self.counts["braking"] += int(braking)
        n_obs = len(obstacles)
        tick.command = JointVelocityCommand(self._seq, state.t_s, state.seq, u)
        tick.diagnostics = ControllerDiagnostics(
            self._seq, state.t_s, state.seq, n_obs, d.H_m.shape[1], d.H_m[:n_obs].reshape(-1),
            np.nan_to_num(d.gamma[:n_obs], nan=-1.0).reshape(-1), u, d.status, braking, ", ".join(stale),
            d.iterations, d.solve_time_ms, d.step_time_ms, 0.0, selection.n_unconsidered, d.qp_status, d.detail)
        tick.status, tick.t_s, tick.library_time_ms = "running", state.t_s, d.library_time_ms
        return tick
