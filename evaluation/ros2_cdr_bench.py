"""Encode and decode time of the ROS 2 bridge's CDR payloads in two libraries, rosbags' serde and pycdr2.

    python -m fasm.evaluation.ros2_cdr_bench [--repeats 2000]

A UR5 JointState (6 joints, name, position, velocity, effort) and a MarkerArray of 8 SPHERE markers (what the
bridge publishes on /fasm/markers for a cell's obstacles and barrier points), each encoded and decoded `repeats`
times; prints the median per call [us] per library and checks that both libraries write payloads of the same values
(each decodes the other's). Needs the `ros2` extra (rosbags, pycdr2).
"""

# No `from __future__ import annotations`: pycdr2 reads the field types of the classes defined in a function.

import argparse
import statistics
import time
from dataclasses import dataclass, field
from functools import partial
from typing import Callable

from fasm.errors import RunError

JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
          "wrist_3_joint"]
MARKERS = 8


def _pycdr2_types() -> dict[str, type]:
    """JointState and MarkerArray (Jazzy and Kilted's definitions) as pycdr2 IdlStructs."""
    from pycdr2 import IdlStruct
    from pycdr2.types import float32, float64, int32, sequence, uint8, uint32

    @dataclass
    class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
        sec: int32 = 0
        nanosec: uint32 = 0

    @dataclass
    class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
        stamp: Time = field(default_factory=Time)
        frame_id: str = ""

    @dataclass
    class JointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
        header: Header = field(default_factory=Header)
        name: sequence[str] = field(default_factory=list)
        position: sequence[float64] = field(default_factory=list)
        velocity: sequence[float64] = field(default_factory=list)
        effort: sequence[float64] = field(default_factory=list)

    @dataclass
    class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
        x: float64 = 0.0
        y: float64 = 0.0
        z: float64 = 0.0

    @dataclass
    class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
        x: float64 = 0.0
        y: float64 = 0.0
        z: float64 = 0.0
        w: float64 = 1.0

    @dataclass
    class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
        position: Vector3 = field(default_factory=Vector3)
        orientation: Quaternion = field(default_factory=Quaternion)

    @dataclass
    class Color(IdlStruct, typename="std_msgs::msg::dds_::ColorRGBA_"):
        r: float32 = 0.0
        g: float32 = 0.0
        b: float32 = 0.0
        a: float32 = 0.0

    @dataclass
    class Image(IdlStruct, typename="sensor_msgs::msg::dds_::CompressedImage_"):
        header: Header = field(default_factory=Header)
        format: str = ""
        data: sequence[uint8] = field(default_factory=list)

    @dataclass
    class UV(IdlStruct, typename="visualization_msgs::msg::dds_::UVCoordinate_"):
        u: float32 = 0.0
        v: float32 = 0.0

    @dataclass
    class MeshFile(IdlStruct, typename="visualization_msgs::msg::dds_::MeshFile_"):
        filename: str = ""
        data: sequence[uint8] = field(default_factory=list)

    @dataclass
    class Marker(IdlStruct, typename="visualization_msgs::msg::dds_::Marker_"):
        header: Header = field(default_factory=Header)
        ns: str = ""
        id: int32 = 0
        type: int32 = 0
        action: int32 = 0
        pose: Pose = field(default_factory=Pose)
        scale: Vector3 = field(default_factory=Vector3)
        color: Color = field(default_factory=Color)
        lifetime: Time = field(default_factory=Time)
        frame_locked: bool = False
        points: sequence[Vector3] = field(default_factory=list)
        colors: sequence[Color] = field(default_factory=list)
        texture_resource: str = ""
        texture: Image = field(default_factory=Image)
        uv_coordinates: sequence[UV] = field(default_factory=list)
        text: str = ""
        mesh_resource: str = ""
        mesh_file: MeshFile = field(default_factory=MeshFile)
        mesh_use_embedded_materials: bool = False

    @dataclass
    class MarkerArray(IdlStruct, typename="visualization_msgs::msg::dds_::MarkerArray_"):
        markers: sequence[Marker] = field(default_factory=list)

    return {"Time": Time, "Header": Header, "JointState": JointState, "Vector3": Vector3, "Pose": Pose,
            "Color": Color, "Marker": Marker, "MarkerArray": MarkerArray}


def _pycdr2_messages() -> tuple[object, object]:
    t = _pycdr2_types()
    header = t["Header"](t["Time"](12, 345), "base")
    joints = t["JointState"](header, list(JOINTS), [0.1 * i for i in range(6)], [0.01 * i for i in range(6)],
                             [1.0 * i for i in range(6)])
    markers = t["MarkerArray"]([t["Marker"](header, "fasm", i, 2, 0, t["Pose"](t["Vector3"](0.1 * i, 0.2, 0.3)),
                                            t["Vector3"](0.2, 0.2, 0.2), t["Color"](1.0, 0.0, 0.0, 0.5))
                                for i in range(MARKERS)])
    return joints, markers


def _rosbags_messages(store):  # noqa: ANN001, ANN202
    import numpy as np

    T = store.types
    stamp = T["builtin_interfaces/msg/Time"](sec=12, nanosec=345)
    header = T["std_msgs/msg/Header"](stamp=stamp, frame_id="base")
    joints = T["sensor_msgs/msg/JointState"](header=header, name=list(JOINTS),
                                             position=np.array([0.1 * i for i in range(6)]),
                                             velocity=np.array([0.01 * i for i in range(6)]),
                                             effort=np.array([1.0 * i for i in range(6)]))
    no_header = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="")
    empty_image = T["sensor_msgs/msg/CompressedImage"](header=no_header, format="", data=np.zeros(0, np.uint8))
    markers = T["visualization_msgs/msg/MarkerArray"](markers=[T["visualization_msgs/msg/Marker"](
        header=header, ns="fasm", id=i, type=2, action=0,
        pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=0.1 * i, y=0.2, z=0.3),
                                         orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
        scale=T["geometry_msgs/msg/Vector3"](x=0.2, y=0.2, z=0.2),
        color=T["std_msgs/msg/ColorRGBA"](r=1.0, g=0.0, b=0.0, a=0.5),
        lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False, points=[], colors=[],
        texture_resource="", texture=empty_image, uv_coordinates=[], text="", mesh_resource="",
        mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False) for i in range(MARKERS)])
    return joints, markers


def _median_us(fn: Callable[[], object], repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return statistics.median(samples) * 1e6


def bench(repeats: int) -> dict[str, dict[str, float]]:
    """{library: {"JointState encode": us, ...}}, median microseconds per call; raises when the libraries' payloads
    do not decode to the same values in the other library."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_KILTED)
    rb_joints, rb_markers = _rosbags_messages(store)
    pc_joints, pc_markers = _pycdr2_messages()
    names = {"JointState": "sensor_msgs/msg/JointState", "MarkerArray": "visualization_msgs/msg/MarkerArray"}
    results: dict[str, dict[str, float]] = {"rosbags": {}, "pycdr2": {}}
    for label, rb_msg, pc_msg in (("JointState", rb_joints, pc_joints), ("MarkerArray", rb_markers, pc_markers)):
        typename = names[label]
        rb_bytes = bytes(store.serialize_cdr(rb_msg, typename))
        pc_bytes = pc_msg.serialize()
        if type(pc_msg).deserialize(rb_bytes) != pc_msg:
            raise RunError(f"pycdr2 reads rosbags' {label} as other values")
        if bytes(store.serialize_cdr(store.deserialize_cdr(pc_bytes, typename), typename)) != rb_bytes:
            raise RunError(f"rosbags reads pycdr2's {label} as other values")
        calls = {"rosbags": (partial(store.serialize_cdr, rb_msg, typename),
                             partial(store.deserialize_cdr, rb_bytes, typename)),
                 "pycdr2": (pc_msg.serialize, partial(type(pc_msg).deserialize, pc_bytes))}
        for library, (encode, decode) in calls.items():
            results[library][f"{label} encode"] = _median_us(encode, repeats)
            results[library][f"{label} decode"] = _median_us(decode, repeats)
    return results


def main(argv: list[str] | None = None) -> int:
    """Print the table of median encode and decode times."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000, help="calls per measurement (default 2000)")
    args = parser.parse_args(argv)
    results = bench(args.repeats)
    columns = list(results["rosbags"])
    print(f"{'library':10s}" + "".join(f"{c:>22s}" for c in columns) + "   [us, median]")
    for library, row in results.items():
        print(f"{library:10s}" + "".join(f"{row[c]:22.1f}" for c in columns))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
