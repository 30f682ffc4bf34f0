"""`fasm ur-gateway`: a UR5 over RTDE as the plant of the distributed stack, on the sim's keys (docs/REAL_CELL.md);
a thin Zenoh shell around the command path, the start-up checks and the supervised link process.

``JointState`` out at the robot's rate, only when its timestamp advanced, ``t_s`` on the host's clock (the stack
clock of a real cell); ``JointVelocityCommand`` in, through the command path to ``speedJ``; ``ServiceStatus`` twice a
second and on every change, ``"done"`` after ``duration_s``; the last stdout line is ``fasm ur-gateway: report
{...}``. With a cell or scenario it waits for the controller (and the observer when there is anything to observe,
up to 3 s for a recorder) before its first state, so all share its first ``t_s``, and refuses to start (exit 1, the
arm unmoved) when the controller plans with other caps than its speedJ's; with a scenario it checks that the arm
stands at the start pose (it never moves it there) and runs for the task's duration."""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from fasm import logs
from fasm.command_policy import check_start_pose, services_to_wait_for
from fasm.errors import FasmError
from fasm.keys import Keys
from fasm.messages import JointState, JointVelocityCommand, ServiceStatus
from fasm.node import ServiceNode
from fasm.transport import Connection
from fasm.ur_gateway.command_path import ROBOT_WATCHDOG_S, CommandPath
from fasm.ur_gateway.link import LinkOptions
from fasm.ur_gateway.link_process import SupervisedLink
from fasm.ur_gateway.robot import CORE_LOGGER
from fasm.ur_gateway.startup import GatewaySettings, caps_refusal

if TYPE_CHECKING:
    from fasm.cell import Run

SERVICE = "ur-gateway"
PAUSE_MAX_S = 0.002  # the state loop runs at least this often, for its stops and kicks (it wakes on every sample)
FIRST_CONNECT_TIMEOUT_S = 15.0  # give up at start when the robot does not answer this long
FIRST_STATE_TIMEOUT_S = 2.0  # then wait this long for the robot's clock to advance
START_TIMEOUT_S = 60.0  # with a scenario: wait this long for the controller
OPTIONAL_WAIT_S = 3.0  # with a scenario: then wait this long for the recorder, if there is one
CONTROLLER_STATUS_TIMEOUT_S = 10.0  # then this long for the controller's status (twice a second) to check its caps
STOP_TIMEOUT_S = 2.0


class _Gateway:
    """The Zenoh shell: the command path's outputs on the node's keys, its inputs from the node's subscriptions,
    and the start sequence, the run and the shutdown around its state loop."""

    def __init__(self, node: ServiceNode, settings: GatewaySettings) -> None:
        self.node, self.settings = node, settings
        # ur_rtde runs in a supervised child process: its crashes and hangs cost a new child, never this process
        options = LinkOptions(settings.robot_ip, frequency_hz=settings.frequency_hz, dry_run=settings.dry_run,
                              watchdog_min_frequency_hz=1.0 / ROBOT_WATCHDOG_S,
                              state_timeout_s=settings.state_timeout_s)
        self.link = SupervisedLink(options, on_event=lambda ev: self.core.events.append(ev))  # said by the state loop
        self.core = CommandPath(self.link, settings, self)
        self.state_pub = node.publisher(node.keys.joint_state, realtime=True)
        self.controller_config: dict | None = None  # the caps the controller announces in its status
        self.last_status = -math.inf
        self.subs: list = []

    # ------------------------------------------------------------------------------------------ outputs
    def say(self, text: str) -> None:
        logging.getLogger(f"fasm.{SERVICE}").info(text)

    def publish_state(self, msg: JointState) -> None:
        self.state_pub.put(msg.encode())

    def drop(self, reason: str, detail: str) -> None:
        self.node.count_drop(reason, detail)

    def status(self, force: bool = False, state: str | None = None, **extra) -> None:
        """The status at most every STATUS_PERIOD_S (at once when `force`d), with the command path's counters."""
        now = time.monotonic()
        if not force and now - self.last_status < ServiceNode.STATUS_PERIOD_S:
            return
        self.last_status = now
        payload = self.core.status_payload()
        payload.update(extra)
        self.node.publish_status(state or self.core.state_name(), self.core.last_t_s, force=True, **payload)

    def fail(self, text: str) -> int:
        """Say why the gateway gives up, publish the "failed" status; the exit status 1."""
        self.say(f"error: {text}")
        self.status(force=True, state="failed")
        return 1

    # ------------------------------------------------------------------------------------------ inputs
    def on_command(self, sample) -> None:
        t_arrival = time.perf_counter()
        msg = self.node.decode(JointVelocityCommand, sample)
        if msg is not None:
            self.core.command(msg.u_rad_s, t_arrival)

    def on_token(self, sample) -> None:
        kind = self.node.zenoh.SampleKind
        if sample.kind in (kind.PUT, kind.DELETE):
            self.core.token(str(sample.key_expr).rsplit("/", 1)[-1], alive=sample.kind == kind.PUT)

    def on_controller_status(self, sample) -> None:
        msg = self.node.decode(ServiceStatus, sample)
        if msg is None:
            return
        try:
            config = json.loads(msg.config_json) if msg.config_json.strip() else {}
        except ValueError:
            config = None
        if not isinstance(config, dict):
            self.node.count_drop("controller status whose config_json is not a JSON object", msg.config_json[:80])
            config = {}
        self.controller_config = config

    # ------------------------------------------------------------------------------------------ the sequence
    def wait(self, until: Callable[[], bool], timeout_s: float,
             failure: Callable[[], str] | None = None) -> int | None:
        """Run the state loop (the link fresh, the robot-side watchdog kicked) until `until()` holds: None then.
        0 when the node was asked to stop. At `timeout_s`: 1 after failing with `failure()`, or None when the wait
        was optional (no `failure`)."""
        t0 = time.monotonic()
        while not until():
            if self.node.stop.is_set():
                return 0
            if time.monotonic() - t0 > timeout_s:
                return None if failure is None else self.fail(failure())
            self.core.poll()
            self.link.wait_state(PAUSE_MAX_S)
        return None

    def connect(self) -> int | None:
        """The link, off the real-time path (the supervisor starts link processes until one is up), and its first
        fresh state; None when up, else the exit status."""
        self.link.start()
        t0 = time.monotonic()
        while self.link.epoch == 0:
            self.status(state="connecting")
            self.core.say_events()
            if self.node.stop.wait(0.01):
                return 0
            if time.monotonic() - t0 > FIRST_CONNECT_TIMEOUT_S:
                last = self.link.events[-1].message if self.link.events else "no answer"
                return self.fail(f"cannot reach the robot at {self.settings.robot_ip} within "
                                 f"{FIRST_CONNECT_TIMEOUT_S:.0f} s ({last}); is it on, in remote control, on this "
                                 "network?")
        return self.wait(lambda: self.core.state_fresh and self.link.last_state is not None, FIRST_STATE_TIMEOUT_S,
                         lambda: "connected, but the robot's timestamp does not advance")

    def subscribe(self, with_cell: bool) -> None:
        """Commands in, the liveliness of the others, and with a cell the controller's status; then announce."""
        keys, session = self.node.keys, self.node.session
        self.subs.append(session.declare_subscriber(keys.command, self.on_command))
        self.subs.append(session.liveliness().declare_subscriber(keys.alive("*"), self.on_token, history=True))
        if with_cell:
            self.subs.append(session.declare_subscriber(keys.status("controller"), self.on_controller_status))
        self.node.announce()

    def wait_for_stack(self, needed: list[str]) -> int | None:
        """With a cell or scenario: the services needed, the caps the controller plans with, up to
        OPTIONAL_WAIT_S for a recorder; None when the run may start, else the exit status."""
        alive = self.core.alive
        self.say(f"waiting for {', '.join(needed)}")
        code = self.wait(lambda: set(needed) <= alive, START_TIMEOUT_S, lambda: (
            f"gave up waiting for {', '.join(sorted(set(needed) - alive))} after {START_TIMEOUT_S:.0f} s"))
        if code is not None:
            return code
        # the controller must plan with the acceleration speedJ drives the arm at, or its barrier rows count on a
        # recovery the arm cannot make (or waste one it can)
        self.say("waiting for the controller's status (the caps it plans with)")
        code = self.wait(lambda: self.controller_config is not None, CONTROLLER_STATUS_TIMEOUT_S, lambda: (
            f"no status from the controller within {CONTROLLER_STATUS_TIMEOUT_S:.0f} s, so the caps it plans with "
            f"are unknown; is it a controller of this version on {self.node.keys.status('controller')}?"))
        if code is not None:
            return code
        got = self.controller_config or {}
        refusal = caps_refusal(got, self.settings.caps)
        if refusal:
            return self.fail(f"{refusal}; the arm was not moved")
        self.say(f"the controller plans with the gateway's acceleration cap, {got['accel_limit_rad_s2']} rad/s^2 "
                 f"({got.get('accel_limit_source')}), and its speed cap, {got['max_speed_rad_s']} rad/s")
        return self.wait(lambda: "recorder" in alive, OPTIONAL_WAIT_S)

    def run(self, duration_s: float | None, with_cell: bool) -> bool:
        """The run: state out, commands in, until `duration_s` (True then) or a stop (False). A controller that
        came back (or changed) must plan with the same caps as the one checked, or the run fails (_Failed)."""
        self.core.start_run()
        end = time.monotonic() + duration_s if duration_s else math.inf
        self.say("running: joint state out, commands in" + (f" for {duration_s:.1f} s" if duration_s else ""))
        self.status(force=True)
        checked = self.controller_config

        def over() -> bool:
            nonlocal checked
            config = self.controller_config
            if with_cell and config is not None and config is not checked:
                checked = config
                refusal = caps_refusal(config, self.settings.caps)
                if refusal:
                    raise _Failed(f"{refusal}; the arm was stopped")
            return time.monotonic() >= end

        return self.wait(over, math.inf) is None

    def finish(self, finished: bool, t_run: float | None) -> None:
        """Stop the arm (speedStop) and close the link, report."""
        self.core.shutdown("done" if finished else "shutdown")
        for sub in self.subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001
                pass
        elapsed = time.monotonic() - t_run if t_run is not None else None
        stopped = self.link.close(STOP_TIMEOUT_S)  # before the report: the last latencies come with it
        report = self.core.report(elapsed)
        report["speed_stop"] = stopped
        if finished:
            self.status(force=True, state="done", progress=1.0, report=report)
            self.say(f"done after {elapsed:.1f} s: arm stopped")
        self.core.say_events()
        logs.report(SERVICE, report)


class _Failed(FasmError):
    """The run cannot go on: the message says why."""


def _say_settings(gw: _Gateway, settings: GatewaySettings, duration_s: float | None, with_cell: bool) -> None:
    gw.say(f"robot {settings.robot_ip}{' (DRY RUN: speedJ is never called)' if settings.dry_run else ''}, "
           f"speedJ caps: {settings.caps.describe()}, command timeout {settings.command_timeout_s} s, state timeout "
           f"{settings.state_timeout_s} s" + (f", {duration_s:.1f} s run" if duration_s else ""))
    if not with_cell:
        gw.say("no cell or scenario given: the gateway neither waits for the controller nor checks the caps it "
               "plans with (a bench run; a cell's stack gives one: `fasm up CELL_OR_SCENARIO --plant ur`)")


def main(conn: Connection, keys: Keys, settings: GatewaySettings, run: Run | None = None) -> int:
    """`fasm ur-gateway` on `run`'s cell or scenario (None: a bench run, no stack to wait for)."""
    logs.configure(SERVICE, quiet=(CORE_LOGGER,))  # the gateway tells the core's events itself, in its own words
    cell, scenario = (run.cell, run.scenario) if run is not None else (None, None)
    q_start = None
    if scenario is not None:  # pinocchio's model, loaded only for a start pose to check
        from fasm.robot import ur5
        from fasm.scenario import initial_configuration

        q_start = initial_configuration(scenario, ur5())
    duration_s = settings.duration_s or (scenario.task.duration_s if scenario is not None else None)
    with ServiceNode(SERVICE, conn, keys) as node:
        gw = _Gateway(node, settings)
        finished = False
        t_run = None
        try:
            _say_settings(gw, settings, duration_s, cell is not None)
            code = gw.connect()
            if code is not None:
                return code
            s = gw.link.last_state
            assert s is not None, "connect() returns None only once the link has a fresh state"
            gw.say(f"robot state: {s.describe()}, q={np.round(s.q_rad, 4).tolist()}")
            if q_start is not None:
                gw.say(check_start_pose(q_start, s.q_rad, settings.dry_run))
            gw.subscribe(cell is not None)
            if cell is not None:
                code = gw.wait_for_stack(services_to_wait_for(scenario, cell))
                if code is not None:
                    return code
            t_run = time.monotonic()
            finished = gw.run(duration_s, cell is not None)
            return 0
        except FasmError as e:  # _Failed, a start pose elsewhere: said, the "failed" status out, exit 1
            return gw.fail(str(e))
        finally:
            gw.finish(finished, t_run)
