"""`fasm up exp1-large-fast --plant ros2` with the driver stand-in of tests/ros2_peer.py as the arm: the loop
closes through ROS 2 topics only (rmw_zenoh's contract: /joint_states in, forward_velocity_controller's commands
out), the arm keeps clear of the scenario's obstacle (min h > 0) and ends within 5 mm of the goal; the obstacle
played as phantoms by `fasm obstacles`, and published by the stand-in on /fasm/obstacles.

The phantom run is the scenario's whole 45 s task on the wall clock (about 55 s with the start) and ends at the goal;
the run with the obstacle on /fasm/obstacles stops after OBSTACLE_RUN_S, when the obstacle has passed the arm (its
nearest approach comes about 3 s into the task): the loop to the goal is the phantom run's claim, the obstacle's path
through ROS topics this one's."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from ros2_peer import DriverPeer

from fasm.cell import gateway_caps
from fasm.robot import ur5
from fasm.scenario import initial_configuration, load_scenario
from fasm.evaluation.launcher import UpSettings, credentials, up

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`

TEST_TIMEOUT_S = 150.0
SCENARIO = "exp1-large-fast"
OBSTACLE_RUN_S = 12.0


def play_obstacles(peer: DriverPeer, scenario, stop: threading.Event) -> None:
    """The scenario's obstacles on /fasm/obstacles at its sensor's rate, as the stand-in's SPHERE markers (ns
    `phantom`, a sensor the scenario's cell lists), from the first command that moves the arm."""
    while not stop.is_set() and not any(h.u_rad_s.any() for h in peer.heard_since(0.0)):
        stop.wait(0.01)
    t0 = time.time()
    period_s = 1.0 / scenario.sensor.rate_hz
    while not stop.wait(period_s):
        t = time.time() - t0
        spheres = [(i, np.asarray(o.position_m) + t * np.asarray(o.velocity_m_s), o.radius_m)
                   for i, o in enumerate(scenario.obstacles)]
        peer.put_spheres(spheres, time.time_ns())


@pytest.mark.parametrize("obstacles", ["phantom", "ros2"])
def test_the_loop_closes_through_ros2_topics_clear_of_the_obstacle_and_at_the_goal(obstacles, tmp_path):
    scenario = load_scenario(SCENARIO)
    q0 = initial_configuration(scenario, ur5())
    accel = gateway_caps(scenario.cell).accel.value
    peers: list[DriverPeer] = []
    stop = threading.Event()

    def on_router(endpoint: str) -> None:
        peer = DriverPeer(endpoint, "ros", credentials()["ros"], q0, accel).start()
        peers.append(peer)
        if obstacles == "ros2":
            threading.Thread(target=play_obstacles, args=(peer, scenario, stop), daemon=True).start()

    settings = UpSettings(SCENARIO, plant="ros2", out=tmp_path / "up", timeout_s=120.0, figures=False,
                          obstacles="none" if obstacles == "ros2" else None,
                          duration_s=OBSTACLE_RUN_S if obstacles == "ros2" else None)
    try:
        metrics = up(settings, on_router=on_router)
    finally:
        stop.set()
        for peer in peers:
            peer.close()
    peer = peers[0]
    summary = {k: metrics.get(k) for k in ("min_h_m", "min_H_m", "final_position_error_m", "duration_s")}
    print(f"{SCENARIO}, obstacle {obstacles}: {summary}, {len(peer.commands)} commands")
    assert metrics["min_h_m"] > 0.0, summary
    assert metrics["min_H_m"] < 0.5, summary  # the controller's barriers saw the obstacle near the arm
    if obstacles == "phantom":
        assert metrics["final_position_error_m"] <= 0.005, summary
    else:
        assert metrics["duration_s"] == pytest.approx(OBSTACLE_RUN_S, abs=1.0), summary
    assert not peer.commands[-1].u_rad_s.any(), "the bridge's last command is not zero"
    assert peer.bad_attachments == 0
    log = (tmp_path / "up" / "ros2.log").read_text()
    assert "done: zero command sent" in log and "refused" not in log, log[-2000:]
