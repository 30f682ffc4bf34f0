"""The recorder's rerun side: robot, obstacles and controller diagnostics into an `.rrd` file (all rerun calls of FASM).

Entity tree (timeline `sim_time`, a duration in seconds; rerun adds the wall clock `log_time` itself):

    world                               view coordinates (right-handed, z up), static
    world/robot/<link>                  collision mesh (static) and pose of the mesh in W
    world/robot/ee                      end-effector origin (barrier point 0)
    world/robot/critical_points         critical points 1..P
    world/ee_path                       end-effector path so far, one strip
    world/obstacles/<id>                obstacle sphere (radius R_o)
    world/obstacles/<id>/r_safe         translucent shell of radius d_min + R_o + r_d
    world/obstacles/<id>/predicted      predicted obstacle path
    plots/q|qd|u/<joint>                joint angle [rad], velocity [rad/s], command [rad/s]
    plots/H|gamma/<point>               one series per obstacle slot; points are "ee" then the critical frames
    plots/timing/solve_ms|step_ms       controller times [ms]
    plots/latency/<key>                 message latencies [ms]
    plots/errors/position_m|orientation_rad
    plots/qp/braking                    1 while the controller brakes, else 0
    plots/qp/status                     text log: a line whenever the QP status or braking changes
    __properties/provenance             the run's provenance (fasm.provenance): a recording property, static
"""

from __future__ import annotations

import math
import threading
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Callable, Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from fasm.errors import ConfigError, FasmError, ModelError
from fasm.recorder.live_view import LOOPBACK, LiveView
from fasm.recorder.rerun_columns import (Series, ellipsoid_columns, points_columns, scalar_columns, strip_columns,
                                         transform_columns)
from fasm.robot import RobotModel, example_robot_data_dir, ur5_urdf_path
from fasm.rotations import quat_wxyz_from_rotation_matrix, quat_xyzw_from_wxyz
from fasm.status import StepStatus

TIMELINE = "sim_time"
WORLD = "world"
ROBOT = "world/robot"
EE = "world/robot/ee"
CRITICAL_POINTS = "world/robot/critical_points"
EE_PATH = "world/ee_path"
OBSTACLES = "world/obstacles"
MEASUREMENTS = "world/measurements"  # what each sensor reported, by sensor id
PHANTOMS = "world/phantom_obstacles"  # what a phantom player reported: obstacles that are not there
PLOTS = "plots"
PROVENANCE = "provenance"  # the recording property (entity __properties/provenance)

_ROBOT_RGBA = (170, 175, 185, 255)
_EE_RGBA = (230, 40, 40, 255)
_POINT_RGBA = (40, 110, 230, 255)
_PATH_RGBA = (40, 180, 90, 255)
_OBSTACLE_RGBA = (240, 140, 20, 255)
_SHELL_RGBA = (240, 140, 20, 60)
_PREDICTED_RGBA = (240, 200, 40, 255)
_MEASUREMENT_RGBA = (120, 120, 120, 255)
_PHANTOM_RGBA = (170, 80, 230, 90)


@dataclass(frozen=True)
class LinkMesh:
    """A link's collision mesh: the file and its placement in the link frame (the URDF `<collision><origin>`)."""

    link: str
    mesh_path: Path
    xyz_link_mesh_m: tuple[float, float, float]
    rpy_link_mesh_rad: tuple[float, float, float]
    scale: tuple[float, float, float]


def _floats(text: str | None, default: tuple[float, float, float]) -> tuple[float, float, float]:
    if text is None:
        return default
    values = tuple(float(v) for v in text.split())
    if len(values) != 3:
        raise ModelError(f"URDF attribute {text!r} has {len(values)} numbers, expected 3")
    return values[0], values[1], values[2]


def _resolve_mesh(filename: str, urdf_path: Path, package_root: Path) -> Path:
    """File of a URDF mesh: `package://example-robot-data/...` lives under `package_root`, the wheel's share folder."""
    prefix = "package://example-robot-data/"
    if filename.startswith(prefix):
        path = package_root / filename[len(prefix) :]
    elif filename.startswith("package://"):
        raise ModelError(f"mesh {filename!r} is in an unknown ROS package; only package://example-robot-data/ is known")
    else:
        path = urdf_path.parent / filename.removeprefix("file://")
    if not path.is_file():
        raise ModelError(f"mesh {filename!r} of {urdf_path} is not a file: looked for {path}")
    return path


def link_meshes(urdf_path: Path | None = None) -> tuple[LinkMesh, ...]:
    """The collision mesh of every link of the URDF (default: the UR5 of example-robot-data) that has one."""
    urdf_path = ur5_urdf_path() if urdf_path is None else urdf_path
    package_root = example_robot_data_dir().parent
    meshes = []
    for link in ET.parse(urdf_path).getroot().iter("link"):
        for collision in link.iter("collision"):
            mesh = collision.find("geometry/mesh")
            if mesh is None:
                continue  # primitive shapes (ee_link's 1 cm box) are not drawn
            origin = collision.find("origin")
            meshes.append(
                LinkMesh(
                    link=link.attrib["name"],
                    mesh_path=_resolve_mesh(mesh.attrib["filename"], urdf_path, package_root),
                    xyz_link_mesh_m=_floats(None if origin is None else origin.get("xyz"), (0.0, 0.0, 0.0)),
                    rpy_link_mesh_rad=_floats(None if origin is None else origin.get("rpy"), (0.0, 0.0, 0.0)),
                    scale=_floats(mesh.get("scale"), (1.0, 1.0, 1.0)),
                )
            )
    return tuple(meshes)


def point_names(robot_model: RobotModel) -> tuple[str, ...]:
    """Names of the barrier points: "ee", then each critical point's frame (with `_<i>` where a frame repeats)."""
    frames = [p.frame for p in robot_model.critical_points]
    return ("ee", *(f if frames.count(f) == 1 else f"{f}_{i}" for i, f in enumerate(frames)))


def blueprint() -> rrb.Blueprint:
    """The opening layout: the 3-D scene on the left, a stack of time series (H, gamma, u, errors, timing) right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="scene", origin=WORLD, contents=f"{WORLD}/**"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="H [m]", origin=f"{PLOTS}/H"),
                rrb.TimeSeriesView(name="gamma", origin=f"{PLOTS}/gamma"),
                rrb.Tabs(
                    rrb.TimeSeriesView(name="u [rad/s]", origin=f"{PLOTS}/u"),
                    rrb.TimeSeriesView(name="q [rad]", origin=f"{PLOTS}/q"),
                    rrb.TimeSeriesView(name="qd [rad/s]", origin=f"{PLOTS}/qd"),
                    active_tab=0,
                ),
                rrb.TimeSeriesView(name="tracking errors", origin=f"{PLOTS}/errors"),
                rrb.Tabs(
                    rrb.TimeSeriesView(
                        name="timing / latency [ms]",
                        origin=PLOTS,
                        contents=[f"{PLOTS}/timing/**", f"{PLOTS}/latency/**"],
                    ),
                    rrb.TimeSeriesView(name="braking", origin=f"{PLOTS}/qp"),
                    rrb.TextLogView(name="QP status", origin=f"{PLOTS}/qp"),
                    active_tab=0,
                ),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=TIMELINE),
    )


def _path(*parts: object) -> str:
    """An entity path from parts, each escaped (obstacle ids and latency keys may hold any character)."""
    texts = [str(p) for p in parts]
    if not all(texts):
        raise ConfigError(f"entity path parts {texts} must all be non-empty (an obstacle id or a key like 'a/b')")
    return "/".join(rr.escape_entity_path_part(t) for t in texts)


def _outcome_text(status: StepStatus, qp_status: str, detail: str, stale: str, braking: bool) -> str:
    """A step's outcome as one line: "QP NO_SOLUTION (DAQP_INFEASIBLE): the solver found no solution ..."."""
    text = f"QP {status.value}" + (f" ({qp_status})" if qp_status else "") + f": {status.message}"
    text += f" ({detail})" if detail else ""
    if braking and not status.braking:  # the controller brakes for another reason than its QP
        text += f"; braking: {stale} too old" if stale else "; braking"
    return text


def _transform(T_W_mesh: Any, scale: tuple[float, float, float]) -> rr.Transform3D:
    """A pinocchio SE3 (and the URDF mesh scale) as a rerun transform: translation [m], quaternion x, y, z, w."""
    return rr.Transform3D(
        translation=T_W_mesh.translation,
        quaternion=rr.Quaternion(xyzw=_quat_xyzw(T_W_mesh)),
        scale=None if scale == (1.0, 1.0, 1.0) else scale,
    )


def _quat_xyzw(T: Any) -> np.ndarray:
    return np.asarray(quat_xyzw_from_wxyz(quat_wxyz_from_rotation_matrix(T.rotation)), dtype=float)


def _vector(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != shape or not np.all(np.isfinite(array)):
        raise ConfigError(f"{name} must be a finite array of shape {shape}, got shape {array.shape}: {array.tolist()}")
    return array


class RerunRecorder:
    """Writes one FASM run to an `.rrd` file through its own `rr.RecordingStream` and, with `view`, streams the same
    data (blueprint included) to a live viewer while it runs (fasm.recorder.live_view).

    Every `log_*` call stamps its data at `t_s` [s] on the `sim_time` timeline. Methods may be called from several
    threads (a lock serialises them); `close()` finishes the file, after which logging raises `FasmError`.
    The time series, link poses, barrier points, obstacles and measurements are held and sent every
    `series_flush_s` [s] of wall time (by a thread of the recorder's) as one chunk per entity, their look sent once
    (static); text lines, clears and the end-effector path go at once: a viewer sees the rest up to that much later.
    The end-effector path gains a point when the end effector has moved `ee_path_min_step_m` [m] since the last one
    and is then re-sent whole, so its size grows with (path length / step)^2: keep the step coarse for long runs.
    """

    def __init__(
        self,
        path: Path,
        robot_model: RobotModel,
        application_id: str = "fasm",
        *,
        point_radius_m: float = 0.02,
        ee_path_min_step_m: float = 0.005,
        view: LiveView | None = None,
        series_flush_s: float = 0.25,
    ) -> None:
        import pinocchio as pin

        if not point_radius_m > 0.0 or not ee_path_min_step_m >= 0.0:
            raise ConfigError(
                f"point_radius_m={point_radius_m} must be > 0 and ee_path_min_step_m={ee_path_min_step_m} >= 0 [m]"
            )
        self._pin = pin
        self.path = Path(path)
        self._model = robot_model.model
        self._data = self._model.createData()  # own workspace: leaves the shared RobotModel.data alone
        self._joint_names = tuple(self._model.names[1:])
        self._point_frame_ids = tuple(robot_model.point_frame_ids)
        self.point_names = point_names(robot_model)
        self._point_radius_m = float(point_radius_m)
        self._ee_path_min_step_m = float(ee_path_min_step_m)
        self._ee_path: list[np.ndarray] = []
        self._shown: set[str] = set()  # optional entities (predictions, shells) currently holding data
        self._closest_links: dict[int, str] = {}  # obstacle -> the closest link last logged
        self._series_slots: dict[str, int] = {}  # H/gamma entity -> number of obstacle slots its series names cover
        self._last_status: tuple[StepStatus, str, str, str, bool] | None = None
        self._lock = threading.Lock()
        self._closed = False
        self._t_s = 0.0  # the time of the rows being logged
        self._series: dict[str, Series] = {}
        self._styled: set[str] = set()  # entities whose static look is sent
        self._series_flush_s = float(series_flush_s)
        self._stop_flushing = threading.Event()
        self._flusher = threading.Thread(target=self._flush_every_period, name="rerun-series", daemon=True)

        # Link geometry first, so a broken model fails before any file is opened.
        pin.framesForwardKinematics(self._model, self._data, pin.neutral(self._model))
        fixed: list[tuple[str, Any, LinkMesh]] = []  # links fixed to W: (entity, T_W_mesh, mesh)
        # moving links: (entity, frame id, T_link_mesh, the columns of its poses, scaled as its mesh)
        self._moving: list[tuple[str, int, Any, Callable[[list], Any]]] = []
        meshes = link_meshes()
        for mesh in meshes:
            if not self._model.existFrame(mesh.link):
                raise ModelError(f"URDF link {mesh.link!r} has no frame in the pinocchio model of the UR5")
            fid = self._model.getFrameId(mesh.link)
            T_link_mesh = pin.SE3(pin.rpy.rpyToMatrix(*mesh.rpy_link_mesh_rad), np.array(mesh.xyz_link_mesh_m))
            entity = _path(*ROBOT.split("/"), mesh.link)
            if self._model.frames[fid].parentJoint == 0:
                fixed.append((entity, self._data.oMf[fid] * T_link_mesh, mesh))
            else:
                self._moving.append((entity, fid, T_link_mesh, transform_columns(mesh.scale)))

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = rr.RecordingStream(application_id)
        self.view = view
        self.view_error: str | None = None
        sinks: list[Any] = [rr.FileSink(self.path)]
        if view is not None:  # the same stream, blueprint first, to the file and the live view
            port = view.port
            sinks.append(rr.GrpcSink(view.viewer_url) if port is None else rr.RelayServerSink(LOOPBACK, port))
        try:
            self._stream.set_sinks(*sinks)
        except RuntimeError as e:  # the relay's port is taken
            raise FasmError(f"cannot serve the live view on {LOOPBACK}:{view and view.port}: {e}; give a free port "
                            "or a viewer's URL to --view") from e
        self._log_scene(meshes, fixed)
        self._flusher.start()

    def _log_scene(self, meshes: Sequence[LinkMesh], fixed: list[tuple[str, Any, LinkMesh]]) -> None:
        """The blueprint and the static scene: view coordinates, link meshes, the fixed links' poses, point styles."""
        self._stream.send_blueprint(blueprint(), make_active=True, make_default=True)
        self._stream.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for mesh in meshes:
            entity = _path(*ROBOT.split("/"), mesh.link)
            asset = rr.Asset3D(path=mesh.mesh_path, media_type=rr.components.MediaType.STL, albedo_factor=_ROBOT_RGBA)
            self._stream.log(entity, asset, static=True)
        for entity, T_W_mesh, mesh in fixed:
            self._stream.log(entity, _transform(T_W_mesh, mesh.scale), static=True)
        # Styles are static (sent once); each sample then carries positions only.
        style = rr.Points3D.from_fields(radii=self._point_radius_m, colors=_EE_RGBA, labels=["ee"])
        self._stream.log(EE, style, static=True)
        style = rr.Points3D.from_fields(
            radii=self._point_radius_m, colors=_POINT_RGBA, labels=list(self.point_names[1:]), show_labels=False
        )
        self._stream.log(CRITICAL_POINTS, style, static=True)
        self._stream.log(EE_PATH, rr.LineStrips3D.from_fields(colors=_PATH_RGBA, radii=0.003), static=True)

    # -- context manager ------------------------------------------------------------------------------------------

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # -- logging --------------------------------------------------------------------------------------------------

    def log_joint_state(self, t_s: float, q_rad: np.ndarray, qd_rad_s: np.ndarray) -> None:
        """Link poses, barrier points, end-effector path and the q [rad], qd [rad/s] series at time t_s [s]."""
        n = len(self._joint_names)
        q = _vector("q_rad", q_rad, (n,))
        qd = _vector("qd_rad_s", qd_rad_s, (n,))
        with self._lock:
            self._set_time(t_s)
            pin, data = self._pin, self._data
            pin.framesForwardKinematics(self._model, data, q)
            for entity, fid, T_link_mesh, columns in self._moving:
                T = data.oMf[fid] * T_link_mesh
                self._row(entity, (T.translation.copy(), _quat_xyzw(T)), columns)
            points_W = np.array([data.oMf[fid].translation for fid in self._point_frame_ids])
            self._row(EE, points_W[:1], points_columns)
            self._row(CRITICAL_POINTS, points_W[1:], points_columns)
            ee = points_W[0]
            if not self._ee_path or float(np.linalg.norm(ee - self._ee_path[-1])) >= self._ee_path_min_step_m:
                self._ee_path.append(ee)
                self._stream.log(EE_PATH, rr.LineStrips3D([np.array(self._ee_path)]))
            for name, value in zip(self._joint_names, q):
                self._row(_path(PLOTS, "q", name), value)
            for name, value in zip(self._joint_names, qd):
                self._row(_path(PLOTS, "qd", name), value)

    def log_obstacle(
        self,
        t_s: float,
        obstacle_id: int | str,
        centre_W: np.ndarray,
        radius_m: float,
        predicted_W: np.ndarray | None = None,
        r_d_m: float | None = None,
        *,
        d_min_m: float = 0.0,
    ) -> None:
        """An obstacle sphere at time t_s [s]; with `r_d_m` [m] also its r_safe = d_min + R_o + r_d shell.

        `predicted_W` (K, 3) [m] is its predicted path. A prediction or shell omitted after being given is cleared.
        """
        centre = _vector("centre_W", centre_W, (3,))
        if not (math.isfinite(radius_m) and radius_m >= 0.0):
            raise ConfigError(f"radius_m={radius_m} must be a finite radius >= 0 [m]")
        predicted = None
        if predicted_W is not None:
            predicted = np.asarray(predicted_W, dtype=float)
            if predicted.ndim != 2 or predicted.shape[1] != 3 or not np.all(np.isfinite(predicted)):
                raise ConfigError(f"predicted_W must be a finite (K, 3) array of positions [m], got {predicted.shape}")
        if r_d_m is not None and not (math.isfinite(r_d_m) and r_d_m >= 0.0 and d_min_m >= 0.0):
            raise ConfigError(f"r_d_m={r_d_m} and d_min_m={d_min_m} must be finite distances >= 0 [m]")
        entity = _path(*OBSTACLES.split("/"), obstacle_id)
        with self._lock:
            self._set_time(t_s)
            self._style(entity, rr.Ellipsoids3D.from_fields(colors=_OBSTACLE_RGBA, fill_mode=rr.components.FillMode.Solid,
                                                            labels=[str(obstacle_id)], show_labels=False))
            self._row(entity, (centre, radius_m), ellipsoid_columns)
            shell = f"{entity}/r_safe"
            if r_d_m is not None:
                self._style(shell, rr.Ellipsoids3D.from_fields(
                    colors=_SHELL_RGBA, fill_mode=rr.components.FillMode.TransparentFillMajorWireframe))
                self._row(shell, (centre, d_min_m + radius_m + r_d_m), ellipsoid_columns)
            self._show(shell, r_d_m is not None)
            path = f"{entity}/predicted"
            if predicted is not None:
                self._style(path, rr.LineStrips3D.from_fields(colors=_PREDICTED_RGBA, radii=0.002))
                self._row(path, predicted, strip_columns)
            self._show(path, predicted is not None)

    def log_measurement(self, t_s: float, sensor_id: str, obstacle_id: int, position_W: np.ndarray, radius_m: float,
                        phantom: bool) -> None:
        """One sensor's measured obstacle centre [m] in W at time t_s [s]: a phantom (an obstacle played to a real
        arm that is not there) as a translucent violet sphere labelled "phantom", any other as a grey point."""
        centre = _vector("position_W", position_W, (3,))
        with self._lock:
            self._set_time(t_s)
            if phantom:
                entity = _path(*PHANTOMS.split("/"), obstacle_id)
                self._style(entity, rr.Ellipsoids3D.from_fields(
                    colors=_PHANTOM_RGBA, fill_mode=rr.components.FillMode.Solid, labels=[f"phantom {obstacle_id}"],
                    show_labels=True))
                self._row(entity, (centre, radius_m), ellipsoid_columns)
            else:
                entity = _path(*MEASUREMENTS.split("/"), sensor_id, obstacle_id)
                self._style(entity, rr.Points3D.from_fields(colors=_MEASUREMENT_RGBA, radii=0.005))
                self._row(entity, centre[None, :], points_columns)

    def log_command(self, t_s: float, u_rad_s: np.ndarray) -> None:
        """The joint-velocity command u [rad/s] sent at time t_s [s]."""
        u = _vector("u_rad_s", u_rad_s, (len(self._joint_names),))
        with self._lock:
            self._set_time(t_s)
            for name, value in zip(self._joint_names, u):
                self._row(_path(PLOTS, "u", name), value)

    def log_diagnostics(
        self,
        t_s: float,
        H_m: np.ndarray,
        gamma: np.ndarray,
        solve_time_ms: float,
        step_time_ms: float,
        status: StepStatus,
        braking: bool,
        position_error_m: float | None = None,
        orientation_error_rad: float | None = None,
        qp_status: str = "",
        detail: str = "",
        stale: str = "",
    ) -> None:
        """One controller step: H [m] and gamma, both (M obstacle slots, P barrier points), times [ms], its outcome
        (the step's status, the solver's own word, the why of a refused input, the inputs too old).

        Non-finite H (an empty slot is +inf) is logged as NaN, a gap in the plot. The outcome is a text line when it
        changes: the status, the solver's word and what the status means for the arm.
        """
        H = np.asarray(H_m, dtype=float)
        g = np.asarray(gamma, dtype=float)
        P = len(self.point_names)
        if H.ndim != 2 or H.shape[1] != P or g.shape != H.shape:
            raise ConfigError(
                f"H_m {H.shape} and gamma {g.shape} must both be (M obstacle slots, {P} points: "
                f"{', '.join(self.point_names)})"
            )
        with self._lock:
            self._set_time(t_s)
            if H.shape[0] > 0:
                for name, values in (("H", H), ("gamma", g)):
                    for p, point in enumerate(self.point_names):
                        entity = _path(PLOTS, name, point)
                        self._name_series(entity, values.shape[0])
                        self._row(entity, np.where(np.isfinite(values[:, p]), values[:, p], np.nan))
            self._row(f"{PLOTS}/timing/solve_ms", float(solve_time_ms))
            self._row(f"{PLOTS}/timing/step_ms", float(step_time_ms))
            self._row(f"{PLOTS}/qp/braking", 1.0 if braking else 0.0)
            if position_error_m is not None:
                self._row(f"{PLOTS}/errors/position_m", float(position_error_m))
            if orientation_error_rad is not None:
                self._row(f"{PLOTS}/errors/orientation_rad", float(orientation_error_rad))
            outcome = (StepStatus(status), str(qp_status), str(detail), str(stale), bool(braking))
            if outcome != self._last_status:
                self._last_status = outcome
                text = _outcome_text(*outcome)
                level = rr.TextLogLevel.WARN if braking else rr.TextLogLevel.INFO
                self._stream.log(f"{PLOTS}/qp/status", rr.TextLog(text, level=level))

    def log_body_clearance(self, t_s: float, distance_m: np.ndarray, links: Sequence[str]) -> None:
        """The signed distance [m] between the robot's link shapes and each obstacle (the sim's truth) at t_s [s], one
        series per obstacle (`plots/body_clearance_m/<i>`), and its closest link as a text line when it changes."""
        d = np.asarray(distance_m, dtype=float).reshape(-1)
        if len(links) != d.size:
            raise ConfigError(f"{d.size} body clearances need as many links, got {list(links)}")
        with self._lock:
            self._set_time(t_s)
            for i, (value, link) in enumerate(zip(d, links)):
                self._row(_path(PLOTS, "body_clearance_m", str(i)), float(value))
                if self._closest_links.get(i) != link:
                    self._closest_links[i] = link
                    self._stream.log(_path(PLOTS, "body_clearance_m", str(i), "link"), rr.TextLog(f"closest link {link}"))

    def log_provenance(self, block: dict[str, Any]) -> None:
        """The run's provenance block (fasm.provenance: version, commit, configuration hash, machine) as the
        recording's property `provenance`, each value a string ("none" where the block holds None)."""
        values = rr.AnyValues()
        for key, value in block.items():
            values = values.with_component_from_data(str(key), "none" if value is None else str(value))
        with self._lock:
            if self._closed:
                raise FasmError(f"the recorder writing {self.path} is closed: create a new RerunRecorder to log more")
            self._stream.send_property(PROVENANCE, values)

    def log_latency(self, t_s: float, key: str, latency_ms: float) -> None:
        """Latency [ms] of the message stream `key` at time t_s [s]; a Zenoh key `a/b` becomes `plots/latency/a/b`."""
        with self._lock:
            self._set_time(t_s)
            self._row(_path(PLOTS, "latency", *str(key).split("/")), float(latency_ms))

    def close(self) -> None:
        """Flush every pending row and close the file (idempotent). A live viewer that cannot be reached does not
        fail the file: rerun gives up on it after some seconds, and `view_error` then says why."""
        self._stop_flushing.set()
        if self._flusher.is_alive() and self._flusher is not threading.current_thread():
            self._flusher.join()
        with self._lock:
            if self._closed:
                return
            self._send_series()
            self._closed = True
            try:
                self._stream.flush()
            except RuntimeError as e:  # only the gRPC sink fails a flush; the file sink still holds every row
                if self.view is None:
                    raise
                self.view_error = str(e)
            self._stream.disconnect()

    # -- helpers (called with the lock held) ----------------------------------------------------------------------

    def _set_time(self, t_s: float) -> None:
        if self._closed:
            raise FasmError(f"the recorder writing {self.path} is closed: create a new RerunRecorder to log more")
        if not math.isfinite(t_s):
            raise ConfigError(f"t_s={t_s} must be a finite time [s]")
        self._stream.set_time(TIMELINE, duration=float(t_s))
        self._t_s = float(t_s)

    def _style(self, entity: str, style: Any) -> None:
        """An entity's look (colours, labels, fill), static, sent once: its rows then carry positions only."""
        if entity not in self._styled:
            self._styled.add(entity)
            self._stream.log(entity, style, static=True)

    def _row(self, entity: str, row: Any, columns: Callable[[list], Any] = scalar_columns) -> None:
        """One row of `entity` at the current time, sent with the entity's other rows at the next flush."""
        series = self._series.get(entity)
        if series is None:
            series = self._series[entity] = Series(columns)
        series.times.append(self._t_s)
        series.rows.append(row)

    def _flush_every_period(self) -> None:
        while not self._stop_flushing.wait(self._series_flush_s):
            with self._lock:
                if not self._closed:
                    self._send_series()

    def _send_series(self) -> None:
        """Every held row, one chunk per entity."""
        for entity, series in self._series.items():
            if series.times:
                self._stream.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, duration=np.array(series.times))],
                                          columns=series.columns(series.rows))
                series.times, series.rows = [], []

    def _show(self, entity: str, present: bool) -> None:
        """Record whether `entity` holds data now; clear it when it held data and no longer does."""
        if present:
            self._shown.add(entity)
        elif entity in self._shown:
            self._shown.discard(entity)
            self._stream.log(entity, rr.Clear(recursive=False))

    def _name_series(self, entity: str, n_slots: int) -> None:
        """Legend names "obstacle <m>" for the series of a multi-slot entity (static, re-sent when M grows)."""
        if self._series_slots.get(entity, 0) < n_slots:
            self._series_slots[entity] = n_slots
            names = [f"obstacle {m}" for m in range(n_slots)]
            self._stream.log(entity, rr.SeriesLines(names=names), static=True)
