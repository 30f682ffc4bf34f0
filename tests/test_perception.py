"""The perception contract's pure cores: the observer's tracks (clocks, sensors, frames, timeouts) and the
controller's obstacle slots (the nearest obstacles take them, re-chosen every step)."""

from __future__ import annotations

import numpy as np
import pytest

from fasm.controller.obstacle_slots import ObstacleBook, clearance_m
from fasm.messages import ObstacleEstimateMessage
from fasm.gpio_bound import GpioGains
from fasm.observer.gpio import GpioObserver
from fasm.cell import PerceptionSensor
from fasm.observer.tracks import ClockError, Dropped, Tracks

GAINS = GpioGains((5.0, 10.0, 2.0), 0.04, 0.9999, 0.8)
T0 = 1.8e9  # a Unix time: the host clock of a real cell


def host_tracks(*sources: PerceptionSensor, **kw) -> Tracks:
    return Tracks(GAINS, sources, clock="host", clock_tolerance_s=0.1, track_timeout_s=0.5, **kw)


def test_a_sensor_clock_offset_is_corrected_to_the_same_estimates_as_a_synchronised_sensor():
    offset = 3.25  # the sensor's clock runs 3.25 s ahead of the host's
    synced = host_tracks(PerceptionSensor("cam"))
    shifted = host_tracks(PerceptionSensor("cam", clock_offset_s=offset))
    for k in range(10):
        t = T0 + 0.04 * k
        p = np.array([0.5, 0.1 * k, 0.3])
        a = synced.measure(1, "cam", "W", t, p, 0.1, now_s=t + 0.01)
        b = shifted.measure(1, "cam", "W", t + offset, p, 0.1, now_s=t + 0.01)
        if k == 0:
            assert a is None and b is None  # the GPIO starts from two samples
            continue
        assert b.t_s == pytest.approx(a.t_s, abs=1e-6)
        np.testing.assert_allclose(b.D, a.D, atol=1e-9)
    assert shifted.stack_time("cam", T0 + offset) == pytest.approx(T0)


def test_a_clock_beyond_the_tolerance_is_an_error_that_names_both_clocks():
    tracks = host_tracks(PerceptionSensor("cam"))
    with pytest.raises(ClockError) as e:
        tracks.measure(1, "cam", "W", T0 + 2.0, np.zeros(3), 0.1, now_s=T0)
    message = str(e.value)
    assert "sensor 'cam'" in message and "sensor's clock" in message and "host" in message
    assert "+2.000 s apart" in message and "clock_offset_s" in message
    assert tracks.ids == []  # nothing tracked from it
    with pytest.raises(ClockError, match="-0.700 s apart"):  # behind by more than the tolerance and a track's life
        tracks.measure(1, "cam", "W", T0 - 0.7, np.zeros(3), 0.1, now_s=T0)
    # Within the tolerance ahead, or late by less than that and a track's life, it is accepted.
    assert tracks.measure(1, "cam", "W", T0 + 0.05, np.zeros(3), 0.1, now_s=T0) is None
    assert tracks.measure(2, "cam", "W", T0 - 0.55, np.zeros(3), 0.1, now_s=T0) is None
    assert tracks.ids == [1, 2]


def test_the_simulated_clock_is_not_checked_against_the_host():
    tracks = Tracks(GAINS, (PerceptionSensor("sim"),), clock="sim")
    assert tracks.measure(0, "sim", "W", 0.0, np.zeros(3), 0.1, now_s=T0) is None
    with pytest.raises(Exception, match="clock = 'utc'"):
        Tracks(GAINS, (), clock="utc")


def test_unknown_sensors_foreign_frames_missing_radii_and_claimed_ids_are_dropped_with_a_reason():
    cam = PerceptionSensor("cam", frame="cam0", position_W_m=(1.0, 0.0, 0.5), quat_W_wxyz=(0.0, 0.0, 0.0, 1.0),
                           default_radius_m=0.08)
    tracks = host_tracks(cam, PerceptionSensor("lidar"))
    drop = tracks.measure(1, "radar", "W", T0, np.zeros(3), 0.1, now_s=T0)
    assert isinstance(drop, Dropped) and "'radar'" in drop.detail and "cam, lidar" in drop.detail
    drop = tracks.measure(1, "cam", "lidar0", T0, np.zeros(3), 0.1, now_s=T0)
    assert isinstance(drop, Dropped) and "frame" in drop.reason
    drop = tracks.measure(1, "lidar", "W", T0, np.zeros(3), 0.0, now_s=T0)
    assert isinstance(drop, Dropped) and "no radius" in drop.reason
    # The camera's frame: rotated by pi about z and placed at (1, 0, 0.5); no radius given, its default applies.
    assert tracks.measure(2, "cam", "cam0", T0, np.array([0.2, 0.1, 0.0]), 0.0, now_s=T0) is None
    estimate = tracks.measure(2, "cam", "cam0", T0 + 0.04, np.array([0.2, 0.1, 0.0]), 0.0, now_s=T0 + 0.04)
    np.testing.assert_allclose(estimate.position_W, [0.8, -0.1, 0.5], atol=1e-9)
    assert estimate.radius_m == 0.08
    drop = tracks.measure(2, "lidar", "W", T0 + 0.08, np.zeros(3), 0.1, now_s=T0 + 0.08)
    assert isinstance(drop, Dropped) and "another sensor" in drop.reason


def test_a_track_not_updated_for_its_timeout_ends_and_a_new_one_starts_fresh():
    tracks = host_tracks(PerceptionSensor("cam"))
    for k in range(5):
        tracks.measure(4, "cam", "W", T0 + 0.04 * k, np.array([0.5, 0.0, 0.3]), 0.1, now_s=T0 + 0.04 * k)
    last = T0 + 0.16
    assert tracks.expire(last + 0.49) == []
    assert tracks.expire(last + 0.51) == [4]
    assert tracks.ids == []
    assert tracks.measure(4, "cam", "W", last + 0.6, np.zeros(3), 0.1, now_s=last + 0.6) is None  # restarts


def test_in_simulated_time_a_track_ends_when_the_other_tracks_have_moved_on():
    tracks = Tracks(GAINS, (PerceptionSensor("sim"),), clock="sim", track_timeout_s=0.5)
    for k in range(30):
        tracks.measure(0, "sim", "W", 0.04 * k, np.zeros(3), 0.1, now_s=0.0)
        if k < 5:
            tracks.measure(1, "sim", "W", 0.04 * k, np.ones(3), 0.1, now_s=0.0)
        ended = tracks.expire()
        assert ended == ([1] if k == 17 else []), k  # 0.68 s - 0.16 s > 0.5 s first at k = 17


def test_the_observer_core_is_the_gpio_for_a_synchronised_world_frame_sensor():
    tracks = host_tracks(PerceptionSensor("cam"))
    core = GpioObserver(3, 0.1, GAINS)
    for k in range(20):
        t, p = T0 + 0.04 * k, np.array([0.5, 0.01 * k, 0.3])
        a, b = tracks.measure(3, "cam", "W", t, p, 0.1, now_s=t), core.update(t, p)
        assert (a is None) == (b is None)
        if a is not None:
            np.testing.assert_array_equal(a.D, b.D)


# ------------------------------------------------------------------------------------------------ slots

POINTS_W = np.array([[0.5, 0.0, 0.4], [0.3, 0.0, 0.4], [0.1, 0.0, 0.3]])


def estimate(obstacle_id: int, position, t_s: float = 10.0, velocity=(0.0, 0.0, 0.0), radius: float = 0.1):
    D = np.vstack([position, velocity, np.zeros(3)])
    return ObstacleEstimateMessage(obstacle_id, t_s + 0.04, obstacle_id, t_s, 0.04, radius, 0.02, D.reshape(-1))


def test_within_the_slots_every_obstacle_is_considered_in_id_order():
    book = ObstacleBook(slots=3, estimate_max_age_s=0.25)
    for i in (5, 2):
        assert book.store(estimate(i, [2.0 + i, 0, 0])) is None
    sel = book.select(10.04, lambda: pytest.fail("no kinematics needed within the slots"))
    assert [o.obstacle_id for o in sel.obstacles] == [2, 5] and sel.n_unconsidered == 0 and sel.stale == []


def test_a_near_obstacle_arriving_after_far_ones_takes_a_slot_and_the_left_out_are_counted():
    book = ObstacleBook(slots=2, estimate_max_age_s=0.25)
    book.store(estimate(1, [3.0, 0.0, 0.4]))  # far, first
    book.store(estimate(2, [2.0, 0.0, 0.4]))
    assert [o.obstacle_id for o in book.select(10.04, lambda: POINTS_W).obstacles] == [1, 2]
    book.store(estimate(7, [0.5, 0.2, 0.4]))  # near, last
    sel = book.select(10.04, lambda: POINTS_W)
    assert [o.obstacle_id for o in sel.obstacles] == [2, 7] and sel.n_unconsidered == 1
    # Re-chosen every step: obstacle 1 moving in (predicted at the step's time) displaces obstacle 2.
    book.store(estimate(1, [3.0, 0.0, 0.4], velocity=(-5.0, 0.0, 0.0)))
    sel = book.select(10.5, lambda: POINTS_W)
    assert [o.obstacle_id for o in sel.obstacles] == [1, 7]
    left_out = estimate(2, [2.0, 0.0, 0.4]).to_estimate()
    assert all(clearance_m(o, POINTS_W, 10.5) < clearance_m(left_out, POINTS_W, 10.5) for o in sel.obstacles)


def test_an_ended_track_is_forgotten_and_a_stale_one_is_reported_with_both_clocks():
    book = ObstacleBook(slots=1, estimate_max_age_s=0.25)
    book.store(estimate(1, [1.0, 0.0, 0.4], t_s=10.0))
    book.store(estimate(2, [3.0, 0.0, 0.4], t_s=12.0))
    sel = book.select(10.1, lambda: POINTS_W)
    assert sel.stale == ["obstacle 2"]  # from the future of this clock: not trusted either, though not considered
    message = book.clock_message("obstacle 2", 10.1)
    assert "stack clock" in message and "-1.900 s apart" in message and "clock_offset_s" in message
    assert book.forget(2) and not book.forget(2)
    assert book.select(10.1, lambda: POINTS_W).stale == []


def test_the_book_refuses_tracks_beyond_its_size():
    book = ObstacleBook(slots=1, estimate_max_age_s=0.25, max_tracks=2)
    assert book.store(estimate(1, [1, 0, 0])) is None and book.store(estimate(2, [1, 0, 0])) is None
    assert "beyond" in book.store(estimate(3, [1, 0, 0]))
    assert book.store(estimate(2, [1, 1, 0])) is None  # an update of a known one is always kept


def test_an_obstacle_heading_for_the_arm_ranks_by_its_path_over_the_lookahead():
    """Far but fast towards the arm beats near but still, once its path over the look-ahead reaches the arm."""
    still = estimate(1, [0.5, 0.5, 0.4])  # 0.5 m beside the end effector, at rest
    coming = estimate(2, [2.0, 0.0, 0.4], velocity=(-1.0, 0.0, 0.0))  # 1.5 m away, 1 m/s straight at it
    at_now = ObstacleBook(slots=1, estimate_max_age_s=0.25)
    path = ObstacleBook(slots=1, estimate_max_age_s=0.25, lookahead_s=3.0)
    for book in (at_now, path):
        book.store(still)
        book.store(coming)
    assert [o.obstacle_id for o in at_now.select(10.04, lambda: POINTS_W).obstacles] == [1]
    assert [o.obstacle_id for o in path.select(10.04, lambda: POINTS_W).obstacles] == [2]
    # The swept distance is the exact one to the segment: a point beside the path's middle.
    e = estimate(3, [0.0, 1.0, 0.0], velocity=(1.0, 0.0, 0.0), radius=0.1).to_estimate()
    assert clearance_m(e, np.array([[0.5, 0.0, 0.0]]), 10.04, lookahead_s=1.0) == pytest.approx(1.0 - 0.1 - 0.02, abs=1e-12)
