"""The ROS 2 bridge's wire contract against independent sources: rmw_zenoh's design document (ros2/rmw_zenoh,
docs/design.md) for key expressions, liveliness tokens and the attachment; rclpy's serialization and the message
packages' type descriptions (their PyPI wheels, the `ros2-test` extra) for the CDR payloads and type hashes."""

from __future__ import annotations

import dataclasses
import json
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from fasm.errors import WireError
from fasm.ros2 import contract as c
from fasm.ros2.messages import (DIAGNOSTIC_ARRAY, FLOAT64_MULTI_ARRAY, JOINT_STATE, MARKER_ARRAY, POSE_STAMPED,
                                TYPES, Codec)

STRING = c.RosType("std_msgs/msg/String", "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
ADD_TWO_INTS = c.RosType("example_interfaces/srv/AddTwoInts",
                         "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a")


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec()


# docs/design.md, "Topic and Service name mapping to Zenoh key expressions", examples using demo_nodes_cpp.
@pytest.mark.parametrize("domain, topic, ros_type, literal", [
    (0, "/chatter", STRING,
     "0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"),
    (0, "/robot1/chatter", STRING,
     "0/robot1/chatter/std_msgs::msg::dds_::String_/"
     "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"),
    (2, "/add_two_ints", ADD_TWO_INTS,
     "2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/"
     "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a"),
])
def test_data_key_expressions_equal_the_design_documents_examples(domain, topic, ros_type, literal):
    assert c.topic_key(domain, topic, ros_type) == literal


@pytest.mark.parametrize("topic", ["chatter", "/chatter/", "//chatter", "/a b", "/1st"])
def test_a_topic_that_is_not_fully_qualified_is_refused(topic):
    with pytest.raises(WireError, match="not a fully qualified ROS 2 name"):
        c.topic_key(0, topic, STRING)


LISTENER = c.Node(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener")
TALKER = c.Node(2, "8b20917502ee955ac4476e0266340d5c", 0, "talker")
SERVER = c.Node(2, "f9980ee0495eaafb3e38f0d19e2eae12", 0, "add_two_ints_server")
CLIENT = c.Node(2, "e1dc8d1b45ae8717fce78689cc655685", 0, "add_two_ints_client")
# docs/design.md, "Graph Cache", "Examples using the demo_nodes_cpp package" (the text says ROS_DOMAIN_ID=0 by
# default, the tokens it shows are of domain 2; they are quoted as written).
TOKENS = [
    (LISTENER, None, "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"),
    (LISTENER, (10, c.EntityKind.SUBSCRIPTION, "/chatter", STRING, 10),
     "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
     "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,10:,:,:,,"),
    (TALKER, (10, c.EntityKind.PUBLISHER, "/chatter", STRING, 7),
     "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
     "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18/::,7:,:,:,,"),
    (SERVER, (10, c.EntityKind.SERVICE, "/add_two_ints", ADD_TWO_INTS, 10),
     "@ros2_lv/2/f9980ee0495eaafb3e38f0d19e2eae12/0/10/SS/%/%/add_two_ints_server/%add_two_ints/"
     "example_interfaces::srv::dds_::AddTwoInts_/"
     "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a/::,10:,:,:,,"),
    (CLIENT, (10, c.EntityKind.CLIENT, "/add_two_ints", ADD_TWO_INTS, 10),
     "@ros2_lv/2/e1dc8d1b45ae8717fce78689cc655685/0/10/SC/%/%/add_two_ints_client/%add_two_ints/"
     "example_interfaces::srv::dds_::AddTwoInts_/"
     "RIHS01_e118de6bf5eeb66a2491b5bda11202e7b68f198d6f67922cf30364858239c81a/::,10:,:,:,,"),
]


@pytest.mark.parametrize("node, entity, literal", TOKENS)
def test_liveliness_tokens_equal_the_design_documents_examples(node, entity, literal):
    if entity is None:
        assert c.node_token(node) == literal
    else:
        entity_id, kind, topic, ros_type, depth = entity
        assert c.entity_token(node, entity_id, kind, topic, ros_type, c.Qos(depth=depth)) == literal


@pytest.mark.parametrize("node, entity, literal", TOKENS)
def test_the_design_documents_tokens_parse_to_their_entities(node, entity, literal):
    parsed = c.parse_token(literal)
    assert parsed.node == node
    if entity is None:
        assert (parsed.kind, parsed.entity_id, parsed.topic) == (c.EntityKind.NODE, 0, None)
    else:
        entity_id, kind, topic, ros_type, depth = entity
        assert parsed == c.Entity(node, entity_id, kind, topic, ros_type.dds_name, ros_type.type_hash,
                                  c.Qos(depth=depth))
    assert c.parse_token(literal + "/a_later_chunk") == parsed  # parts a later rmw_zenoh appends are ignored


def test_a_namespaced_node_and_its_enclave_are_mangled_and_come_back():
    node = c.Node(0, "1f", 3, "fasm", namespace="/cell_a/arm", enclave="/fasm")
    token = c.entity_token(node, 4, c.EntityKind.PUBLISHER, "/cell_a/arm/fasm/markers", MARKER_ARRAY, c.Qos())
    assert token.startswith("@ros2_lv/0/1f/3/4/MP/%fasm/%cell_a%arm/fasm/%cell_a%arm%fasm%markers/"
                            "visualization_msgs::msg::dds_::MarkerArray_/RIHS01_86cb")
    assert token.endswith("/::,:,:,:,,")  # every QoS value rmw_zenoh's default
    assert c.parse_token(token).node == node


@pytest.mark.parametrize("token, message", [
    ("@ros2_lv/0/1f/0/0/XX/%/%/n", "kind 'XX' is none of"),
    ("@ros2_lv/0/1f/0/0/NN/%/%", "is not @ros2_lv/<domain>"),
    ("@ros2_lv/0/1f/0/1/MP/%/%/n", "has no topic, type, hash and QoS"),
    ("@ros2_lv/0/1f/0/1/MP/%/%/n/%t/T_/RIHS01_x/::,:,:", "is not reliability:durability"),
])
def test_a_malformed_token_is_refused_with_what_is_wrong(token, message):
    with pytest.raises(WireError, match=message):
        c.parse_token(token)


def test_qos_values_are_rmws_enums_and_round_trip_through_the_field():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, ReliabilityPolicy

    for ours, theirs in ((c.Reliability, ReliabilityPolicy), (c.Durability, DurabilityPolicy),
                         (c.History, HistoryPolicy), (c.Liveliness, LivelinessPolicy)):
        assert {m.name: int(m) for m in ours} == {m.name: int(theirs[m.name]) for m in ours}
    qos = c.Qos(c.Reliability.BEST_EFFORT, c.Durability.TRANSIENT_LOCAL, c.History.KEEP_ALL, 1, 0, 2_000_000, 3, 4,
                c.Liveliness.MANUAL_BY_TOPIC, 5, 6)
    assert c.qos_field(qos) == "2:1:2,1:0,2000000:3,4:3,5,6"
    assert c.parse_qos_field(c.qos_field(qos)) == qos
    with pytest.raises(WireError, match="reliability 7 is none of"):
        c.parse_qos_field("7::,:,:,:,,")


def _gid(text: str) -> bytes:
    return bytes(range(16)) if not text else text.encode().ljust(16, b"\0")[:16]


def test_the_attachment_has_the_design_documents_positional_layout():
    # docs/design.md, "Publishers": "an attachment containing a sequence number, a source timestamp and publisher
    # GID. It is encoded as such: 8 bytes for the sequence number (int64_t), encoded as a little-endian; 8 bytes for
    # the timestamp (number of ns since UNIX EPOCH as int64_t), encoded as a little-endian; 1 byte for the length of
    # the publisher GID (currently always 16); 16 bytes for the publisher GID (array of 16 int8_t)"
    gid = _gid("")
    stamp_ns = 1_766_548_800_123_456_789
    literal = (7).to_bytes(8, "little") + stamp_ns.to_bytes(8, "little") + bytes([16]) + gid
    attachment = c.Attachment(7, stamp_ns, gid)
    assert c.encode_attachment(attachment) == literal
    assert c.decode_attachment(literal) == attachment


def _zenoh_ext_string(s: str) -> bytes:
    return bytes([len(s)]) + s.encode()  # zenoh-ext: LEB128 length (one byte below 128), then the bytes


def test_an_older_peers_labelled_attachment_is_refused_by_name():
    # rmw_zenoh_cpp 0.2.0 to 0.2.3 (attachment_helpers.cpp before "Change serialization format" #601/#605): each
    # value after its label, as zenoh-ext serializes a string, an int64 and the 16-byte GID.
    labelled = (_zenoh_ext_string("sequence_number") + struct.pack("<q", 7)
                + _zenoh_ext_string("source_timestamp") + struct.pack("<q", 1_766_548_800_123_456_789)
                + _zenoh_ext_string("source_gid") + bytes([16]) + _gid("g"))
    with pytest.raises(WireError, match=r"labelled attachment .* older than 0\.2\.4 \(Jazzy\) or 0\.6\.0"):
        c.decode_attachment(labelled)
    for data in (b"", c.encode_attachment(c.Attachment(1, 2, _gid("g")))[:-1]):
        with pytest.raises(WireError, match="is not rmw_zenoh's positional layout"):
            c.decode_attachment(data)


def test_a_gid_is_the_xxh3_128_of_the_token_low_half_first():
    token = TOKENS[2][2]
    gid = c.entity_gid(token)
    assert len(gid) == 16 and gid != c.entity_gid(TOKENS[1][2])
    import xxhash

    digest = xxhash.xxh3_128_digest(token.encode())  # canonical: high 64 bits then low, each big-endian
    assert gid == digest[8:][::-1] + digest[:8][::-1]


def _share() -> Path:
    return Path(sys.prefix) / "share"


@pytest.mark.parametrize("ros_type", TYPES, ids=lambda t: t.name)
def test_every_vendored_type_hash_is_the_installed_packages(ros_type):
    description = json.loads((_share() / f"{ros_type.name}.json").read_text())
    hashes = {h["type_name"]: h["hash_string"] for h in description["type_hashes"]}
    assert hashes[ros_type.name] == ros_type.type_hash


def plain(value):
    """A message's values as dicts, lists, ints, floats and strings, from rosbags' dataclasses or rclpy's classes."""
    if dataclasses.is_dataclass(value):
        # rosbags' fields include the type name and the constants (upper case: ROS field names are lower case)
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                if f.name != "__msgtype__" and not f.name.isupper()}
    if hasattr(value, "get_fields_and_field_types"):
        return {name: plain(getattr(value, name)) for name in value.get_fields_and_field_types()}
    if isinstance(value, bytes) and len(value) == 1:  # rclpy's `byte` field
        return value[0]
    if isinstance(value, (list, tuple, np.ndarray)) or type(value).__name__ == "array":
        return [plain(v) for v in value]
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    return value


def _ours(codec: Codec):
    T = codec.types
    header = codec.header(1_766_548_800_123_456_789, "base")
    point = T["geometry_msgs/msg/Point"]
    pose = T["geometry_msgs/msg/Pose"](position=point(x=0.4, y=-0.1, z=0.3),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=1.0, z=0.0, w=0.0))
    color = T["std_msgs/msg/ColorRGBA"]
    no_header = codec.header(0, "")

    def marker(i: int):
        return T["visualization_msgs/msg/Marker"](
            header=header, ns="obstacles", id=i, type=2 if i else 4, action=0, pose=pose,
            scale=T["geometry_msgs/msg/Vector3"](x=0.25, y=0.25, z=0.25), color=color(r=1.0, g=0.5, b=0.0, a=0.75),
            lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=200_000_000), frame_locked=bool(i % 2),
            points=[point(x=0.1 * k, y=0.0, z=1.0) for k in range(i)], colors=[color(r=0.0, g=0.0, b=1.0, a=1.0)] * i,
            texture_resource="", texture=T["sensor_msgs/msg/CompressedImage"](header=no_header, format="",
                                                                              data=np.zeros(0, np.uint8)),
            uv_coordinates=[], text=f"h={i}", mesh_resource="",
            mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
            mesh_use_embedded_materials=False)

    kv = T["diagnostic_msgs/msg/KeyValue"]
    status = T["diagnostic_msgs/msg/DiagnosticStatus"]
    return {
        JOINT_STATE: codec.joint_state(1_766_548_800_123_456_789, ["shoulder_pan_joint", "elbow_joint"],
                                       np.array([0.5, -1.25]), np.array([0.01, 0.0]), frame_id="base"),
        FLOAT64_MULTI_ARRAY: codec.float64_multi_array(np.array([0.1, -0.2, 0.3, 0.0, 0.05, -1e-3])),
        POSE_STAMPED: T[POSE_STAMPED.name](header=header, pose=pose),
        MARKER_ARRAY: T[MARKER_ARRAY.name](markers=[marker(i) for i in range(3)]),
        DIAGNOSTIC_ARRAY: T[DIAGNOSTIC_ARRAY.name](header=header, status=[
            status(level=1, name="fasm: controller", message="braking", hardware_id="ur5",
                   values=[kv(key="H", value="0.12"), kv(key="solver_time_s", value="0.0004")]),
            status(level=0, name="fasm: bridge", message="ok", hardware_id="", values=[])]),
    }


def _rclpy_class(ros_type):
    import importlib

    pkg, kind, name = ros_type.name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


@pytest.mark.parametrize("ros_type", TYPES, ids=lambda t: t.name)
def test_what_the_bridge_encodes_rclpy_decodes_to_the_same_values(codec, ros_type):
    from rclpy.serialization import deserialize_message

    message = _ours(codec)[ros_type]
    payload = codec.encode(ros_type, message)
    assert payload[:4] == b"\x00\x01\x00\x00"
    assert plain(deserialize_message(payload, _rclpy_class(ros_type))) == plain(message)


@pytest.mark.parametrize("ros_type", TYPES, ids=lambda t: t.name)
def test_what_rclpy_serialises_the_bridge_decodes_to_the_same_values(codec, ros_type):
    from rclpy.serialization import deserialize_message, serialize_message

    theirs = deserialize_message(codec.encode(ros_type, _ours(codec)[ros_type]), _rclpy_class(ros_type))
    payload = serialize_message(theirs)  # Fast-CDR's bytes, its padding included
    assert plain(codec.decode(ros_type, payload)) == plain(theirs)


def test_a_payload_that_is_not_cdr_is_refused(codec):
    with pytest.raises(WireError, match="not a plain CDR encapsulation header"):
        codec.decode(JOINT_STATE, b"\x00\x07\x00\x00" + bytes(32))
    with pytest.raises(WireError, match="sensor_msgs/msg/JointState payload of 12 bytes does not decode"):
        codec.decode(JOINT_STATE, b"\x00\x01\x00\x00" + bytes(8))
    payload = codec.encode(FLOAT64_MULTI_ARRAY, codec.float64_multi_array(np.ones(2)))
    assert list(codec.decode(FLOAT64_MULTI_ARRAY, payload + bytes(7)).data) == [1.0, 1.0]  # alignment padding
    with pytest.raises(WireError, match="more than padding after it"):
        codec.decode(FLOAT64_MULTI_ARRAY, payload + bytes(8))
