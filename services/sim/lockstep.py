"""The simulated plant's side of the control loop without Zenoh: when the plant steps and what it sends.

Joint state out at 500 Hz (realtime) or once per control period (lockstep), commands in (to the scenario's [plant]:
its delay, lag and acceleration cap, `fasm.plant`), the scenario's obstacles moving, their sensed positions out at the sensor's rate with
its noise and latency, and the truth (obstacle centres, MuJoCo's minimum distances to the real link shapes).

A lockstep period: the measurements due; a wait until the controller holds the estimate of every obstacle's newest
measurement; the truth and the joint state; a wait for the command answering that state; then the plant steps
through the period. The run is deterministic and faster than real time. A realtime period: every STEP_S of wall
time the measurements and the state, then the plant's step with the newest command, as a robot's speedJ applies
it every cycle (a controller planning at the plant's own rate is waited for up to ANSWER_WINDOW of the step).

The deadlines are the controller's, one per period of its rate (`control_rate_hz`, default 1 / ts_s): a command
meets its period's when it arrives within one control period of the state it answers; a period missed is a command
that came later, or a period with no command at all (the state it answers is a whole period or more after the
previous answered one's). Without commands for `command_timeout_s` the arm brakes to rest (realtime only: in
lockstep plant time stands still without them).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import Protocol

import numpy as np

from fasm.messages import JointState, JointVelocityCommand, ObstacleEstimateMessage, ObstacleMeasurement, PlantTruth
from fasm.obstacle_sensor import ObstacleSensor
from fasm.robot import ur5
from fasm.scenario import Scenario, initial_configuration
from fasm.sim.body_clearance import BodyClearanceMeter
from fasm.sim.mujoco_plant import MujocoPlant
from fasm.statistics import median_p99_max

STEP_S = 0.002  # the plant's step and the 500 Hz state rate
SIM_SENSOR = "sim"  # the sensor id of the simulated obstacle sensor
# Realtime: the share of a period the sim waits for the answer to its state before it steps the plant without it
ANSWER_WINDOW = 0.75
TRUTH_EVERY = 5  # realtime: the truth every fifth plant step (100 Hz)
LATE_STEP_S = 0.01  # realtime: a plant step ending this far behind the wall clock is counted late
TIMED_STATES = 1000  # a state unanswered for this many newer ones (2 s in realtime) is no longer timed


@dataclass(frozen=True)
class SimSettings:
    """How the sim runs: lockstep or realtime, its watchdog, what it waits for and for how long."""

    lockstep: bool = False
    command_timeout_s: float = 0.1
    wait_for: tuple[str, ...] = ("controller", "observer")
    start_timeout_s: float = 30.0
    command_wait_s: float = 10.0  # lockstep: give up when the controller is silent that long
    duration_s: float | None = None  # None: the scenario's task duration
    control_rate_hz: float | None = None  # realtime: the controller's rate, whose periods are the deadlines; None: 1 / ts_s


class Outbox(Protocol):
    """Where the sim's messages go (the node: a publisher per key)."""

    def state(self, msg: JointState) -> None: ...

    def truth(self, msg: PlantTruth) -> None: ...

    def measurement(self, msg: ObstacleMeasurement) -> None: ...


def make_plant(scenario: Scenario, settings: SimSettings) -> MujocoPlant:
    """The scenario's MuJoCo UR5 at its start configuration, its joints moved by the scenario's [plant] (delay, lag,
    acceleration cap: the model `fasm experiment` runs) with a 2 ms step."""
    return MujocoPlant(initial_configuration(scenario, ur5()), tuple(o.radius_m for o in scenario.obstacles),
                       settings=dataclasses.replace(scenario.plant, substep_s=STEP_S),
                       # In lockstep the sim waits for every command, so its watchdog would only see plant time stand still.
                       command_timeout_s=None if settings.lockstep else settings.command_timeout_s,
                       obstacle_half_axes_m=tuple(tuple(o.half_axis_m) for o in scenario.obstacles))


class Lockstep:
    """The plant, its obstacle sensor and the exchange with the controller, period by period.

    The input methods (`command`, `estimate_held`, `controller_gone`) may be called from the transport's threads
    while one loop calls `start`, `period` and `finish`; messages go out through `outbox` outside the lock.
    `clock` [s] paces a realtime run and times the commands, `sleep` waits for the wall clock to catch up."""

    def __init__(self, plant: MujocoPlant, scenario: Scenario, settings: SimSettings, outbox: Outbox,
                 stop: threading.Event | None = None, clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.plant, self.scenario, self.settings, self.outbox = plant, scenario, settings, outbox
        self.stop = stop if stop is not None else threading.Event()
        self._clock, self._sleep = clock, sleep
        self.sensor = ObstacleSensor(scenario.sensor, scenario.obstacles)
        self.radii_m = np.array([o.radius_m for o in scenario.obstacles])
        self.body = BodyClearanceMeter.for_obstacles(scenario.obstacles)  # the plant's link shapes, as `simulate` judges
        ts = scenario.cell.controller.ts_s
        self.substeps = max(1, int(round(ts / STEP_S)))  # plant steps per control period
        self.duration_s = settings.duration_s or scenario.task.duration_s
        self.n_periods = int(round(self.duration_s / ts))
        self.control_period_s = 1.0 / settings.control_rate_hz if settings.control_rate_hz else ts
        self._answered = threading.Condition()
        self._pending: deque[tuple[float, np.ndarray]] = deque()  # (plant time it came, u) in arrival order
        self._last_answer = -1  # the newest state seq a command answered
        self._hold = False  # the controller is gone: brake at the next step
        self._estimated: dict[int, float] = {}  # obstacle id -> newest measurement time the controller holds an estimate of
        self._sent: dict[int, tuple[int, float]] = {}  # obstacle id -> (measurements sent, the newest one's time)
        self._sent_at: dict[int, tuple[float, float]] = {}  # state seq -> (clock() when it went out, its plant time)
        self._latencies_ms: list[float] = []
        self._t_answered: float | None = None  # realtime: the plant time of the newest state a command answered
        self.late_commands = 0  # realtime: commands that came more than a control period after their state
        self.skipped_periods = 0  # realtime: control periods without a command
        self.repeat_answers = 0  # commands answering a state already answered: brakes on a state gone stale
        self.late_steps = 0  # realtime: plant steps that ended more than LATE_STEP_S behind the wall clock
        self.max_behind_s = 0.0  # realtime: the furthest the plant fell behind the wall clock [s]
        self._seq = {"state": 0, "meas": 0, "truth": 0}
        self._wall0 = self._clock()
        if scenario.obstacles:
            plant.set_obstacles(self._obstacle_centres(0.0))

    # --- inputs ------------------------------------------------------------------------------------------------

    def command(self, msg: JointVelocityCommand) -> None:
        """A command, issued now on plant time (the plant adds its delay); it answers its state (timed when that is
        known)."""
        with self._answered:
            sent = self._sent_at.pop(msg.state_seq, None)
        if sent is not None:
            latency_s = self._clock() - sent[0]
            self._latencies_ms.append(1e3 * latency_s)
            if not self.settings.lockstep:
                self._deadline(latency_s, sent[1])
        with self._answered:
            self.repeat_answers += int(msg.state_seq <= self._last_answer)
            self._pending.append((self.plant.t_s, msg.u_rad_s))
            self._last_answer = max(self._last_answer, msg.state_seq)
            self._answered.notify_all()

    def estimate_held(self, msg: ObstacleEstimateMessage) -> None:
        """The controller's echo of an estimate it has stored: the lockstep waits for these, not the observer's."""
        with self._answered:
            self._estimated[msg.obstacle_id] = max(self._estimated.get(msg.obstacle_id, -np.inf), msg.t_meas_s)
            self._answered.notify_all()

    def controller_gone(self) -> str:
        """The controller's liveliness token went: brake at once (a restarted controller's first command resumes
        motion); the message to log."""
        with self._answered:
            self._pending.clear()
            self._hold = True
        return f"the controller is gone at t={self.plant.t_s:.3f} s; braking"

    def _deadline(self, latency_s: float, t_state: float) -> None:
        """Realtime: judge the first command answering a state against the controller's period."""
        period = self.control_period_s
        self.late_commands += int(latency_s > period)
        previous = 0.0 if self._t_answered is None else self._t_answered
        self.skipped_periods += max(0, int(round((t_state - previous) / period)) - (self._t_answered is not None))
        self._t_answered = max(t_state, previous)

    @property
    def missed_deadlines(self) -> int:
        """Realtime: control periods whose command came late or not at all."""
        return self.late_commands + self.skipped_periods

    # --- the loop ----------------------------------------------------------------------------------------------

    def start(self) -> None:
        """Start the wall clock a realtime run keeps pace with."""
        self._wall0 = self._clock()

    @property
    def wall_s(self) -> float:
        """Wall time since `start` [s]."""
        return self._clock() - self._wall0

    def period(self) -> str | None:
        """Run one control period; the reason to stop the run, if there is one."""
        if self.settings.lockstep:
            return self._lockstep_period()
        self._realtime_period()  # realtime never stops for want of a command: the plant's watchdog brakes
        return None

    def finish(self) -> dict:
        """The last truth and state out; the report: states, commands matched to a state, missed deadlines and
        the state-to-command latency [ms]."""
        self._publish_truth()
        self._publish_state()
        report: dict = {"states": self._seq["state"], "commands_matched": len(self._latencies_ms)}
        if self.settings.lockstep:
            report["missed_deadlines"] = 0  # the plant waits for every command
        else:
            periods = int(round(self.plant.t_s / self.control_period_s))
            if self._t_answered is None:  # no command at all
                self.skipped_periods = periods
            else:  # the periods after the last answer
                self.skipped_periods += max(0, int(round((self.plant.t_s - self._t_answered) / self.control_period_s)) - 1)
            report.update({"control_rate_hz": 1.0 / self.control_period_s, "control_periods": periods,
                           "missed_deadlines": self.missed_deadlines, "late_commands": self.late_commands,
                           "skipped_periods": self.skipped_periods, "repeat_answers": self.repeat_answers,
                           "plant_late_steps": self.late_steps,
                           "plant_max_behind_ms": 1e3 * self.max_behind_s,
                           "missed_share": self.missed_deadlines / periods if periods else 0.0})
        if self._latencies_ms:
            report["state_to_command_ms"] = median_p99_max(self._latencies_ms)
        return report

    def answered(self, state_seq: int) -> bool:
        """Whether a command answering this state (or a newer one) has arrived."""
        with self._answered:
            return self._last_answer >= state_seq

    def estimates_caught_up(self) -> bool:
        """The controller holds the estimate of every obstacle's newest measurement (the GPIO answers from the
        second one on)."""
        with self._answered:
            return all(n < 2 or self._estimated.get(i, -np.inf) >= t - 1e-9 for i, (n, t) in self._sent.items())

    def _answered_or_stopped(self, state_seq: int) -> bool:
        return self._last_answer >= state_seq or self.stop.is_set()

    def _lockstep_period(self) -> str | None:
        wait_s = self.settings.command_wait_s
        self._publish_measurements()
        with self._answered:
            if not self._answered.wait_for(self.estimates_caught_up, wait_s):
                return (f"the controller holds no estimate of the newest obstacle measurement after {wait_s} s; "
                        "stopping (are the observer and the controller running, the controller with --lockstep?)")
        self._publish_truth()
        state_seq = self._publish_state()
        with self._answered:
            if not self._answered.wait_for(partial(self._answered_or_stopped, state_seq), wait_s):
                return f"no command for state {state_seq} within {wait_s} s; stopping"
        for _ in range(self.substeps):
            self._advance()
        return None

    def _realtime_period(self) -> None:
        for i in range(self.substeps):
            self._publish_measurements()
            state_seq = self._publish_state()
            if self.control_period_s <= STEP_S + 1e-12:
                # A controller at the plant's rate: like a robot's controller, which receives on its own, idle (GIL
                # released) until this state's command is in or most of the step is gone, and only then the
                # MuJoCo work, so the plant's own computation never delays a command's arrival.
                answer_by = self._wall0 + self.plant.t_s + ANSWER_WINDOW * STEP_S
                with self._answered:
                    self._answered.wait_for(partial(self._answered_or_stopped, state_seq),
                                            max(0.0, answer_by - self._clock()))
            if i % TRUTH_EVERY == 0:
                self._publish_truth()
            self._advance()
            lag = self._wall0 + self.plant.t_s - self._clock()
            if lag > 0:
                self._sleep(lag)
            else:  # behind the wall clock: the plant's own loop is late (its state is, then, really old)
                self.late_steps += int(-lag > LATE_STEP_S)
                self.max_behind_s = max(self.max_behind_s, -lag)

    def _obstacle_centres(self, t_s: float) -> np.ndarray:
        return np.array([o.position_at(t_s) for o in self.scenario.obstacles]).reshape(-1, 3)

    def _publish_measurements(self) -> None:
        for m in self.sensor.poll(self.plant.t_s):
            self._seq["meas"] += 1
            with self._answered:
                n, _ = self._sent.get(m.obstacle_id, (0, -np.inf))
                self._sent[m.obstacle_id] = (n + 1, m.t_meas_s)
            self.outbox.measurement(ObstacleMeasurement(self._seq["meas"], m.t_meas_s, m.obstacle_id,
                                                        self.scenario.obstacles[m.obstacle_id].radius_m, m.position_W,
                                                        SIM_SENSOR, "W",
                                                        () if m.half_axis_W is None else m.half_axis_W))

    def _publish_state(self) -> int:
        plant = self.plant
        self._seq["state"] += 1
        seq = self._seq["state"]
        with self._answered:
            self._sent_at[seq] = (self._clock(), plant.t_s)
            self._sent_at.pop(seq - TIMED_STATES, None)
        self.outbox.state(JointState(seq, plant.t_s, plant.q, plant.qd))
        return seq

    def _publish_truth(self) -> None:
        plant = self.plant
        self._seq["truth"] += 1
        centres = self._obstacle_centres(plant.t_s)
        poses = self.body.poses(plant.q, centres)
        body, fixed = self.body.clearance(poses), self.body.clearance(poses, self.body.fixed_links)
        self.outbox.truth(PlantTruth(self._seq["truth"], plant.t_s, centres.reshape(-1), self.radii_m.copy(),
                                     body.distance_m, ",".join(body.link), fixed.distance_m, ",".join(fixed.link)))

    def _advance(self) -> None:
        plant = self.plant
        with self._answered:
            if self._hold:
                self._hold = False
                plant.hold()
            while self._pending:
                plant.command(*self._pending.popleft())
        plant.step()
        if self.scenario.obstacles:
            plant.set_obstacles(self._obstacle_centres(plant.t_s))
