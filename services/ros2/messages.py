"""The bridge's ROS 2 message types, their vendored RIHS01 type hashes, and their CDR payloads through rosbags' serde.

The library was chosen by `python -m fasm.evaluation.ros2_cdr_bench` (median per call [us], on the shared 2-core
machine while other jobs ran; a UR5 JointState and a MarkerArray of 8 SPHERE markers):

    library   JointState encode  decode   MarkerArray encode  decode
    rosbags                24.7    32.1                327.7   605.3
    pycdr2                 80.6    74.3               1221.9  1119.3

A second run gave rosbags 33.5, 45.3, 361.6, 469.9 and pycdr2 105.5, 95.5, 964.0, 1085.9: the same order.
rosbags (typed, maintained, with the message definitions of each ROS 2 distribution) is 2 to 4 times faster than
pycdr2 and needs no hand-written IDL. The hashes are those of the message packages' own type descriptions
(`share/<pkg>/msg/<Type>.json`, common_interfaces 5.5.1); Jazzy's and Kilted's definitions of these types are the
same, and :class:`Codec` refuses a rosbags whose definitions hash otherwise.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from fasm.errors import WireError
from fasm.ros2.contract import RosType

JOINT_STATE = RosType("sensor_msgs/msg/JointState",
                      "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e")
FLOAT64_MULTI_ARRAY = RosType("std_msgs/msg/Float64MultiArray",
                              "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f")
POSE_STAMPED = RosType("geometry_msgs/msg/PoseStamped",
                       "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8")
MARKER_ARRAY = RosType("visualization_msgs/msg/MarkerArray",
                       "RIHS01_86cb8800b6fb05b5eff1abd7a56f62a5641d3ae9a1c29e78e67e704f1d067dcf")
DIAGNOSTIC_ARRAY = RosType("diagnostic_msgs/msg/DiagnosticArray",
                           "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e")
TYPES = (JOINT_STATE, FLOAT64_MULTI_ARRAY, POSE_STAMPED, MARKER_ARRAY, DIAGNOSTIC_ARRAY)

CDR_LE = b"\x00\x01\x00\x00"  # the encapsulation header rmw_zenoh's Fast-CDR writes on a little-endian host
CDR_BE = b"\x00\x00\x00\x00"


class Codec:
    """CDR payloads (encapsulation header, little endian) of the bridge's types, and their message classes
    (`codec.types["sensor_msgs/msg/JointState"]`, rosbags dataclasses; primitive arrays are numpy arrays).

    Made once per process: building the serializers takes tens of milliseconds."""

    def __init__(self) -> None:
        from rosbags.typesys import Stores, get_typestore

        self._store = get_typestore(Stores.ROS2_KILTED)
        for ros_type in TYPES:
            found = self._store.hash_rihs01(ros_type.name)
            if found != ros_type.type_hash:
                raise WireError(f"rosbags' definition of {ros_type.name} hashes to {found}, not the vendored "
                                f"{ros_type.type_hash}: this rosbags describes another version of the type")
        self.types: dict[str, Any] = self._store.types

    def encode(self, ros_type: RosType, message: object) -> bytes:
        """The payload of `message` (an instance of `self.types[ros_type.name]`)."""
        return bytes(self._store.serialize_cdr(message, ros_type.name, little_endian=True))

    def decode(self, ros_type: RosType, payload: bytes) -> Any:
        """The message a payload carries; WireError when it is not a CDR `ros_type`.

        Up to 7 bytes after the message are padding: Fast-CDR aligns an empty sequence of 8-byte elements at the end
        of a message (JointState without efforts) and sends the padding, which rosbags' `deserialize_cdr` refuses."""
        if payload[:4] not in (CDR_LE, CDR_BE):
            raise WireError(f"{ros_type.name} payload starts {payload[:4].hex()}, not a plain CDR encapsulation "
                            f"header ({CDR_LE.hex()} little endian, {CDR_BE.hex()} big endian)")
        msgdef = self._store.get_msgdef(ros_type.name)
        read = msgdef.deserialize_cdr_le if payload[:4] == CDR_LE else msgdef.deserialize_cdr_be
        try:
            message, end = read(memoryview(payload)[4:], 0, msgdef.cls, self._store)
        except Exception as e:  # rosbags raises struct.error, IndexError, UnicodeDecodeError, ... on a bad payload
            raise WireError(f"{ros_type.name} payload of {len(payload)} bytes does not decode: {e}") from e
        if not 0 <= len(payload) - 4 - end < 8:
            raise WireError(f"{ros_type.name} payload of {len(payload)} bytes holds {end + 4} bytes of message: "
                            f"more than padding after it")
        return message

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        """A std_msgs/Header stamped `stamp_ns` [ns since the Unix epoch]."""
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        return self.types["std_msgs/msg/Header"](stamp=self.types["builtin_interfaces/msg/Time"](sec=sec,
                                                                                                nanosec=nanosec),
                                                 frame_id=frame_id)

    def joint_state(self, stamp_ns: int, names: list[str], position_rad: np.ndarray,
                    velocity_rad_s: np.ndarray | None = None, effort: np.ndarray | None = None,
                    frame_id: str = "") -> Any:
        """A sensor_msgs/JointState; velocity and effort empty when not given, as ROS writes an unknown field."""
        def array(x: np.ndarray | None) -> np.ndarray:
            return np.zeros(0) if x is None else np.asarray(x, dtype=np.float64)
        return self.types[JOINT_STATE.name](header=self.header(stamp_ns, frame_id), name=list(names),
                                            position=array(position_rad), velocity=array(velocity_rad_s),
                                            effort=array(effort))

    def float64_multi_array(self, data: np.ndarray) -> Any:
        """A std_msgs/Float64MultiArray of `data` with an empty layout, as forward_velocity_controller reads it."""
        layout = self.types["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0)
        return self.types[FLOAT64_MULTI_ARRAY.name](layout=layout, data=np.asarray(data, dtype=np.float64))
