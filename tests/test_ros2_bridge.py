"""The ROS 2 bridge's pure core (fasm.ros2.bridge, fasm.ros2.graph): joint states matched by name, markers as
obstacle measurements, the command gate's safety policy, and the graph's keys and tokens; the messages it writes
decoded by rclpy (the `ros2-test` extra) to the values it meant."""

from __future__ import annotations

import numpy as np
import pytest

from fasm.cell import Ros2Settings, cell_from_dict
from fasm.command_policy import Hold
from fasm.errors import ConfigError, WireError
from fasm.holds import HoldCause
from fasm.messages import ControllerDiagnostics, ObstacleEstimateMessage
from fasm.robot import JOINT_NAMES
from fasm.ros2 import bridge
from fasm.ros2.contract import EntityKind, parse_token
from fasm.ros2.graph import graph
from fasm.ros2.messages import DIAGNOSTIC_ARRAY, MARKER_ARRAY, JOINT_STATE, Codec


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec()


def test_joint_states_are_matched_by_name_not_position(codec):
    names = ["wrist_3_joint", "elbow_joint", "shoulder_pan_joint", "wrist_1_joint", "shoulder_lift_joint",
             "wrist_2_joint", "gripper_joint"]
    q = np.arange(7) * 0.1
    msg = codec.joint_state(1_700_000_000_123_456_789, names, q, -q)
    state = bridge.fasm_joint_state(codec.decode(JOINT_STATE, codec.encode(JOINT_STATE, msg)), 5, 12.5)
    expected = [q[names.index(j)] for j in JOINT_NAMES]
    np.testing.assert_array_equal(state.q_rad, expected)
    np.testing.assert_array_equal(state.qd_rad_s, -np.asarray(expected))
    assert (state.seq, state.t_s) == (5, 12.5)


def test_a_driver_prefix_matches_and_a_missing_or_doubled_joint_is_refused_by_name():
    assert bridge.joint_order([f"ur5_{j}" for j in reversed(JOINT_NAMES)]).tolist() == [5, 4, 3, 2, 1, 0]
    with pytest.raises(WireError, match=r"elbow_joint \(none of"):
        bridge.joint_order([j for j in JOINT_NAMES if j != "elbow_joint"])
    with pytest.raises(WireError, match=r"elbow_joint \(several of"):
        bridge.joint_order([j for j in JOINT_NAMES if j != "elbow_joint"] + ["a_elbow_joint", "b_elbow_joint"])


def test_the_joint_matcher_matches_again_only_when_the_names_change():
    match = bridge.JointMatcher()
    first = match(list(JOINT_NAMES))
    assert match(list(JOINT_NAMES)) is first and first.tolist() == [0, 1, 2, 3, 4, 5]
    assert match(list(reversed(JOINT_NAMES))).tolist() == [5, 4, 3, 2, 1, 0]
    with pytest.raises(WireError, match="wrist_3_joint"):
        match(list(JOINT_NAMES[:5]))


def test_a_joint_state_without_velocities_is_refused(codec):
    with pytest.raises(WireError, match="needs both for every joint"):
        bridge.fasm_joint_state(codec.joint_state(0, list(JOINT_NAMES), np.zeros(6)), 1, 0.0)


def _marker(codec, kind, marker_id=3, ns="", frame="base_link", scale=(0.4, 0.4, 0.3), quat_xyzw=(0, 0, 0, 1),
            action=bridge.ADD):
    m = bridge._marker(codec, codec.header(2_500_000_000, frame), ns, marker_id, kind, (1, 1, 1, 1),
                       (0.6, -0.4, 0.18), scale, (quat_xyzw[3], *quat_xyzw[:3]))
    m.action = action
    return m


def test_markers_become_sphere_and_capsule_measurements(codec):
    s = np.sqrt(0.5)
    array = codec.types["visualization_msgs/msg/MarkerArray"](markers=[
        _marker(codec, bridge.SPHERE), _marker(codec, bridge.CYLINDER, 4, ns="tracker", quat_xyzw=(s, 0, 0, s)),
        _marker(codec, bridge.SPHERE, 5, frame="camera"), _marker(codec, bridge.LINE_LIST, 6),
        _marker(codec, bridge.SPHERE, 7, action=bridge.DELETE)])
    decoded = codec.decode(MARKER_ARRAY, codec.encode(MARKER_ARRAY, array))
    found, refused = bridge.measurements(decoded, "base_link", "ros2", 9)
    sphere, capsule, camera = found
    assert (sphere.obstacle_id, sphere.sensor_id, sphere.frame, sphere.radius_m, sphere.t_s) == (3, "ros2", "W", 0.2, 2.5)
    assert sphere.half_axis is None
    np.testing.assert_allclose(sphere.position_W, [0.6, -0.4, 0.18])
    # a quarter turn about x lays the cylinder's z axis along -y: the segment of 0.3 m has the half-axis (0, -0.15, 0)
    assert capsule.sensor_id == "tracker"
    np.testing.assert_allclose(capsule.half_axis, [0.0, -0.15, 0.0], atol=1e-12)
    assert camera.frame == "camera"
    assert [r.split(":")[0] for r in refused] == ["marker ''/6", "marker ''/7"]


def test_a_goal_in_another_frame_is_refused(codec):
    t = codec.types
    pose = t["geometry_msgs/msg/PoseStamped"](header=codec.header(0, "tool0"), pose=t["geometry_msgs/msg/Pose"](
        position=t["geometry_msgs/msg/Point"](x=0.5, y=0.0, z=0.3),
        orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=1.0, z=0.0, w=0.0)))
    with pytest.raises(WireError, match="give it in 'base_link'"):
        bridge.pose_goal(pose, "base_link")
    pose.header.frame_id = "base_link"
    assert bridge.pose_goal(pose, "base_link") == ((0.5, 0.0, 0.3), (0.0, 0.0, 1.0, 0.0))


def test_no_motion_before_a_fresh_state_and_a_live_controller():
    gate = bridge.CommandGate(0.6, 0.05)
    u = np.full(6, 0.1)
    assert gate.command(u, 0.0).hold is Hold.NOT_STARTED and gate.cause(0.0) is HoldCause.NOT_STARTED
    gate.start()
    verdict = gate.command(u, 0.0)
    assert verdict.hold is Hold.STATE_STALE and gate.message(verdict.hold) == "no joint state yet"
    gate.state(0.0)
    assert gate.command(u, 0.01).hold is Hold.CONTROLLER_GONE and gate.cause(0.01) is HoldCause.CONTROLLER_GONE
    gate.controller(alive=True)
    assert gate.cause(0.02) is HoldCause.NO_COMMAND
    verdict = gate.command(u, 0.02)
    assert verdict.hold is None and not verdict.refused and gate.cause(0.02) is None
    np.testing.assert_array_equal(verdict.u_rad_s, u)


def test_stale_states_a_gone_controller_and_the_end_send_zero_once_then_again_while_held():
    gate = bridge.CommandGate(0.6, 0.05)
    gate.start()
    gate.controller(alive=True)
    gate.state(0.0)
    assert gate.command(np.full(6, 0.1), 0.01).hold is None
    assert gate.poll(0.04) is None
    zero = gate.poll(0.051)
    assert zero.hold is Hold.STATE_STALE and not zero.u_rad_s.any()
    assert gate.message(zero.hold) == "the joint states went stale"
    assert gate.command(np.full(6, 0.1), 0.052).hold is Hold.STATE_STALE
    assert gate.poll(0.06) is None and gate.poll(0.051 + bridge.ZERO_REPEAT_S).hold is Hold.STATE_STALE
    gate.state(1.0)
    assert gate.poll(1.0) is None and gate.cause(1.0) is HoldCause.NO_COMMAND  # fresh again: waits for a command
    gate.controller(alive=False)
    assert gate.poll(1.001).hold is Hold.CONTROLLER_GONE
    gate.finish()
    assert gate.poll(1.002).hold is Hold.RUN_ENDED and gate.cause(1.002) is HoldCause.RUN_ENDED
    assert gate.counts["zero: the joint states went stale"] == 1 and gate.counts["held: the joint states went stale"] == 1


def test_a_command_above_the_speed_cap_is_refused_with_zero_and_counted():
    gate = bridge.CommandGate(0.6, 0.05)
    gate.start()
    gate.controller(alive=True)
    gate.state(0.0)
    verdict = gate.command([0.0, 0.0, -0.61, 0.0, 0.0, 0.0], 0.0)
    assert verdict.hold is None and not verdict.u_rad_s.any()
    assert "joint 2 at 0.6100 rad/s is above the cell's speed cap 0.6 rad/s; sent zero" in verdict.refused
    assert "not 6 finite" in gate.command([np.nan] * 6, 0.0).refused
    assert gate.counts["refused: not 6 finite velocities"] == 1
    assert gate.counts["refused: above the speed cap"] == 1 and gate.counts["sent"] == 0


def test_the_graph_has_rmw_zenoh_keys_and_tokens_for_the_cells_topics():
    g = graph(Ros2Settings(domain_id=7, command_topic="/arm/forward_velocity_controller/commands"), "ab12", 0)
    assert g.node_token == "@ros2_lv/7/ab12/0/0/NN/%/%/fasm_bridge"
    e = g.endpoints
    assert e["joint_states"].key == ("7/joint_states/sensor_msgs::msg::dds_::JointState_/"
                                     "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e")
    assert e["command"].key.startswith("7/arm/forward_velocity_controller/commands/std_msgs::msg::dds_::")
    parsed = parse_token(e["command"].token)
    assert (parsed.kind, parsed.topic, parsed.entity_id, parsed.qos.depth) == (EntityKind.PUBLISHER,
                                                                               "/arm/forward_velocity_controller/commands", 4, 10)
    assert e["command"].token.split("/")[9] == "%arm%forward_velocity_controller%commands"
    assert len({ep.gid for ep in e.values()}) == 6


def test_the_cells_ros2_table_is_read_and_checked():
    cell = cell_from_dict({"ros2": {"domain_id": 3, "joint_states_topic": "/ur/joint_states"}}, "c.toml")
    assert cell.ros2 == Ros2Settings(domain_id=3, joint_states_topic="/ur/joint_states")
    for table, message in (({"domain_id": 300}, "0 to 232"), ({"markers_topic": "fasm/markers"}, "fully qualified"),
                           ({"topic": "/x"}, "topic")):
        with pytest.raises(ConfigError, match=message):
            cell_from_dict({"ros2": table}, "c.toml")


def test_markers_and_diagnostics_decode_in_rclpy_to_what_the_bridge_meant(codec):
    from rclpy.serialization import deserialize_message
    from diagnostic_msgs.msg import DiagnosticArray
    from visualization_msgs.msg import MarkerArray

    capsule = ObstacleEstimateMessage(1, 0.0, 2, 0.0, 0.04, 0.1, 0.02, np.array([0.5, 0.1, 0.3, 0, 0, 0]),
                                      np.array([0.0, 0.0, 0.2]))
    points = np.array([[0.4, 0.1, 0.3], [0.0, 0.0, 0.5]])
    payload = codec.encode(MARKER_ARRAY, bridge.markers_message(codec, 5_000_000_001, "base_link", [capsule], points))
    markers = deserialize_message(payload, MarkerArray).markers
    assert [(m.ns, m.type) for m in markers] == [("fasm/obstacle", 3), ("fasm/margin", 3), ("fasm/nearest", 5),
                                                  ("fasm/points", 7)]
    obstacle, margin, nearest, _ = markers
    assert (obstacle.scale.x, obstacle.scale.z, margin.scale.x) == pytest.approx((0.2, 0.6, 0.24))
    assert (obstacle.header.stamp.sec, obstacle.header.stamp.nanosec, obstacle.header.frame_id) == (5, 1, "base_link")
    assert [(p.x, p.y, p.z) for p in nearest.points] == [(0.5, 0.1, 0.3), (0.4, 0.1, 0.3)]
    d = ControllerDiagnostics(3, 1.0, 41, 1, 2, np.array([0.12, 0.05]), np.array([0.5, 0.7]), np.zeros(6),
                              "PROXQP_SOLVED", True, "obstacle 0", 4, 0.3, 0.9, 1.2)
    status = deserialize_message(codec.encode(DIAGNOSTIC_ARRAY, bridge.diagnostics_message(codec, 0, d, 2)),
                                 DiagnosticArray).status[0]
    values = {kv.key: kv.value for kv in status.values}
    assert status.level == bytes([bridge.DIAGNOSTIC_WARN]) and status.message == "braking (obstacle 0 stale)"
    assert (values["min_H_m"], values["braking"], values["solve_time_ms"], values["commands_refused"]) == \
        ("0.05", "True", "0.3", "2")


def test_up_with_ros2_runs_the_bridge_and_the_phantoms_with_the_caps_the_controller_plans_with():
    from fasm.cell import Cap
    from fasm.evaluation.launcher import UpSettings, resolve, run_caps, run_path, service_commands

    s = UpSettings("exp1-large-fast", plant="ros2", max_speed_rad_s=0.5)
    resolved = resolve(s)
    cmds = service_commands(s, "tcp/127.0.0.1:1", resolved)
    assert set(cmds) == {"recorder", "observer", "controller", "ros2", "obstacles"}
    argv, user = cmds["ros2"]
    controller = cmds["controller"][0]
    # both are given the run file, whose [caps] both plan and refuse with
    assert user == "ros2" and argv[argv.index("ros2") + 1] == controller[controller.index("controller") + 1] == \
        str(run_path(s, resolved))
    assert "--realtime" in controller and "--max-speed-rad-s" not in controller + argv
    assert run_caps(resolved).max_speed == Cap(0.5, "fasm up --max-speed-rad-s")
    assert run_caps(resolved).accel == Cap(1.4, "the UR gateway's default")
    observer = cmds["observer"][0]
    assert observer[observer.index("--clock") + 1] == "host"
    assert "obstacles" not in service_commands(UpSettings("exp1-large-fast", plant="ros2", obstacles="none"),
                                               "tcp/127.0.0.1:1")
    with pytest.raises(ConfigError, match="--dry-run: the UR gateway's"):
        service_commands(UpSettings("exp1-large-fast", plant="ros2", dry_run=True), "tcp/127.0.0.1:1")


def test_the_shipped_rviz_file_shows_the_bridges_markers_in_its_world_frame():
    import importlib.resources

    import yaml

    path = importlib.resources.files("fasm.ros2") / "fasm.rviz"
    config = yaml.safe_load(path.read_text())["Visualization Manager"]
    ros = Ros2Settings()
    assert config["Global Options"]["Fixed Frame"] == ros.world_frame
    markers = [d for d in config["Displays"] if d["Class"] == "rviz_default_plugins/MarkerArray"]
    assert [d["Topic"]["Value"] for d in markers] == [ros.markers_topic]
    assert set(markers[0]["Namespaces"]) == {"fasm/obstacle", "fasm/margin", "fasm/points", "fasm/nearest"}
