"""A MuJoCo plant of the example-robot-data UR5 whose joints move by `fasm.plant.JointVelocityPlant` (the scenario's
delay, lag and speedj-like acceleration cap, and the command watchdog), with the signed distances between its
collision geometry and obstacles, spheres or capsules of constant orientation (the core of the sim service; no Zenoh).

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
from fasm.plant import DEFAULT_BRAKE_DECEL_RAD_S2, VELOCITY_LIMIT_RAD_S, JointVelocityPlant
from fasm.robot import END_EFFECTOR_FRAME, JOINT_NAMES, example_robot_data_dir, ur5_urdf_path
from fasm.scenario import PlantSettings

__all__ = ["DEFAULT_BRAKE_DECEL_RAD_S2", "SPEEDJ_PLANT", "VELOCITY_LIMIT_RAD_S", "MujocoPlant", "ur5_mjcf_xml",
           "ur5_model", "ur5_spec"]

PACKAGE_PREFIX = "package://example-robot-data/robots/"
SPEEDJ_PLANT = PlantSettings(substep_s=0.002, accel_limit_rad_s2=4.0)  # a bare speedj: no delay, no lag, 4 rad/s^2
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
    """The UR5 in MuJoCo, its joints moved by a `JointVelocityPlant` of the given [plant] settings (a speedj-like
    cap on the leading axis after the delay and the lag; the watchdog brakes at `brake_decel_rad_s2` when the
    active command is older than `command_timeout_s`, None: never).

    qpos/qvel are written directly and `mj_kinematics` places the bodies, rather than a velocity actuator: the
    joint motion is the shared model's exactly, no inertia, gains or contacts enter, and equal commands give
    bit-equal states.
    """

    def __init__(
        self,
        q0_rad: np.ndarray,
        obstacle_radii_m: tuple[float, ...] | list[float] | np.ndarray,
        *,
        settings: PlantSettings = SPEEDJ_PLANT,
        command_timeout_s: float | None = 0.1,
        brake_decel_rad_s2: float = DEFAULT_BRAKE_DECEL_RAD_S2,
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
        self.motion = JointVelocityPlant(settings, q0, command_timeout_s=command_timeout_s,
                                         brake_decel_rad_s2=brake_decel_rad_s2)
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
        self._sync()

    # --- state -----------------------------------------------------------------------------------------------
    @property
    def timestep_s(self) -> float:
        """The plant's step [s] (the [plant] substep)."""
        return self.motion.settings.substep_s

    @property
    def command_timeout_s(self) -> float | None:
        """The watchdog's timeout [s]; None: it never fires."""
        return self.motion.command_timeout_s

    @property
    def t_s(self) -> float:
        """Plant time [s]."""
        return self.motion.t_s

    @property
    def q(self) -> np.ndarray:
        """Joint angles [rad], in JOINT_NAMES order (a copy)."""
        return self.motion.q

    @property
    def qd(self) -> np.ndarray:
        """Joint velocities [rad/s] (a copy)."""
        return self.motion.qd

    @property
    def braking(self) -> bool:
        """True while the watchdog holds the arm: no command yet, or the active one older than the timeout."""
        return self.motion.braking

    @property
    def ee_pos_W(self) -> np.ndarray:
        """Position [m] of `ee_link` in W."""
        return self.data.xpos[self._ee_body].copy()

    # --- inputs ----------------------------------------------------------------------------------------------
    def command(self, t_s: float, u_rad_s: np.ndarray) -> bool:
        """A target joint velocity [rad/s] issued at plant time t_s [s], acting after the [plant] delay (each |u_i|
        clamped to 3.15 rad/s). A command issued before the last accepted one is ignored (False)."""
        return self.motion.command(t_s, u_rad_s)

    def hold(self) -> None:
        """Brake to rest now, as when the watchdog fires (the controller is gone); a fresh command lifts it."""
        self.motion.hold()

    def reset(self, q_rad: np.ndarray) -> None:
        """Place the arm at rest at q_rad [rad] and forget the commands (the watchdog holds it); time goes on."""
        self.motion.reset(q_rad)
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
        """Advance one timestep of the shared joint model and place the bodies."""
        self.motion.substep()
        self._sync()

    def _sync(self) -> None:
        self.data.qpos[:] = self.motion.q
        self.data.qvel[:] = self.motion.qd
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
