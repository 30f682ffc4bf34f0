"""Every service, as a process, under a flood of payloads that are not valid messages on every key it subscribes to:
it must stay alive, keep answering valid messages, and count each bad payload, by reason, in its ServiceStatus.

The flood is published with CongestionControl.BLOCK, so Zenoh queues rather than drops it and every payload reaches
the service: the drop counts are asserted *exactly* (not >= 95 %). The services' own publishers are DROP, which is
why the answers to valid messages are waited for, not counted, here.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from zenoh_fixtures import (  # noqa: F401
    Inbox, client, dropped, hard_timeout, is_alive, keys, put_reliably, reliable_publisher, router, service,
    status_extra,
)

from fasm.messages import (
    ControllerDiagnostics, JointState, JointVelocityCommand, Message, MessageError, ObstacleEstimateMessage,
    ObstacleMeasurement, PlantTruth, ReferencePose, ServiceStatus,
)
from fasm.robot import ur5
from fasm.scenario import load_scenario
from fasm.scenario import initial_configuration
from fasm.status import StepStatus

TEST_TIMEOUT_S = 45.0
SCENARIO = "exp1-small-fast"
PER_KEY = 2000
STATUS_WAIT_S = 8.0

VALID: dict[type[Message], Message] = {
    JointState: JointState(7, 1.5, np.linspace(-1, 1, 6), np.zeros(6)),
    JointVelocityCommand: JointVelocityCommand(7, 1.5, 7, np.full(6, 0.1)),
    ReferencePose: ReferencePose(7, 1.5, np.array([0.5, 0.1, 0.3]), np.array([1.0, 0.0, 0.0, 0.0])),
    ObstacleMeasurement: ObstacleMeasurement(7, 1.5, 0, 0.1, np.array([0.5, 0.0, 0.2])),
    ObstacleEstimateMessage: ObstacleEstimateMessage(7, 1.54, 0, 1.5, 0.04, 0.1, 0.0426, np.arange(9.0)),
    ControllerDiagnostics: ControllerDiagnostics(7, 1.5, 7, 1, 2, np.ones(2), np.ones(2), np.zeros(6),
                                                 StepStatus.SOLVED, False, "", 3, 0.1, 0.2, 0.3),
    PlantTruth: PlantTruth(7, 1.5, np.array([0.5, 0.0, 0.2]), np.array([0.1]), np.array([0.3]), "forearm_link",
                           np.array([0.4]), "shoulder_link"),
    ServiceStatus: ServiceStatus(7, 1.5, "sim", "running", '{"dropped": {}}'),
}
HAS_STR = {ObstacleMeasurement, ControllerDiagnostics, PlantTruth, ServiceStatus}  # bodies with a length-prefixed string (see the crafted-prefix test below)


def non_finite_variants(msg: Message) -> list[bytes]:
    """The message re-encoded with NaN, +inf or -inf in each float field and each vector entry in turn
    (Message.encode does not validate, decode must refuse)."""
    out = []
    for f in dataclasses.fields(msg):
        wire = msg.WIRE[f.name]
        for bad in (np.nan, np.inf, -np.inf):
            if wire == "f64":
                out.append(dataclasses.replace(msg, **{f.name: bad}).encode())
            elif wire == "vec" or isinstance(wire, tuple):
                v = np.asarray(getattr(msg, f.name), dtype=float)
                for i in range(v.size):
                    w = v.copy()
                    w[i] = bad
                    out.append(dataclasses.replace(msg, **{f.name: w}).encode())
    return out


def semantic_variants(msg: Message) -> list[bytes]:
    """Well-formed bodies that break a message's own rules: vector sizes, radii, quaternion norm, shapes."""
    r = dataclasses.replace
    out = []
    for f in dataclasses.fields(msg):
        wire = msg.WIRE[f.name]
        if isinstance(wire, tuple):  # fixed-size vectors one too short, one too long, empty
            v = np.asarray(getattr(msg, f.name), dtype=float)
            out += [r(msg, **{f.name: v[:-1]}).encode(), r(msg, **{f.name: np.append(v, 0.0)}).encode(),
                    r(msg, **{f.name: np.zeros(0)}).encode()]
    if isinstance(msg, ReferencePose):
        out += [r(msg, quat_wxyz=np.array([2.0, 0, 0, 0])).encode(), r(msg, quat_wxyz=np.zeros(4)).encode()]
    if isinstance(msg, ObstacleMeasurement):
        out += [r(msg, radius_m=-0.1).encode(), r(msg, sensor_id="").encode(), r(msg, frame="cam 0").encode(),
                r(msg, sensor_id="x" * 65).encode()]
    if isinstance(msg, ObstacleEstimateMessage):
        out += [r(msg, D=np.zeros(0)).encode(), r(msg, D=np.zeros(4)).encode(), r(msg, ts_s=0.0).encode(),
                r(msg, radius_m=-1.0).encode(), r(msg, r_d_m=-0.01).encode()]
    if isinstance(msg, ControllerDiagnostics):
        out += [r(msg, n_obstacles=2).encode(), r(msg, H_m=np.ones(3)).encode()]
    if isinstance(msg, PlantTruth):
        out += [r(msg, radii_m=np.array([0.1, 0.2])).encode(), r(msg, min_distance_m=np.zeros(0)).encode(),
                r(msg, fixed_min_distance_m=np.zeros(2)).encode(), r(msg, closest_links="").encode(),
                r(msg, closest_links="forearm_link,base_link").encode(), r(msg, fixed_links="base link").encode()]
    return out


def malformed_payloads(cls: type[Message], n: int, seed: int) -> list[bytes]:
    """n payloads, none of them a valid `cls`: wrong version, wrong kind, truncated, extended, non-finite,
    rule-breaking, and random bytes to make up the number."""
    rng = np.random.default_rng(seed)
    b = VALID[cls].encode()
    cls.decode(b)  # the base is valid
    out = [bytes([v]) + b[1:] for v in range(256) if v != b[0]]
    out += [b[:1] + bytes([k]) + b[2:] for k in range(256) if k != cls.KIND]
    out += [b[:i] for i in range(len(b))]  # every truncation, the empty payload included
    out += [b + rng.integers(0, 256, k, dtype=np.uint8).tobytes() for k in range(1, 65)]
    out += non_finite_variants(VALID[cls]) + semantic_variants(VALID[cls])
    assert len(out) < n, len(out)
    while len(out) < n:
        p = rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
        if cls not in HAS_STR and rng.random() < 0.5:
            p = bytes([b[0], cls.KIND]) + p  # a random body behind a valid header
        elif p[:2] == b[:2]:
            continue
        out.append(p)
    for p in out:  # checked here too: every one must be refused as a MessageError, nothing else
        with pytest.raises(MessageError):
            cls.decode(p)
    return out


def flood(session, targets: list[tuple[str, type[Message]]], seed: int = 0) -> dict[str, int]:
    """PER_KEY malformed payloads on each key; returns the expected drop count per reason."""
    expected: dict[str, int] = {}
    for j, (key, cls) in enumerate(targets):
        pub = reliable_publisher(session, key)
        payloads = malformed_payloads(cls, PER_KEY, seed + j)
        for p in payloads:
            pub.put(p)
        reason = f"bad {cls.__name__}"
        expected[reason] = expected.get(reason, 0) + len(payloads)
    return expected


def wait_for_drops(statuses: Inbox, expected: dict[str, int], name: str, proc) -> None:
    ok = statuses.wait_for(lambda ms: bool(ms) and dropped(ms[-1]) == expected, STATUS_WAIT_S)
    last = dropped(statuses.messages[-1]) if statuses.messages else None
    assert ok, f"{name} counted {last}, expected {expected}; log:\n{proc.log()[-2000:]}"


def check_log(proc, expected: dict[str, int]) -> None:
    """The first drop of each reason is logged, the others only counted."""
    log = proc.log()
    for reason in expected:
        assert log.count(f"dropped {reason}") == 1, log[-2000:]


def test_observer_survives_and_counts_malformed_measurements(client, keys, service):
    op = client("operator")
    sensor = client("perception")  # only perception identities (and the sim) may put measurements
    statuses = Inbox(op, keys.status("observer"), ServiceStatus)
    estimates = Inbox(op, keys.estimate("*"), ObstacleEstimateMessage)
    obs = service("observer", SCENARIO, keys=keys, user="observer")
    expected = flood(sensor, [(keys.measurement(0), ObstacleMeasurement)])
    wait_for_drops(statuses, expected, "observer", obs)
    assert estimates.messages == [], "a malformed measurement produced an estimate"

    assert is_alive(op, keys, "observer")
    pub = reliable_publisher(sensor, keys.measurement(3))
    for k in range(2):
        pub.put(ObstacleMeasurement(k + 1, k * 0.04, 3, 0.1, np.array([0.5, 0.01 * k, 0.2])).encode())
    assert estimates.wait_count(1, 5.0), "no estimate for valid measurements after the flood"
    assert estimates.messages[0].obstacle_id == 3
    assert obs.stop() == 0, obs.log()
    assert statuses.wait_for(lambda ms: ms[-1].state == "stopped", 3.0)
    assert dropped(statuses.messages[-1]) == expected
    check_log(obs, expected)


def test_controller_survives_and_counts_malformed_inputs(client, keys, service):
    plant = client("sim")  # each input from the identity that may put it
    statuses = Inbox(plant, keys.status("controller"), ServiceStatus)
    commands = Inbox(plant, keys.command, JointVelocityCommand)
    ctl = service("controller", SCENARIO, "--lockstep", keys=keys, user="controller")
    expected = flood(plant, [(keys.joint_state, JointState)])
    expected |= flood(client("observer"), [(keys.estimate(0), ObstacleEstimateMessage)], seed=1)
    expected |= flood(client("operator"), [(keys.reference, ReferencePose)], seed=2)
    wait_for_drops(statuses, expected, "controller", ctl)
    assert commands.messages == [], "a malformed joint state was answered"
    assert status_extra(statuses.messages[-1])["steps"] == 0

    assert is_alive(plant, keys, "controller")
    q0 = initial_configuration(load_scenario(SCENARIO), ur5())
    put_reliably(plant, keys.joint_state, JointState(1, 0.04, q0, np.zeros(6)).encode())
    assert commands.wait_count(1, 5.0), "no command for a valid state after the flood"
    c = commands.messages[0]
    assert c.state_seq == 1 and np.isfinite(c.u_rad_s).all() and np.abs(c.u_rad_s).max() <= 0.6 + 1e-9
    assert ctl.stop() == 0, ctl.log()
    assert statuses.wait_for(lambda ms: ms[-1].state == "stopped", 3.0)
    assert dropped(statuses.messages[-1]) == expected
    check_log(ctl, expected)


def test_sim_survives_and_counts_malformed_commands(client, keys, service):
    ctl = client("controller")  # only the controller may put on fasm/*/cmd/**
    statuses = Inbox(ctl, keys.status("sim"), ServiceStatus)
    states = Inbox(ctl, keys.joint_state, JointState)
    sim = service("sim", SCENARIO, "--realtime", "--wait-for", "", keys=keys, user="sim")
    assert states.wait_count(1, 10.0), sim.log()
    expected = flood(ctl, [(keys.command, JointVelocityCommand)])
    wait_for_drops(statuses, expected, "sim", sim)
    assert not any(s.qd_rad_s.any() for s in states.messages), "a malformed command moved the arm"

    assert is_alive(ctl, keys, "sim")
    n_before = len(states.messages)
    assert states.wait_count(n_before + 100, 5.0), "the sim stopped publishing joint states"
    pub = reliable_publisher(ctl, keys.command)
    u = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.2])
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and not states.messages[-1].qd_rad_s.any():  # the delay, then the ramp
        latest = states.messages[-1]
        pub.put(JointVelocityCommand(1, latest.t_s, latest.seq, u).encode())
        time.sleep(0.02)
    assert states.messages[-1].qd_rad_s[5] > 0, "a valid command after the flood did not move the arm"
    assert sim.stop() == 0, sim.log()
    assert statuses.wait_for(lambda ms: ms[-1].state == "stopped", 3.0)
    assert dropped(statuses.messages[-1]) == expected
    check_log(sim, expected)


def test_recorder_survives_and_counts_malformed_messages(client, keys, service, tmp_path):
    plant = client("sim")  # each key from the identity that may put it
    ctl = client("controller")
    statuses = Inbox(plant, keys.status("recorder"), ServiceStatus)
    rec = service("recorder", SCENARIO, "--out", str(tmp_path / "rec"), "--no-figures", keys=keys, user="recorder")
    expected = flood(plant, [(keys.joint_state, JointState), (keys.truth, PlantTruth),
                             (keys.status("sim"), ServiceStatus)], seed=10)
    expected |= flood(client("observer"), [(keys.estimate(0), ObstacleEstimateMessage)], seed=15)
    expected |= flood(ctl, [(keys.command, JointVelocityCommand), (keys.diagnostics, ControllerDiagnostics)], seed=20)
    wait_for_drops(statuses, expected, "recorder", rec)
    assert status_extra(statuses.messages[-1])["states"] == 0, "a malformed joint state was recorded"

    assert is_alive(plant, keys, "recorder")
    # Still recording: one valid state, answered by one valid controller step, is heard and judged at the end.
    q0 = initial_configuration(load_scenario(SCENARIO), ur5())
    put_reliably(plant, keys.joint_state, JointState(1, 0.0, q0, np.zeros(6)).encode())
    n_points = ur5().n_points
    diag = ControllerDiagnostics(1, 0.0, 1, 1, n_points, np.full(n_points, 0.5), np.full(n_points, 0.1), np.zeros(6),
                                 StepStatus.SOLVED, False, "", 3, 0.1, 0.2, 0.3)
    put_reliably(ctl, keys.diagnostics, diag.encode())
    assert statuses.wait_for(lambda ms: status_extra(ms[-1])["states"] == 1, 5.0), "a valid state after the flood was not recorded"
    assert rec.stop() == 0, rec.log()
    assert (tmp_path / "rec" / "metrics.json").is_file()
    check_log(rec, expected)


def crafted_string_length(cls: type[Message]) -> bytes:
    """A valid `cls` whose first string's length prefix claims 2**40 bytes (LEB128), the rest unchanged."""
    marker = "QQQQQQQQ"
    if cls is ServiceStatus:
        msg = dataclasses.replace(VALID[cls], service=marker)
    else:
        msg = dataclasses.replace(VALID[cls], qp_status=marker)
    b = msg.encode()
    i = b.index(marker.encode())
    assert b[i - 1] == len(marker)
    huge = bytes([0x80, 0x80, 0x80, 0x80, 0x80, 0x20])  # 2**40 in LEB128
    return b[: i - 1] + huge + b[i:]


@pytest.mark.parametrize("cls", [ServiceStatus, ControllerDiagnostics], ids=lambda c: c.__name__)
def test_recorder_survives_a_string_length_prefix_larger_than_the_payload(client, keys, service, tmp_path, cls):
    op = client("operator")
    statuses = Inbox(op, keys.status("recorder"), ServiceStatus)
    rec = service("recorder", SCENARIO, "--out", str(tmp_path / "rec"), "--no-figures", keys=keys, user="recorder")
    key, producer = (keys.status("sim"), "sim") if cls is ServiceStatus else (keys.diagnostics, "controller")
    put_reliably(client(producer), key, crafted_string_length(cls))
    counted = lambda ms: bool(ms) and dropped(ms[-1]).get(f"bad {cls.__name__}") == 1  # noqa: E731
    deadline = time.monotonic() + 5.0
    while rec.alive() and not statuses.wait_for(counted, 0.1) and time.monotonic() < deadline:
        pass
    ok = statuses.wait_for(counted, 0.0)
    assert rec.alive(), f"the recorder died (exit code {rec.proc.returncode}); log:\n{rec.log()[:400]}"
    assert ok, statuses.messages[-1:]


def test_recorder_survives_diagnostics_for_another_point_count(client, keys, service, tmp_path):
    ctl = client("controller")
    statuses = Inbox(ctl, keys.status("recorder"), ServiceStatus)
    rec = service("recorder", SCENARIO, "--out", str(tmp_path / "rec"), "--no-figures", keys=keys, user="recorder")
    odd = VALID[ControllerDiagnostics]  # n_obstacles 1, n_points 2
    assert odd.n_points != ur5().n_points
    ControllerDiagnostics.decode(odd.encode())  # valid as a message
    put_reliably(ctl, keys.diagnostics, odd.encode())
    counted = lambda ms: bool(ms) and sum(dropped(ms[-1]).values()) == 1  # noqa: E731
    deadline = time.monotonic() + 3.0
    while rec.alive() and not statuses.wait_for(counted, 0.1) and time.monotonic() < deadline:
        pass
    assert rec.alive(), f"the recorder died (exit code {rec.proc.returncode}); log:\n{rec.log()[-600:]}"
    assert statuses.wait_for(counted, 0.0), statuses.messages[-1:]
