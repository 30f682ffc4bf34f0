"""`fasm controller` as a process behind the router: one command and one diagnostics per joint state, braking on
stale inputs (a silent plant in realtime, an old obstacle estimate), counted in diagnostics and status."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from zenoh_fixtures import (  # noqa: F401
    Inbox, client, hard_timeout, keys, reliable_publisher, router, service, status_extra,
)

from fasm.controller.mpc import FasmController, Reference
from fasm.messages import (
    ControllerDiagnostics, JointState, JointVelocityCommand, ObstacleEstimateMessage, ReferencePose, ServiceStatus,
)
from fasm.robot import ur5
from fasm.scenario import load_scenario
from fasm.scenario import initial_configuration
from fasm.status import StepStatus

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`

TEST_TIMEOUT_S = 40.0
SCENARIO = "exp1-small-fast"
U_MAX = 0.6  # [rad/s], the scenario's u_max_rad_s
TS_S = 0.04
REPLY_S = 5.0  # the most a single command may take to come back (the first step warms the solver up)


@pytest.fixture(scope="module")
def q0() -> np.ndarray:
    sc = load_scenario(SCENARIO)
    assert sc.cell.controller.u_max_rad_s == U_MAX and sc.cell.controller.ts_s == TS_S
    assert sc.cell.controller.accel_limit_rad_s2 is None  # so braking_command is a full stop: zeros
    return initial_configuration(sc, ur5())


class Loop:
    """The test as the plant: publish a state, wait for the command answering it, integrate it over ts."""

    def __init__(self, client, keys, q0: np.ndarray) -> None:
        plant = client("sim")  # only the plant (sim or gateway) may put on fasm/*/state/**
        self.session = plant
        self.commands = Inbox(plant, keys.command, JointVelocityCommand)
        self.diagnostics = Inbox(plant, keys.diagnostics, ControllerDiagnostics)
        self.status = Inbox(plant, keys.status("controller"), ServiceStatus)
        self.state_pub = reliable_publisher(plant, keys.joint_state)
        self.estimate_pub = reliable_publisher(client("observer"), keys.estimate(0))  # the observer's key
        self.q = q0.copy()
        self.seq = 0

    def t(self) -> float:
        return self.seq * TS_S

    def step(self) -> JointVelocityCommand:
        self.seq += 1
        seq = self.seq
        self.state_pub.put(JointState(seq, self.t(), self.q, np.zeros(6)).encode())
        assert self.commands.wait_for(lambda ms: any(m.state_seq == seq for m in ms), REPLY_S), f"no command for state {seq}"
        assert self.diagnostics.wait_for(lambda ms: any(m.state_seq == seq for m in ms), REPLY_S), f"no diagnostics for state {seq}"
        cmd = [m for m in self.commands.messages if m.state_seq == seq][-1]
        self.q = self.q + TS_S * cmd.u_rad_s
        return cmd

    def diagnostics_for(self, seq: int) -> ControllerDiagnostics:
        return [d for d in self.diagnostics.messages if d.state_seq == seq][-1]

    def publish_estimate(self, t_meas_s: float, position: np.ndarray) -> None:
        D = np.concatenate([position, np.zeros(6)])  # at rest: position, velocity, acceleration
        self.estimate_pub.put(ObstacleEstimateMessage(1, t_meas_s + TS_S, 0, t_meas_s, TS_S, 0.0866, 0.0426, D).encode())


def test_lockstep_answers_every_state_once(client, keys, service, q0):
    ctl = service("controller", SCENARIO, "--lockstep", keys=keys, user="controller")
    loop = Loop(client, keys, q0)
    robot, sc = ur5(), load_scenario(SCENARIO)
    target = np.asarray(sc.task.legs[0].position_m)
    err0 = np.linalg.norm(robot.kinematics(q0).ee_pos_W - target)
    n = 30
    for _ in range(n):
        loop.step()
    assert not loop.commands.wait_count(n + 1, 0.5), "more commands than states (lockstep has no stale-state braking)"
    cmds, diags = loop.commands.messages, loop.diagnostics.messages
    assert [c.state_seq for c in cmds] == list(range(1, n + 1))
    assert [d.state_seq for d in diags] == list(range(1, n + 1))
    assert [c.seq for c in cmds] == [d.seq for d in diags] == list(range(1, n + 1))
    for c, d in zip(cmds, diags):
        assert c.t_s == pytest.approx(c.state_seq * TS_S)
        assert np.abs(c.u_rad_s).max() <= U_MAX + 1e-9
        np.testing.assert_array_equal(d.u_rad_s, c.u_rad_s)
        assert not d.braking and d.stale == "" and d.n_obstacles == 0
        assert d.status is StepStatus.SOLVED and d.qp_status and d.latency_ms >= 0
    assert max(np.abs(c.u_rad_s).max() for c in cmds) > 0.05, "the arm was never driven"
    err = np.linalg.norm(robot.kinematics(loop.q).ee_pos_W - target)
    assert err < err0 - 0.02, f"closed loop over {n * TS_S:.1f} s: error {err0:.3f} m -> {err:.3f} m"
    assert loop.commands.errors == loop.diagnostics.errors == []
    assert ctl.stop() == 0, ctl.log()


def test_an_old_obstacle_estimate_gives_a_braking_command(client, keys, service, q0):
    ctl = service("controller", SCENARIO, "--lockstep", "--estimate-max-age-s", "0.25", keys=keys, user="controller")
    loop = Loop(client, keys, q0)
    far = np.array([2.0, 2.0, 2.0])  # nowhere near the arm: only its age matters
    assert np.abs(loop.step().u_rad_s).max() > 0.05  # moving before any estimate

    loop.publish_estimate(loop.t() + TS_S - 1.0, far)  # measured 1 s before the next state
    for _ in range(20):  # the estimate and the states travel on different keys: wait until it is in use
        cmd = loop.step()
        d = loop.diagnostics_for(loop.seq)
        if d.n_obstacles == 1:
            break
    assert d.n_obstacles == 1, "the controller never used the estimate"
    assert d.stale == "obstacle 0" and d.braking
    np.testing.assert_array_equal(cmd.u_rad_s, np.zeros(6))
    np.testing.assert_array_equal(d.u_rad_s, np.zeros(6))
    stale_steps = 0
    for _ in range(3):  # it stays stale while no newer estimate comes
        cmd = loop.step()
        stale_steps += 1
        assert loop.diagnostics_for(loop.seq).stale == "obstacle 0"
        np.testing.assert_array_equal(cmd.u_rad_s, np.zeros(6))

    loop.publish_estimate(loop.t() + TS_S - 0.01, far)  # fresh
    for _ in range(20):
        cmd = loop.step()
        d = loop.diagnostics_for(loop.seq)
        if d.stale == "":
            break
    assert d.stale == "" and not d.braking and d.n_obstacles == 1
    assert np.abs(cmd.u_rad_s).max() > 0.05, "no motion once the estimate is fresh"
    braked = [d for d in loop.diagnostics.messages if d.stale]
    assert all(d.braking and not d.u_rad_s.any() for d in braked)
    assert loop.status.wait_for(lambda ms: any(status_extra(m).get("stale_estimate", 0) == len(braked) for m in ms), 3.0), \
        [status_extra(m) for m in loop.status.messages]
    assert ctl.stop() == 0, ctl.log()


def test_realtime_brakes_when_the_states_stop(client, keys, service, q0):
    ctl = service("controller", SCENARIO, "--realtime", "--state-max-age-s", "0.05", keys=keys, user="controller")
    loop = Loop(client, keys, q0)
    loop.step()  # the first step warms up the solver

    def stream(duration_s: float) -> None:  # a 500 Hz plant that holds still
        t0 = time.perf_counter()
        k = 0
        while time.perf_counter() - t0 < duration_s:
            k += 1
            loop.seq += 1
            loop.state_pub.put(JointState(loop.seq, 1.0 + k * 0.002, loop.q, np.zeros(6)).encode())
            time.sleep(max(0.0, t0 + k * 0.002 - time.perf_counter()))

    th = threading.Thread(target=stream, args=(0.4,))
    th.start()
    th.join(5.0)
    assert not th.is_alive()
    last = loop.seq
    t_last = time.perf_counter()
    # Braking commands every state_max_age_s once the states stop: wait for eight of them.
    assert loop.commands.wait_for(lambda ms: sum(m.state_seq == last for m in ms) >= 9, 3.0), ctl.log()
    # Commands and diagnostics share one sequence: a command is a step's when a diagnostics has its seq, else it is
    # a stale-state brake (which has no diagnostics). Matching on seq, not on order, keeps this exact even if a
    # command is lost in transit (the command publisher is DROP + express).
    time.sleep(0.1)  # the diagnostics of the last step, on a lower priority than its command
    diags = {d.seq: d for d in loop.diagnostics.messages}
    received = loop.commands.snapshot()
    steps = [r for r in received if r.msg.seq in diags]
    braking = [r for r in received if r.msg.seq not in diags]
    assert len({r.msg.seq for r in received}) == len(received), "a command seq repeated"
    assert [r.msg.seq for r in received] == sorted(r.msg.seq for r in received), "commands out of order"
    for r in steps:
        np.testing.assert_array_equal(r.msg.u_rad_s, diags[r.msg.seq].u_rad_s)
        assert r.msg.state_seq == diags[r.msg.seq].state_seq
    assert all(np.abs(r.msg.u_rad_s).max() > 0.05 for r in steps[-5:]), "the arm was not driven before the stop"
    assert len(steps) >= 8, f"{len(steps)} steps for {last} states"  # 0.4 s at 25 Hz, each on the newest state
    for r in braking:
        np.testing.assert_array_equal(r.msg.u_rad_s, np.zeros(6))  # no acceleration limit: a full stop at once
    after_stop = [r for r in braking if r.msg.state_seq == last]
    assert len(after_stop) >= 8
    assert all(r.t_wall > t_last + 0.03 for r in after_stop)
    gaps = np.diff([r.t_wall for r in after_stop])
    assert 0.03 < float(np.median(gaps)) < 0.1, gaps  # one per state_max_age_s of silence
    assert [d.state_seq for d in diags.values()] == sorted({d.state_seq for d in diags.values()}), \
        "a state answered twice or out of order"

    # Diagnostics come for real steps only; the status counts both.
    n_braking = len(braking)
    assert loop.status.wait_for(lambda ms: any(status_extra(m).get("stale_state", 0) >= n_braking for m in ms), 3.0)
    st = [status_extra(m) for m in loop.status.messages if status_extra(m).get("stale_state", 0) >= n_braking][0]
    assert st["steps"] == len(diags), (st, len(diags))
    assert ctl.stop() == 0, ctl.log()


def test_states_after_plant_time_goes_back_are_answered_or_counted(client, keys, service, q0):
    ctl = service("controller", SCENARIO, "--lockstep", keys=keys, user="controller")
    loop = Loop(client, keys, q0)
    for t in (10.0, 10.04):  # a first run of the plant ...
        loop.seq += 1
        loop.state_pub.put(JointState(loop.seq, t, q0, np.zeros(6)).encode())
        assert loop.commands.wait_count(loop.seq, REPLY_S)
    for t in (0.0, 0.04, 0.08):  # ... and the plant restarted: its time starts again at 0
        loop.seq += 1
        loop.state_pub.put(JointState(loop.seq, t, q0, np.zeros(6)).encode())
    loop.commands.wait_count(5, 2.0)
    answered = {c.state_seq for c in loop.commands.messages} & {3, 4, 5}
    assert loop.status.wait_for(lambda ms: bool(ms) and status_extra(ms[-1]).get("steps", 0) >= 2, 3.0)
    counted = status_extra(loop.status.messages[-1]).get("states_superseded", 0)  # replaced before a step read it
    assert len(answered) + counted == 3, f"answered {sorted(answered)}, counted {counted} of the 3 states"
    assert ctl.stop() == 0, ctl.log()


def test_a_reference_pose_on_its_key_is_followed_as_a_unit_quaternion(client, keys, service, q0):
    """A ReferencePose replaces the scenario's task; its quaternion, accepted within 10 % of unit norm, is
    normalised: the command is the one a controller computes for the unit quaternion."""
    ctl = service("controller", SCENARIO, "--lockstep", keys=keys, user="controller")
    loop = Loop(client, keys, q0)
    robot, sc = ur5(), load_scenario(SCENARIO)
    kin = robot.kinematics(q0)
    target = kin.ee_pos_W + np.array([0.05, -0.1, 0.05])
    unit = kin.ee_quat_wxyz + np.array([0.0, 0.15, -0.1, 0.05])  # about 0.4 rad away from the current one
    unit /= np.linalg.norm(unit)
    operator = client("operator")
    reliable_publisher(operator, keys.reference).put(ReferencePose(1, 0.0, target, 1.05 * unit).encode())
    time.sleep(0.3)  # the reference arrives before the state
    cmd = loop.step()
    config = sc.controller_settings(max_obstacles=max(1, len(sc.obstacles)))  # as the node builds it
    expected = FasmController(config, robot).step(q0, Reference(target, unit), [], loop.t()).u_rad_s
    np.testing.assert_allclose(cmd.u_rad_s, expected, atol=1e-6)
    scaled = FasmController(config, robot).step(q0, Reference(target, 1.05 * unit), [], loop.t()).u_rad_s
    assert np.abs(scaled - expected).max() > 1e-4, "the test cannot tell a normalised quaternion from a scaled one"
    assert ctl.stop() == 0, ctl.log()


def estimate_at(obstacle_id: int, t_meas_s: float, position: np.ndarray) -> ObstacleEstimateMessage:
    D = np.concatenate([position, np.zeros(6)])  # at rest
    return ObstacleEstimateMessage(obstacle_id, t_meas_s + TS_S, obstacle_id, t_meas_s, TS_S, 0.0866, 0.0426, D)


def test_a_near_obstacle_arriving_after_a_far_one_takes_the_only_slot(client, keys, service, q0):
    """exp1-small-fast has one obstacle, so one slot: the nearer of two tracks constrains the QP, re-chosen every
    step, and the one left out is counted in the diagnostics."""
    ctl = service("controller", SCENARIO, "--lockstep", keys=keys, user="controller")
    loop = Loop(client, keys, q0)
    observer = client("observer")
    far_pub, near_pub = reliable_publisher(observer, keys.estimate(5)), reliable_publisher(observer, keys.estimate(9))
    points = ur5().point_positions(q0)
    far, near = points[0] + np.array([1.5, 0.0, 0.0]), points[0] + np.array([0.0, 0.0, 0.35])
    loop.step()
    far_pub.put(estimate_at(5, loop.t(), far).encode())
    for _ in range(20):
        loop.step()
        if loop.diagnostics_for(loop.seq).n_obstacles == 1:
            break
    d = loop.diagnostics_for(loop.seq)
    assert d.n_obstacles == 1 and d.n_unconsidered == 0
    H_far = d.H_m.min()
    near_pub.put(estimate_at(9, loop.t(), near).encode())
    for _ in range(20):
        loop.step()
        if loop.diagnostics_for(loop.seq).n_unconsidered == 1:
            break
    d = loop.diagnostics_for(loop.seq)
    assert d.n_obstacles == 1 and d.n_unconsidered == 1
    r_safe = load_scenario(SCENARIO).cell.controller.d_min_m + 0.0866 + 0.0426
    H_near = np.linalg.norm(ur5().point_positions(loop.q) - near, axis=1).min() - r_safe
    assert d.H_m.min() == pytest.approx(H_near, abs=0.01), "the slot holds the far obstacle, not the near one"
    assert d.H_m.min() < H_far - 0.5
    assert ctl.stop() == 0, ctl.log()


def test_an_ended_track_is_forgotten_and_a_lost_observer_brakes_the_arm(client, keys, service, q0):
    ctl = service("controller", SCENARIO, "--lockstep", keys=keys, user="controller")
    loop = Loop(client, keys, q0)
    observer = client("observer")
    pub = reliable_publisher(observer, keys.estimate(3))
    loop.step()
    pub.put(estimate_at(3, loop.t(), np.array([2.0, 2.0, 2.0])).encode())
    for _ in range(20):
        loop.step()
        if loop.diagnostics_for(loop.seq).n_obstacles == 1:
            break
    assert loop.diagnostics_for(loop.seq).n_obstacles == 1
    pub.delete()  # the observer ends the track
    for _ in range(20):
        loop.step()
        if loop.diagnostics_for(loop.seq).n_obstacles == 0:
            break
    d = loop.diagnostics_for(loop.seq)
    assert d.n_obstacles == 0 and not d.braking
    assert loop.status.wait_for(lambda ms: any(status_extra(m).get("tracks_dropped") == 1 for m in ms), 3.0)

    obs = service("observer", SCENARIO, keys=keys, user="observer")
    assert not loop.diagnostics_for(loop.step().state_seq).braking
    obs.kill()  # a crashed observer: its liveliness token goes within milliseconds
    for _ in range(20):
        cmd = loop.step()
        if loop.diagnostics_for(loop.seq).braking:
            break
    d = loop.diagnostics_for(loop.seq)
    assert d.braking and d.stale == "observer"
    np.testing.assert_array_equal(cmd.u_rad_s, np.zeros(6))
    assert "the observer's liveliness token is gone" in ctl.log()


def test_a_cell_alone_holds_the_pose_of_its_first_joint_state(client, keys, service, q0, tmp_path):
    """No task and no reference pose: the reference is the end effector's pose at the first joint state, so a
    still arm stays still and a displaced one is driven back to that pose."""
    cell = tmp_path / "hold-cell.toml"
    cell.write_text('name = "hold-cell"\n\n[controller]\nhorizon = 1\n')
    ctl = service("controller", str(cell), "--lockstep", keys=keys, user="controller")
    loop = Loop(client, keys, q0)
    robot = ur5()
    held = robot.kinematics(q0).ee_pos_W
    for _ in range(3):
        assert np.abs(loop.step().u_rad_s).max() < 1e-3, "a still arm at the held pose is not moved"
    loop.q = q0 + np.array([0.15, 0.0, 0.0, 0.0, 0.0, 0.0])
    err0 = np.linalg.norm(robot.kinematics(loop.q).ee_pos_W - held)
    for _ in range(40):
        loop.step()
    err = np.linalg.norm(robot.kinematics(loop.q).ee_pos_W - held)
    assert err0 > 0.05 and err < 0.2 * err0, f"error to the held pose {err0:.3f} m -> {err:.3f} m"
    assert ctl.stop() == 0, ctl.log()
