"""`fasm sim --realtime` as a process behind the router: its rates, its obstacle sensor and truth, commands that move
the joints, and the watchdog that brakes the arm to rest when the commands stop."""

from __future__ import annotations

import time

import numpy as np
import pytest

from zenoh_fixtures import Inbox, client, hard_timeout, keys, reliable_publisher, router, service  # noqa: F401

from fasm.messages import JointState, JointVelocityCommand, ObstacleMeasurement, PlantTruth
from fasm.robot import ur5
from fasm.scenario import load_scenario
from fasm.scenario import initial_configuration

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`

TEST_TIMEOUT_S = 40.0
SCENARIO = "exp1-small-fast"
STEP_S = 0.002  # 500 Hz
COMMAND_TIMEOUT_S = 0.1


def window(items, t0: float, t1: float) -> list:
    return [r for r in items if t0 <= r.t_wall < t1]


@pytest.mark.flaky(reruns=2)  # wall-clock rates and latencies on a shared 2-core machine: rerun, never loosened
def test_realtime_sim_rates_motion_and_watchdog(client, keys, service):
    sc = load_scenario(SCENARIO)
    delay_s = sc.plant.delay_s
    assert sc.sensor.rate_hz == 25.0 and sc.sensor.noise_std_m == 0.0 and sc.sensor.latency_s == 0.0
    ctl = client("controller")  # only the controller may put on fasm/*/cmd/**
    states = Inbox(ctl, keys.joint_state, JointState)
    meas = Inbox(ctl, keys.measurement("*"), ObstacleMeasurement)
    truth = Inbox(ctl, keys.truth, PlantTruth)
    sim = service("sim", SCENARIO, "--realtime", "--wait-for", "", "--command-timeout-s", str(COMMAND_TIMEOUT_S),
                  keys=keys, user="sim")
    assert states.wait_count(1, 10.0), sim.log()

    # --- rates over one second of wall time, after a short settling ----------------------------------------
    time.sleep(0.3)
    t0 = time.perf_counter()
    time.sleep(1.05)
    w_states = window(states.snapshot(), t0, t0 + 1.0)
    w_meas = window(meas.snapshot(), t0, t0 + 1.0)
    w_truth = window(truth.snapshot(), t0, t0 + 1.0)
    # What the sim published in that second is the span of sequence numbers; what reached us may be less. The state
    # publisher is DROP + express + REAL_TIME (fasm.node.ServiceNode.publisher(realtime=True)): each state is a batch
    # of its own, the REAL_TIME queue holds two, and a tx stall over wait_before_drop (1 ms) drops the next ones.
    # On this 2-core machine under load that lost up to 20 % of a second's states (measured; without express, none),
    # so the rates count published messages and the losses get a loose bound of their own.
    for name, w, rate, min_received in (("states", w_states, 500, 0.7), ("measurements", w_meas, 25, 0.9),
                                        ("truth", w_truth, 100, 0.9)):
        assert w, f"no {name} in the window"
        published = w[-1].msg.seq - w[0].msg.seq + 1
        assert 0.9 * rate <= published <= 1.1 * rate, f"{published} {name} in 1 s, expected {rate} +- 10 %"
        assert len(w) >= min_received * published, f"{published - len(w)} of {published} {name} lost on loopback"

    snap = states.snapshot()
    all_states, t_wall = [r.msg for r in snap], [r.t_wall for r in snap]
    seqs = [s.seq for s in all_states]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs), "joint states out of order or repeated"
    ratio = (all_states[-1].t_s - all_states[0].t_s) / (t_wall[-1] - t_wall[0])
    assert 0.9 < ratio < 1.1, f"plant time runs at {ratio:.2f} x wall time"
    for s in all_states:
        assert s.t_s == pytest.approx((s.seq - 1) * STEP_S, abs=1e-9)  # one state per 2 ms plant step
    q0 = initial_configuration(sc, ur5())
    np.testing.assert_allclose(all_states[0].q_rad, q0, atol=1e-12)  # the scenario's start, at rest
    assert not any(s.qd_rad_s.any() for s in all_states)

    obstacle = sc.obstacles[0]
    m = [r.msg for r in meas.snapshot()]
    assert {x.obstacle_id for x in m} == {0} and all(r.key == keys.measurement(0) for r in meas.snapshot())
    for x in m:
        assert x.t_s == pytest.approx((x.seq - 1) / sc.sensor.rate_hz, abs=1e-9)  # sampled every 40 ms from t = 0
    for x in m:
        assert x.radius_m == obstacle.radius_m
        np.testing.assert_allclose(x.position_W, obstacle.position_at(x.t_s), atol=1e-12)  # noise-free sensor
    for tr in (r.msg for r in w_truth):
        np.testing.assert_allclose(tr.obstacles_W, obstacle.position_at(tr.t_s), atol=1e-12)
        np.testing.assert_array_equal(tr.radii_m, [obstacle.radius_m])
        assert tr.min_distance_m.shape == (1,) and tr.min_distance_m[0] > 0

    # --- a command moves the joints -----------------------------------------------------------------------
    u = np.array([0.3, 0.0, 0.0, 0.0, 0.0, -0.2])
    cmd_pub = reliable_publisher(ctl, keys.command)
    q_before = states.messages[-1].q_rad
    t_end = time.perf_counter() + 0.6
    seq = 0
    while time.perf_counter() < t_end:  # 50 Hz, well inside the 0.1 s watchdog
        seq += 1
        latest = states.messages[-1]
        cmd_pub.put(JointVelocityCommand(seq, latest.t_s, latest.seq, u).encode())
        t_last_cmd = latest.t_s  # plant time no later than the sim's when it hears this command
        time.sleep(0.02)
    moving = [r.msg for r in states.snapshot()]
    # the plant's 30 ms lag approaches u exponentially: after the 0.6 s of commands it is within 1e-6 rad/s
    assert moving[-1].qd_rad_s == pytest.approx(u, abs=1e-6), "the joints did not reach the commanded velocity"
    dq = moving[-1].q_rad - q_before
    assert dq[0] > 0.1 and dq[5] < -0.06 and np.abs(dq[1:5]).max() < 1e-12, dq

    # --- no more commands: the watchdog brakes to rest ----------------------------------------------------
    brake_from = t_last_cmd + delay_s + COMMAND_TIMEOUT_S  # the last command acts delay_s late, then times out
    assert states.wait_for(lambda ms: ms[-1].t_s > brake_from + 0.3, 5.0)
    after = [s for s in states.messages if s.t_s > t_last_cmd]
    still = [s for s in after if s.t_s < brake_from - 0.005]
    assert still and all(s.qd_rad_s == pytest.approx(u, abs=1e-6) for s in still), "braked before the timeout"
    at_rest = [s for s in after if not s.qd_rad_s.any()]
    assert at_rest, "the arm never came to rest"
    t_rest = at_rest[0].t_s
    assert t_rest <= brake_from + 0.1 + 0.02, f"at rest {t_rest - brake_from:.3f} s after the command timeout"
    final = [s for s in after if s.t_s >= t_rest]
    assert all(not s.qd_rad_s.any() for s in final), "moved again after coming to rest"
    assert all(np.array_equal(s.q_rad, final[0].q_rad) for s in final)

    assert states.errors == meas.errors == truth.errors == []
    assert sim.stop() == 0, sim.log()
