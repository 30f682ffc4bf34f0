"""`fasm sim`: the MuJoCo UR5 as the plant of the distributed stack.

Joint state out at 500 Hz (realtime) or once per control period (lockstep), commands in (speedj-like, after the
scenario's actuation delay), the scenario's obstacles moving, their sensed positions out at the sensor's rate with
its noise and latency, and the truth (obstacle centres, MuJoCo's minimum distances to the real link shapes).
In lockstep the plant advances only once the command answering its latest state has arrived: the run is then
deterministic and faster than real time. Without commands for `command_timeout_s` the arm brakes to rest.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from fasm.keys import Keys
from fasm.messages import JointState, JointVelocityCommand, ObstacleEstimateMessage, ObstacleMeasurement, PlantTruth
from fasm.node import ServiceNode, wait_for_services
from fasm.robot import ur5
from fasm.scenario import Scenario
from fasm.scenario import initial_configuration
from fasm.sim.mujoco_plant import MujocoPlant
from fasm.obstacle_sensor import ObstacleSensor
from fasm.transport import Connection
from fasm.statistics import median_p99_max

STEP_S = 0.002  # the plant's step and the 500 Hz state rate
SIM_SENSOR = "sim"  # the sensor id of the simulated obstacle sensor
# Realtime: the share of a period the sim waits for the answer to its state before it steps the plant without it
ANSWER_WINDOW = 0.75


@dataclass(frozen=True)
class SimSettings:
    """How the sim service runs: lockstep or real time, its watchdog, whom it waits for, how long."""

    lockstep: bool = False
    command_timeout_s: float = 0.1
    wait_for: tuple[str, ...] = ("controller", "observer")
    start_timeout_s: float = 30.0
    command_wait_s: float = 10.0  # lockstep: give up when the controller is silent that long
    duration_s: float | None = None  # None: the scenario's task duration


def main(conn: Connection, keys: Keys, scenario: Scenario, settings: SimSettings) -> int:
    """Run the scenario's plant, sensor and obstacles on the stack until its duration ends; the exit status."""
    radii = tuple(o.radius_m for o in scenario.obstacles)
    plant = MujocoPlant(initial_configuration(scenario, ur5()), radii,
                        # speedj always has an acceleration; "no limit" in a scenario becomes a very high one
                        accel_limit_rad_s2=scenario.plant.accel_limit_rad_s2 or 1e6,
                        # In lockstep the sim waits for every command, so its watchdog would only see plant time stand still.
                        command_timeout_s=1e9 if settings.lockstep else settings.command_timeout_s,
                        timestep_s=STEP_S,
                        obstacle_half_axes_m=tuple(tuple(o.half_axis_m) for o in scenario.obstacles))
    sensor = ObstacleSensor(scenario.sensor, scenario.obstacles)
    delay_s = scenario.plant.delay_s
    ts = scenario.controller.ts_s
    duration_s = settings.duration_s or scenario.task.duration_s
    with ServiceNode("sim", conn, keys) as node:
        pending: deque[tuple[float, np.ndarray]] = deque()
        answered = threading.Condition()
        last_answer = {"state_seq": -1}
        estimated: dict[int, float] = {}  # obstacle id -> newest measurement time the controller holds an estimate of

        sent_at: dict[int, float] = {}  # state seq -> perf_counter when published (realtime latency)
        latencies_ms: list[float] = []
        missed = {"deadlines": 0}

        def on_command(sample) -> None:
            msg = node.decode(JointVelocityCommand, sample)
            if msg is None:
                return
            with answered:
                t_sent = sent_at.pop(msg.state_seq, None)
            if t_sent is not None:
                latencies_ms.append(1e3 * (time.perf_counter() - t_sent))
            with answered:
                pending.append((plant_time() + delay_s, msg.u_rad_s))
                last_answer["state_seq"] = max(last_answer["state_seq"], msg.state_seq)
                answered.notify_all()

        def on_estimate(sample) -> None:
            msg = node.decode(ObstacleEstimateMessage, sample)
            if msg is not None:
                with answered:
                    estimated[msg.obstacle_id] = max(estimated.get(msg.obstacle_id, -np.inf), msg.t_meas_s)
                    answered.notify_all()

        def plant_time() -> float:
            return plant.t_s

        hold = threading.Event()

        def on_controller_token(sample) -> None:
            # A dead controller is seen in milliseconds through its liveliness token: brake without waiting for
            # the command timeout. A restarted controller's first command resumes motion.
            if str(sample.kind).endswith("DELETE"):
                with answered:
                    pending.clear()
                    hold.set()
                print(f"fasm sim: the controller is gone at t={plant.t_s:.3f} s; braking", flush=True)

        node.session.liveliness().declare_subscriber(keys.alive("controller"), on_controller_token)

        node.session.declare_subscriber(keys.command, on_command)
        if settings.lockstep and scenario.obstacles:
            # Not the observer's estimates themselves: the controller's echo of each one it has stored. Waiting on
            # those makes the controller hold the estimate before the next state reaches it, whatever the router's
            # order of forwarding (seen under load: a state overtaking an estimate changed the run).
            node.session.declare_subscriber(keys.estimate_held, on_estimate)
        state_pub = node.publisher(keys.joint_state, realtime=True)
        truth_pub = node.publisher(keys.truth)
        meas_pubs = [node.publisher(keys.measurement(i)) for i in range(len(scenario.obstacles))]
        node.announce()
        missing = wait_for_services(node.session, keys, list(settings.wait_for), settings.start_timeout_s, node.stop)
        if missing:
            print(f"fasm sim: gave up waiting for {', '.join(missing)} after {settings.start_timeout_s} s", flush=True)
            return 1
        seq = {"state": 0, "meas": 0, "truth": 0}

        sent: dict[int, list[float]] = {i: [] for i in range(len(scenario.obstacles))}

        def publish_measurements(t: float) -> None:
            for m in sensor.poll(t):
                seq["meas"] += 1
                meas_pubs[m.obstacle_id].put(ObstacleMeasurement(seq["meas"], m.t_meas_s, m.obstacle_id,
                                                                 scenario.obstacles[m.obstacle_id].radius_m, m.position_W,
                                                                 SIM_SENSOR, "W",
                                                                 () if m.half_axis_W is None else m.half_axis_W).encode())
                sent[m.obstacle_id].append(m.t_meas_s)

        def observer_caught_up() -> bool:
            """The controller holds the estimate of every obstacle's newest measurement (the GPIO answers from the
            second one on)."""
            return all(len(times) < 2 or estimated.get(i, -np.inf) >= times[-1] - 1e-9 for i, times in sent.items())

        def publish_state() -> int:
            if not settings.lockstep and seq["state"] and last_answer["state_seq"] < seq["state"]:
                missed["deadlines"] += 1  # the previous state got no command before this one
            seq["state"] += 1
            with answered:
                sent_at[seq["state"]] = time.perf_counter()
                sent_at.pop(seq["state"] - 1000, None)  # unanswered for 2 s: no longer timed
            state_pub.put(JointState(seq["state"], plant.t_s, plant.q, plant.qd).encode())
            return seq["state"]

        def publish_truth() -> None:
            seq["truth"] += 1
            centres = np.array([o.position_at(plant.t_s) for o in scenario.obstacles]).reshape(-1, 3)
            distances = plant.min_distances() if len(radii) else np.zeros(0)
            truth_pub.put(PlantTruth(seq["truth"], plant.t_s, centres.reshape(-1), np.array(radii), distances).encode())

        def advance() -> None:
            with answered:
                if hold.is_set():
                    hold.clear()
                    plant.hold()
                while pending and pending[0][0] <= plant.t_s + 0.5 * STEP_S:
                    plant.command(plant.t_s, pending.popleft()[1])
            plant.step()
            if scenario.obstacles:
                plant.set_obstacles(np.array([o.position_at(plant.t_s) for o in scenario.obstacles]))

        if scenario.obstacles:
            plant.set_obstacles(np.array([o.position_at(0.0) for o in scenario.obstacles]))
        substeps = max(1, int(round(ts / STEP_S)))
        n_steps = int(round(duration_s / ts))
        wall0 = time.perf_counter()
        print(f"fasm sim: {scenario.name}, {'lockstep' if settings.lockstep else 'realtime'}, {duration_s:.1f} s", flush=True)
        for k in range(n_steps):
            if node.stop.is_set():
                break
            if settings.lockstep:
                publish_measurements(plant.t_s)
                with answered:
                    if not answered.wait_for(observer_caught_up, settings.command_wait_s):
                        print(f"fasm sim: the controller holds no estimate of the newest obstacle measurement after "
                              f"{settings.command_wait_s} s; stopping (are the observer and the controller running, "
                              "the controller with --lockstep?)", flush=True)
                        return 1
                publish_truth()
                state_seq = publish_state()
                with answered:
                    if not answered.wait_for(lambda seq=state_seq: last_answer["state_seq"] >= seq or node.stop.is_set(), settings.command_wait_s):
                        print(f"fasm sim: no command for state {state_seq} within {settings.command_wait_s} s; stopping", flush=True)
                        return 1
                for _ in range(substeps):
                    advance()
            else:
                for i in range(substeps):
                    publish_measurements(plant.t_s)
                    state_seq = publish_state()
                    # Like a robot's controller, which receives on its own: idle (GIL released) until this state's
                    # command is in or most of the period is gone, and only then the MuJoCo work of the period, so
                    # the plant's own computation never delays a command's arrival.
                    answer_by = wall0 + plant.t_s + ANSWER_WINDOW * STEP_S
                    with answered:
                        answered.wait_for(lambda seq=state_seq: last_answer["state_seq"] >= seq or node.stop.is_set(),
                                          max(0.0, answer_by - time.perf_counter()))
                    if i % 5 == 0:
                        publish_truth()
                    advance()
                    lag = wall0 + plant.t_s - time.perf_counter()
                    if lag > 0:
                        time.sleep(lag)
            node.publish_status("running", plant.t_s, progress=(k + 1) / n_steps, braking=bool(plant.braking))
        publish_truth()
        publish_state()
        report = {"states": seq["state"], "commands_matched": len(latencies_ms), "missed_deadlines": missed["deadlines"]}
        if latencies_ms:
            report["state_to_command_ms"] = median_p99_max(latencies_ms)
        node.publish_status("done", plant.t_s, force=True, progress=1.0, wall_s=time.perf_counter() - wall0, **report)
        print(f"fasm sim: done, {plant.t_s:.2f} s simulated in {time.perf_counter() - wall0:.1f} s", flush=True)
        print("fasm sim: report " + json.dumps(report), flush=True)
    return 0
