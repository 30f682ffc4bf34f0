"""rmw_zenoh's wire contract: data key expressions, liveliness tokens, the QoS field, GIDs and the attachment.

Pure: no Zenoh. Written from rmw_zenoh's own source (docs/design.md, rmw_zenoh_cpp/src/detail/liveliness_utils.cpp,
attachment_helpers.cpp, qos.cpp). Supported peers: rmw_zenoh_cpp >= 0.2.4 (Jazzy), >= 0.6.0 (Kilted 0.6.x, and
Rolling since), which write the positional attachment; the earlier Jazzy builds 0.2.0 to 0.2.3 write a labelled one
(``"sequence_number"``, value, ``"source_timestamp"``, value, ``"source_gid"``, value), which
:func:`decode_attachment` refuses by name. Humble (0.1.x) has no type hashes (``TypeHashNotSupported`` in its keys):
not supported.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from enum import Enum, IntEnum
from typing import Any

from fasm.errors import WireError

ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16
ATTACHMENT = struct.Struct("<qqB16s")  # sequence number, source timestamp [ns], GID length (LEB128 of 16), GID
_LABELLED_PREFIX = b"\x0fsequence_number"  # zenoh-ext's string: LEB128 length 15, then the label
_HASH = re.compile(r"RIHS01_[0-9a-f]{64}")
_SESSION_ID = re.compile(r"[0-9a-f]{1,32}")
_TOPIC = re.compile(r"(/[A-Za-z_][A-Za-z0-9_]*)+")
_NODE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_INFINITE_S, _INFINITE_NS = 9223372036, 854775807  # RMW_DURATION_INFINITE


@dataclass(frozen=True)
class RosType:
    """A ROS 2 message or service type: its name (`pkg/msg/Type`, `pkg/srv/Type`) and its RIHS01 type hash
    (REP-2016)."""

    name: str
    type_hash: str

    def __post_init__(self) -> None:
        parts = self.name.split("/")
        if len(parts) != 3 or parts[1] not in ("msg", "srv") or not all(parts):
            raise WireError(f"ROS type name {self.name!r} is not of the form pkg/msg/Type or pkg/srv/Type")
        if not _HASH.fullmatch(self.type_hash):
            raise WireError(f"type hash {self.type_hash!r} of {self.name} is not RIHS01_ and 64 lowercase hex digits")

    @property
    def dds_name(self) -> str:
        """The type's DDS name, as rmw_zenoh writes it in keys: `pkg::msg::dds_::Type_`."""
        pkg, kind, name = self.name.split("/")
        return f"{pkg}::{kind}::dds_::{name}_"


def check_topic(topic: str) -> str:
    """`topic` if it is a fully qualified ROS 2 topic name (`/a/b`, no empty or trailing part); else WireError."""
    if not _TOPIC.fullmatch(topic):
        raise WireError(f"topic {topic!r} is not a fully qualified ROS 2 name: write it as /name or /namespace/name "
                        "(letters, digits, underscores; no empty part, no trailing /)")
    return topic


def topic_key(domain_id: int, topic: str, ros_type: RosType) -> str:
    """The data key expression `<domain_id>/<topic without its outer />/<dds type name>/<type hash>`."""
    _check_domain(domain_id)
    return f"{domain_id}/{check_topic(topic).strip('/')}/{ros_type.dds_name}/{ros_type.type_hash}"


def mangle(name: str) -> str:
    """A name as one chunk of a liveliness token: every `/` written `%`."""
    return name.replace("/", "%")


class Reliability(IntEnum):
    """rmw_qos_reliability_policy_e."""

    SYSTEM_DEFAULT = 0
    RELIABLE = 1
    BEST_EFFORT = 2


class Durability(IntEnum):
    """rmw_qos_durability_policy_e."""

    SYSTEM_DEFAULT = 0
    TRANSIENT_LOCAL = 1
    VOLATILE = 2


class History(IntEnum):
    """rmw_qos_history_policy_e."""

    SYSTEM_DEFAULT = 0
    KEEP_LAST = 1
    KEEP_ALL = 2


class Liveliness(IntEnum):
    """rmw_qos_liveliness_policy_e (2 is the deprecated MANUAL_BY_NODE)."""

    SYSTEM_DEFAULT = 0
    AUTOMATIC = 1
    MANUAL_BY_TOPIC = 3


@dataclass(frozen=True)
class Qos:
    """An entity's QoS as its token carries it; the defaults are rmw_zenoh's (qos.cpp), durations [s] and [ns]."""

    reliability: Reliability = Reliability.RELIABLE
    durability: Durability = Durability.VOLATILE
    history: History = History.KEEP_LAST
    depth: int = 42
    deadline_s: int = _INFINITE_S
    deadline_ns: int = _INFINITE_NS
    lifespan_s: int = _INFINITE_S
    lifespan_ns: int = _INFINITE_NS
    liveliness: Liveliness = Liveliness.AUTOMATIC
    lease_s: int = _INFINITE_S
    lease_ns: int = _INFINITE_NS


_DEFAULT_QOS = Qos()


def qos_field(qos: Qos) -> str:
    """The token's QoS chunk: `reliability:durability:history,depth:deadline_s,deadline_ns:lifespan_s,lifespan_ns:
    liveliness,lease_s,lease_ns`, a value equal to rmw_zenoh's default left empty (qos_to_keyexpr)."""
    def f(name: str) -> str:
        value = getattr(qos, name)
        return "" if value == getattr(_DEFAULT_QOS, name) else str(int(value))
    return ":".join([f("reliability"), f("durability"), f"{f('history')},{f('depth')}",
                     f"{f('deadline_s')},{f('deadline_ns')}", f"{f('lifespan_s')},{f('lifespan_ns')}",
                     f"{f('liveliness')},{f('lease_s')},{f('lease_ns')}"])


def parse_qos_field(field: str) -> Qos:
    """The Qos a token's QoS chunk says (keyexpr_to_qos); WireError when it is not one."""
    parts = field.split(":")
    groups = [p.split(",") for p in parts[2:6]] if len(parts) == 6 else []
    if [len(g) for g in groups] != [2, 2, 2, 3]:
        raise WireError(f"QoS field {field!r} is not reliability:durability:history,depth:deadline_s,deadline_ns:"
                        "lifespan_s,lifespan_ns:liveliness,lease_s,lease_ns")
    names = ("reliability", "durability", "history", "depth", "deadline_s", "deadline_ns", "lifespan_s",
             "lifespan_ns", "liveliness", "lease_s", "lease_ns")
    values = [parts[0], parts[1], *groups[0], *groups[1], *groups[2], *groups[3]]
    kinds = {"reliability": Reliability, "durability": Durability, "history": History, "liveliness": Liveliness}
    given: dict[str, Any] = {}
    for name, text in zip(names, values):
        if text == "":
            continue
        if not text.isdigit():
            raise WireError(f"QoS field {field!r}: {name} {text!r} is not a non-negative integer")
        try:
            given[name] = kinds[name](int(text)) if name in kinds else int(text)
        except ValueError:
            raise WireError(f"QoS field {field!r}: {name} {text} is none of "
                            f"{[int(v) for v in kinds[name]]}") from None
    return Qos(**given)


class EntityKind(Enum):
    """The kind chunk of a liveliness token."""

    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


@dataclass(frozen=True)
class Node:
    """A ROS 2 node as rmw_zenoh names it: its session's Zenoh id (lowercase hex), its id within the session, its
    name, namespace and SROS enclave (`/` for none)."""

    domain_id: int
    session_id: str
    node_id: int
    name: str
    namespace: str = "/"
    enclave: str = "/"

    def __post_init__(self) -> None:
        _check_domain(self.domain_id)
        if not _SESSION_ID.fullmatch(self.session_id):
            raise WireError(f"Zenoh session id {self.session_id!r} is not 1 to 32 lowercase hex digits")
        if not _NODE_NAME.fullmatch(self.name):
            raise WireError(f"node name {self.name!r} is not letters, digits and underscores")
        for value in (self.namespace, self.enclave):
            if value != "/":
                check_topic(value)
        if self.node_id < 0:
            raise WireError(f"node id {self.node_id} is negative")


@dataclass(frozen=True)
class Entity:
    """A liveliness token, parsed: the node, the entity's id and kind, and for a publisher, subscription, service or
    client its topic, DDS type name, type hash and QoS (None for a node)."""

    node: Node
    entity_id: int
    kind: EntityKind
    topic: str | None = None
    dds_type: str | None = None
    type_hash: str | None = None
    qos: Qos | None = None


def node_token(node: Node) -> str:
    """The node's liveliness token `@ros2_lv/<domain>/<session>/<node id>/<node id>/NN/<enclave>/<namespace>/<name>`."""
    return "/".join([ADMIN_SPACE, str(node.domain_id), node.session_id, str(node.node_id), str(node.node_id),
                     EntityKind.NODE.value, mangle(node.enclave), mangle(node.namespace), node.name])


def entity_token(node: Node, entity_id: int, kind: EntityKind, topic: str, ros_type: RosType, qos: Qos) -> str:
    """A publisher's, subscription's, service's or client's liveliness token: the node's chunks with the entity's id
    and kind, then `<mangled topic>/<dds type name>/<type hash>/<qos>`."""
    if kind is EntityKind.NODE:
        raise WireError("a node's token has no topic: use node_token")
    if entity_id < 0:
        raise WireError(f"entity id {entity_id} is negative")
    return "/".join([ADMIN_SPACE, str(node.domain_id), node.session_id, str(node.node_id), str(entity_id), kind.value,
                     mangle(node.enclave), mangle(node.namespace), node.name, mangle(check_topic(topic)),
                     ros_type.dds_name, ros_type.type_hash, qos_field(qos)])


def liveliness_selector(domain_id: int) -> str:
    """The key expression a peer subscribes to and queries for every token of `domain_id`."""
    _check_domain(domain_id)
    return f"{ADMIN_SPACE}/{domain_id}/**"


def parse_token(token: str) -> Entity:
    """The entity a liveliness token announces; WireError when it is not one. Chunks after the QoS (a later
    rmw_zenoh may add some) are ignored."""
    parts = token.split("/")
    if len(parts) < 9 or parts[0] != ADMIN_SPACE or not all(parts):
        raise WireError(f"liveliness token {token!r} is not {ADMIN_SPACE}/<domain>/<session>/<node id>/<entity id>/"
                        "<kind>/<enclave>/<namespace>/<node name>[/<topic>/<type>/<hash>/<qos>]")
    try:
        kind = EntityKind(parts[5])
    except ValueError:
        raise WireError(f"liveliness token {token!r}: kind {parts[5]!r} is none of "
                        f"{[k.value for k in EntityKind]}") from None
    if not (parts[1].isdigit() and parts[3].isdigit() and parts[4].isdigit()):
        raise WireError(f"liveliness token {token!r}: domain, node id and entity id must be non-negative integers")
    node = Node(int(parts[1]), parts[2], int(parts[3]), parts[8], _demangle(parts[7]), _demangle(parts[6]))
    if kind is EntityKind.NODE:
        return Entity(node, int(parts[4]), kind)
    if len(parts) < 13:
        raise WireError(f"liveliness token {token!r} of a {kind.name.lower()} has no topic, type, hash and QoS")
    return Entity(node, int(parts[4]), kind, _demangle(parts[9]), parts[10], parts[11], parse_qos_field(parts[12]))


def entity_gid(token: str) -> bytes:
    """The entity's 16-byte GID as rmw_zenoh derives it: XXH3-128 of its liveliness token, the low 64 bits then the
    high 64 bits, each in the host's (little-endian) byte order."""
    import xxhash

    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(GID_SIZE, "little")


@dataclass(frozen=True)
class Attachment:
    """What every rmw_zenoh sample carries besides its payload: the publisher's sequence number (from 1), the
    source timestamp [ns since the Unix epoch] and the publisher's GID."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes

    def __post_init__(self) -> None:
        if len(self.gid) != GID_SIZE:
            raise WireError(f"GID of {len(self.gid)} bytes: rmw_zenoh's are {GID_SIZE}")


def encode_attachment(attachment: Attachment) -> bytes:
    """The positional attachment (rmw_zenoh >= 0.2.4 / 0.6.0): int64 LE sequence number, int64 LE source timestamp
    [ns], the GID's length as one byte (16) and the GID: 33 bytes."""
    return ATTACHMENT.pack(attachment.sequence_number, attachment.source_timestamp_ns, GID_SIZE, attachment.gid)


def decode_attachment(data: bytes) -> Attachment:
    """The attachment of a sample; WireError for a labelled one (an rmw_zenoh older than 0.2.4 / 0.6.0), a missing
    one or any other layout."""
    if data.startswith(_LABELLED_PREFIX):
        raise WireError("labelled attachment (sequence_number, source_timestamp, source_gid as named pairs): the peer "
                        "runs rmw_zenoh_cpp older than 0.2.4 (Jazzy) or 0.6.0 (Kilted, Rolling), whose samples this "
                        "bridge does not read; update the peer's rmw_zenoh_cpp")
    if len(data) != ATTACHMENT.size or data[16] != GID_SIZE:
        raise WireError(f"attachment of {len(data)} bytes is not rmw_zenoh's positional layout ({ATTACHMENT.size} "
                        f"bytes: int64 sequence number, int64 timestamp, 0x10, 16-byte GID)")
    seq, stamp_ns, _, gid = ATTACHMENT.unpack(data)
    return Attachment(seq, stamp_ns, gid)


def _demangle(chunk: str) -> str:
    return chunk.replace("%", "/")


def _check_domain(domain_id: int) -> None:
    if not 0 <= domain_id <= 232:
        raise WireError(f"ROS domain id {domain_id} is outside 0..232")
