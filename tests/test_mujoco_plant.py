"""The MuJoCo plant (services/sim/mujoco_plant.py): model import, agreement with pinocchio, speedj tracking, the
watchdog, determinism and robot-obstacle distances."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("mujoco")

from fasm.errors import ConfigError  # noqa: E402
from fasm.robot import JOINT_NAMES, RobotModel, example_robot_data_dir  # noqa: E402
from fasm.scenario import PlantSettings  # noqa: E402
from fasm.sim.mujoco_plant import (  # noqa: E402
    DEFAULT_BRAKE_DECEL_RAD_S2,
    VELOCITY_LIMIT_RAD_S,
    MujocoPlant,
    ur5_mjcf_xml,
    ur5_model,
)

DT = 0.002
ACCEL = 4.0
# URDF link -> its collision mesh (the mesh frame is the link frame: the URDF gives no collision origin)
LINK_MESHES = {
    "base_link": "base",
    "shoulder_link": "shoulder",
    "upper_arm_link": "upperarm",
    "forearm_link": "forearm",
    "wrist_1_link": "wrist1",
    "wrist_2_link": "wrist2",
    "wrist_3_link": "wrist3",
}


def run(plant: MujocoPlant, steps: int, u: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Advance `steps` steps, commanding `u` (stamped with the plant time) before each one if given; return the
    (steps + 1, 6) joint angles and velocities, the initial ones first."""
    qs, qds = [plant.q], [plant.qd]
    for _ in range(steps):
        if u is not None:
            plant.command(plant.t_s, u)
        plant.step()
        qs.append(plant.q)
        qds.append(plant.qd)
    return np.array(qs), np.array(qds)


# --- the model ---------------------------------------------------------------------------------------------------
def test_model_keeps_the_urdf_joints_fixed_links_and_adds_inert_obstacles():
    model = ur5_model((0.05, 0.1))
    assert tuple(model.joint(j).name for j in range(model.njnt)) == JOINT_NAMES
    assert model.nq == model.nv == 6 and model.nmocap == 2
    for name in ("base_link", "ee_link", "tool0", "obstacle_0", "obstacle_1"):
        assert model.body(name).id > 0  # fixed links survive as bodies
    np.testing.assert_array_equal(model.opt.gravity, 0.0)
    for i, radius in enumerate((0.05, 0.1)):
        geom = model.geom(f"obstacle_{i}")
        assert geom.size[0] == radius and geom.contype[0] == 0 and geom.conaffinity[0] == 0
    assert ur5_model((0.05, 0.1)) is model  # cached per radii
    assert ur5_model((0.05,)) is not model
    assert "obstacle_1" in ur5_mjcf_xml((0.05, 0.1))


def test_world_frame_links_and_end_effector_agree_with_pinocchio(robot: RobotModel, rng):
    import pinocchio as pin

    plant = MujocoPlant(np.zeros(6), [])
    data = robot.model.createData()
    for _ in range(30):
        q = rng.uniform(-np.pi, np.pi, size=6)
        plant.reset(q)
        np.testing.assert_allclose(plant.ee_pos_W, robot.kinematics(q).ee_pos_W, atol=1e-6)
        pin.framesForwardKinematics(robot.model, data, q)
        for link in (*LINK_MESHES, "ee_link", "tool0"):
            placement = data.oMf[robot.model.getFrameId(link)]
            body = plant.data.body(link)
            np.testing.assert_allclose(body.xpos, placement.translation, atol=1e-6)
            np.testing.assert_allclose(body.xmat.reshape(3, 3), placement.rotation, atol=1e-6)


# --- speedj tracking -----------------------------------------------------------------------------------------
def test_velocity_ramps_at_the_acceleration_limit_and_reaches_the_command():
    q0 = np.linspace(-1.0, 1.0, 6)
    plant = MujocoPlant(q0, [], settings=PlantSettings(substep_s=DT, accel_limit_rad_s2=ACCEL))
    u = np.array([0.6, -0.3, 0.0, 0.15, 0.0, 0.0])
    qs, qds = run(plant, 100, u)
    ramp_steps = round(0.6 / ACCEL / DT)  # 75 steps = 0.15 s on the leading axis
    k = np.arange(ramp_steps + 1)[:, None]
    np.testing.assert_allclose(qds[: ramp_steps + 1], k * ACCEL * DT * u / 0.6, atol=1e-12)  # a straight line
    np.testing.assert_allclose(qds[ramp_steps:], np.tile(u, (100 - ramp_steps + 1, 1)), atol=1e-12)
    t_ramp = ramp_steps * DT
    q_end = q0 + u * (0.5 * t_ramp + (100 - ramp_steps) * DT)  # the ramp's area, then cruising
    np.testing.assert_allclose(qs[-1], q_end, atol=1e-12)
    assert plant.t_s == pytest.approx(100 * DT)
    assert not plant.braking


def test_commands_are_clamped_to_the_velocity_limit():
    plant = MujocoPlant(np.zeros(6), [], settings=PlantSettings(substep_s=DT, accel_limit_rad_s2=40.0))
    _, qds = run(plant, 100, np.array([10.0, -10.0, 1.0, 0.0, 0.0, 0.0]))
    np.testing.assert_allclose(qds[-1], [VELOCITY_LIMIT_RAD_S, -VELOCITY_LIMIT_RAD_S, 1.0, 0.0, 0.0, 0.0])


def test_bad_commands_are_refused_with_the_value():
    plant = MujocoPlant(np.zeros(6), [0.05])
    with pytest.raises(ConfigError, match="u_rad_s"):
        plant.command(0.0, np.zeros(5))
    with pytest.raises(ConfigError, match="nan"):
        plant.command(0.0, np.array([0.0, np.nan, 0, 0, 0, 0]))
    with pytest.raises(ConfigError, match="centres_W"):
        plant.set_obstacles(np.zeros((2, 3)))
    with pytest.raises(ConfigError, match="brake_decel_rad_s2"):
        MujocoPlant(np.zeros(6), [], brake_decel_rad_s2=0.0)


# --- the watchdog ------------------------------------------------------------------------------------------------
def test_watchdog_holds_the_arm_before_the_first_command():
    plant = MujocoPlant(np.full(6, 0.3), [])
    assert plant.braking
    qs, qds = run(plant, 20)
    np.testing.assert_array_equal(qs, 0.3)
    np.testing.assert_array_equal(qds, 0.0)


def test_watchdog_brakes_to_rest_after_commands_stop():
    timeout = 0.1
    plant = MujocoPlant(np.zeros(6), [], command_timeout_s=timeout)
    u = np.array([0.6, -0.6, 0.3, 0.0, 0.2, -0.1])
    run(plant, 200, u)  # 0.4 s: at the command
    t_last = plant.t_s - DT  # the last command was stamped at the start of the last step
    np.testing.assert_allclose(plant.qd, u)
    # no more commands: the command is held until the timeout, then the watchdog brakes at brake_decel on the
    # leading axis (10 rad/s^2: 0.6 rad/s -> 0 in 60 ms, well within 100 ms of the detection)
    t_brake, t_rest = None, None
    while t_rest is None and plant.t_s < 2.0:
        qd_before, t_before = plant.qd, plant.t_s
        plant.step()
        if not plant.braking:
            np.testing.assert_allclose(plant.qd, u)
            continue
        t_brake = t_before if t_brake is None else t_brake
        change = np.abs(plant.qd - qd_before)
        assert np.max(change) <= DEFAULT_BRAKE_DECEL_RAD_S2 * DT * (1 + 1e-12)
        assert np.all(plant.qd * u >= 0)  # slows down, never reverses
        if np.all(plant.qd == 0.0):
            t_rest = plant.t_s
    assert t_rest is not None
    assert t_brake == pytest.approx(t_last + timeout, abs=1.5 * DT)  # detected within one step of the timeout
    stop_s = 0.6 / DEFAULT_BRAKE_DECEL_RAD_S2
    assert stop_s <= 0.1
    assert t_rest <= t_last + timeout + stop_s + 2 * DT
    q_rest = plant.q
    run(plant, 10)
    np.testing.assert_array_equal(plant.q, q_rest)
    # a stale command (stamped before the timeout window) does not release the arm; a fresh one does
    assert plant.command(plant.t_s - timeout - 2 * DT, u)  # newer than the last one, but already stale
    plant.step()
    assert plant.braking and np.all(plant.qd == 0.0)
    assert plant.command(plant.t_s, u)
    assert not plant.command(plant.t_s - DT, -u)  # out of order: ignored
    plant.step()
    assert not plant.braking
    np.testing.assert_allclose(plant.qd, ACCEL * DT * u / 0.6)


def test_two_plants_given_the_same_commands_agree_exactly(rng):
    q0 = rng.uniform(-1.0, 1.0, size=6)
    plants = [MujocoPlant(q0, [0.05]), MujocoPlant(q0, [0.05])]
    commands = rng.uniform(-1.0, 1.0, size=(400, 6))
    for k, u in enumerate(commands):
        for plant in plants:
            if k % 4 == 0 and not 150 <= k < 300:  # a command every 8 ms, and a gap that trips the watchdog
                plant.command(plant.t_s, u)
            plant.step()
    np.testing.assert_array_equal(plants[0].q, plants[1].q)
    np.testing.assert_array_equal(plants[0].qd, plants[1].qd)
    assert plants[0].t_s == plants[1].t_s and not np.array_equal(plants[0].q, q0)


# --- distances ---------------------------------------------------------------------------------------------------
def _stl_triangles(path) -> np.ndarray:
    """(n, 3, 3) triangle vertices [m] of a binary STL file."""
    raw = path.read_bytes()
    n = int(np.frombuffer(raw, dtype="<u4", count=1, offset=80)[0])
    record = np.dtype([("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    return np.frombuffer(raw, dtype=record, count=n, offset=84)["v"].astype(float)


def _surface_samples(triangles: np.ndarray, spacing_m: float = 0.01) -> np.ndarray:
    """Points on the triangles, no two neighbours further apart than spacing_m."""
    edges = np.linalg.norm(triangles - np.roll(triangles, 1, axis=1), axis=2).max(axis=1)
    divisions = np.maximum(1, np.ceil(edges / spacing_m)).astype(int)
    points = []
    for n in np.unique(divisions):
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        w = np.stack([i[keep], j[keep], n - i[keep] - j[keep]], axis=1) / n  # barycentric weights
        points.append(np.einsum("kw,twd->tkd", w, triangles[divisions == n]).reshape(-1, 3))
    return np.vstack(points)


@pytest.fixture(scope="module")
def link_surface_points() -> dict[str, np.ndarray]:
    mesh_dir = example_robot_data_dir() / "ur_description" / "meshes" / "ur5" / "collision"
    return {link: _surface_samples(_stl_triangles(mesh_dir / f"{mesh}.stl")) for link, mesh in LINK_MESHES.items()}


def _mesh_distance(
    robot: RobotModel, q: np.ndarray, surface: dict[str, np.ndarray], centre: np.ndarray, r: float
) -> float:
    """Distance [m] from a sphere to the sampled link surfaces, placed by pinocchio (>= the true distance)."""
    import pinocchio as pin

    data = robot.model.createData()
    pin.framesForwardKinematics(robot.model, data, q)
    best = np.inf
    for link, points in surface.items():
        placement = data.oMf[robot.model.getFrameId(link)]
        points_W = points @ placement.rotation.T + placement.translation
        best = min(best, float(np.min(np.linalg.norm(points_W - centre, axis=1))))
    return best - r


def test_distance_to_a_far_sphere_is_its_distance_to_the_nearest_link(robot, start_q, link_surface_points):
    radius = 0.05
    kin = robot.kinematics(start_q)
    wrist_3 = robot.point_positions(start_q)[-1]  # the last critical point is wrist_3_link's origin
    axis = (kin.ee_pos_W - wrist_3) / np.linalg.norm(kin.ee_pos_W - wrist_3)  # the tool axis
    centres = np.array([kin.ee_pos_W + 0.25 * axis, kin.ee_pos_W + 0.5 * axis])
    plant = MujocoPlant(start_q, [radius, radius])
    plant.set_obstacles(centres)
    d = plant.min_distances()
    assert d.shape == (2,)
    expected = [_mesh_distance(robot, start_q, link_surface_points, c, radius) for c in centres]
    np.testing.assert_allclose(d, expected, atol=0.003)  # the sampled surface is within 0.3 mm of the true one
    assert 0.1 < d[0] < d[1] < plant.distmax_m
    # the link surface is no further away than any critical point (all inside the links) nor the end-effector
    # origin (ee_link lies 0.5 mm beyond the wrist_3 flange mesh, hence the 1 mm)
    centre_distances = np.linalg.norm(kin.points_W - centres[0], axis=1) - radius
    assert d[0] <= centre_distances[1:].min() + 1e-6
    assert d[0] <= centre_distances[0] + 0.001


def test_distances_never_exceed_the_sampled_surface_distance(robot, rng, link_surface_points):
    """MuJoCo measures to each link's convex hull, which contains the mesh: never further than the mesh."""
    radius = 0.04
    plant = MujocoPlant(np.zeros(6), [radius] * 4)
    for _ in range(3):
        q = rng.uniform(-np.pi, np.pi, size=6)
        plant.reset(q)
        centres = robot.point_positions(q)[rng.choice(7, 4)] + rng.normal(scale=0.3, size=(4, 3))
        plant.set_obstacles(centres)
        for d, centre in zip(plant.min_distances(), centres):
            expected = _mesh_distance(robot, q, link_surface_points, centre, radius)
            if expected < plant.distmax_m:
                assert d <= expected + 1e-6


def test_a_sphere_over_the_end_effector_gives_a_negative_distance(robot, start_q):
    plant = MujocoPlant(start_q, [0.05])
    plant.set_obstacles(robot.kinematics(start_q).ee_pos_W[None, :])
    d = plant.min_distances()
    assert d.shape == (1,) and d[0] < -0.02
    plant.set_obstacles(np.array([[0.0, 0.0, 50.0]]))
    assert plant.min_distances()[0] == pytest.approx(plant.distmax_m)  # far beyond distmax: capped
