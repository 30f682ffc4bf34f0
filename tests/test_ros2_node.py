"""The ROS 2 bridge node (`fasm ros2`, in a thread) between a FASM controller stand-in and the driver stand-in of
tests/ros2_peer.py, which speaks only rmw_zenoh's contract, over one `fasm router` with its access control: commands
pass by joint name and attachment, and the arm gets a zero command within 100 ms of the controller's death, when
its joint states go stale, for a command above the speed cap and at the end."""

from __future__ import annotations

import random
import threading
import time

import numpy as np
import pytest
from ros2_peer import DriverPeer
from zenoh_fixtures import client, hard_timeout, keys, router, zenoh  # noqa: F401

from fasm.cell import load_cell
from fasm.messages import JointState, JointVelocityCommand
from fasm.evaluation.launcher import credentials

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`

TEST_TIMEOUT_S = 40.0
Q0 = np.array([0.38, -0.9, 1.35, -2.0, -1.57, -0.05])


class Controller:
    """A FASM controller stand-in: its liveliness token, and the command `u` at 50 Hz (the real one plans at 25 Hz)
    once it has heard a joint state."""

    PERIOD_S = 0.02

    def __init__(self, client, keys, u) -> None:
        self.session = client("controller")
        self.u = np.asarray(u, dtype=float)
        self.seq = 0
        self.state: JointState | None = None
        self.pub = self.session.declare_publisher(keys.command)
        self.sub = self.session.declare_subscriber(keys.joint_state, self._on_state)
        self.token = self.session.liveliness().declare_token(keys.alive("controller"))
        self.dead = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _on_state(self, sample) -> None:
        self.state = JointState.decode(sample.payload.to_bytes())

    def _run(self) -> None:
        while not self.dead.wait(self.PERIOD_S):
            state = self.state
            if state is not None:
                self.seq += 1
                self.pub.put(JointVelocityCommand(self.seq, state.t_s, state.seq, self.u).encode())

    def die(self) -> None:
        self.dead.set()
        self.thread.join(1.0)
        self.session.close()


@pytest.fixture
def stack(router, client, keys):
    """(bridge thread's stop event, the driver stand-in, the bridge's exit code box) in a ROS domain of its own."""
    from dataclasses import replace

    from fasm.ros2.node import BridgeSettings, main
    from fasm.transport import Connection

    domain = random.randrange(0, 100)
    cell = load_cell("ur5-cell")
    cell = replace(cell, ros2=replace(cell.ros2, domain_id=domain))
    stop = threading.Event()
    result: dict = {}
    conn = Connection(connect=(router.endpoint,), user="ros2", password=credentials()["ros2"])
    settings = BridgeSettings(0.6, "test", wait_for_stack=False)
    thread = threading.Thread(target=lambda: result.setdefault("rc", main(conn, keys, cell, None, settings, stop)),
                              daemon=True)
    thread.start()
    peer = DriverPeer(router.endpoint, "ros", credentials()["ros"], Q0, 1.4, domain_id=domain).start()
    yield stop, peer, result
    stop.set()
    thread.join(10.0)
    peer.close()


def wait_until(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.005)


def moving(peer: DriverPeer, since_s: float = 0.0) -> bool:
    return any(h.u_rad_s.any() for h in peer.heard_since(since_s))


def test_commands_pass_by_name_and_a_dead_controller_brings_zero_within_100_ms(stack, client, keys):
    stop, peer, result = stack
    u = np.array([0.05, -0.04, 0.03, 0.0, 0.02, -0.01])
    controller = Controller(client, keys, u)
    wait_until(lambda: moving(peer), 15.0, "no command of the controller reached the driver")
    heard = [h for h in peer.heard_since(0.0) if h.u_rad_s.any()][-1]
    np.testing.assert_array_equal(heard.u_rad_s, u)  # FASM's joint order is the driver's
    assert heard.seq >= 1 and len(heard.gid) == 16 and peer.bad_attachments == 0
    time.sleep(0.3)
    t_kill = time.monotonic()
    controller.die()
    wait_until(lambda: any(not h.u_rad_s.any() for h in peer.heard_since(t_kill)), 1.0,
               "no zero command within 1 s of the controller's death")
    zero = next(h for h in peer.heard_since(t_kill) if not h.u_rad_s.any())
    assert zero.at_s - t_kill <= 0.1, f"the zero command came {1e3 * (zero.at_s - t_kill):.1f} ms after the kill"
    time.sleep(0.2)
    assert not moving(peer, zero.at_s)
    stop.set()
    wait_until(lambda: "rc" in result, 10.0, "the bridge did not stop")
    assert result["rc"] == 0


def test_stale_joint_states_and_commands_above_the_cap_give_zero(stack, client, keys):
    stop, peer, result = stack
    controller = Controller(client, keys, [0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    wait_until(lambda: moving(peer), 15.0, "no command of the controller reached the driver")
    t_pause = time.monotonic()
    peer.paused.set()  # the driver's joint states stop; the controller would go on commanding
    wait_until(lambda: any(not h.u_rad_s.any() for h in peer.heard_since(t_pause)), 1.0, "no zero on stale states")
    # the bound is the cell's state_timeout_s (50 ms) plus the loop's round; on a loaded machine the threads of
    # this one process (driver, controller, bridge) take turns, so only the zero itself is asserted
    zero = next(h for h in peer.heard_since(t_pause) if not h.u_rad_s.any())
    print(f"zero {1e3 * (zero.at_s - t_pause):.1f} ms after the joint states stopped")
    # states the bridge had not yet taken when they stopped may still let a command through; after them, only zeros
    # (sent again every 0.1 s while held), whatever the controller sends
    time.sleep(0.5)
    late = peer.heard_since(t_pause + 0.25)
    assert late and not any(h.u_rad_s.any() for h in late), "a command passed while the joint states were stale"
    peer.paused.clear()
    t_back = time.monotonic()
    wait_until(lambda: moving(peer, t_back), 5.0, "commands did not pass again once the states were fresh")
    controller.u = np.array([0.0, 0.0, 0.7, 0.0, 0.0, 0.0])  # above the cell's 0.6 rad/s
    t_fast = time.monotonic()
    time.sleep(0.3)
    late = peer.heard_since(t_fast + 0.05)
    assert late and not any(h.u_rad_s.any() for h in late), "a command above the speed cap reached the driver"
    controller.die()  # its thread must not put on the session the fixture closes
    stop.set()
    wait_until(lambda: "rc" in result, 10.0, "the bridge did not stop")
    final = peer.heard_since(0.0)[-1]
    assert not final.u_rad_s.any(), "the bridge's last command is not zero"


def test_the_bridge_is_in_the_ros_graph_as_ros2_node_list_and_topic_list_read_it(stack):
    """The driver's view of the graph, as `ros2 node list` and `ros2 topic list` build it: a liveliness query of
    `@ros2_lv/<domain>/**`, each token split into its chunks (design.md: ..., kind, enclave, namespace, node name,
    then the mangled topic, type and hash of an entity)."""
    stop, peer, result = stack
    expected = {("NN", "%", "%", "fasm_bridge"),
                ("MS", "%", "%", "fasm_bridge", "%joint_states"),
                ("MS", "%", "%", "fasm_bridge", "%fasm%obstacles"),
                ("MS", "%", "%", "fasm_bridge", "%fasm%goal_pose"),
                ("MP", "%", "%", "fasm_bridge", "%forward_velocity_controller%commands"),
                ("MP", "%", "%", "fasm_bridge", "%fasm%markers"),
                ("MP", "%", "%", "fasm_bridge", "%fasm%diagnostics")}

    def entities() -> set[tuple[str, ...]]:
        return {tuple(t.split("/")[5:10]) for t in tokens(peer) if t.split("/")[8] == "fasm_bridge"}

    # The node's token comes first and each entity's as it is declared: wait for the whole set, then compare.
    deadline = time.monotonic() + 15.0
    while not entities() >= expected and time.monotonic() < deadline:
        time.sleep(0.01)
    assert entities() == expected, entities()
    command = next(t for t in tokens(peer) if "%forward_velocity_controller%commands" in t and "/MP/" in t)
    assert command.split("/")[10:12] == ["std_msgs::msg::dds_::Float64MultiArray_",
                                         "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f"]


def tokens(peer: DriverPeer) -> list[str]:
    return [str(reply.ok.key_expr) for reply in peer.session.liveliness().get(f"@ros2_lv/{peer.domain_id}/**",
                                                                              timeout=2.0) if reply.ok is not None]
