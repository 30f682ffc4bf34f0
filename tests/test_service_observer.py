"""`fasm observer` as a process behind the router: measurements in, exactly one GPIO estimate per measurement out
(after the first of each obstacle), equal to the pure core's."""

from __future__ import annotations

import numpy as np
import pytest

from zenoh_fixtures import (  # noqa: F401
    Inbox, client, dropped, hard_timeout, keys, reliable_publisher, router, service, status_extra,
)

from fasm.messages import ObstacleEstimateMessage, ObstacleMeasurement, ServiceStatus
from fasm.gpio_bound import GpioGains
from fasm.observer.gpio import GpioObserver
from fasm.scenario import load_scenario

TEST_TIMEOUT_S = 40.0
SCENARIO = "exp1-small-fast"
N_MEAS = 50  # per obstacle
TS_S = 0.04  # the sensor period of the scenario (25 Hz), the observer's ts
MAX_TRACKS = 64


def gains() -> GpioGains:
    sc = load_scenario(SCENARIO)
    return GpioGains(tuple(sc.cell.observer.alpha), 1.0 / sc.sensor.rate_hz, sc.cell.observer.eta, sc.cell.observer.delta_cm)


# Two constant-velocity obstacles; obstacle 7's first sample is off by 2 cm, so its observer starts with a wrong
# velocity that it has to correct.
TRUTH = {
    0: (0.10, np.array([0.60, -0.40, 0.16]), np.array([0.0, 0.145, 0.0])),
    7: (0.05, np.array([0.30, 0.20, 0.50]), np.array([-0.05, 0.02, 0.08])),
}


def measured(i: int, k: int) -> np.ndarray:
    _, p0, v = TRUTH[i]
    glitch = np.array([0.02, 0.0, 0.0]) if (i == 7 and k == 0) else 0.0
    return p0 + v * (k * TS_S) + glitch


def test_observer_answers_each_measurement_with_the_core_estimate(client, keys, service):
    assert gains().ts_s == pytest.approx(TS_S)
    op = client("operator")
    sensor = client("perception")  # only perception identities (and the sim) may put measurements
    estimates = Inbox(op, keys.estimate("*"), ObstacleEstimateMessage)
    statuses = Inbox(op, keys.status("observer"), ServiceStatus)
    obs = service("observer", SCENARIO, keys=keys, user="observer")

    pubs = {i: reliable_publisher(sensor, keys.measurement(i)) for i in TRUTH}
    seq = 0
    for k in range(N_MEAS):
        for i, (radius, _, _) in TRUTH.items():
            seq += 1
            pubs[i].put(ObstacleMeasurement(seq, k * TS_S, i, radius, measured(i, k)).encode())

    expected = len(TRUTH) * (N_MEAS - 1)
    assert estimates.wait_count(expected, 10.0), f"{len(estimates.messages)} of {expected} estimates; log:\n{obs.log()}"
    assert not estimates.wait_count(expected + 1, 0.5), "more estimates than measurements after the first"
    assert estimates.errors == []

    by_id: dict[int, list[ObstacleEstimateMessage]] = {}
    for r in estimates.snapshot():
        assert r.key == keys.estimate(r.msg.obstacle_id), "an estimate on another obstacle's key"
        by_id.setdefault(r.msg.obstacle_id, []).append(r.msg)
    assert sorted(by_id) == sorted(TRUTH)
    r_d = None
    for i, (radius, p0, v) in TRUTH.items():
        got = by_id[i]
        assert len(got) == N_MEAS - 1
        core = GpioObserver(i, radius, gains())
        core_estimates = [core.update(k * TS_S, measured(i, k)) for k in range(N_MEAS)]
        assert core_estimates[0] is None  # the first measurement only starts the observer
        for k, (msg, ref) in enumerate(zip(got, core_estimates[1:]), start=1):
            assert msg.t_meas_s == pytest.approx(k * TS_S, abs=1e-12)
            assert msg.t_s == pytest.approx(msg.t_meas_s + TS_S, abs=1e-12)  # valid one sensor period later
            assert msg.ts_s == pytest.approx(TS_S)
            assert msg.radius_m == radius
            assert msg.r_d_m == pytest.approx(0.0426, abs=1e-4)
            np.testing.assert_allclose(msg.D.reshape(-1, 3), ref.D, rtol=0, atol=1e-12)  # the service is the core
        r_d = got[0].r_d_m
        v_err = np.array([np.linalg.norm(m.D.reshape(-1, 3)[1] - v) for m in got])
        p_err = np.array([np.linalg.norm(m.D.reshape(-1, 3)[0] - (p0 + v * m.t_s)) for m in got])
        if i == 0:  # started from two exact samples: exact from the first estimate on
            assert v_err.max() < 1e-9 and p_err.max() < 1e-9
        else:  # the glitch gives a 0.5 m/s error at the start, which decays
            assert v_err[0] > 0.4
            assert v_err[-10:].max() < 0.15 * v_err[0], v_err
            assert p_err[-1] < 0.5 * p_err[:5].max()
    assert r_d == pytest.approx(0.0426, abs=1e-4)

    # Refused, not estimated, and counted: a measurement not newer than the last, and a 65th obstacle id (the
    # observer keeps at most 64 tracks).
    t_last = (N_MEAS - 1) * TS_S
    pubs[0].put(ObstacleMeasurement(seq + 1, t_last, 0, TRUTH[0][0], measured(0, N_MEAS - 1)).encode())
    more = [reliable_publisher(sensor, keys.measurement(100 + j)) for j in range(MAX_TRACKS - 1)]  # with 0 and 7
    for j, pub in enumerate(more):
        pub.put(ObstacleMeasurement(seq + 2 + j, t_last, 100 + j, 0.1, np.zeros(3)).encode())
    refused = {"measurement refused by the observer": 1, "measurement of an obstacle beyond the observer's tracks": 1}
    assert statuses.wait_for(lambda ms: bool(ms) and dropped(ms[-1]) == refused, 3.0), statuses.messages[-1:]
    assert len(estimates.messages) == expected, "a refused measurement gave an estimate"
    assert status_extra(statuses.messages[-1])["obstacles"] == MAX_TRACKS

    assert obs.stop() == 0, obs.log()
    assert statuses.wait_for(lambda ms: ms[-1].state == "stopped", 3.0)
    assert dropped(statuses.messages[-1]) == refused


def test_a_track_whose_measurements_stop_ends_after_its_timeout_and_is_counted(client, keys, service, tmp_path):
    """On the host clock: measurements of obstacle 3 stop; track_timeout_s later the observer deletes its estimate
    key (the controller forgets it) and counts the ended track, while obstacle 4, still measured, goes on."""
    import time

    import zenoh

    cell = tmp_path / "cell.toml"
    cell.write_text(f'name = "c"\nrobot = "{keys.robot}"\ntrack_timeout_s = 0.3\n[[perception]]\nsensor_id = "cam"\n')
    obs = service("observer", str(cell), keys=keys, user="observer")
    sensor, listener = client("perception"), client("recorder")
    deleted: list[tuple[str, float]] = []
    listener.declare_subscriber(keys.estimate("*"), lambda s: deleted.append((str(s.key_expr), time.monotonic()))
                                if s.kind == zenoh.SampleKind.DELETE else None)
    statuses = Inbox(listener, keys.status("observer"), ServiceStatus)
    pubs = {i: reliable_publisher(sensor, keys.measurement(i)) for i in (3, 4)}
    t_last_3 = 0.0
    for k in range(60):  # 2.4 s at 25 Hz; obstacle 3 only for the first 0.8 s
        for i, pub in pubs.items():
            if i == 4 or k < 20:
                pub.put(ObstacleMeasurement(k + 1, time.time(), i, 0.1, np.array([0.5, 0.01 * i, 0.3]), "cam", "W").encode())
                t_last_3 = time.monotonic() if i == 3 else t_last_3
        time.sleep(0.04)
    assert [key for key, _ in deleted] == [keys.estimate(3)], deleted
    assert 0.3 < deleted[0][1] - t_last_3 < 0.6, deleted[0][1] - t_last_3  # its timeout, checked every 50 ms
    assert statuses.wait_for(lambda ms: bool(ms) and status_extra(ms[-1]).get("tracks_dropped") == 1
                             and status_extra(ms[-1]).get("obstacles") == 1, 3.0), statuses.messages[-1:]
    assert obs.stop() == 0, obs.log()
