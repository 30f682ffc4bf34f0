"""`fasm sim`: the MuJoCo UR5 as the plant of the distributed stack; the node wires `fasm.sim.lockstep.Lockstep`
(the plant, its sensor, the lockstep or realtime exchange with the controller) to the keys."""

from __future__ import annotations

from fasm import logs
from fasm.keys import Keys
from fasm.messages import JointState, JointVelocityCommand, ObstacleEstimateMessage, ObstacleMeasurement, PlantTruth
from fasm.node import ServiceNode, wait_for_services
from fasm.scenario import Scenario
from fasm.sim.lockstep import Lockstep, SimSettings, make_plant
from fasm.transport import Connection

__all__ = ["SimSettings", "main"]


class _Publishers:
    """The sim's outbox: each message on its key."""

    def __init__(self, node: ServiceNode, keys: Keys, n_obstacles: int) -> None:
        self._state = node.publisher(keys.joint_state, realtime=True)
        self._truth = node.publisher(keys.truth)
        self._measurements = [node.publisher(keys.measurement(i)) for i in range(n_obstacles)]

    def state(self, msg: JointState) -> None:
        self._state.put(msg.encode())

    def truth(self, msg: PlantTruth) -> None:
        self._truth.put(msg.encode())

    def measurement(self, msg: ObstacleMeasurement) -> None:
        self._measurements[msg.obstacle_id].put(msg.encode())


def _subscribe(node: ServiceNode, keys: Keys, sim: Lockstep) -> None:
    def on_command(sample) -> None:
        msg = node.decode(JointVelocityCommand, sample)
        if msg is not None:
            sim.command(msg)

    def on_estimate(sample) -> None:
        msg = node.decode(ObstacleEstimateMessage, sample)
        if msg is not None:
            sim.estimate_held(msg)

    def on_controller_token(sample) -> None:
        # A dead controller is seen in milliseconds through its liveliness token: brake without waiting for
        # the command timeout.
        if sample.kind == node.zenoh.SampleKind.DELETE:
            node.log.warning(sim.controller_gone())

    node.session.liveliness().declare_subscriber(keys.alive("controller"), on_controller_token)
    node.session.declare_subscriber(keys.command, on_command)
    if sim.settings.lockstep and sim.scenario.obstacles:
        # Not the observer's estimates themselves: the controller's echo of each one it has stored. Waiting on
        # those makes the controller hold the estimate before the next state reaches it, whatever the router's
        # order of forwarding (under load a state can overtake an estimate, and that changes the run).
        node.session.declare_subscriber(keys.estimate_held, on_estimate)


def main(conn: Connection, keys: Keys, scenario: Scenario, settings: SimSettings) -> int:
    """Run the scenario's task (or `settings.duration_s`) once the services waited for are up; 1 when they are
    not, or when the controller stops answering in lockstep."""
    log = logs.configure("sim")
    plant = make_plant(scenario, settings)
    with ServiceNode("sim", conn, keys) as node:
        sim = Lockstep(plant, scenario, settings, _Publishers(node, keys, len(scenario.obstacles)), node.stop)
        _subscribe(node, keys, sim)
        node.announce()
        missing = wait_for_services(node.session, keys, list(settings.wait_for), settings.start_timeout_s, node.stop)
        if missing:
            log.error("gave up waiting for %s after %s s", ", ".join(missing), settings.start_timeout_s)
            return 1
        sim.start()
        log.info("%s, %s, %.1f s", scenario.name, "lockstep" if settings.lockstep else "realtime", sim.duration_s)
        for k in range(sim.n_periods):
            if node.stop.is_set():
                break
            failure = sim.period()
            if failure:
                log.error(failure)
                return 1
            node.publish_status("running", plant.t_s, progress=(k + 1) / sim.n_periods, braking=bool(plant.braking))
        report = sim.finish()
        node.publish_status("done", plant.t_s, force=True, progress=1.0, wall_s=sim.wall_s, **report)
        log.info("done, %.2f s simulated in %.1f s", plant.t_s, sim.wall_s)
        logs.report("sim", report)
    return 0
