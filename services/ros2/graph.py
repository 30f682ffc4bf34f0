"""The bridge's ROS 2 graph: its node and the publishers and subscriptions of the cell's [ros2] topics, each with
its data key, liveliness token and GID in rmw_zenoh's format (fasm.ros2.contract). Pure: no Zenoh."""

from __future__ import annotations

from dataclasses import dataclass

from fasm.cell import Ros2Settings
from fasm.ros2.contract import EntityKind, Node, Qos, RosType, entity_gid, entity_token, node_token, topic_key
from fasm.ros2.messages import DIAGNOSTIC_ARRAY, FLOAT64_MULTI_ARRAY, JOINT_STATE, MARKER_ARRAY, POSE_STAMPED

QOS = Qos(depth=10)  # reliable, volatile, keep last 10: rclcpp's default, which ur_robot_driver's topics use


@dataclass(frozen=True)
class Endpoint:
    """A publisher or subscription of the bridge: its topic and type, kind, data key, token and GID."""

    topic: str
    ros_type: RosType
    kind: EntityKind
    key: str
    token: str
    gid: bytes


@dataclass(frozen=True)
class Graph:
    """The bridge's node token and its endpoints by role (joint_states, obstacles, goal_pose in; command, markers,
    diagnostics out)."""

    node: Node
    node_token: str
    endpoints: dict[str, Endpoint]


ROLES = (("joint_states", JOINT_STATE, EntityKind.SUBSCRIPTION), ("obstacles", MARKER_ARRAY, EntityKind.SUBSCRIPTION),
         ("goal_pose", POSE_STAMPED, EntityKind.SUBSCRIPTION), ("command", FLOAT64_MULTI_ARRAY, EntityKind.PUBLISHER),
         ("markers", MARKER_ARRAY, EntityKind.PUBLISHER), ("diagnostics", DIAGNOSTIC_ARRAY, EntityKind.PUBLISHER))


def graph(settings: Ros2Settings, session_id: str, node_id: int = 0) -> Graph:
    """The bridge's graph in the cell's domain, for the Zenoh session `session_id` (lowercase hex): the node is
    entity `node_id`, its endpoints the ids after it in ROLES' order."""
    node = Node(settings.domain_id, session_id, node_id, settings.node_name)
    endpoints = {}
    for k, (role, ros_type, kind) in enumerate(ROLES, start=node_id + 1):
        topic = getattr(settings, f"{role}_topic")
        token = entity_token(node, k, kind, topic, ros_type, QOS)
        endpoints[role] = Endpoint(topic, ros_type, kind, topic_key(settings.domain_id, topic, ros_type), token,
                                   entity_gid(token))
    return Graph(node, node_token(node), endpoints)
