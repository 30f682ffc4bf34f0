"""A MuJoCo plant of the example-robot-data UR5, velocity-driven like a UR's `speedj`, with a command watchdog and
the signed distances between its collision geometry and obstacles, spheres or capsules of constant orientation
(the core of the sim service; no Zenoh).

The MJCF is compiled from `ur5_robot.urdf` in the installed wheel: MuJoCo cannot resolve `package://` URIs nor read
the `.dae` visual meshes, so the URDF text is rewritten in memory (visuals dropped, the `.stl` collision meshes give
both the collision and the rendered geometry, mesh paths made absolute) and fixed links are kept as bodies
(`fusestatic="false"`), so `ee_link` and `tool0` exist. World frame W = `base_link`, as in `fasm.robot`.
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from fasm.errors import ConfigError, ModelError
from fasm.robot import END_EFFECTOR_FRAME, JOINT_NAMES, example_robot_data_dir, ur5_urdf_path

PACKAGE_PREFIX = "package://example-robot-data/robots/"
VELOCITY_LIMIT_RAD_S = 3.15  # |u| cap of a UR5 joint (the URDF's limit of the three big joints)
# Braking when commands go stale: 10 rad/s^2 is ur_rtde's speedStop default; it stops 0.6 rad/s in 60 ms and the
# velocity limit 3.15 rad/s in 315 ms.
DEFAULT_BRAKE_DECEL_RAD_S2 = 10.0
DEFAULT_DISTMAX_M = 1.0
OBSTACLE_PARK_W = (0.0, 0.0, -100.0)  # where obstacle spheres wait before the first set_obstacles [m]


def _mujoco_urdf_text() -> str:
    """The UR5 URDF rewritten for MuJoCo's importer: no visuals, absolute .stl paths, fixed links kept."""
    robots_dir = example_robot_data_dir()
    root = ET.parse(ur5_urdf_path()).getroot()
    for link in root.findall("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
    for mesh in root.iter("mesh"):
        filename = mesh.get("filename", "")
        if not filename.startswith(PACKAGE_PREFIX) or not filename.endswith(".stl"):
            raise ModelError(
                f"unexpected collision mesh {filename!r} in {ur5_urdf_path()}: expected {PACKAGE_PREFIX}<path>.stl"
            )
        mesh.set("filename", str(robots_dir / filename.removeprefix(PACKAGE_PREFIX)))
    extension = ET.SubElement(root, "mujoco")
    ET.SubElement(extension, "compiler", fusestatic="false", discardvisual="false", strippath="false", angle="radian")
    return ET.tostring(root, encoding="unicode")


def _obstacle_geom(radius_m: float, half_axis_m: tuple[float, ...]) -> dict:
    """The geom of a sphere (no half-axis) or of a capsule around [-a, a] in its body's frame: MuJoCo's capsule lies
    along its local z, turned onto a."""
    a = np.asarray(half_axis_m, dtype=float)
    length = float(np.linalg.norm(a)) if a.size else 0.0
    if length <= 1e-9:
        return {"type": mujoco.mjtGeom.mjGEOM_SPHERE, "size": [float(radius_m), 0.0, 0.0]}
    quat = np.zeros(4)
    mujoco.mju_quatZ2Vec(quat, a / length)
    return {"type": mujoco.mjtGeom.mjGEOM_CAPSULE, "size": [float(radius_m), length, 0.0], "quat": quat.tolist()}


def ur5_spec(obstacle_radii_m: tuple[float, ...], obstacle_half_axes_m: tuple[tuple[float, ...], ...] = ()) -> mujoco.MjSpec:
    """The UR5 as an MjSpec: no gravity, no contacts, one mocap obstacle `obstacle_<i>` per radius [m]: a sphere, or
    a capsule of constant half-axis a [m] in W where `obstacle_half_axes_m[i]` is not empty."""
    spec = mujoco.MjSpec.from_string(_mujoco_urdf_text())
    spec.modelname = "fasm_ur5"
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.option.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)  # we measure distances, nothing touches
    for i, radius in enumerate(obstacle_radii_m):
        body = spec.worldbody.add_body(name=f"obstacle_{i}", mocap=True, pos=list(OBSTACLE_PARK_W))
        half_axis = obstacle_half_axes_m[i] if i < len(obstacle_half_axes_m) else ()
        body.add_geom(
            name=f"obstacle_{i}",
            contype=0,
            conaffinity=0,  # obstacles never push the robot
            rgba=[0.9, 0.2, 0.2, 0.5],
            **_obstacle_geom(radius, half_axis),
        )
    return spec


@functools.lru_cache(maxsize=16)
def ur5_model(obstacle_radii_m: tuple[float, ...], obstacle_half_axes_m: tuple[tuple[float, ...], ...] = ()) -> mujoco.MjModel:
    """The compiled UR5 + obstacle model, cached per tuple of radii [m] and of half-axes (treat it as read-only)."""
    model = ur5_spec(obstacle_radii_m, obstacle_half_axes_m).compile()
    names = tuple(model.joint(j).name for j in range(model.njnt))
    if names != JOINT_NAMES or model.nq != len(JOINT_NAMES):
        raise ModelError(f"MuJoCo imported the joints {names} from {ur5_urdf_path()}, expected {JOINT_NAMES}")
    return model


def ur5_mjcf_xml(obstacle_radii_m: tuple[float, ...], obstacle_half_axes_m: tuple[tuple[float, ...], ...] = ()) -> str:
    """The MJCF text of the model (for viewers and recorders; its mesh paths are absolute, valid on this host)."""
    spec = ur5_spec(obstacle_radii_m, obstacle_half_axes_m)
    spec.compile()
    return spec.to_xml()


def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0.0:
        raise ConfigError(f"{name} must be a positive finite number, got {value!r}")
    return value


class MujocoPlant:
    """The UR5 in MuJoCo, driven kinematically by speedj-like joint-velocity commands.

    Each step the joint velocity moves towards the target at most `accel_limit_rad_s2 * dt`, measured on the leading
    axis (UR speedj semantics: the velocity vector moves along a straight line, the joint with the largest change
    at the limit). The angles integrate by the trapezoid rule (exact for these ramps). A target older than
    `command_timeout_s` (or none yet) is replaced by zero, approached at `brake_decel_rad_s2`: `braking` is true then.

    qpos/qvel are written directly and `mj_kinematics` places the bodies, rather than a velocity actuator: the
    speedj profile is reproduced exactly, no inertia, gains or contacts enter, and equal commands give bit-equal
    states.
    """

    def __init__(
        self,
        q0_rad: np.ndarray,
        obstacle_radii_m: tuple[float, ...] | list[float] | np.ndarray,
        *,
        accel_limit_rad_s2: float = 4.0,
        command_timeout_s: float = 0.1,
        brake_decel_rad_s2: float = DEFAULT_BRAKE_DECEL_RAD_S2,
        timestep_s: float = 0.002,
        distmax_m: float = DEFAULT_DISTMAX_M,
        obstacle_half_axes_m: tuple[tuple[float, ...], ...] = (),
    ) -> None:
        n_joints = len(JOINT_NAMES)
        q0 = np.asarray(q0_rad, dtype=float)
        if q0.shape != (n_joints,) or not np.all(np.isfinite(q0)):
            raise ConfigError(f"q0_rad must be {n_joints} finite joint angles [rad], got {q0_rad!r}")
        radii = tuple(float(r) for r in np.asarray(obstacle_radii_m, dtype=float).reshape(-1))
        if any(not np.isfinite(r) or r <= 0.0 for r in radii):
            raise ConfigError(f"obstacle_radii_m must be positive finite radii [m], got {list(radii)}")
        self.accel_limit_rad_s2 = _check_positive("accel_limit_rad_s2", accel_limit_rad_s2)
        self.command_timeout_s = _check_positive("command_timeout_s", command_timeout_s)
        self.brake_decel_rad_s2 = _check_positive("brake_decel_rad_s2", brake_decel_rad_s2)
        self.timestep_s = _check_positive("timestep_s", timestep_s)
        self.distmax_m = _check_positive("distmax_m", distmax_m)
        self.obstacle_radii_m = radii
        half_axes = tuple(tuple(float(x) for x in a) for a in obstacle_half_axes_m)
        if len(half_axes) > len(radii) or any(len(a) not in (0, 3) or not np.all(np.isfinite(a)) for a in half_axes):
            raise ConfigError(f"obstacle_half_axes_m must give each obstacle () (a sphere) or a finite 3-vector [m] "
                              f"(a capsule's half-axis in W), at most one per radius, got {list(half_axes)}")
        self.obstacle_half_axes_m = half_axes

        self.model = ur5_model(radii, half_axes)
        self.data = mujoco.MjData(self.model)
        self._robot_geoms = np.flatnonzero(self.model.body_mocapid[self.model.geom_bodyid] < 0)
        self._obstacle_geoms = np.array([self.model.geom(f"obstacle_{i}").id for i in range(len(radii))], dtype=int)
        self._ee_body = self.model.body(END_EFFECTOR_FRAME).id

        self._n_steps = 0  # time counts whole steps, so it does not drift over long runs
        self._q = q0.copy()
        self._qd = np.zeros(n_joints)
        self._u = np.zeros(n_joints)
        self._t_command_s: float | None = None
        self._sync()

    # --- state -----------------------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Plant time [s]."""
        return self._n_steps * self.timestep_s

    @property
    def q(self) -> np.ndarray:
        """Joint angles [rad], in JOINT_NAMES order (a copy)."""
        return self._q.copy()

    @property
    def qd(self) -> np.ndarray:
        """Joint velocities [rad/s] (a copy)."""
        return self._qd.copy()

    @property
    def braking(self) -> bool:
        """True while the watchdog holds the arm: no command yet, or the last one is older than the timeout."""
        return self._t_command_s is None or self.t_s - self._t_command_s > self.command_timeout_s + 1e-9

    @property
    def ee_pos_W(self) -> np.ndarray:
        """Position [m] of `ee_link` in W."""
        return self.data.xpos[self._ee_body].copy()

    # --- inputs ----------------------------------------------------------------------------------------------
    def command(self, t_s: float, u_rad_s: np.ndarray) -> bool:
        """A speedj-like target joint velocity [rad/s] issued at plant time t_s [s]; each |u_i| is clamped to
        3.15 rad/s. The watchdog counts from t_s. A command older than the last accepted one is ignored (False)."""
        u = np.asarray(u_rad_s, dtype=float)
        if u.shape != self._q.shape or not np.all(np.isfinite(u)):
            raise ConfigError(f"u_rad_s must be {len(JOINT_NAMES)} finite joint velocities [rad/s], got {u_rad_s!r}")
        t = float(t_s)
        if not np.isfinite(t):
            raise ConfigError(f"t_s must be a finite time [s], got {t_s!r}")
        if self._t_command_s is not None and t < self._t_command_s:
            return False
        self._u = np.clip(u, -VELOCITY_LIMIT_RAD_S, VELOCITY_LIMIT_RAD_S)
        self._t_command_s = t
        return True

    def hold(self) -> None:
        """Brake to rest now, as when the watchdog fires (the controller is gone); a fresh command lifts it."""
        self._t_command_s = None

    def reset(self, q_rad: np.ndarray) -> None:
        """Place the arm at rest at q_rad [rad] and forget the command (the watchdog holds it); time goes on."""
        q = np.asarray(q_rad, dtype=float)
        if q.shape != self._q.shape or not np.all(np.isfinite(q)):
            raise ConfigError(f"q_rad must be {len(JOINT_NAMES)} finite joint angles [rad], got {q_rad!r}")
        self._q = q.copy()
        self._qd = np.zeros_like(q)
        self._u = np.zeros_like(q)
        self._t_command_s = None
        self._sync()

    def set_obstacles(self, centres_W: np.ndarray) -> None:
        """Move the obstacles to centres [m] in W, shape (n_obstacles, 3) (a capsule keeps its orientation)."""
        centres = np.asarray(centres_W, dtype=float)
        n = len(self.obstacle_radii_m)
        if centres.shape != (n, 3) or not np.all(np.isfinite(centres)):
            raise ConfigError(f"centres_W must be {n} finite 3-D points [m], shape ({n}, 3), got {centres_W!r}")
        if n:
            self.data.mocap_pos[:] = centres
            mujoco.mj_kinematics(self.model, self.data)

    # --- dynamics --------------------------------------------------------------------------------------------
    def step(self) -> None:
        """Advance one timestep: velocity towards the (watchdog-checked) target, angles integrate."""
        if self.braking:
            target, accel = np.zeros_like(self._u), self.brake_decel_rad_s2
        else:
            target, accel = self._u, self.accel_limit_rad_s2
        change = target - self._qd
        lead = float(np.max(np.abs(change)))
        max_change = accel * self.timestep_s
        qd_next = target.copy() if lead <= max_change else self._qd + change * (max_change / lead)
        self._q = self._q + 0.5 * self.timestep_s * (self._qd + qd_next)
        self._qd = qd_next
        self._n_steps += 1
        self._sync()

    def _sync(self) -> None:
        self.data.qpos[:] = self._q
        self.data.qvel[:] = self._qd
        self.data.time = self.t_s
        mujoco.mj_kinematics(self.model, self.data)

    # --- distances -------------------------------------------------------------------------------------------
    def min_distances(self) -> np.ndarray:
        """Per obstacle, the signed minimum distance [m] between any robot geom and it (negative when
        penetrating). Robot meshes count as their convex hulls (MuJoCo's collision geometry); values are capped at
        `distmax_m`."""
        out = np.full(len(self._obstacle_geoms), self.distmax_m)
        for i, obstacle in enumerate(self._obstacle_geoms):
            for geom in self._robot_geoms:
                d = mujoco.mj_geomDistance(self.model, self.data, int(geom), int(obstacle), self.distmax_m, None)
                out[i] = min(out[i], d)
        return out
