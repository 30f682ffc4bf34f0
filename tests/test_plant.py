"""The joint-velocity plant and the sensor (shared/plant.py, shared/obstacle_sensor.py): delay, lag, caps, watchdog, timing."""

from __future__ import annotations

import numpy as np
import pytest

from fasm.scenario import ObstacleSettings, PlantSettings, SensorSettings
from fasm.obstacle_sensor import ObstacleSensor
from fasm.plant import JointVelocityPlant

DT = 0.002


def run(plant: JointVelocityPlant, substeps: int) -> tuple[np.ndarray, np.ndarray]:
    """Advance; return the (substeps + 1, 6) joint angles and velocities, the initial ones first."""
    qs, qds = [plant.q.copy()], [plant.qd.copy()]
    for _ in range(substeps):
        plant.substep()
        qs.append(plant.q.copy())
        qds.append(plant.qd.copy())
    return np.array(qs), np.array(qds)


def test_delay_leaves_the_arm_at_rest_until_the_command_takes_effect():
    q0 = np.linspace(-1.0, 1.0, 6)
    plant = JointVelocityPlant(PlantSettings(substep_s=DT, delay_s=0.08), q0)
    u = np.array([0.5, -0.5, 0.1, 0.0, 0.3, -0.6])
    plant.command(0.0, u)
    qs, qds = run(plant, 60)
    # substeps 0..39 cover [0, 0.08): nothing moves
    np.testing.assert_array_equal(qs[:41], np.tile(q0, (41, 1)))
    np.testing.assert_array_equal(qds[:41], 0.0)
    assert plant.t_s == pytest.approx(0.12)
    # from 0.08 s on the joints follow the command (no lag, no cap: at once)
    np.testing.assert_allclose(qds[41:], np.tile(u, (20, 1)), atol=1e-12)
    assert np.all(np.sign(qs[-1] - q0) == np.sign(u))


def test_commands_take_effect_in_order_each_after_the_delay():
    plant = JointVelocityPlant(PlantSettings(substep_s=DT, delay_s=0.04), np.zeros(6))
    plant.command(0.0, np.full(6, 0.2))
    plant.command(0.02, np.full(6, -0.4))
    _, qds = run(plant, 40)
    np.testing.assert_allclose(qds[1:21, 0], 0.0)  # before 0.04 s
    np.testing.assert_allclose(qds[21:31, 0], 0.2)  # 0.04 .. 0.06 s
    np.testing.assert_allclose(qds[31:, 0], -0.4)  # from 0.06 s


def test_acceleration_limit_bounds_every_change_of_velocity(rng):
    accel = 4.0
    plant = JointVelocityPlant(PlantSettings(substep_s=DT, delay_s=0.08, lag_s=0.03, accel_limit_rad_s2=accel), np.zeros(6))
    all_qd = [plant.qd.copy()]
    for k in range(25):  # a new random command every 40 ms, often far from the current velocity
        plant.command(k * 0.04, rng.uniform(-0.6, 0.6, size=6))
        _, qds = run(plant, 20)
        all_qd.extend(qds[1:])
    jumps = np.abs(np.diff(np.array(all_qd), axis=0))
    assert np.max(jumps) <= accel * DT * (1 + 1e-12)
    assert np.max(jumps) == pytest.approx(accel * DT)  # the cap is reached


def test_acceleration_limited_ramp_integrates_exactly():
    """From rest to u = 0.4 rad/s at a = 4 rad/s^2: qd = a t up to 0.1 s, q = a t^2 / 2 then u^2 / 2a + u (t - u/a)."""
    a, u = 4.0, 0.4
    plant = JointVelocityPlant(PlantSettings(substep_s=DT, accel_limit_rad_s2=a), np.zeros(6))
    plant.command(0.0, np.full(6, u))
    qs, qds = run(plant, 100)
    t = DT * np.arange(101)
    np.testing.assert_allclose(qds[:, 0], np.minimum(a * t, u), atol=1e-12)
    q_exact = np.where(t <= u / a, 0.5 * a * t**2, u**2 / (2 * a) + u * (t - u / a))
    np.testing.assert_allclose(qs[:, 0], q_exact, atol=1e-12)


def test_first_order_lag_approaches_the_command_like_an_exponential():
    lag = 0.03
    plant = JointVelocityPlant(PlantSettings(substep_s=DT, lag_s=lag), np.zeros(6))
    plant.command(0.0, np.full(6, 1.0))
    _, qds = run(plant, 150)
    t = DT * np.arange(151)
    assert np.all(np.diff(qds[:, 0]) >= 0) and np.all(qds[:, 0] <= 1.0)  # monotone, no overshoot
    np.testing.assert_allclose(qds[:, 0], 1 - np.exp(-t / lag), atol=0.02)


def test_without_lag_or_cap_the_velocity_is_the_delayed_command():
    plant = JointVelocityPlant(PlantSettings(substep_s=DT), np.zeros(6))
    for k, value in enumerate([0.3, -0.6, 0.0, 0.45]):
        plant.command(k * 0.04, np.full(6, value))
        _, qds = run(plant, 20)
        np.testing.assert_allclose(qds[1:, 0], value, atol=1e-12)


def test_without_lag_or_cap_the_plant_integrates_exactly():
    """The ideal plant of docs/DECISIONS.md, "A plant with delay and lag": theta_{k+1} = theta_k + ts u_k at every control step."""
    q0 = np.zeros(6)
    plant = JointVelocityPlant(PlantSettings(substep_s=DT), q0)
    q_ideal = q0.copy()
    for k, value in enumerate([0.5, -0.6, 0.2, 0.2]):
        u = np.full(6, value)
        plant.command(k * 0.04, u)
        run(plant, 20)
        q_ideal = q_ideal + 0.04 * u
        np.testing.assert_allclose(plant.q, q_ideal, rtol=0, atol=1e-12)


def test_without_lag_or_cap_the_integration_error_stays_below_half_a_substep():
    """Whatever the fix of the test above, the error must not accumulate: |q - q_ideal| <= 0.5 dt |u|."""
    plant = JointVelocityPlant(PlantSettings(substep_s=DT), np.zeros(6))
    q_ideal = np.zeros(6)
    for k, value in enumerate([0.5, -0.6, 0.2, 0.2, 0.6, -0.3, 0.0]):
        plant.command(k * 0.04, np.full(6, value))
        run(plant, 20)
        q_ideal += 0.04 * value
        assert np.max(np.abs(plant.q - q_ideal)) <= 0.5 * DT * abs(value) + 1e-12


@pytest.mark.parametrize("delay_s", [0.0, 0.08])
def test_commands_take_effect_on_time_over_a_long_run(delay_s):
    """Over 50 s (Experiments 2 and 3 run A -> B -> A) every command acts from the substep starting at t + delay."""
    ts, per_step = 0.04, 20
    plant = JointVelocityPlant(PlantSettings(substep_s=DT, delay_s=delay_s), np.zeros(1), velocity_limit_rad_s=None)
    velocities = []
    steps = 1250
    for k in range(steps):
        plant.command(k * ts, np.array([float(k + 1)]))
        for _ in range(per_step):
            plant.substep()
            velocities.append(plant.qd[0])
    velocities = np.array(velocities)
    offset = int(round(delay_s / DT))
    expected = np.concatenate([np.zeros(offset), np.repeat(np.arange(1.0, steps + 1), per_step)])[: len(velocities)]
    late = np.nonzero(velocities != expected)[0]
    assert late.size == 0, f"{late.size} substeps run the wrong command, the first at t = {late[0] * DT:.3f} s"


def test_lag_and_cap_keep_the_velocity_on_the_straight_line_to_the_target():
    """speedj's semantics under the lag: the lag's acceleration scaled as a whole, the leading axis at the cap, so
    qd stays a multiple of the target until the lag alone is within the cap."""
    a, lag = 4.0, 0.03
    plant = JointVelocityPlant(PlantSettings(substep_s=DT, lag_s=lag, accel_limit_rad_s2=a), np.zeros(6))
    u = np.array([0.6, -0.3, 0.15, 0.0, 0.45, -0.06])
    plant.command(0.0, u)
    _, qds = run(plant, 200)
    np.testing.assert_allclose(qds, np.outer(qds[:, 0] / u[0], u), atol=1e-12)  # on the line 0 -> u
    jumps = np.abs(np.diff(qds, axis=0))
    assert np.max(jumps) <= a * DT * (1 + 1e-12)
    # capped while the lag asks more than a (|u - qd| > a lag on the leading axis), then the lag's exponential
    capped = np.abs(u[0] - qds[:-1, 0]) > a * lag
    np.testing.assert_allclose(jumps[capped, 0], a * DT, atol=1e-15)
    free = ~capped
    np.testing.assert_allclose(jumps[free, 0], (u[0] - qds[:-1, 0])[free] * DT / lag, atol=1e-15)
    assert qds[-1, 0] == pytest.approx(u[0], abs=1e-3)


def test_the_watchdog_brakes_at_its_rate_without_the_lag_and_a_fresh_command_lifts_it():
    plant = JointVelocityPlant(PlantSettings(substep_s=DT, delay_s=0.08, lag_s=0.03, accel_limit_rad_s2=4.0),
                               np.zeros(6), command_timeout_s=0.1, brake_decel_rad_s2=10.0)
    assert plant.braking  # no command yet
    u = np.array([0.6, -0.3, 0.2, 0.0, 0.1, 0.0])
    for k in range(25):  # 1 s of commands every 40 ms: the watchdog counts from each one's due time t + delay
        plant.command(k * 0.04, u)
        run(plant, 20)
        assert k < 2 or not plant.braking
    qd_cruise = plant.qd
    # the last command (issued at 0.96 s) was due at 1.04 s: held until 1.14 s, then braked at 10 rad/s^2
    _, qds = run(plant, 40)  # to 1.08 s
    assert not plant.braking
    _, qds = run(plant, 30)  # to 1.14 s, the timeout's end
    assert not plant.braking
    run(plant, 1)
    assert plant.braking
    _, qds = run(plant, 100)
    jumps = np.abs(np.diff(qds, axis=0))
    assert np.max(jumps) == pytest.approx(10.0 * DT)  # the brake's rate, not the lag's
    np.testing.assert_array_equal(qds[-1], 0.0)
    assert np.all(qds * np.sign(qd_cruise) >= -1e-15)  # slows down, never reverses
    assert not plant.command(plant.t_s - 1.0, u)  # issued before the last one: ignored
    plant.command(plant.t_s - 0.2, u)  # due 0.12 s ago: already stale, the arm stays held
    run(plant, 1)
    assert plant.braking
    plant.command(plant.t_s, u)
    run(plant, 41)
    assert not plant.braking and np.max(np.abs(plant.qd)) > 0


def test_hold_drops_the_commands_on_their_way():
    plant = JointVelocityPlant(PlantSettings(substep_s=DT, delay_s=0.08), np.zeros(6))
    plant.command(0.0, np.full(6, 0.5))
    run(plant, 10)
    plant.hold()
    qs, qds = run(plant, 60)  # the command would have acted from 0.08 s
    np.testing.assert_array_equal(qds, 0.0)
    assert plant.braking


# ---- sensor ----


def two_obstacles() -> tuple[ObstacleSettings, ...]:
    return (
        ObstacleSettings(radius_m=0.0866, position_m=(0.60, -0.40, 0.16), velocity_m_s=(0.0, 0.145, 0.0)),
        ObstacleSettings(radius_m=0.1, waypoints=((0.0, 0.0, 0.0, 0.5), (1.0, 0.2, 0.0, 0.5))),
    )


def poll_all(sensor: ObstacleSensor, until_s: float, dt: float = DT):
    """Poll on a fine grid; return (poll time, measurement) pairs in arrival order."""
    out = []
    for i in range(int(round(until_s / dt)) + 1):
        t = i * dt
        out.extend((t, m) for m in sensor.poll(t))
    return out


def test_sensor_samples_at_its_rate_with_the_stated_latency():
    rate, latency = 25.0, 0.03
    obstacles = two_obstacles()
    got = poll_all(ObstacleSensor(SensorSettings(rate_hz=rate, latency_s=latency), obstacles), 1.0)
    # samples at k / 25 s reach the observer at k / 25 + 0.03 <= 1 s: k = 0..24, for each of the two obstacles
    assert len(got) == 2 * 25
    for index, (t_poll, m) in enumerate(got):
        k, obstacle_id = divmod(index, 2)
        assert m.obstacle_id == obstacle_id
        assert m.t_meas_s == pytest.approx(k / rate, abs=1e-12)
        assert m.t_avail_s == pytest.approx(m.t_meas_s + latency, abs=1e-12)
        assert m.t_avail_s - 1e-9 <= t_poll < m.t_avail_s + DT  # delivered at the first poll after arrival
        np.testing.assert_allclose(m.position_W, obstacles[obstacle_id].position_at(m.t_meas_s), atol=1e-15)


def test_sensor_without_latency_delivers_each_sample_when_taken():
    got = poll_all(ObstacleSensor(SensorSettings(rate_hz=10.0), two_obstacles()[:1]), 0.5, dt=0.01)
    assert [round(m.t_meas_s, 9) for _, m in got] == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    assert all(t == pytest.approx(m.t_meas_s) for t, m in got)


def test_sensor_noise_is_deterministic_for_a_seed():
    settings = SensorSettings(rate_hz=25.0, noise_std_m=0.01, seed=42)
    a = [m.position_W for _, m in poll_all(ObstacleSensor(settings, two_obstacles()), 0.5)]
    b = [m.position_W for _, m in poll_all(ObstacleSensor(settings, two_obstacles()), 0.5)]
    c = [m.position_W for _, m in poll_all(ObstacleSensor(SensorSettings(rate_hz=25.0, noise_std_m=0.01, seed=43), two_obstacles()), 0.5)]
    np.testing.assert_array_equal(np.array(a), np.array(b))
    assert not np.allclose(np.array(a), np.array(c))


def test_sensor_noise_has_the_stated_spread():
    std = 0.01
    obstacle = (ObstacleSettings(radius_m=0.1, position_m=(0.0, 0.0, 0.0), velocity_m_s=(0.0, 0.0, 0.0)),)
    sensor = ObstacleSensor(SensorSettings(rate_hz=100.0, noise_std_m=std, seed=1), obstacle)
    samples = np.array([m.position_W for m in sensor.poll(20.0)])  # 2001 samples taken at once
    assert samples.shape == (2001, 3)
    assert np.abs(samples.mean(axis=0)).max() < 4 * std / np.sqrt(len(samples))
    np.testing.assert_allclose(samples.std(axis=0), std, rtol=0.06)
