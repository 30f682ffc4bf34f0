"""`fasm ur-gateway`: a UR5 over RTDE as the plant of the distributed stack, on the sim's keys.

A thin Zenoh shell around the gateway's core (:mod:`fasm.ur_gateway`):

- **state out**: the robot's joint angles and velocities (RTDEReceive) as ``JointState`` on ``keys.joint_state`` at
  the robot's rate (500 Hz e-Series, 125 Hz CB3). ``t_s`` is in the host clock (Unix time, the stack clock of a real
  cell): the robot's own clock (``getTimestamp()``, its controller's uptime) plus an offset fixed at the first
  sample of every link (:class:`HostClockMap`), so it advances exactly as the robot's; ``seq`` counts up. A sample
  is published only when the robot's timestamp advanced: the state of a frozen robot or a dead link (ur_rtde keeps
  returning its cached values) is never re-published as fresh.
- **commands in**: ``JointVelocityCommand`` on ``keys.command``, decoded (bad ones dropped and counted), checked
  (:class:`SafeCommandFilter`: shape, finiteness, safety mode normal, robot mode running, program running; fast
  commands scaled down to ``max_speed_rad_s``), then ``speedJ(qd, acceleration_rad_s2)``. Refused as well: commands
  while the robot state is stale, before the run started, after the controller's liveliness token went away (until
  it is back), during shutdown. Every refusal is counted by reason in the status.
- **stops** (``speedJ(0)`` at 10 rad/s^2 at once, ``speedStop`` on shutdown and at the end of the run): when commands
  stop for ``command_timeout_s`` (:class:`Watchdog`), when the robot's clock stops advancing for ``state_timeout_s``,
  when the robot leaves normal / running / playing (a fault), when the controller's liveliness token disappears
  (seen within milliseconds of a killed controller), on SIGINT / SIGTERM and after ``duration_s``. The robot-side
  watchdog (``setWatchdog``, ``ROBOT_WATCHDOG_S``; fed by every input and by a kick after ``KICK_PERIOD_S`` without
  one) stops the arm when this process, its link process or the network dies: across a dropped link nothing the
  gateway sends arrives, so that watchdog is the command to rest (80 ms after the last input).
- **link**: ur_rtde runs in a supervised child process (:class:`~fasm.ur_gateway.link_process.SupervisedLink`), so
  that its crashes and hangs never take Zenoh or the stop path with them. A child that crashes, hangs or loses its
  link is replaced with backoff (counted, one line on stdout per event, a forced status); every new link starts
  with speedJ(0) and commands are refused (``link_recheck``) until :func:`resume_check` passes on it: the robot's
  clock advancing, safety mode normal, robot mode running, program playing, the arm where the link left it (within
  ``POSE_TOLERANCE_RAD`` plus the drift the robot-side watchdog allows) and the controller alive. The status lists,
  per link, the robot time at which its checks passed (``resumes``).
- **status**: ``ServiceStatus`` (``node.publish_status``) twice a second and on every change, with the counters;
  after ``duration_s`` the arm is stopped and the state is ``"done"`` (the recorder ends its recording on it). The
  last line on stdout is ``fasm ur-gateway: report {...}``: the counters and the latency from a command's arrival in
  the callback to the return of ``speedJ`` (median, p99, max).

With a cell or a scenario (``fasm up --plant ur``) the gateway waits for the controller (and the observer when the
scenario has obstacles or the cell perception sources, and up to 3 s for a recorder) before it publishes the first
state, so that they all share its first ``t_s``, and refuses to start (exit 1, the arm unmoved) when the controller's
status announces another acceleration cap than its own speedJ acceleration, naming both and where each came from.
With a scenario it also checks that the arm stands at the scenario's start pose (it never moves the arm there
itself) and runs for the scenario's task duration unless ``duration_s`` is given. Commands before that are refused
(``not_started``).

Joint angles are frame-free; nothing Cartesian is published (UR's ``base`` frame would need
:func:`fasm.ur_gateway.frames.base_link_from_ur_base` to become the stack's world frame ``base_link``).
"""

from __future__ import annotations

import json
import logging
import math
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from fasm.errors import ConfigError, FasmError
from fasm.keys import Keys
from fasm.messages import JointState, JointVelocityCommand, ServiceStatus
from fasm.node import ServiceNode
from fasm.transport import Connection
from fasm.statistics import median_p99_max
from fasm.ur_gateway.clock import HostClockMap
from fasm.ur_gateway.command_filter import SafeCommandFilter
from fasm.ur_gateway.link_process import LinkOptions, SupervisedLink
from fasm.ur_gateway.resume import POSE_TOLERANCE_RAD, drift_allowance_rad, resume_check
from fasm.ur_gateway.robot import HARD_SPEED_LIMIT_RAD_S, RobotState
from fasm.ur_gateway.supervision import LinkEvent
from fasm.ur_gateway.watchdog import Watchdog

SERVICE = "ur-gateway"
POLL_S = 0.0005  # the start sequence's poll period (the robot's is 2 ms)
PAUSE_MAX_S = 0.002  # the state loop runs at least this often (it wakes on every sample from the link process)
KICK_PERIOD_S = 0.01  # kick the robot-side watchdog after this long without any other input (> a CB3 period)
# setWatchdog: the robot ends its control script (the arm brakes) after this long without any input. With the
# gateway's kicks the only silence that long is a dead gateway or a dead link, and then this is the time to the
# robot's stop: nothing the gateway sends can cross a link that is gone.
ROBOT_WATCHDOG_S = 0.08
FIRST_CONNECT_TIMEOUT_S = 15.0  # give up at start when the robot does not answer this long
START_TIMEOUT_S = 60.0  # with a scenario: wait this long for the controller
OPTIONAL_WAIT_S = 3.0  # with a scenario: then wait this long for the recorder, if there is one
CONTROLLER_STATUS_TIMEOUT_S = 10.0  # then this long for the controller's status (twice a second) to check its caps
START_POSE_TOLERANCE_RAD = POSE_TOLERANCE_RAD
STOP_TIMEOUT_S = 2.0
HOUSEKEEPING_S = 0.01  # full state reads without a new sample, link events, status: at most this often
LATENCY_KEEP = 500_000  # latency samples kept (about 17 min at 500 Hz)
STATUS_LATENCY_WINDOW = 2000


@dataclass(frozen=True)
class GatewaySettings:
    robot_ip: str
    dry_run: bool = False
    acceleration_rad_s2: float = 1.4
    max_speed_rad_s: float = 0.6
    command_timeout_s: float = 0.1
    state_timeout_s: float = 0.05
    frequency_hz: float = -1.0
    duration_s: float | None = None
    scenario: str | None = None

    def __post_init__(self) -> None:
        if not self.robot_ip:
            raise ConfigError("robot_ip is empty: expected the UR controller's address")
        if not (math.isfinite(self.acceleration_rad_s2) and 0 < self.acceleration_rad_s2 <= 40.0):
            raise ConfigError(f"acceleration_rad_s2 {self.acceleration_rad_s2!r}: expected (0, 40] rad/s^2")
        if not (math.isfinite(self.max_speed_rad_s) and 0 < self.max_speed_rad_s <= HARD_SPEED_LIMIT_RAD_S):
            raise ConfigError(f"max_speed_rad_s {self.max_speed_rad_s!r}: expected (0, {HARD_SPEED_LIMIT_RAD_S}] rad/s")
        for name in ("command_timeout_s", "state_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 5.0):
                raise ConfigError(f"{name} {v!r}: expected a time in (0, 5] s")
        if not (self.frequency_hz == -1.0 or 0 < self.frequency_hz <= 500.0):
            raise ConfigError(f"frequency_hz {self.frequency_hz!r}: expected -1 (the robot's rate) or (0, 500] Hz")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(f"duration_s {self.duration_s!r}: expected a positive time [s] or none")


def robot_watchdog_hz(robot_watchdog_s: float = ROBOT_WATCHDOG_S) -> float:
    """The robot-side watchdog's minimum input frequency: the last line of defence when this process, its link
    process or the network dies. The gateway feeds it (speedJ, its stops, kicks every KICK_PERIOD_S otherwise)
    whether or not commands come, so it fires only when nothing reaches the robot any more."""
    return 1.0 / robot_watchdog_s


def latency_stats(samples_s) -> dict | None:
    """median, p99, max [ms] and the count of latency samples given in seconds (None without samples)."""
    a = np.asarray(samples_s, dtype=float)
    if a.size == 0:
        return None
    return {**median_p99_max(1e3 * a, digits=4), "n": int(a.size)}


class _Gateway:
    """The gateway's state between the Zenoh callbacks (commands, liveliness) and the state loop."""

    def __init__(self, node: ServiceNode, link: SupervisedLink, settings: GatewaySettings) -> None:
        self.node, self.link, self.settings = node, link, settings
        self.filter = SafeCommandFilter(settings.max_speed_rad_s, require_playing=not settings.dry_run)
        self.watchdog = Watchdog(settings.command_timeout_s, settings.state_timeout_s)
        self.lock = threading.Lock()  # serialises every control call (speedJ, stops, kicks) of this process
        self.counts: Counter[str] = Counter()  # commands_received, commands_sent, states_published, ...
        self.refused: Counter[str] = Counter()  # the gateway's own refusals (the filter counts its own)
        self.stops: Counter[str] = Counter()  # stops by reason
        # command arrival -> speedJ return: measured by the link process's acks (here, in a dry run)
        self.latencies_s: deque[float] = deque(maxlen=LATENCY_KEEP) if settings.dry_run else link.latencies_s
        self.events: deque[LinkEvent] = deque()
        self.alive: set[str] = set()
        self.commanding = False  # a motion command went out since the last stop
        self.publishing = False  # the run started: state out, commands in
        self.closing = False
        self.controller_gone = False
        self.fault: str | None = None  # the robot's motion refusal reason, or None
        self.fault_text = ""
        self.state_fresh = False
        self.seq = 0
        self.clock_map = HostClockMap()  # t_s (host clock) = robot timestamp + offset fixed per link
        self.last_ts: float | None = None
        self.last_t_s = 0.0
        # motion after a new link: only once the robot was checked again (resume_check)
        self.checked_epoch = 0  # the link epoch whose checks passed
        self.checking_epoch = 0  # the link epoch being checked
        self.resume_reason: str | None = None  # why motion has not resumed yet on a new link
        self.last_good: RobotState | None = None  # the last fresh state on a checked link: where the arm should be
        self.lost_state: RobotState | None = None  # last_good when the new link came
        self.resumes: deque[dict] = deque(maxlen=100)  # per new link: when its checks passed (robot clock)
        self.last_control = -math.inf  # monotonic time of the last control input (speedJ, stop, kick)
        self.last_status = -math.inf
        self.last_seen_ts: float | None = None
        self.seen_epoch = 0
        self.period_s: float | None = None  # the robot's period: the smallest step of its timestamps
        self.last_poll: float | None = None
        self.max_loop_gap_s = 0.0
        self.last_full_read = -math.inf
        self.last_housekeeping = -math.inf
        self.last_dry_print = 0.0
        self.dry_printed = 0
        self.state_pub = node.publisher(node.keys.joint_state, realtime=True)

    # ------------------------------------------------------------------------------------------ output
    def say(self, text: str) -> None:
        print(f"fasm {SERVICE}: {text}", flush=True)

    def on_link_event(self, ev: LinkEvent) -> None:  # the supervisor's thread: queue it for the state loop
        self.events.append(ev)

    def state_name(self) -> str:
        if self.closing:
            return "stopping"
        if not self.link.is_connected():
            return "link down"
        if not self.state_fresh:
            return "robot state stale"
        if self.fault is not None:
            return f"robot not ready ({self.fault})"
        if self.resume_reason is not None:
            return f"new link: checking the robot ({self.resume_reason})"
        if self.controller_gone:
            return "controller gone"
        if not self.publishing:
            return "waiting for the controller"
        if self.settings.dry_run:
            return "dry run"
        return "commanding" if self.commanding else "holding"

    def report(self, elapsed_s: float | None = None) -> dict:
        link = self.link
        with self.lock:
            lat = list(self.latencies_s)
        r = {
            "robot_ip": self.settings.robot_ip, "dry_run": self.settings.dry_run,
            "states_published": self.counts["states_published"],
            "samples_missed": self.counts["samples_missed"], "max_gap_ms": self.counts["max_gap_ms"],
            "robot_period_ms": round(1e3 * self.period_s, 3) if self.period_s else None,
            "max_loop_gap_ms": round(1e3 * self.max_loop_gap_s, 1),
            "commands_received": self.counts["commands_received"], "commands_sent": self.counts["commands_sent"],
            "dry_run_commands": link.counters["dry_run_commands"], "limited": self.filter.limited,
            "refused": {**{k: v for k, v in self.filter.counts().items() if k not in ("passed", "limited") and v},
                        **{k: v for k, v in self.refused.items() if v}},
            "stops": dict(self.stops),
            "link": {k: v for k, v in link.counters.items() if k != "dry_run_commands"},
            "command_to_speedj_ms": latency_stats(lat),
            "link_epochs": link.epoch, "resumes": list(self.resumes),
            "clock_offset_s": self.clock_map.offset_s, "clock_estimates": self.clock_map.estimates,
        }
        if elapsed_s:
            r["seconds"] = round(elapsed_s, 3)
            r["state_rate_hz"] = round(self.counts["states_published"] / elapsed_s, 1)
        return r

    def publish_status(self, force: bool = False, state: str | None = None, **extra) -> None:
        now = time.monotonic()
        if not force and now - self.last_status < ServiceNode.STATUS_PERIOD_S:
            return
        self.last_status = now
        s = self.link.last_state
        with self.lock:
            n = len(self.latencies_s)
            recent = [self.latencies_s[i] for i in range(max(0, n - STATUS_LATENCY_WINDOW), n)]
        payload = {
            "states_published": self.counts["states_published"], "seq": self.seq,
            "samples_missed": self.counts["samples_missed"], "max_gap_ms": self.counts["max_gap_ms"],
            "commands_received": self.counts["commands_received"], "commands_sent": self.counts["commands_sent"],
            "dry_run_commands": self.link.counters["dry_run_commands"], "limited": self.filter.limited,
            "refused": {**{k: v for k, v in self.filter.counts().items() if k not in ("passed", "limited") and v},
                        **{k: v for k, v in self.refused.items() if v}},
            "stops": dict(self.stops), "link": dict(self.link.counters),
            "connected": self.link.is_connected(), "state_fresh": self.state_fresh, "fault": self.fault,
            "robot": s.describe() if s is not None else None,
            "safety_mode": s.safety_mode if s is not None else None,
            "robot_mode": s.robot_mode if s is not None else None,
            "runtime_state": s.runtime_state if s is not None else None,
            "controller_gone": self.controller_gone, "commanding": self.commanding,
            "command_to_speedj_ms": latency_stats(recent),
            "link_epoch": self.link.epoch, "resume_pending": self.resume_reason, "resumes": list(self.resumes),
            "link_process_pid": self.link.child_pid,
        }
        payload.update(extra)
        self.node.publish_status(state or self.state_name(), self.last_t_s, force=True, **payload)

    # ------------------------------------------------------------------------------------------ motion
    def stop(self, reason: str) -> None:
        """Brake now (speedJ(0) at the link's stop deceleration, never blocks); call with self.lock held."""
        self.link.stop()
        self.last_control = time.monotonic()
        self.stops[reason] += 1
        self.commanding = False

    def on_command(self, sample) -> None:
        t_arrival = time.perf_counter()
        msg = self.node.decode(JointVelocityCommand, sample)
        if msg is None:
            return
        with self.lock:
            self.counts["commands_received"] += 1
            why = None
            if self.closing:
                why = "shutdown"
            elif not self.publishing:
                why = "not_started"
            elif self.controller_gone:
                why = "controller_gone"
            elif not self.watchdog.state_fresh():
                why = "state_stale"
            elif self.resume_reason is not None or self.link.last_state_epoch != self.checked_epoch:
                why = "link_recheck"
            if why is not None:
                self.refused[why] += 1
                return
            qd = self.filter.filter(msg.u_rad_s, self.link.last_state)
            if qd is None:
                return
            self.watchdog.feed_command()
            ok = self.link.speed_j(qd, self.settings.acceleration_rad_s2, t_arrival)
            t_done = time.perf_counter()
            if ok:
                self.last_control = time.monotonic()
                self.counts["commands_sent"] += 1
                self.commanding = not self.settings.dry_run
                if self.settings.dry_run:
                    self.latencies_s.append(t_done - t_arrival)
            else:
                self.refused["speed_j_failed"] += 1

    def on_token(self, sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if str(sample.kind).endswith("PUT"):
            self.alive.add(name)
            if name == "controller" and self.controller_gone:
                with self.lock:
                    self.controller_gone = False
                self.say("the controller is back: its commands move the arm again")
        elif str(sample.kind).endswith("DELETE"):
            self.alive.discard(name)
            if name == "controller":
                with self.lock:
                    self.controller_gone = True
                    self.stop("controller_gone")
                self.say(f"the controller is gone at t={self.last_t_s:.3f} s: arm stopped, commands refused until "
                         "it is back")

    # ------------------------------------------------------------------------------------------ state loop
    def publish_state(self, s: RobotState, host_arrival_s: float, link_epoch: int) -> None:
        if not (np.all(np.isfinite(s.q_rad)) and np.all(np.isfinite(s.qd_rad_s))
                and s.q_rad.shape == (6,) and s.qd_rad_s.shape == (6,)):
            self.node.count_drop("non-finite robot state", f"q={s.q_rad.tolist()} qd={s.qd_rad_s.tolist()}")
            return
        ts = s.timestamp_s
        if self.last_ts is not None and ts < self.last_ts:
            self.say(f"the robot's clock restarted ({self.last_ts:.3f} s -> {ts:.3f} s); t_s continues")
        estimates = self.clock_map.estimates
        self.last_t_s = self.clock_map.map(ts, host_arrival_s, link_epoch)
        if self.clock_map.estimates != estimates:
            self.say(f"host clock = robot clock + {self.clock_map.offset_s:.6f} s (fixed for this link)")
        self.last_ts = ts
        self.seq += 1
        self.state_pub.put(JointState(self.seq, self.last_t_s, s.q_rad, s.qd_rad_s).encode())
        self.counts["states_published"] += 1

    def check_resume(self, s: RobotState, fresh: bool) -> bool:
        """On a new link: hold the arm until the robot passes every check again; True when something changed."""
        epoch = self.link.last_state_epoch
        if epoch != self.checking_epoch:  # the first state of this link (which may follow another unchecked one)
            self.checking_epoch = epoch
            self.lost_state = self.last_good  # the last fresh state of the last checked link
            with self.lock:
                self.resume_reason = "pending"
                self.stop("new_link")  # the new link's first input: zero velocity
        expected = tol = None
        if self.lost_state is not None:
            expected = self.lost_state.q_rad
            tol = POSE_TOLERANCE_RAD + drift_allowance_rad(self.lost_state.qd_rad_s, ROBOT_WATCHDOG_S + KICK_PERIOD_S,
                                                           self.settings.acceleration_rad_s2)
        verdict = resume_check(s, state_fresh=fresh, expected_q_rad=expected, tolerance_rad=tol,
                               require_playing=not self.settings.dry_run, controller_alive=not self.controller_gone)
        if verdict.ok:
            with self.lock:
                self.checked_epoch = epoch
                self.resume_reason = None
                self.last_good = s
            self.resumes.append({"epoch": epoch, "checks_passed_robot_s": s.timestamp_s,
                                 "lost_robot_s": self.lost_state.timestamp_s if self.lost_state is not None else None})
            self.say(f"link {epoch}: {verdict.message}: " + ("commands are logged (dry run)" if self.settings.dry_run
                     else "commands move the arm" + (" again" if epoch > 1 else "")))
            return True
        if verdict.reason != self.resume_reason:
            with self.lock:
                self.resume_reason = verdict.reason
            self.refused[f"link_check_{verdict.reason}"] += 1
            if verdict.reason not in ("no_state", "state_stale"):  # the usual first moments of a link: not news
                self.say(f"link {epoch}: motion waits: {verdict.message}")
            return True
        return False

    def pause(self) -> None:
        """Wait for the link process's next sample, at most PAUSE_MAX_S (the stops and kicks need a round that
        often even when no sample comes)."""
        self.link.wait_state(PAUSE_MAX_S)

    def poll(self) -> None:
        """One round of the state loop: read, publish when the robot's clock advanced, stop when need be."""
        link, wd = self.link, self.watchdog
        now = time.monotonic()
        if self.publishing and self.last_poll is not None:  # a late round: this process did not get the CPU
            self.max_loop_gap_s = max(self.max_loop_gap_s, now - self.last_poll)
        self.last_poll = now
        force = False
        # every new sample the link process sent since the last round, oldest first (a late round publishes them
        # all); the latest state at least every HOUSEKEEPING_S anyway, so that a dead link or a mode change is seen
        samples = link.take_samples()
        s = None
        if samples or now - self.last_full_read >= HOUSEKEEPING_S:
            s = link.read_state()
            self.last_full_read = now
        for sample, host_s, epoch in samples:
            if epoch != self.seen_epoch:  # a new link: its first sample follows no other
                self.seen_epoch = epoch
                self.last_seen_ts = None
            if self.last_seen_ts is not None and sample.timestamp_s > self.last_seen_ts:
                delta = sample.timestamp_s - self.last_seen_ts
                self.period_s = delta if self.period_s is None else min(self.period_s, delta)
                if self.publishing:  # robot periods whose sample never reached this process (a starved CPU)
                    missed = int(round(delta / self.period_s)) - 1
                    if missed > 0:
                        self.counts["samples_missed"] += missed
                        self.counts["max_gap_ms"] = max(self.counts["max_gap_ms"], int(round(1e3 * delta)))
            self.last_seen_ts = sample.timestamp_s
            if wd.feed_state(sample.timestamp_s, now) and self.publishing:
                self.publish_state(sample, host_s, epoch)
        if s is not None:
            reason = s.motion_refusal()
            if reason == "runtime_state" and self.settings.dry_run:
                reason = None
            if reason != self.fault:
                force = True
                with self.lock:
                    self.fault = reason
                    if reason is not None:
                        self.stop("fault")
                if reason is not None:
                    self.fault_text = s.describe()
                    self.counts["faults"] += 1
                    self.say(f"robot not ready for motion: {self.fault_text}; arm stopped, commands refused")
                else:
                    self.say(f"robot ready for motion again ({s.describe()})")
        fresh = wd.state_fresh(now)
        if fresh != self.state_fresh:
            force = True
            self.state_fresh = fresh
            if not fresh:
                with self.lock:
                    self.stop("state_stale")
                self.counts["stale"] += 1
                self.say(f"robot state stale ({wd.check(now).describe()}): arm stopped, no state published, "
                         "commands refused")
            else:
                self.say("robot state fresh" + (" again" if self.counts["stale"] else "") + " (the robot's clock "
                         "advances)")
        if s is not None:
            if link.last_state_epoch != self.checked_epoch:
                force |= self.check_resume(s, fresh)
            elif fresh and s.connected and self.fault is None:
                self.last_good = s
        verdict = wd.check(now)
        with self.lock:
            if self.commanding and "command_stale" in verdict.reasons:
                self.stop("command_stale")
                self.say(f"{verdict.describe()}: arm stopped")
                force = True
            # The robot-side watchdog is fed whenever nothing else went to the robot for KICK_PERIOD_S, commanding
            # or not, so that only a dead gateway or link trips it. The control script reads its input registers
            # once a robot period and the last package wins: a kick (command register 0) right after a speedJ(0)
            # would overwrite the stop before the robot saw it, hence the gap (the link process enforces it too).
            if fresh and now - self.last_control >= KICK_PERIOD_S:
                self.last_control = now
                link.kick_watchdog()
        if not force and now - self.last_housekeeping < HOUSEKEEPING_S:
            return
        self.last_housekeeping = now
        while self.events:
            ev = self.events.popleft()
            force = True
            self.say(f"RTDE link {ev.kind}: {ev.message}")
        if self.settings.dry_run:
            n = link.counters["dry_run_commands"]
            if n > self.dry_printed and (self.dry_printed == 0 or now - self.last_dry_print > 2.0):
                last = link.dry_run_log[-1] if link.dry_run_log else None
                self.say(f"dry run: {n} commands logged, none sent; last speedJ({list(last[1]) if last else '?'}, "
                         f"{last[2] if last else '?'}) not called")
                self.dry_printed, self.last_dry_print = n, now
        self.publish_status(force)


def _check_start_pose(q_start: np.ndarray, s: RobotState, dry_run: bool, say) -> None:
    err = np.abs(np.asarray(s.q_rad) - q_start)
    j = int(np.argmax(err))
    if err[j] <= START_POSE_TOLERANCE_RAD:
        say(f"the arm stands at the scenario's start pose (largest difference {err[j]:.4f} rad)")
        return
    text = (f"the arm is at q={np.round(s.q_rad, 4).tolist()} rad, the scenario starts at "
            f"q={np.round(q_start, 4).tolist()} rad (joint {j} differs by {err[j]:.3f} rad > "
            f"{START_POSE_TOLERANCE_RAD} rad)")
    if dry_run:
        say(f"warning: {text} (dry run: nothing moves, going on)")
        return
    raise FasmError(f"{text}: move the arm to the start pose first (e.g. moveJ from the teach pendant); the gateway "
                    "never moves it there by itself")


def _quiet_core_logging() -> None:
    """The core logs every link event and filter refusal; the shell prints them itself (once, with its prefix), so
    only the core's errors get through, on stderr."""
    core = logging.getLogger("fasm.ur_gateway")
    if not core.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(f"fasm {SERVICE}: %(message)s"))
        core.addHandler(handler)
    core.setLevel(logging.ERROR)
    core.propagate = False


def caps_refusal(announced: dict, settings: GatewaySettings, accel_source: str, speed_source: str) -> str | None:
    """Why the gateway must not drive the arm for a controller that announced `announced` (its status's
    config_json), or None: the controller's QP must plan with the acceleration and the speed speedJ drives the arm
    at, or its barrier rows count on motion the arm does not make."""
    for key, unit, mine, source in (("accel_limit_rad_s2", "rad/s^2", settings.acceleration_rad_s2, accel_source),
                                    ("max_speed_rad_s", "rad/s", settings.max_speed_rad_s, speed_source)):
        value = announced.get(key)
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isclose(value, mine, rel_tol=1e-9):
            what = "acceleration" if key.startswith("accel") else "speed"
            plans = f"with no {what} cap" if value is None else f"with {value} {unit}"
            where = announced.get(key.replace("_rad_s2", "_source").replace("_rad_s", "_source"), "no source announced")
            flag = "--acceleration-rad-s2 A" if what == "acceleration" else "--max-speed-rad-s V"
            return (f"the controller plans {plans} ({where}) but the gateway drives speedJ at {mine} {unit} ({source}): "
                    f"give both one {what} cap (the cell's [limits], or `fasm up --plant ur {flag}`, which passes it to both)")
    return None


def main(conn: Connection, keys: Keys, settings: GatewaySettings, caps=None) -> int:
    """`caps` (fasm.cell.Caps): the settings' speedJ acceleration and speed with where they came from, for the
    message that refuses a controller planning with another acceleration cap."""
    _quiet_core_logging()
    cell = scenario = None
    q_start = None
    if settings.scenario:  # a cell, or a scenario (the experiment on its cell)
        from fasm.cell import load_cell_or_scenario

        cell, scenario = load_cell_or_scenario(settings.scenario)
    if scenario is not None:
        from fasm.robot import ur5
        from fasm.scenario import initial_configuration

        q_start = initial_configuration(scenario, ur5())
    duration_s = settings.duration_s or (scenario.task.duration_s if scenario is not None else None)
    accel_source = caps.accel.source if caps is not None else "GatewaySettings.acceleration_rad_s2"
    speed_source = caps.max_speed.source if caps is not None else "GatewaySettings.max_speed_rad_s"
    controller_config: list[dict] = []  # the caps the controller announces in its status

    gw_box: list[_Gateway] = []

    def on_event(ev: LinkEvent) -> None:
        if gw_box:
            gw_box[0].on_link_event(ev)

    # ur_rtde runs in a supervised child process: its crashes and hangs cost a new child, never this process
    link = SupervisedLink(LinkOptions(settings.robot_ip, frequency_hz=settings.frequency_hz, dry_run=settings.dry_run,
                                      watchdog_min_frequency_hz=robot_watchdog_hz(),
                                      state_timeout_s=settings.state_timeout_s),
                          on_event=on_event)
    with ServiceNode(SERVICE, conn, keys) as node:
        gw = _Gateway(node, link, settings)
        gw_box.append(gw)
        say = gw.say
        subs = []
        finished = False
        t_run = None
        try:
            say(f"robot {settings.robot_ip}{' (DRY RUN: speedJ is never called)' if settings.dry_run else ''}, "
                f"max {settings.max_speed_rad_s} rad/s{f' ({caps.max_speed.source})' if caps else ''}, acceleration "
                f"{settings.acceleration_rad_s2} rad/s^2{f' ({accel_source})' if caps else ''}, command timeout "
                f"{settings.command_timeout_s} s, state timeout {settings.state_timeout_s} s"
                + (f", {duration_s:.1f} s run" if duration_s else ""))
            if cell is None:
                say("no cell or scenario given: the gateway neither waits for the controller nor checks the caps it "
                    "plans with (a bench run; a cell's stack gives one: `fasm up CELL_OR_SCENARIO --plant ur`)")
            # 1. the link, off the real-time path (probe and ur_rtde constructors under timeouts)
            t0 = time.monotonic()
            while not link.connect():
                gw.publish_status(state="connecting")
                while gw.events:
                    ev = gw.events.popleft()
                    say(f"RTDE link {ev.kind}: {ev.message}")
                if node.stop.is_set():
                    return 0
                if time.monotonic() - t0 > FIRST_CONNECT_TIMEOUT_S:
                    last = link.events[-1].message if link.events else "no answer"
                    say(f"error: cannot reach the robot at {settings.robot_ip} within {FIRST_CONNECT_TIMEOUT_S:.0f} s "
                        f"({last}); is it on, in remote control, on this network?")
                    gw.publish_status(force=True, state="failed")
                    return 1
                node.stop.wait(0.5)
            link.start(period_s=0.01)
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline and not node.stop.is_set():
                gw.poll()
                if gw.state_fresh and link.last_state is not None:
                    break
                time.sleep(POLL_S)
            if link.last_state is None or not gw.state_fresh:
                say("error: connected, but the robot's timestamp does not advance")
                gw.publish_status(force=True, state="failed")
                return 1
            say(f"robot state: {link.last_state.describe()}, q={np.round(link.last_state.q_rad, 4).tolist()}")
            if q_start is not None:
                _check_start_pose(q_start, link.last_state, settings.dry_run, say)
            # 2. Zenoh: commands in, liveliness of the others
            subs.append(node.session.declare_subscriber(keys.command, gw.on_command))
            subs.append(node.session.liveliness().declare_subscriber(keys.alive("*"), gw.on_token, history=True))

            def on_controller_status(sample) -> None:
                msg = node.decode(ServiceStatus, sample)
                if msg is not None:
                    try:
                        config = json.loads(msg.config_json) if msg.config_json.strip() else {}
                    except ValueError:
                        config = None
                    if not isinstance(config, dict):
                        node.count_drop("controller status whose config_json is not a JSON object", msg.config_json[:80])
                        config = {}
                    controller_config[:] = [config]

            if cell is not None:
                subs.append(node.session.declare_subscriber(keys.status("controller"), on_controller_status))
            node.announce()
            # 3. with a cell or scenario: wait for the stack, keeping the link fresh and the robot-side watchdog kicked
            if cell is not None:
                needed = ["controller"] + (["observer"] if (scenario.obstacles if scenario else cell.perception) else [])
                say(f"waiting for {', '.join(needed)}")
                t0 = time.monotonic()
                while not set(needed) <= gw.alive:
                    if node.stop.is_set():
                        return 0
                    if time.monotonic() - t0 > START_TIMEOUT_S:
                        say(f"error: gave up waiting for {', '.join(sorted(set(needed) - gw.alive))} after "
                            f"{START_TIMEOUT_S:.0f} s")
                        gw.publish_status(force=True, state="failed")
                        return 1
                    gw.poll()
                    gw.pause()
                # the controller must plan with the acceleration speedJ drives the arm at, or its barrier rows count
                # on a recovery the arm cannot make (or waste one it can)
                say("waiting for the controller's status (the caps it plans with)")
                t0 = time.monotonic()
                while not controller_config:
                    if node.stop.is_set():
                        return 0
                    if time.monotonic() - t0 > CONTROLLER_STATUS_TIMEOUT_S:
                        say(f"error: no status from the controller within {CONTROLLER_STATUS_TIMEOUT_S:.0f} s, so "
                            f"the caps it plans with are unknown; is it a controller of this version on {keys.status('controller')}?")
                        gw.publish_status(force=True, state="failed")
                        return 1
                    gw.poll()
                    gw.pause()
                got = controller_config[0]
                refusal = caps_refusal(got, settings, accel_source, speed_source)
                if refusal:
                    say(f"error: {refusal}; the arm was not moved")
                    gw.publish_status(force=True, state="failed")
                    return 1
                say(f"the controller plans with the gateway's acceleration cap, {got['accel_limit_rad_s2']} rad/s^2 "
                    f"({got.get('accel_limit_source')}), and its speed cap, {got['max_speed_rad_s']} rad/s")
                t0 = time.monotonic()
                while "recorder" not in gw.alive and time.monotonic() - t0 < OPTIONAL_WAIT_S and not node.stop.is_set():
                    gw.poll()
                    gw.pause()
            # 4. the run
            with gw.lock:
                gw.publishing = True
            t_run = time.monotonic()
            end = t_run + duration_s if duration_s else math.inf
            say("running: joint state out, commands in" + (f" for {duration_s:.1f} s" if duration_s else ""))
            gw.publish_status(force=True)
            checked = controller_config[0] if controller_config else None
            while not node.stop.is_set():
                if time.monotonic() >= end:
                    finished = True
                    break
                if cell is not None and controller_config and controller_config[0] is not checked:
                    # a controller that came back (or changed) must plan with the same caps as the one checked
                    checked = controller_config[0]
                    refusal = caps_refusal(checked, settings, accel_source, speed_source)
                    if refusal:
                        say(f"error: {refusal}; the arm was stopped")
                        gw.publish_status(force=True, state="failed")
                        return 1
                gw.poll()
                gw.pause()
            return 0
        finally:
            with gw.lock:
                gw.closing = True
                gw.stop("shutdown" if not finished else "done")
            for sub in subs:
                try:
                    sub.undeclare()
                except Exception:  # noqa: BLE001
                    pass
            stopped = link.speed_stop(STOP_TIMEOUT_S) if link.control is not None else True
            elapsed = time.monotonic() - t_run if t_run is not None else None
            report = gw.report(elapsed)
            report["speed_stop"] = bool(stopped)
            if finished:
                gw.publish_status(force=True, state="done", progress=1.0, report=report)
                say(f"done after {elapsed:.1f} s: arm stopped")
            link.close(STOP_TIMEOUT_S)
            while gw.events:
                ev = gw.events.popleft()
                say(f"RTDE link {ev.kind}: {ev.message}")
            say("report " + json.dumps(report))

