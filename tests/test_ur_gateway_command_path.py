"""The gateway's command path without Zenoh or a robot: a fake link, a recorder for its outputs, a hand-set clock.
Which commands reach speedJ, when the arm is stopped and why, what is published, and the start-up checks."""

from __future__ import annotations

from collections import Counter, deque
from types import SimpleNamespace

import numpy as np
import pytest

from fasm.ur_gateway.command_path import KICK_PERIOD_S, CommandPath
from fasm.ur_gateway.robot import RobotState
from fasm.command_policy import services_to_wait_for
from fasm.holds import HoldCause
from fasm.cell import Cap, Caps
from fasm.ur_gateway.startup import GatewaySettings

Q0 = (0.1, -1.5, 1.5, -1.5, -1.5, 0.0)


class FakeLink:
    """The link process as the command path sees it: samples queued by the test, every control call recorded."""

    def __init__(self) -> None:
        self.epoch = 1
        self.last_state: RobotState | None = None
        self.last_state_epoch = 0
        self.latencies_s: deque[float] = deque()
        self.child_pid = None
        self.counters: Counter = Counter()
        self.calls: list[tuple] = []
        self._state: RobotState | None = None
        self._state_epoch = 0
        self._pending: list = []

    def sample(self, t_robot_s: float, q=Q0, epoch: int = 1, **modes) -> None:
        kw = dict(safety_mode=1, robot_mode=7, runtime_state=2)
        kw.update(modes)
        s = RobotState(t_robot_s, np.array(q, dtype=float), np.zeros(6), **kw)
        self._state, self._state_epoch = s, epoch
        self._pending.append((s, 5000.0 + t_robot_s, epoch))

    def is_connected(self) -> bool:
        return self._state is not None

    def read_state(self) -> RobotState | None:
        self.last_state, self.last_state_epoch = self._state, self._state_epoch
        return self._state

    def take_samples(self) -> list:
        out, self._pending = self._pending, []
        return out

    def speed_j(self, qd_rad_s, acceleration_rad_s2: float, t_arrival: float | None = None) -> bool:
        self.calls.append(("speed_j", tuple(float(x) for x in qd_rad_s), acceleration_rad_s2))
        return True

    def stop(self, deceleration_rad_s2: float | None = None) -> bool:
        self.calls.append(("stop",))
        return True

    def kick_watchdog(self) -> bool:
        self.calls.append(("kick",))
        return True

    def rearm(self) -> bool:
        self.calls.append(("rearm",))
        return True

    def kinds(self) -> list[str]:
        return [c[0] for c in self.calls]


class Recorder:
    """The command path's outputs, kept."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.states: list = []
        self.drops: list[tuple[str, str]] = []
        self.statuses: list[bool] = []

    def say(self, text: str) -> None:
        self.lines.append(text)

    def publish_state(self, msg) -> None:
        self.states.append(msg)

    def drop(self, reason: str, detail: str) -> None:
        self.drops.append((reason, detail))

    def status(self, force: bool) -> None:
        self.statuses.append(force)


class Cell:
    """A command path on a fake link with its clock in the test's hands; `t` is local time, `t_robot` the robot's."""

    def __init__(self, **settings) -> None:
        self.t = 100.0
        self.t_robot = 10.0
        self.link = FakeLink()
        self.out = Recorder()
        self.path = CommandPath(self.link, GatewaySettings("127.0.0.9", **settings), self.out, clock=lambda: self.t)

    def tick(self, dt: float = 0.002, advance: bool = True, **sample) -> None:
        """One robot period: the clock moves on, a sample comes (its timestamp advanced unless not `advance`)."""
        self.t += dt
        if advance:
            self.t_robot += dt
        self.link.sample(self.t_robot, **sample)
        self.path.poll()

    def command(self, u=(0.1,) * 6) -> bool:
        return self.path.command(np.array(u, dtype=float), t_arrival=0.0)


def running(**settings) -> Cell:
    """A cell whose first link passed its checks and whose run started."""
    c = Cell(**settings)
    c.tick()
    c.path.start_run()
    c.link.calls.clear()
    return c


def test_commands_wait_for_the_run_and_the_checked_link_then_reach_speedj_with_the_acceleration_cap():
    c = Cell(caps=Caps(Cap(2.0, "test"), Cap(0.6, "test")))
    assert not c.command()
    assert c.path.refused["not_started"] == 1
    c.path.start_run()
    assert not c.command()  # no robot state yet: the robot's clock is not known to advance
    assert c.path.refused["state_stale"] == 1
    c.tick()  # the first sample of link 1: speedJ(0) first, then the checks pass
    assert c.link.kinds()[0] == "stop" and c.path.stops["new_link"] == 1
    assert any(line.startswith("link 1: ") and "commands move the arm" in line for line in c.out.lines)
    c.link.calls.clear()
    assert c.command((0.1, -0.2, 0.0, 0.3, 0.0, 0.05))
    assert c.link.calls == [("speed_j", (0.1, -0.2, 0.0, 0.3, 0.0, 0.05), 2.0)]
    assert c.path.counts["commands_sent"] == 1 and c.path.status_payload()["commanding"]
    assert c.path.state_name() == "commanding"


def test_a_fast_command_is_scaled_to_the_speed_cap_and_a_nan_one_never_reaches_speedj():
    c = running(caps=Caps(Cap(1.4, "test"), Cap(0.6, "test")))
    assert c.command((1.2, -0.6, 0, 0, 0, 0))
    assert c.link.calls == [("speed_j", (0.6, -0.3, 0.0, 0.0, 0.0, 0.0), 1.4)]
    c.link.calls.clear()
    assert not c.command((float("nan"), 0, 0, 0, 0, 0))
    assert c.link.calls == [] and c.path.filter.counts()["non_finite"] == 1


def test_commands_that_stop_coming_stop_the_arm_once():
    c = running(command_timeout_s=0.1)
    assert c.command()
    for _ in range(49):  # 98 ms: within the timeout
        c.tick()
    assert "stop" not in c.link.kinds()
    for _ in range(5):
        c.tick()
    assert c.link.kinds().count("stop") == 1 and c.path.stops["command_stale"] == 1
    assert not c.path.status_payload()["commanding"]
    assert any(line.startswith("no command for 0.10") and line.endswith("arm stopped") for line in c.out.lines)


def test_a_robot_clock_that_stops_advancing_stops_the_arm_and_nothing_is_published():
    c = running(state_timeout_s=0.05)
    assert c.command()
    published = len(c.out.states)
    for _ in range(30):  # 60 ms of samples whose timestamp does not advance
        c.tick(advance=False)
    assert c.path.stops["state_stale"] == 1 and not c.path.state_fresh
    assert len(c.out.states) == published
    assert not c.command() and c.path.refused["state_stale"] == 1
    c.tick()
    assert c.path.state_fresh and len(c.out.states) == published + 1


def test_states_are_published_once_per_robot_period_on_the_host_clock():
    c = running()
    n = len(c.out.states)
    c.tick()
    c.tick(advance=False)  # the same robot timestamp again: not news
    c.tick()
    msgs = c.out.states[n:]
    assert len(msgs) == 2 and msgs[1].seq == msgs[0].seq + 1
    offset = c.path.clock_map.offset_s
    assert msgs[1].t_s == pytest.approx(c.t_robot + offset, abs=1e-9)
    assert msgs[1].t_s - msgs[0].t_s == pytest.approx(0.002, abs=1e-9)  # exactly the robot's own step


def test_a_fault_stops_the_arm_and_the_filter_refuses_motion_until_the_robot_is_ready():
    c = running()
    assert c.command()
    c.tick(safety_mode=3)
    assert c.path.fault == "safety_mode" and c.path.stops["fault"] == 1
    assert c.path.state_name() == "robot not ready (safety_mode)"
    assert not c.command() and c.path.filter.counts()["safety_mode"] == 1
    c.tick()
    assert c.path.fault is None and c.command()


def test_a_control_script_the_robot_ended_is_rearmed_at_most_every_two_seconds_while_the_state_is_fresh():
    c = running()

    def rearms_after(seconds: float, dt: float = 0.002, **sample) -> int:
        for _ in range(int(round(seconds / dt))):
            c.tick(dt=dt, **sample)
        return c.link.kinds().count("rearm")

    assert rearms_after(0.002, runtime_state=1) == 1 and c.path.fault == "runtime_state"
    assert rearms_after(1.9, runtime_state=1) == 1  # 1.9 s on: not yet
    assert rearms_after(0.2, runtime_state=1) == 2  # 2.1 s on
    assert rearms_after(3.0, dt=0.5, advance=False, runtime_state=1) == 2  # a frozen clock: not into a dead link
    assert rearms_after(3.0, safety_mode=3, runtime_state=1) == 2  # a protective stop not yet cleared
    assert rearms_after(0.002, runtime_state=1) == 3  # cleared: at once, more than two seconds since the last
    assert rearms_after(3.0) == 3 and c.path.fault is None  # playing: nothing to re-arm


def test_a_robot_that_scales_its_speed_down_is_not_commanded_until_it_runs_at_full_speed_again():
    """The pendant's speed slider below 100 %: speedJ would move the arm slower than the controller plans."""
    c = running()
    assert c.command()
    c.tick(speed_scaling=0.5)
    assert c.path.fault == "speed_scaling" and c.path.stops["fault"] == 1
    assert c.path.hold_cause() is HoldCause.SPEED_SCALED
    assert not c.command() and c.path.filter.counts()["speed_scaling"] == 1
    assert any("speed scaling 50 %" in line for line in c.out.lines)
    c.tick(speed_scaling=0.995)  # within rounding of full speed
    assert c.path.fault is None and c.command()


def test_a_new_link_stops_the_arm_and_motion_waits_until_the_arm_is_where_the_old_link_left_it():
    c = running()
    c.tick(q=Q0, epoch=2)  # link 2, the arm where it was
    assert c.path.stops["new_link"] == 2 and c.path.checked_epoch == 2
    moved = (Q0[0] + 0.2,) + Q0[1:]
    c.tick(q=moved, epoch=3)  # link 3: joint 0 moved by 0.2 rad while the link was down
    assert c.path.resume_reason == "pose_moved" and c.path.refused["link_check_pose_moved"] == 1
    assert any("link 3: motion waits: the arm is at" in line and "joint 0 differs" in line for line in c.out.lines)
    assert not c.command() and c.path.refused["link_recheck"] == 1
    c.tick(q=Q0, epoch=3)  # moved back
    assert c.path.resume_reason is None and c.path.checked_epoch == 3 and c.command()
    assert [r["epoch"] for r in c.path.resumes] == [1, 2, 3]


def test_the_controller_going_stops_the_arm_and_its_return_lets_its_commands_through():
    c = running()
    c.path.token("controller", alive=True)
    assert c.command()
    c.path.token("controller", alive=False)
    assert c.link.kinds()[-1] == "stop" and c.path.stops["controller_gone"] == 1
    assert not c.command() and c.path.refused["controller_gone"] == 1
    c.path.token("controller", alive=True)
    assert c.command() and "controller" in c.path.alive


def test_the_robot_side_watchdog_is_kicked_after_a_kick_period_without_other_input():
    c = running()
    assert c.command()
    c.link.calls.clear()
    c.tick(dt=KICK_PERIOD_S / 2)
    assert "kick" not in c.link.kinds()
    c.tick(dt=KICK_PERIOD_S / 2 + 1e-6)
    assert c.link.kinds() == ["kick"]


def test_shutdown_stops_the_arm_and_refuses_every_command_after():
    c = running()
    assert c.command()
    c.path.shutdown("done")
    assert c.link.kinds()[-1] == "stop" and c.path.stops["done"] == 1 and c.path.state_name() == "stopping"
    assert not c.command() and c.path.refused["shutdown"] == 1
    report = c.path.report(elapsed_s=1.0)
    assert report["commands_received"] == 2 and report["commands_sent"] == 1
    assert report["refused"] == {"shutdown": 1} and report["stops"] == {"new_link": 1, "done": 1}


def test_a_dry_run_needs_no_playing_program_and_hands_its_commands_to_the_link():
    c = Cell(dry_run=True)
    c.tick(runtime_state=1)  # no control script plays in a dry run
    c.path.start_run()
    assert c.path.fault is None and c.path.checked_epoch == 1
    c.link.calls.clear()
    assert c.command() and not c.path.status_payload()["commanding"] and c.link.kinds() == ["speed_j"]  # the link logs it (DryRunLink)
    assert c.path.state_name() == "dry run" and c.path.latencies_s is c.link.latencies_s


# ----------------------------------------------------------------------------------------------- start-up checks
def test_a_real_arm_waits_for_the_observer_when_there_is_anything_to_observe():
    from fasm.cell import SCENARIO_SENSORS, PerceptionSensor

    camera, own = (PerceptionSensor("camera"),), SCENARIO_SENSORS
    scenario = SimpleNamespace(obstacles=[]), SimpleNamespace(obstacles=["sphere"])
    both = ["controller", "observer"]
    assert services_to_wait_for(scenario[0], SimpleNamespace(perception=own)) == ["controller"]  # nothing to observe
    assert services_to_wait_for(scenario[1], SimpleNamespace(perception=own)) == both  # its obstacles, played
    assert services_to_wait_for(scenario[0], SimpleNamespace(perception=own + camera)) == both  # the cell's camera
    assert services_to_wait_for(None, SimpleNamespace(perception=camera)) == both
    assert services_to_wait_for(None, SimpleNamespace(perception=())) == ["controller"]


def test_the_status_names_what_holds_the_arm_and_goes_out_at_once_when_that_changes():
    """Not started, then no command yet, then free; a stopped program, re-uploaded, then free at the next command;
    a protective stop; the run's end. Each change forces a status (the phantom player waits on it)."""
    from fasm.holds import HoldCause

    c = Cell()
    c.tick()
    assert c.path.hold_cause() is HoldCause.NOT_STARTED and c.path.status_payload()["hold"] == "not_started"
    c.path.start_run()
    c.out.statuses.clear()
    c.tick()
    assert c.path.hold_cause() is HoldCause.NO_COMMAND and c.out.statuses == [True]
    seen = []
    for step in ("command", dict(runtime_state=1), dict(runtime_state=1), {}, "command", dict(safety_mode=3), {},
                 "command"):
        if step == "command":
            assert c.command()
            c.out.statuses.clear()
            c.tick()
        else:
            c.out.statuses.clear()
            c.tick(**step)
        seen.append((c.path.status_payload()["hold"], any(c.out.statuses)))  # a forced status went out
    assert seen == [(None, True), ("program_stopped", True), ("program_stopped", False), ("no_command", True),
                    (None, True), ("safety_stop", True), ("no_command", True), (None, True)]
    c.path.shutdown("done")
    assert c.path.hold_cause() is HoldCause.RUN_ENDED
    # every hold of the run on the stack clock, from its first state to its end (the phantom player's start-up wait
    # and the stopped program among them), in the status and the report
    holds = c.path.status_payload()["holds"]
    assert [[c for c, _ in h["causes"]] for h in holds] == [["no_command"], ["program_stopped", "no_command"],
                                                            ["safety_stop", "no_command"]]
    assert holds[0]["start_s"] == pytest.approx(c.out.states[0].t_s) and all(h["end_s"] for h in holds)
    assert c.path.report()["holds"] == holds
    dry = running(dry_run=True)
    dry.tick(runtime_state=1)  # a dry run needs no program: its commands are logged, so nothing holds it
    assert dry.path.hold_cause() is None
