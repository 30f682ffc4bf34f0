"""The recorder's rerun sink: a short synthetic run written to an `.rrd` file and read back with rerun's RrdReader."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

import rerun as rr  # the recorder's dependency is in the `stack` extra
import pyarrow as pa
from rerun.chunk import RrdReader

from fasm.errors import ConfigError, FasmError
from fasm.recorder.rerun_log import RerunRecorder, link_meshes, point_names
from fasm.robot import JOINT_NAMES, RobotModel
from fasm.status import StepStatus

K = 50  # joint states, commands and controller steps
DT_S = 0.01
Q0_RAD = np.array([0.0, -1.2, 1.2, -1.5, -1.57, 0.0])
LINKS = ("base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")
OBSTACLE_RADIUS_M, R_D_M, D_MIN_M = 0.05, 0.0426, 0.03
MIN_STEP_M = 0.005


@dataclass
class Run:
    """What the synthetic run logged, to compare with what the file holds."""

    path: Path
    t_s: np.ndarray
    q: np.ndarray  # (K, 6)
    u: np.ndarray  # (K, 6)
    H: np.ndarray  # (K, M, P)
    gamma: np.ndarray  # (K, M, P)
    obstacle_t_s: list[float] = field(default_factory=list)
    obstacle_centres: list[np.ndarray] = field(default_factory=list)


@pytest.fixture(autouse=True)
def strict_rerun():
    """rerun logs a warning and drops the data on a bad call; strict mode raises instead, so bad calls fail tests."""
    previous = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(previous)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory, robot: RobotModel) -> Run:
    previous = rr.strict_mode()
    rr.set_strict_mode(True)
    path = tmp_path_factory.mktemp("recorder") / "run.rrd"
    rng = np.random.default_rng(7)
    t = np.arange(K) * DT_S
    ramp = 0.5 * (1.0 - np.cos(np.pi * t / t[-1]))  # 0 -> 1, smooth at both ends
    q = Q0_RAD + 0.3 * ramp[:, None] * np.array([1.0, 0.5, -0.5, 0.3, 0.3, 0.3])
    u = rng.normal(size=(K, 6))
    P = robot.n_points
    H = np.stack([0.4 - 0.005 * np.arange(K)[:, None] + 0.01 * np.arange(P), np.full((K, P), np.inf)], axis=1)
    gamma = rng.uniform(0.5, 5.0, size=(K, 2, P))
    result = Run(path, t, q, u, H, gamma)
    with RerunRecorder(path, robot, application_id="fasm_test", ee_path_min_step_m=MIN_STEP_M) as rec:
        for k in range(K):
            rec.log_joint_state(t[k], q[k], np.gradient(q, DT_S, axis=0)[k])
            rec.log_command(t[k], u[k])
            braking = 30 <= k < 40
            rec.log_diagnostics(
                t[k], H[k], gamma[k], solve_time_ms=0.5 + 0.01 * k, step_time_ms=1.0 + 0.01 * k,
                status=StepStatus.NO_SOLUTION if braking else StepStatus.SOLVED, braking=braking,
                qp_status="PROXQP_MAX_ITER_REACHED" if braking else "PROXQP_SOLVED",
                position_error_m=0.1 / (1 + k), orientation_error_rad=0.05 / (1 + k),
            )
            if k % 2 == 0:  # 25 obstacle estimates; the last 5 without a prediction
                centre = np.array([0.5, -0.2 + 0.004 * k, 0.4])
                predicted = centre + np.outer(np.arange(1, 6) * 0.01, [0.0, 0.4, 0.0]) if k < 40 else None
                rec.log_obstacle(t[k], 0, centre, OBSTACLE_RADIUS_M, predicted, R_D_M, d_min_m=D_MIN_M)
                result.obstacle_t_s.append(t[k])
                result.obstacle_centres.append(centre)
            if k % 5 == 0:
                rec.log_latency(t[k], "fasm/joint_state", 2.0 + k)
                rec.log_body_clearance(t[k], [0.2 - 0.004 * k], ["forearm_link" if k < 25 else "wrist_1_link"])
    rr.set_strict_mode(previous)
    return result


class Readback:
    """The rows of one recording store of an `.rrd`, grouped by entity, read with `rerun.chunk.RrdReader`."""

    def __init__(self, path: Path) -> None:
        reader = RrdReader(path)
        self.recordings = reader.recordings()
        self.blueprints = reader.blueprints()
        self.static: dict[str, list[pa.RecordBatch]] = defaultdict(list)
        self.temporal: dict[str, list[pa.RecordBatch]] = defaultdict(list)
        for chunk in reader.stream().to_chunks():
            target = self.static if chunk.is_static else self.temporal
            target[chunk.entity_path.lstrip("/")].append(chunk.to_record_batch())
        self.blueprint_batches = [c.to_record_batch() for c in reader.stream(store=self.blueprints[0]).to_chunks()]

    def rows(self, entity: str, column: str) -> tuple[np.ndarray, list]:
        """(sim_time [ns], values) of every time-stamped row of `entity` holding `column`, sorted by time."""
        times: list[int] = []
        values: list = []
        for batch in self.temporal.get(entity, []):
            if column in batch.schema.names:
                times += batch.column("sim_time").cast(pa.int64()).to_pylist()
                values += batch.column(column).to_pylist()
        order = np.argsort(times, kind="stable")
        return np.asarray(times, dtype=np.int64)[order], [values[i] for i in order]

    def static_value(self, entity: str, column: str):
        for batch in self.static.get(entity, []):
            if column in batch.schema.names:
                return batch.column(column).to_pylist()[0]
        raise KeyError(f"{entity} has no static {column}")

    def scalars(self, entity: str) -> tuple[np.ndarray, np.ndarray]:
        times, values = self.rows(entity, "Scalars:scalars")
        return times, np.array(values, dtype=float)


@pytest.fixture(scope="module")
def back(run: Run) -> Readback:
    return Readback(run.path)


def ns(t_s) -> np.ndarray:
    return np.round(np.asarray(t_s) * 1e9).astype(np.int64)


def test_the_file_holds_one_recording_and_its_blueprint(back: Readback):
    assert [r.application_id for r in back.recordings] == ["fasm_test"]
    assert [b.application_id for b in back.blueprints] == ["fasm_test"]


def test_every_entity_of_the_scene_and_the_plots_exists(back: Readback):
    entities = set(back.static) | set(back.temporal)
    expected = {f"world/robot/{link}" for link in LINKS} | {
        "world", "world/robot/ee", "world/robot/critical_points", "world/ee_path",
        "world/obstacles/0", "world/obstacles/0/r_safe", "world/obstacles/0/predicted",
        "plots/H/ee", "plots/gamma/ee", "plots/u/shoulder_pan_joint", "plots/timing/solve_ms", "plots/timing/step_ms",
        "plots/errors/position_m", "plots/errors/orientation_rad", "plots/qp/braking", "plots/qp/status",
        "plots/latency/fasm/joint_state",
    }
    expected |= {f"plots/{kind}/{joint}" for kind in ("q", "qd", "u") for joint in JOINT_NAMES}
    expected |= {f"plots/{kind}/{name}" for kind in ("H", "gamma") for name in ("shoulder_link", "wrist_3_link")}
    assert expected <= entities, sorted(expected - entities)


@pytest.mark.parametrize(
    "entity", ["plots/u/shoulder_pan_joint", "plots/q/elbow_joint", "plots/timing/solve_ms", "plots/qp/braking"]
)
def test_a_time_series_has_one_row_per_logged_sample_on_sim_time(back: Readback, run: Run, entity: str):
    times, values = back.scalars(entity)
    assert len(times) == K
    np.testing.assert_array_equal(times, ns(run.t_s))
    assert values.shape == (K, 1)


def test_scalar_values_round_trip(back: Readback, run: Run):
    _, u = back.scalars("plots/u/wrist_2_joint")
    np.testing.assert_array_equal(u[:, 0], run.u[:, 4])
    _, q = back.scalars("plots/q/shoulder_pan_joint")
    np.testing.assert_array_equal(q[:, 0], run.q[:, 0])
    _, braking = back.scalars("plots/qp/braking")
    np.testing.assert_array_equal(braking[:, 0], [1.0 if 30 <= k < 40 else 0.0 for k in range(K)])
    times, body = back.scalars("plots/body_clearance_m/0")
    np.testing.assert_array_equal(times, ns(run.t_s[::5]))
    np.testing.assert_allclose(body[:, 0], 0.2 - 0.004 * np.arange(0, K, 5))
    times, text = back.rows("plots/body_clearance_m/0/link", "TextLog:text")
    assert text == [["closest link forearm_link"], ["closest link wrist_1_link"]] and list(times) == list(ns(run.t_s[[0, 25]]))
    times, latency = back.scalars("plots/latency/fasm/joint_state")
    np.testing.assert_array_equal(times, ns(run.t_s[::5]))
    np.testing.assert_array_equal(latency[:, 0], 2.0 + np.arange(0, K, 5))


def test_H_and_gamma_have_one_series_per_obstacle_slot_and_empty_slots_are_gaps(
    back: Readback, run: Run, robot: RobotModel
):
    for p, name in enumerate(point_names(robot)):
        times, H = back.scalars(f"plots/H/{name}")
        np.testing.assert_array_equal(times, ns(run.t_s))
        assert H.shape == (K, 2)
        np.testing.assert_array_equal(H[:, 0], run.H[:, 0, p])
        assert np.all(np.isnan(H[:, 1]))  # +inf (empty slot) is logged as NaN
        _, gamma = back.scalars(f"plots/gamma/{name}")
        np.testing.assert_array_equal(gamma, run.gamma[:, :, p])
        assert back.static_value(f"plots/H/{name}", "SeriesLines:names") == ["obstacle 0", "obstacle 1"]


def test_point_names_are_ee_then_the_critical_frames(robot: RobotModel, back: Readback):
    names = point_names(robot)
    assert names == ("ee", *(p.frame for p in robot.critical_points))
    assert {e.removeprefix("plots/H/") for e in back.temporal if e.startswith("plots/H/")} == set(names)


def test_link_meshes_are_the_seven_collision_stls_at_the_link_origins():
    meshes = link_meshes()
    assert tuple(m.link for m in meshes) == LINKS
    for mesh in meshes:
        assert mesh.mesh_path.suffix == ".stl" and mesh.mesh_path.parent.name == "collision"
        assert mesh.xyz_link_mesh_m == (0.0, 0.0, 0.0) and mesh.rpy_link_mesh_rad == (0.0, 0.0, 0.0)
        assert mesh.scale == (1.0, 1.0, 1.0)


def test_link_meshes_are_static_assets_with_the_stl_bytes(back: Readback):
    for mesh in link_meshes():
        entity = f"world/robot/{mesh.link}"
        assert bytes(back.static_value(entity, "Asset3D:blob")[0]) == mesh.mesh_path.read_bytes()
        assert back.static_value(entity, "Asset3D:media_type") == ["model/stl"]
        assert not back.rows(entity, "Asset3D:blob")[0].size  # never re-sent per sample


def test_link_transforms_are_the_pinocchio_frame_placements(back: Readback, run: Run, robot: RobotModel):
    import pinocchio as pin

    data = robot.model.createData()
    np.testing.assert_array_equal(back.static_value("world/robot/base_link", "Transform3D:translation"), [[0, 0, 0]])
    np.testing.assert_array_equal(back.static_value("world/robot/base_link", "Transform3D:quaternion"), [[0, 0, 0, 1]])
    for link in LINKS[1:]:
        times, translations = back.rows(f"world/robot/{link}", "Transform3D:translation")
        _, quaternions = back.rows(f"world/robot/{link}", "Transform3D:quaternion")
        np.testing.assert_array_equal(times, ns(run.t_s))
        for k in (0, 17, K - 1):
            pin.framesForwardKinematics(robot.model, data, run.q[k])
            oMf = data.oMf[robot.model.getFrameId(link)]
            np.testing.assert_allclose(translations[k][0], oMf.translation, atol=1e-6)
            quat_xyzw = pin.Quaternion(oMf.rotation).coeffs()  # pinocchio's order is rerun's: x, y, z, w
            assert abs(float(np.dot(quaternions[k][0], quat_xyzw))) == pytest.approx(1.0, abs=1e-6)


def test_barrier_points_are_the_robot_model_positions(back: Readback, run: Run, robot: RobotModel):
    times, ee = back.rows("world/robot/ee", "Points3D:positions")
    _, critical = back.rows("world/robot/critical_points", "Points3D:positions")
    np.testing.assert_array_equal(times, ns(run.t_s))
    for k in (0, K // 2, K - 1):
        points = robot.point_positions(run.q[k])
        np.testing.assert_allclose(ee[k], points[:1], atol=1e-6)
        np.testing.assert_allclose(critical[k], points[1:], atol=1e-6)
    assert back.static_value("world/robot/critical_points", "Points3D:labels") == list(point_names(robot)[1:])


def test_ee_path_grows_by_points_at_least_one_step_apart(back: Readback, run: Run, robot: RobotModel):
    times, strips = back.rows("world/ee_path", "LineStrips3D:strips")
    ee_W = np.array([robot.point_positions(q)[0] for q in run.q])
    assert 10 < len(times) <= K
    assert [len(s[0]) for s in strips] == list(range(1, len(times) + 1))  # one row per appended point
    kept = [ee_W[0]]  # the rule: keep a position once it lies a step away from the last one kept
    for p in ee_W[1:]:
        if np.linalg.norm(p - kept[-1]) >= MIN_STEP_M:
            kept.append(p)
    np.testing.assert_allclose(np.array(strips[-1][0]), kept, atol=1e-6)
    np.testing.assert_array_equal(times[0], 0)


def test_obstacle_sphere_shell_and_prediction(back: Readback, run: Run):
    times, centres = back.rows("world/obstacles/0", "Ellipsoids3D:centers")
    _, half_sizes = back.rows("world/obstacles/0", "Ellipsoids3D:half_sizes")
    np.testing.assert_array_equal(times, ns(run.obstacle_t_s))
    np.testing.assert_allclose(np.array(centres)[:, 0], run.obstacle_centres, atol=1e-6)
    np.testing.assert_allclose(half_sizes, np.full((25, 1, 3), OBSTACLE_RADIUS_M), atol=1e-7)
    _, shell = back.rows("world/obstacles/0/r_safe", "Ellipsoids3D:half_sizes")
    np.testing.assert_allclose(shell, np.full((25, 1, 3), D_MIN_M + OBSTACLE_RADIUS_M + R_D_M), atol=1e-7)
    predicted_t, _ = back.rows("world/obstacles/0/predicted", "LineStrips3D:strips")
    cleared_t, _ = back.rows("world/obstacles/0/predicted", "Clear:is_recursive")
    np.testing.assert_array_equal(predicted_t, ns(run.obstacle_t_s[:20]))
    np.testing.assert_array_equal(cleared_t, ns(run.obstacle_t_s[20:21]))  # cleared once, when it stops coming


def test_qp_status_is_a_text_line_per_change(back: Readback, run: Run):
    times, texts = back.rows("plots/qp/status", "TextLog:text")
    _, levels = back.rows("plots/qp/status", "TextLog:level")
    np.testing.assert_array_equal(times, ns(run.t_s[[0, 30, 40]]))
    solved = f"QP SOLVED (PROXQP_SOLVED): {StepStatus.SOLVED.message}"
    failed = f"QP NO_SOLUTION (PROXQP_MAX_ITER_REACHED): {StepStatus.NO_SOLUTION.message}"
    assert texts == [[solved], [failed], [solved]]
    assert levels == [["INFO"], ["WARN"], ["INFO"]]


def test_blueprint_opens_on_the_scene_and_the_time_series(back: Readback):
    views = {}
    for batch in back.blueprint_batches:
        if "ViewBlueprint:space_origin" in batch.schema.names:
            for kind, name, origin in zip(
                batch.column("ViewBlueprint:class_identifier").to_pylist(),
                batch.column("ViewBlueprint:display_name").to_pylist(),
                batch.column("ViewBlueprint:space_origin").to_pylist(),
            ):
                views[origin[0]] = (kind[0], name[0])
    assert views["world"][0] == "3D"
    for origin in ("plots/H", "plots/gamma", "plots/u", "plots/errors", "plots"):
        assert views[origin][0] == "TimeSeries", origin
    timelines = [
        batch.column("TimePanelBlueprint:timeline").to_pylist()
        for batch in back.blueprint_batches
        if "TimePanelBlueprint:timeline" in batch.schema.names
    ]
    assert timelines == [[["sim_time"]]]


def test_bad_shapes_and_a_closed_recorder_raise(tmp_path: Path, robot: RobotModel):
    rec = RerunRecorder(tmp_path / "bad.rrd", robot)
    message = r"H_m \(2, 3\) and gamma \(2, 3\) must both be \(M obstacle slots, 7 points: ee, shoulder_link, "
    with pytest.raises(ConfigError, match=message):
        rec.log_diagnostics(0.0, np.zeros((2, 3)), np.zeros((2, 3)), 1.0, 1.0, "PROXQP_SOLVED", False)
    with pytest.raises(ConfigError, match=r"q_rad must be a finite array of shape \(6,\), got shape \(5,\)"):
        rec.log_joint_state(0.0, np.zeros(5), np.zeros(6))
    with pytest.raises(ConfigError, match=r"t_s=nan must be a finite time \[s\]"):
        rec.log_command(float("nan"), np.zeros(6))
    with pytest.raises(ConfigError, match=r"entity path parts \['plots', 'latency', 'fasm', ''\] must all be"):
        rec.log_latency(0.0, "fasm/", 1.0)
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(FasmError, match="is closed: create a new RerunRecorder"):
        rec.log_command(0.0, np.zeros(6))
    assert Readback(tmp_path / "bad.rrd").recordings


def test_measurements_are_logged_on_the_stack_clock_and_phantoms_as_such(robot: RobotModel):
    """A sensor's timestamp minus its cell's clock offset, relative to the run's first state; a phantom sensor's
    measurements as phantom obstacles."""
    from fasm.messages import JointState, ObstacleMeasurement
    from fasm.recorder.node import _Writer
    from fasm.recorder.stream_metrics import StreamLog
    from fasm.scenario import read_toml, scenario_from_dict

    data, _ = read_toml("exp1-large-fast")
    data["perception"] = [{"sensor_id": "phantom", "clock_offset_s": 2.0}]
    scenario = scenario_from_dict(data, "offset.toml")
    calls = []

    class Rec:
        def log_joint_state(self, *args) -> None:
            pass

        def log_measurement(self, *args, **kwargs) -> None:
            calls.append((args, kwargs))

    writer = _Writer(scenario, robot, Rec(), StreamLog())
    writer.handle(JointState(1, 1000.0, np.zeros(6), np.zeros(6)))
    writer.handle(ObstacleMeasurement(1, 1002.5, 0, 0.2, np.array([0.6, 0.0, 0.2]), "phantom", "W"))
    writer.handle(ObstacleMeasurement(2, 1000.25, 0, 0.2, np.array([0.6, 0.0, 0.2]), "sim", "W"))
    writer.handle(ObstacleMeasurement(3, 1000.3, 0, 0.2, np.array([0.6, 0.0, 0.2]), "sim", "cam0"))  # not in W
    assert [(a[0], a[1], k["phantom"]) for a, k in calls] == [(pytest.approx(0.5), "phantom", True),
                                                            (pytest.approx(0.25), "sim", False)]


def test_sequence_gaps_count_the_messages_lost_on_the_way():
    from fasm.recorder.node import SequenceGaps

    gaps = SequenceGaps()
    assert [gaps.seen("joint state", s) for s in (1, 2, 5, 6, 9)] == [0, 0, 2, 0, 2]
    assert gaps.seen("truth", 7) == 0  # each stream its own sequence
    assert gaps.seen("joint state", 1) == 0  # a restarted sender starts over: no gap
    assert gaps.seen("joint state", 3) == 1


def test_the_provenance_is_a_static_property_of_the_recording(tmp_path: Path, robot: RobotModel):
    from fasm.provenance import provenance

    block = provenance("some configuration")
    with RerunRecorder(tmp_path / "prov.rrd", robot) as rec:
        rec.log_provenance({**block, "config_sha256": None})
        rec.log_provenance(block)  # static: the last one stands
    back = Readback(tmp_path / "prov.rrd")
    assert "__properties/provenance" not in back.temporal
    batches = back.static["__properties/provenance"]
    assert [v for b in batches for v in b.column("config_sha256").to_pylist()] == [["none"], [block["config_sha256"]]]
    for key in ("fasm_version", "git_commit", "machine"):
        assert back.static_value("__properties/provenance", key) == [block[key]]
    with pytest.raises(FasmError, match="is closed"):
        rec.log_provenance(block)
