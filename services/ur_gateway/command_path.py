"""The gateway's command path without Zenoh: commands through :mod:`fasm.command_policy`'s refusals and
:class:`SafeCommandFilter` to ``speedJ``; the state loop (:meth:`CommandPath.poll`) publishes the robot's samples,
feeds the policy its events and sends the stops it asks for. The status names what holds the arm (``"hold"``) at once
when that changes (the phantom player moves its obstacles only while it is null) and keeps every hold of the run on
the stack clock (``"holds"``: for the recorder, also those from before it joined).
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import numpy as np

from fasm import command_policy as policy
from fasm.command_policy import POSE_TOLERANCE_RAD, Event, Hold, Watchdog
from fasm.holds import HoldCause, HoldLog
from fasm.messages import JointState
from fasm.statistics import median_p99_max
from fasm.ur_gateway.link import KickSpacing, LinkEvent
from fasm.ur_gateway.robot import HOUSEKEEPING_S, RobotState, SafeCommandFilter
from fasm.ur_gateway.startup import GatewaySettings, drift_allowance_rad, resume_check

if TYPE_CHECKING:
    from fasm.ur_gateway.link_process import SupervisedLink

KICK_PERIOD_S = 0.01  # kick the robot-side watchdog after this long without any other input (> a CB3 period)
# setWatchdog: the robot ends its control script (the arm brakes) after this long without any input, the last line
# of defence when this process, its link process or the network dies. The gateway feeds it (speedJ, its stops, kicks
# every KICK_PERIOD_S otherwise) whether or not commands come, so the only silence that long is a dead gateway or a
# dead link, and then this is the time to the robot's stop: nothing the gateway sends can cross a link that is gone.
ROBOT_WATCHDOG_S = 0.08
REARM_SPACING_S = 2.0  # a re-arm at most this often while the robot is normal and running with no script playing
STATUS_LATENCY_WINDOW = 2000
HOLDS_IN_STATUS = 100  # the status carries the run's latest holds, at most this many
INITIAL = Hold.NOT_STARTED | Hold.LINK_DOWN | Hold.STATE_STALE | Hold.NO_COMMAND
NAMES = {Hold.RUN_ENDED: "stopping", Hold.LINK_DOWN: "link down", Hold.STATE_STALE: "robot state stale",
         Hold.NOT_READY: "robot not ready ({fault})", Hold.LINK_RECHECK: "new link: checking the robot ({resume})",
         Hold.CONTROLLER_GONE: "controller gone", Hold.NOT_STARTED: "waiting for the controller",
         Hold.NO_COMMAND: "holding"}


def state_name(state: Hold, moves_arm: bool, fault: str | None = None, resume: str | None = None) -> str:
    """The state in words, for the status; "dry run" when a link that never moves the arm is held by nothing but
    the lack of a command."""
    h = policy.first(state)
    if not moves_arm and h in (None, Hold.NO_COMMAND):
        return "dry run"
    return "commanding" if h is None else NAMES[h].format(fault=fault, resume=resume)


def latency_stats(samples_s) -> dict | None:
    """median, p99, max [ms] and the count of latency samples given in seconds (None without samples)."""
    a = np.asarray(samples_s, dtype=float)
    return {**median_p99_max(1e3 * a, digits=4), "n": int(a.size)} if a.size else None


class HostClockMap:
    """The robot's clock (``getTimestamp()``: seconds since its controller started) mapped onto the host clock.

    ``t_host = t_robot + offset_s``, the offset fixed at the first sample of every link (a new `link_epoch`) and
    when the robot's clock goes back (a restarted controller): ``offset_s = host time of that sample's arrival -
    t_robot``. It then stays fixed for the link's life, so the published times advance exactly as the robot's
    (freshness is judged on the robot's own timestamp, never on the mapped one). The mapped time never goes back:
    a new offset that would put a sample at or before the last one published is raised to just after it.
    """

    MIN_STEP_S = 1e-6

    def __init__(self) -> None:
        self.offset_s: float | None = None
        self.link_epoch: object = None
        self.estimates = 0  # how often the offset was (re)estimated
        self.last_robot_s: float | None = None
        self.last_host_s: float | None = None

    def map(self, t_robot_s: float, t_host_arrival_s: float, link_epoch: object = 0) -> float:
        """The host time [s] of a robot sample taken at `t_robot_s`, which arrived at host time `t_host_arrival_s`."""
        restarted = self.last_robot_s is not None and t_robot_s < self.last_robot_s
        if self.offset_s is None or link_epoch != self.link_epoch or restarted:
            offset = t_host_arrival_s - t_robot_s
            if self.last_host_s is not None and t_robot_s + offset <= self.last_host_s:
                offset = self.last_host_s + self.MIN_STEP_S - t_robot_s
            self.offset_s, self.link_epoch = offset, link_epoch
            self.estimates += 1
        self.last_robot_s, self.last_host_s = t_robot_s, t_robot_s + self.offset_s
        return self.last_host_s


class Outputs(Protocol):
    """Where the command path speaks: a line for the operator, a joint state, a dropped sample, a status."""

    def say(self, text: str) -> None: ...
    def publish_state(self, msg: JointState) -> None: ...
    def drop(self, reason: str, detail: str) -> None: ...
    def status(self, force: bool) -> None: ...


class CommandPath:
    """The gateway's state between the callbacks (commands, liveliness) and the state loop.

    `lock` serialises every transition and every control call (speedJ, stops, kicks): :meth:`command` and
    :meth:`token` may come from other threads than :meth:`poll`. The link's threads append its events to `events`.
    `clock` is monotonic seconds.
    """

    def __init__(self, link: SupervisedLink, settings: GatewaySettings, out: Outputs, *,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.link, self.settings, self.out, self.clock = link, settings, out, clock
        self.moves_arm = not settings.dry_run  # a dry run's commands are logged: no control script needs to play
        self.filter = SafeCommandFilter(settings.max_speed_rad_s, require_playing=self.moves_arm)
        self.watchdog = Watchdog(settings.command_timeout_s, settings.state_timeout_s, clock=clock)
        self.kicks = KickSpacing(KICK_PERIOD_S)
        self.lock = threading.RLock()
        self.state = INITIAL
        self.counts: Counter[str] = Counter()  # commands_received, commands_sent, states_published, ...
        self.refused: Counter[str] = Counter()  # the gateway's own refusals (the filter counts its own)
        self.stops: Counter[str] = Counter()  # stops by reason
        self.latencies_s = link.latencies_s  # command arrival -> speedJ return, measured by the link process
        self.events: deque[LinkEvent] = deque()  # said by poll()
        self.alive: set[str] = set()
        self.fault: str | None = None  # the robot's motion refusal reason, or None
        self.seq = 0
        self.clock_map = HostClockMap()
        self.last_t_s = 0.0  # the host time of the last state published
        self.last_sent: tuple[tuple[float, ...], float] | None = None  # the last speedJ handed to the link
        self.checked_epoch = self.checking_epoch = 0  # the link epoch whose checks passed, the one being checked
        self.resume_reason: str | None = None  # why motion has not resumed yet on a new link
        self.last_good: RobotState | None = None  # the last fresh state on a checked link: where the arm should be
        self.lost_state: RobotState | None = None  # last_good when the new link came
        self.resumes: deque[dict] = deque(maxlen=100)  # per new link: when its checks passed (robot clock)
        self.last_seen_ts: float | None = None
        self.seen_epoch = 0
        self.period_s: float | None = None  # the robot's period: the smallest step of its timestamps
        self.last_poll: float | None = None
        self.max_loop_gap_s = 0.0
        self.last_full_read = self.last_housekeeping = self.last_rearm = -math.inf
        self.last_dry_print, self.dry_printed = 0.0, 0
        self.last_hold: HoldCause | None = HoldCause.NOT_STARTED  # the hold the state loop last saw
        self.holds = HoldLog()  # the run's holds on the stack clock, from its first published state to its end

    def fire(self, event: Event, stop_reason: str = "") -> bool:
        """Apply `event` to the state under the lock; brake now (speedJ(0), never blocks) when the transition says
        so, counted under `stop_reason`. True when it did."""
        with self.lock:
            self.state, stop = policy.transition(self.state, event)
            if stop:
                self.link.stop()
                self.kicks.fed(self.clock())
                self.stops[stop_reason] += 1
            return stop

    @property
    def publishing(self) -> bool:
        return not self.state & Hold.NOT_STARTED

    @property
    def state_fresh(self) -> bool:
        return not self.state & Hold.STATE_STALE

    @property
    def controller_gone(self) -> bool:
        return bool(self.state & Hold.CONTROLLER_GONE)

    def state_name(self) -> str:
        return state_name(self.state, self.moves_arm, self.fault, self.resume_reason)

    def hold_cause(self) -> HoldCause | None:
        """What holds the arm now, None when the controller's commands move it (in a dry run: are logged)."""
        return policy.cause(self.state, self.moves_arm, self.fault)

    def say_events(self) -> bool:
        """Say every queued link event; True when there was one."""
        said = bool(self.events)
        while self.events:
            ev = self.events.popleft()
            self.out.say(f"RTDE link {ev.kind}: {ev.message}")
        return said

    def start_run(self) -> None:
        """The run starts: state out, commands in."""
        self.fire(Event.RUN_STARTED)

    def shutdown(self, reason: str) -> None:
        """The run ends (`reason` "done" or "shutdown"): stop the arm, refuse every command from now on."""
        self.fire(Event.SHUTDOWN, reason)
        if self.seq:  # the run's end ends its last hold
            self.holds.update(self.last_t_s, None)

    def _check_hold(self) -> bool:
        """Log the hold at the last state's time; True when it changed (its status goes out at once)."""
        cause = self.hold_cause()
        if self.publishing and self.seq and cause is not HoldCause.RUN_ENDED:
            self.holds.update(self.last_t_s, cause)
        changed, self.last_hold = cause != self.last_hold, cause
        return changed

    # ------------------------------------------------------------------------------------------ reporting
    def _counts(self) -> dict:
        """The fields that the report and the status share."""
        c, link = self.counts, self.link.counters
        return {
            **{k: c[k] for k in ("states_published", "samples_missed", "max_gap_ms", "commands_received",
                                 "commands_sent")},
            "dry_run_commands": link["dry_run_commands"], "limited": self.filter.limited,
            "refused": {**{k: v for k, v in self.filter.counts().items() if k not in ("passed", "limited") and v},
                        **{k: v for k, v in self.refused.items() if v}},
            "stops": dict(self.stops), "link": dict(link), "link_epoch": self.link.epoch, "resumes": list(self.resumes),
        }

    def report(self, elapsed_s: float | None = None) -> dict:
        """The run's counters and command-to-speedJ latency, for the last line of the gateway's output."""
        with self.lock:
            lat = list(self.latencies_s)
        r = {
            "robot_ip": self.settings.robot_ip, "dry_run": self.settings.dry_run, **self._counts(),
            "robot_period_ms": round(1e3 * self.period_s, 3) if self.period_s else None,
            "max_loop_gap_ms": round(1e3 * self.max_loop_gap_s, 1), "command_to_speedj_ms": latency_stats(lat),
            "clock_offset_s": self.clock_map.offset_s, "clock_estimates": self.clock_map.estimates,
            "holds": [h.to_dict() for h in self.holds.holds],
        }
        if elapsed_s:
            r["seconds"] = round(elapsed_s, 3)
            r["state_rate_hz"] = round(self.counts["states_published"] / elapsed_s, 1)
        return r

    def status_payload(self) -> dict:
        """The gateway's status fields: counters, the robot's modes, the link, the recent latency."""
        s = self.link.last_state
        with self.lock:
            n = len(self.latencies_s)
            recent = [self.latencies_s[i] for i in range(max(0, n - STATUS_LATENCY_WINDOW), n)]
        return {
            **self._counts(), "seq": self.seq,
            "connected": self.link.is_connected(), "state_fresh": self.state_fresh, "fault": self.fault,
            "robot": s.describe() if s is not None else None,
            **{k: getattr(s, k) if s is not None else None for k in ("safety_mode", "robot_mode", "runtime_state")},
            "controller_gone": self.controller_gone, "commanding": not self.state & Hold.NO_COMMAND,
            "command_to_speedj_ms": latency_stats(recent), "resume_pending": self.resume_reason,
            "hold": None if (hold := self.hold_cause()) is None else hold.key,
            "holds": [h.to_dict() for h in self.holds.holds[-HOLDS_IN_STATUS:]],
            "link_process_pid": self.link.child_pid,
        }

    # ------------------------------------------------------------------------------------------ motion
    def command(self, u_rad_s, t_arrival: float) -> bool:
        """One decoded command [rad/s] that arrived at ``perf_counter()`` `t_arrival`: through the state's refusals
        and the filter to speedJ. True when speedJ was handed to the link."""
        with self.lock:
            self.counts["commands_received"] += 1
            live = self.state  # with what the state loop has not seen yet: a stale clock, a new link's first state
            if not self.watchdog.state_fresh():
                live |= Hold.STATE_STALE
            if self.link.last_state_epoch != self.checked_epoch:
                live |= Hold.LINK_RECHECK
            why = policy.refusal(live)
            if why is not None:
                self.refused[why] += 1
                return False
            qd = self.filter.filter(u_rad_s, self.link.last_state)
            if qd is None:
                return False
            self.watchdog.feed_command()
            if not self.link.speed_j(qd, self.settings.acceleration_rad_s2, t_arrival):
                self.refused["speed_j_failed"] += 1
                return False
            self.kicks.fed(self.clock())
            self.last_sent = (tuple(float(x) for x in qd), self.settings.acceleration_rad_s2)
            self.counts["commands_sent"] += 1
            if self.moves_arm:
                self.fire(Event.COMMAND_SENT)
            return True

    def token(self, name: str, alive: bool) -> None:
        """A service's liveliness token came (`alive`) or went; the controller's going stops the arm."""
        if alive:
            self.alive.add(name)
            if name == "controller" and self.controller_gone:
                self.fire(Event.CONTROLLER_BACK)
                self.out.say("the controller is back: its commands move the arm again")
            return
        self.alive.discard(name)
        if name == "controller":
            self.fire(Event.CONTROLLER_GONE, "controller_gone")
            self.out.say(f"the controller is gone at t={self.last_t_s:.3f} s: arm stopped, commands refused until "
                         "it is back")

    # ------------------------------------------------------------------------------------------ state loop
    def publish_state(self, s: RobotState, host_arrival_s: float, link_epoch: int) -> None:
        """Publish one robot sample, its time mapped onto the host clock."""
        if not (np.all(np.isfinite(s.q_rad)) and np.all(np.isfinite(s.qd_rad_s))
                and s.q_rad.shape == (6,) and s.qd_rad_s.shape == (6,)):
            self.out.drop("non-finite robot state", f"q={s.q_rad.tolist()} qd={s.qd_rad_s.tolist()}")
            return
        ts, last, estimates = s.timestamp_s, self.clock_map.last_robot_s, self.clock_map.estimates
        if last is not None and ts < last:
            self.out.say(f"the robot's clock restarted ({last:.3f} s -> {ts:.3f} s); t_s continues")
        self.last_t_s = self.clock_map.map(ts, host_arrival_s, link_epoch)
        if self.clock_map.estimates != estimates:
            self.out.say(f"host clock = robot clock + {self.clock_map.offset_s:.6f} s (fixed for this link)")
        self.seq += 1
        self.out.publish_state(JointState(self.seq, self.last_t_s, s.q_rad, s.qd_rad_s))
        self.counts["states_published"] += 1

    def check_resume(self, s: RobotState, fresh: bool) -> bool:
        """On a new link: hold the arm until the robot passes every check again; True when something changed."""
        epoch = self.link.last_state_epoch
        if epoch != self.checking_epoch:  # the first state of this link (which may follow another unchecked one)
            self.checking_epoch = epoch
            self.lost_state = self.last_good  # the last fresh state of the last checked link
            with self.lock:
                self.resume_reason = "pending"
                self.fire(Event.NEW_LINK, "new_link")  # the new link's first input: zero velocity
        lost = self.lost_state
        tol = None if lost is None else POSE_TOLERANCE_RAD + drift_allowance_rad(
            lost.qd_rad_s, ROBOT_WATCHDOG_S + KICK_PERIOD_S, self.settings.acceleration_rad_s2)
        verdict = resume_check(s, state_fresh=fresh, expected_q_rad=None if lost is None else lost.q_rad,
                               tolerance_rad=tol, require_playing=self.moves_arm,
                               controller_alive=not self.controller_gone)
        if verdict.ok:
            with self.lock:
                self.checked_epoch, self.resume_reason, self.last_good = epoch, None, s
                self.fire(Event.CHECKS_PASSED)
            self.resumes.append({"epoch": epoch, "checks_passed_robot_s": s.timestamp_s,
                                 "lost_robot_s": lost.timestamp_s if lost is not None else None})
            self.out.say(f"link {epoch}: {verdict.message}: " + ("commands move the arm" + (" again" if epoch > 1
                         else "") if self.moves_arm else "commands are logged (dry run)"))
            return True
        if verdict.reason == self.resume_reason:
            return False
        with self.lock:
            self.resume_reason = verdict.reason
        self.refused[f"link_check_{verdict.reason}"] += 1
        if verdict.reason not in ("no_state", "state_stale"):  # the usual first moments of a link: not news
            self.out.say(f"link {epoch}: motion waits: {verdict.message}")
        return True

    def poll(self) -> None:
        """One round of the state loop: read, publish when the robot's clock advanced, stop when need be."""
        now = self.clock()
        if self.publishing and self.last_poll is not None:  # a late round: this process did not get the CPU
            self.max_loop_gap_s = max(self.max_loop_gap_s, now - self.last_poll)
        self.last_poll = now
        # every new sample since the last round, oldest first (a late round publishes them all); the latest state
        # at least every HOUSEKEEPING_S anyway, so that a dead link or a mode change is seen
        samples = self.link.take_samples()
        s = None
        if samples or now - self.last_full_read >= HOUSEKEEPING_S:
            s = self.link.read_state()
            self.last_full_read = now
        self._take(samples, now)
        connected = self.link.is_connected()
        if connected == bool(self.state & Hold.LINK_DOWN):
            self.fire(Event.LINK_UP if connected else Event.LINK_LOST)
        force = self._check_fault(s) if s is not None else False
        fresh = self.watchdog.state_fresh(now)
        force |= self._check_freshness(fresh, now)
        if s is not None:
            if self.link.last_state_epoch != self.checked_epoch:
                force |= self.check_resume(s, fresh)
            elif fresh and s.connected and self.fault is None:
                self.last_good = s
        force |= self._check_commands(fresh, now)
        force |= self._check_hold()
        if not force and now - self.last_housekeeping < HOUSEKEEPING_S:
            return
        self.last_housekeeping = now
        force |= self.say_events()
        if not self.moves_arm:
            self._say_dry_run(now)
        self.out.status(force)

    def _take(self, samples: list[tuple[RobotState, float, int]], now: float) -> None:
        """Feed the watchdog every sample, count the robot periods that never arrived, publish the new ones."""
        for sample, host_s, epoch in samples:
            if epoch != self.seen_epoch:  # a new link: its first sample follows no other
                self.seen_epoch, self.last_seen_ts = epoch, None
            if self.last_seen_ts is not None and sample.timestamp_s > self.last_seen_ts:
                delta = sample.timestamp_s - self.last_seen_ts
                self.period_s = delta if self.period_s is None else min(self.period_s, delta)
                missed = int(round(delta / self.period_s)) - 1  # robot periods whose sample never came (a starved CPU)
                if self.publishing and missed > 0:
                    self.counts["samples_missed"] += missed
                    self.counts["max_gap_ms"] = max(self.counts["max_gap_ms"], int(round(1e3 * delta)))
            self.last_seen_ts = sample.timestamp_s
            if self.watchdog.feed_state(sample.timestamp_s, now) and self.publishing:
                self.publish_state(sample, host_s, epoch)

    def _check_fault(self, s: RobotState) -> bool:
        """Stop when the robot leaves normal / running / playing; True when its readiness changed."""
        reason = s.motion_refusal(require_playing=self.moves_arm)
        if reason == self.fault:
            return False
        with self.lock:
            self.fault = reason
            self.fire(Event.READY if reason is None else Event.FAULT, "fault")
        if reason is not None:
            self.counts["faults"] += 1
            self.out.say(f"robot not ready for motion: {s.describe()}; arm stopped, commands refused")
        else:
            self.out.say(f"robot ready for motion again ({s.describe()})")
        return True

    def _check_freshness(self, fresh: bool, now: float) -> bool:
        """Stop when the robot's clock stopped advancing; True when the freshness changed."""
        if fresh == self.state_fresh:
            return False
        self.fire(Event.STATE_FRESH if fresh else Event.STATE_STALE, "state_stale")
        if not fresh:
            self.counts["stale"] += 1
            self.out.say(f"robot state stale ({self.watchdog.check(now).describe()}): arm stopped, no state "
                         "published, commands refused")
        else:
            self.out.say("robot state fresh" + (" again" if self.counts["stale"] else "") + " (the robot's clock "
                         "advances)")
        return True

    def _check_commands(self, fresh: bool, now: float) -> bool:
        """Stop when commands stopped coming while commanding (True then); kick the robot-side watchdog whenever
        nothing else went to the robot for KICK_PERIOD_S, commanding or not: only a dead gateway or link trips it;
        ask for a re-arm when the robot ended the control script (a protective stop cleared, the watchdog tripped)."""
        verdict = self.watchdog.check(now)
        with self.lock:
            if fresh and self.fault == "runtime_state" and now - self.last_rearm > REARM_SPACING_S:
                self.last_rearm = now
                self.link.rearm()
            stopped = "command_stale" in verdict.reasons and self.fire(Event.COMMAND_STALE, "command_stale")
            if stopped:
                self.out.say(f"{verdict.describe()}: arm stopped")
            if fresh and self.kicks.kick_due(now):
                self.kicks.fed(now)
                self.link.kick_watchdog()
        return stopped

    def _say_dry_run(self, now: float) -> None:
        """In a dry run: say how many commands were logged instead of sent, every 2 s at most."""
        n = self.link.counters["dry_run_commands"]
        if n > self.dry_printed and (self.dry_printed == 0 or now - self.last_dry_print > 2.0):
            qd, acc = self.last_sent if self.last_sent is not None else ("?", "?")
            self.out.say(f"dry run: {n} commands logged, none sent; last speedJ({list(qd)}, {acc}) not called")
            self.dry_printed, self.last_dry_print = n, now
