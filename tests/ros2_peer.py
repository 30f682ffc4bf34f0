"""A stand-in for ur_robot_driver that speaks only rmw_zenoh's wire contract, written apart from the bridge.

It shares the message definitions (fasm.ros2.messages: the CDR codec and the vendored type hashes) and nothing else:
its keys, liveliness tokens, GIDs and attachments are built here from rmw_zenoh's docs/design.md and
attachment_helpers.cpp. It declares a node `ur_driver_standin` with a publisher of `/joint_states` and a
subscription of `/forward_velocity_controller/commands`, publishes the joint states at 500 Hz (its joint names in
another order than the driver's, to hold the bridge to matching by name), and integrates the last velocity command
as forward_velocity_controller and the UR do: the joints' velocities follow it at most at the acceleration cap.
It may also publish obstacles on `/fasm/obstacles` (MarkerArray, SPHERE markers).
"""

from __future__ import annotations

import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import xxhash

from fasm.ros2.messages import FLOAT64_MULTI_ARRAY, JOINT_STATE, MARKER_ARRAY, Codec

DRIVER_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
                 "wrist_3_joint")
PUBLISHED_ORDER = (3, 0, 5, 1, 4, 2)  # the order the stand-in lists its joints in: not the driver's


def _key(domain: int, topic: str, ros_type) -> str:
    dds = "{0}::{1}::dds_::{2}_".format(*ros_type.name.split("/"))
    return f"{domain}/{topic.strip('/')}/{dds}/{ros_type.type_hash}"


def _token(domain: int, zid: str, entity: int, kind: str, node: str, topic: str = "", ros_type=None) -> str:
    # design.md: @ros2_lv/<domain>/<zid>/<nid>/<id>/<kind>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]
    base = f"@ros2_lv/{domain}/{zid}/0/{entity}/{kind}/%/%/{node}"
    if not topic:
        return base
    dds = "{0}::{1}::dds_::{2}_".format(*ros_type.name.split("/"))
    return f"{base}/{topic.replace('/', '%')}/{dds}/{ros_type.type_hash}/::,10:,:,:,,"


def _attachment(seq: int, gid: bytes) -> bytes:
    return struct.pack("<q", seq) + struct.pack("<q", time.time_ns()) + bytes([len(gid)]) + gid


@dataclass
class Heard:
    """A command the stand-in received: its arrival [s, monotonic], velocities and attachment fields."""

    at_s: float
    u_rad_s: np.ndarray
    seq: int
    gid: bytes


@dataclass
class DriverPeer:
    """The stand-in: `start()` it, read `commands` (every one heard) and `q_rad`; `paused` stops its joint states."""

    endpoint: str
    user: str
    password: str
    q0_rad: np.ndarray
    accel_rad_s2: float
    domain_id: int = 0
    rate_hz: float = 500.0
    commands: list[Heard] = field(default_factory=list)
    paused: threading.Event = field(default_factory=threading.Event)
    bad_attachments: int = 0

    def __post_init__(self) -> None:
        self.codec = Codec()
        self.q_rad = np.array(self.q0_rad, dtype=float)
        self.qd_rad_s = np.zeros(6)
        self.u_rad_s = np.zeros(6)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._seq = {"joint_states": 0, "obstacles": 0}

    def start(self) -> "DriverPeer":
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{self.endpoint}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("transport/auth/usrpwd/user", f'"{self.user}"')
        conf.insert_json5("transport/auth/usrpwd/password", f'"{self.password}"')
        self.session = zenoh.open(conf)
        zid, d, node = str(self.session.zid()), self.domain_id, "ur_driver_standin"
        tokens = {"node": _token(d, zid, 0, "NN", node),
                  "joint_states": _token(d, zid, 1, "MP", node, "/joint_states", JOINT_STATE),
                  "commands": _token(d, zid, 2, "MS", node, "/forward_velocity_controller/commands",
                                     FLOAT64_MULTI_ARRAY),
                  "obstacles": _token(d, zid, 3, "MP", node, "/fasm/obstacles", MARKER_ARRAY)}
        self.gids = {k: xxhash.xxh3_128_intdigest(t.encode()).to_bytes(16, "little") for k, t in tokens.items()}
        self.tokens = [self.session.liveliness().declare_token(t) for t in tokens.values()]
        self.sub = self.session.declare_subscriber(_key(d, "/forward_velocity_controller/commands", FLOAT64_MULTI_ARRAY),
                                                   self._on_command)
        self.pubs = {"joint_states": self.session.declare_publisher(_key(d, "/joint_states", JOINT_STATE)),
                     "obstacles": self.session.declare_publisher(_key(d, "/fasm/obstacles", MARKER_ARRAY))}
        self._thread = threading.Thread(target=self._run, name="driver-standin", daemon=True)
        self._thread.start()
        return self

    def _on_command(self, sample) -> None:
        now = time.monotonic()
        att = sample.attachment.to_bytes() if sample.attachment is not None else b""
        if len(att) != 33 or att[16] != 16:
            self.bad_attachments += 1
            return
        seq = struct.unpack("<q", att[:8])[0]
        msg = self.codec.decode(FLOAT64_MULTI_ARRAY, sample.payload.to_bytes())
        u = np.asarray(msg.data, dtype=float)
        if u.shape != (6,):  # forward_velocity_controller ignores a command of the wrong size
            return
        with self._lock:
            self.u_rad_s = u
            self.commands.append(Heard(now, u, seq, att[17:]))

    def _put(self, role: str, payload: bytes) -> None:
        self._seq[role] += 1
        self.pubs[role].put(payload, attachment=_attachment(self._seq[role], self.gids[role]))

    def _run(self) -> None:
        dt = 1.0 / self.rate_hz
        next_t = time.monotonic()
        names = [DRIVER_JOINTS[i] for i in PUBLISHED_ORDER]
        while not self._stop.is_set():
            with self._lock:
                step = np.clip(self.u_rad_s - self.qd_rad_s, -self.accel_rad_s2 * dt, self.accel_rad_s2 * dt)
                self.qd_rad_s = self.qd_rad_s + step
                self.q_rad = self.q_rad + self.qd_rad_s * dt
                q, qd = self.q_rad.copy(), self.qd_rad_s.copy()
            if not self.paused.is_set():
                order = list(PUBLISHED_ORDER)
                msg = self.codec.joint_state(time.time_ns(), names, q[order], qd[order], np.zeros(6))
                self._put("joint_states", self.codec.encode(JOINT_STATE, msg))
            next_t += dt
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def put_spheres(self, spheres: list[tuple[int, np.ndarray, float]], stamp_ns: int, ns: str = "phantom") -> None:
        """Obstacles on /fasm/obstacles: (id, centre [m] in base_link, radius [m]) as SPHERE markers."""
        t = self.codec.types
        header = self.codec.header(stamp_ns, "base_link")
        markers = []
        for obstacle_id, centre, radius in spheres:
            markers.append(t["visualization_msgs/msg/Marker"](
                header=header, ns=ns, id=obstacle_id, type=2, action=0,
                pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](x=float(centre[0]), y=float(centre[1]), z=float(centre[2])),
                    orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
                scale=t["geometry_msgs/msg/Vector3"](x=2 * radius, y=2 * radius, z=2 * radius),
                color=t["std_msgs/msg/ColorRGBA"](r=1.0, g=0.0, b=0.0, a=1.0),
                lifetime=t["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False, points=[],
                colors=[], texture_resource="",
                texture=t["sensor_msgs/msg/CompressedImage"](header=header, format="", data=np.zeros(0, np.uint8)),
                uv_coordinates=[], text="", mesh_resource="",
                mesh_file=t["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
                mesh_use_embedded_materials=False))
        payload = self.codec.encode(MARKER_ARRAY, t["visualization_msgs/msg/MarkerArray"](markers=markers))
        self._put("obstacles", payload)

    def heard_since(self, t_s: float) -> list[Heard]:
        with self._lock:
            return [h for h in self.commands if h.at_s >= t_s]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        for token in self.tokens:
            token.undeclare()
        self.session.close()
