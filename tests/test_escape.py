"""The escapability oracle: an escape is shown only by a clean replay through the sweep's plant and judge (the body's
collision meshes, or the paper's barrier points)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest


from fasm.cli import main
from fasm.errors import ConfigError
from fasm.robot import ur5
from fasm.scenario import ObstacleSettings, PlantSettings, Scenario, load_scenario
from fasm.evaluation.escape import (ESCAPE_SHOWN, NOT_ESCAPABLE, UNDECIDED, EscapeSettings, Playback, PlantModel, _rollout,
                                    collided_runs, find_escape, judged_by_simulate, replay)
from fasm.evaluation.escape_body import capsule_end_points, obstacle_spheres, segment_point_distance
from fasm.evaluation.experiment import simulate
from fasm.scenario import initial_configuration
from fasm.evaluation.escapability import fixed_link_reason, inescapable_reason, point_speed_bounds
from fasm.obstacle import segment_distance

DURATION_S = 2.0
UR_PLANT = PlantSettings(substep_s=0.002, delay_s=0.05, lag_s=0.03, accel_limit_rad_s2=4.0)


def _scenario(obstacle_from_point, point: int, plant: PlantSettings = UR_PLANT) -> Scenario:
    """exp1-large-fast cut to 2 s with one obstacle placed relative to barrier point `point` at the start."""
    base = load_scenario("exp1-large-fast")
    base = base.replace(task=base.task.cut(DURATION_S), obstacles=(), plant=plant)
    robot = ur5()
    p0 = robot.point_positions(initial_configuration(base, robot))[point]
    return base.replace(obstacles=(obstacle_from_point(p0),))


def _approaching_end_effector(p0: np.ndarray) -> ObstacleSettings:
    """A 5 cm sphere 12 cm below the end effector (the wrist is above it), rising at 0.1 m/s: it reaches a resting
    arm after 0.7 s."""
    direction = np.array([0.0, 0.0, -1.0])
    return ObstacleSettings(radius_m=0.05, position_m=tuple(p0 + 0.12 * direction), velocity_m_s=tuple(-0.1 * direction))


def _crossing_forearm(robot) -> Scenario:
    """exp1-large-fast cut to 2 s with a 3 cm sphere crossing the forearm's capsule axis a quarter of the way from
    the wrist at 0.1 m/s, square to it and level: it passes 9 cm or more from every barrier point, through the link."""
    base = load_scenario("exp1-large-fast")
    base = base.replace(task=base.task.cut(DURATION_S), obstacles=(), plant=UR_PLANT)
    kin = robot.kinematics(initial_configuration(base, robot))
    a, b = kin.segments_W[[c.link for c in robot.capsules].index("forearm_link")]
    across = np.cross([0.0, 0.0, 1.0], b - a)
    across /= np.linalg.norm(across)
    start = a + 0.25 * (b - a) + 0.165 * across
    return base.replace(obstacles=(ObstacleSettings(radius_m=0.03, position_m=tuple(start), velocity_m_s=tuple(-0.1 * across)),))


def _swallowing_shoulder(p0: np.ndarray) -> ObstacleSettings:
    """A 25 cm sphere closing on the shoulder point (on the base's axis: no joint moves it) from 5 cm off."""
    direction = np.array([1.0, 0.0, 0.0])
    return ObstacleSettings(radius_m=0.25, position_m=tuple(p0 + 0.30 * direction), velocity_m_s=tuple(-0.15 * direction))


def test_plant_model_is_the_plant_it_models():
    # The NLP's linear map over one control period equals JointVelocityPlant's substeps (no clipping), for the ideal and
    # the UR-like plant, including the rest through the delay.
    from fasm.plant import JointVelocityPlant

    rng = np.random.default_rng(3)
    for plant in (PlantSettings(substep_s=0.002, delay_s=0.0135), UR_PLANT):
        model = PlantModel.of(plant, 0.04)
        q0 = rng.uniform(-1, 1, 6)
        u = np.cumsum(rng.uniform(-0.02, 0.02, (30, 6)), axis=0)  # small steps: the acceleration cap stays idle
        q_model, _ = _rollout(model, q0, u)
        sim = JointVelocityPlant(plant, q0)
        q_plant = []
        for k in range(len(u) + 2):
            sim.command(0.04 * k, u[min(k, len(u) - 1)])
            for _ in range(20):
                sim.substep()
                if sim._n_substeps == model.n_delay + model.n_sub * len(q_plant):
                    q_plant.append(sim.q.copy())
        assert model.n_delay == (7 if plant.delay_s == 0.0135 else 25)
        np.testing.assert_allclose(np.array(q_plant[: len(q_model)]), q_model, atol=1e-12)


def test_slow_obstacle_at_the_end_effector_has_a_verified_escape_for_the_points(robot):
    scenario = _scenario(_approaching_end_effector, 0)
    n_steps = int(round(DURATION_S / 0.04))
    assert replay(scenario, np.zeros((n_steps, 6)), robot, "points").collided  # staying at rest is hit
    result = find_escape(scenario, robot, EscapeSettings(guesses=("rest",), robot_model="points"))
    assert result.verdict == ESCAPE_SHOWN and result.verified and result.found and result.robot_model == "points"
    assert result.min_clearance_m > 0.005  # the margin the search aims for, with room to spare
    assert np.abs(result.commands_rad_s).max() <= scenario.cell.controller.u_max_rad_s
    # The sweep's own judge agrees on the commands, and so does the replay's clearance with simulate's fine distance.
    assert judged_by_simulate(scenario, result.commands_rad_s, robot, "points") == (False, False)
    trace = simulate(scenario, robot, controller_factory=lambda cfg, rob: Playback(result.commands_rad_s, cfg, rob.n_points),
                     measure_body=False)
    assert trace.min_h_fine_m + scenario.cell.controller.d_min_m == pytest.approx(result.min_clearance_m, abs=1e-9)
    json.dumps(result.to_json())  # the record is plain JSON


def test_an_arm_hit_between_its_points_escapes_on_the_body(robot):
    # The points stay clear of the crossing sphere while the forearm does not; the body's oracle moves it away.
    scenario = _crossing_forearm(robot)
    rest = np.zeros((int(round(DURATION_S / 0.04)), 6))
    assert replay(scenario, rest, robot, "points").min_clearance_m > 0.05
    held = replay(scenario, rest, robot)
    assert held.collided and held.worst_part == "forearm_link" and held.min_clearance_m < -0.05
    assert fixed_link_reason(scenario, initial_configuration(scenario, robot)) is None
    result = find_escape(scenario, robot, EscapeSettings(guesses=("rest",)))
    assert result.verdict == ESCAPE_SHOWN and result.verified and result.robot_model == "body"
    assert result.min_clearance_m > 0.005 and np.abs(result.commands_rad_s).max() <= scenario.cell.controller.u_max_rad_s
    # simulate's judge on the meshes agrees with the replay to the distance and the link, and the points stay clear.
    trace = simulate(scenario, robot, controller_factory=lambda cfg, rob: Playback(result.commands_rad_s, cfg, rob.n_points))
    assert not trace.collided and not trace.collided_points and not trace.joint_limits_violated
    assert trace.min_body_clearance_m == pytest.approx(result.min_clearance_m, abs=1e-9)
    assert trace.closest_link == result.worst_part


def test_swallowing_sphere_is_not_escapable_on_the_base_and_undecided_for_the_points(robot):
    scenario = _scenario(_swallowing_shoulder, 1)
    q0 = initial_configuration(scenario, robot)
    assert inescapable_reason(scenario, robot.point_positions(q0), point_speed_bounds(robot, 0.6)) is not None
    body = find_escape(scenario, robot)  # the base is inside the sphere by the end: no search
    assert body.verdict == NOT_ESCAPABLE and body.attempts == 0 and body.commands_rad_s is None
    assert "the fixed base_link" in body.reason and body.reason in body.line()
    # Wherever the arm is, the base is hit the same: the proof does not depend on q.
    assert fixed_link_reason(scenario, q0 + 0.5) == body.reason
    points = find_escape(scenario, robot, EscapeSettings(guesses=("rest", "repulse"), max_iter=200, robot_model="points"))
    assert points.verdict == UNDECIDED and not points.verified
    assert points.min_clearance_m < 0.0 and points.worst_part == "point 1"


def test_the_search_measures_capsules_and_covers_capsule_obstacles(robot):
    import casadi as ca

    # The rows' distance is the segment distance, and the capsule ends' model places them where the robot does.
    rng = np.random.default_rng(5)
    a, b, c = rng.normal(size=(3, 3, 40))
    b[:, :5] = a[:, :5]  # a few zero-length segments: points
    length2 = np.sum((b - a) ** 2, axis=0)
    inv = np.where(length2 > 1e-12, 1.0 / np.maximum(length2, 1e-12), 0.0)
    got = np.asarray(segment_point_distance(ca.DM(a), ca.DM(b), ca.DM(c), inv)).ravel()
    np.testing.assert_allclose(got, segment_distance(c.T, a.T, b.T), atol=1e-6)
    q = rng.uniform(-1, 1, 6)
    ends = ur5(capsule_end_points(robot.capsules)).point_positions(q)[1:]
    np.testing.assert_allclose(ends.reshape(-1, 2, 3), robot.kinematics(q).segments_W, atol=1e-12)
    # A capsule obstacle's spheres hold it and reach at most the excess beyond it.
    capsule = ObstacleSettings(radius_m=0.05, shape="capsule", half_axis_m=(0.1, 0.0, 0.12), position_m=(0.3, 0.1, 0.2))
    offsets, radius = obstacle_spheres(capsule, 0.0005)
    assert radius == pytest.approx(0.0505)
    centre, axis = np.array(capsule.position_m), np.array(capsule.half_axis_m)
    x = centre + rng.uniform(-1.2, 1.2, (20000, 1)) * axis + rng.uniform(-0.06, 0.06, (20000, 3))
    inside = segment_distance(x, centre - axis, centre + axis) <= 0.05
    covered = np.min(np.linalg.norm(x[:, None] - (centre + offsets)[None], axis=-1), axis=1) <= radius
    assert inside.sum() > 1000 and np.all(covered[inside])
    sphere = ObstacleSettings(radius_m=0.05, position_m=(0.3, 0.1, 0.2))
    assert obstacle_spheres(sphere, 0.0005)[1] == 0.05 and obstacle_spheres(sphere, 0.0005)[0].shape == (1, 3)


def test_replay_rejects_commands_that_collide_or_break_the_limits(robot):
    scenario = _scenario(_approaching_end_effector, 0, PlantSettings(substep_s=0.002))
    n_steps = int(round(DURATION_S / 0.04))
    rest = replay(scenario, np.zeros((n_steps, 6)), robot, "points")
    assert rest.collided and not rest.escapes and rest.worst_part == "point 0" and rest.min_clearance_m < 0
    assert judged_by_simulate(scenario, np.zeros((n_steps, 6)), robot, "points")[0]  # simulate calls it a collision too
    body = replay(scenario, np.zeros((n_steps, 6)), robot)  # and so do both judges of the body (wrist_2 deepest at the end)
    assert body.collided and body.worst_part == "wrist_2_link" and judged_by_simulate(scenario, np.zeros((n_steps, 6)), robot)[0]
    too_fast = replay(scenario, np.full((n_steps, 6), 0.61), robot)
    assert not too_fast.admissible and not too_fast.escapes
    # Driving wrist_3 (box [-2, 0]) up at full speed leaves the joint box.
    up = np.zeros((n_steps, 6))
    up[:, 5] = 0.6
    assert not replay(scenario, up, robot).joint_box_kept
    with pytest.raises(ConfigError, match="expected \\(50, 6\\)"):
        replay(scenario, np.zeros((3, 6)), robot)


def test_cli_escape_prints_a_line_a_run_and_writes_json(tmp_path, capsys):
    out = tmp_path / "escape.json"
    sweep = tmp_path / "tiny.toml"
    sweep.write_text('name = "tiny"\nbase = "exp1-large-fast"\nduration_s = 2.0\nruns = 2\nseed = 7\n'
                     '[obstacles]\ncount = 1\nspeed_m_s = [0.05, 0.1]\nradius_m = [0.03, 0.05]\napproach_time_s = [1.0, 1.5]\n'
                     '[plant]\nkinds = ["ideal"]\n[[controllers]]\nkind = "fasm"\n')
    assert main(["escape", str(sweep), "0", "--out", str(out), "--guesses", "rest"]) == 0  # the old --out FILE
    printed = capsys.readouterr()
    assert "fasm: --out FILE.json is deprecated, use --out DIR (the file is DIR/escape.json)" in printed.err
    lines = [line for line in printed.out.splitlines() if line.startswith("run ")]
    record = json.loads(out.read_text())
    assert [r["run"] for r in record["runs"]] == [0]
    assert len(lines) == 1 and lines[0].startswith(f"run 0: {record['runs'][0]['verdict']}")
    assert len(record["runs"][0]["commands_rad_s"]) == 50
    # Run 1's sphere ends inside the base: not escapable, proven without a search.
    assert main(["escape", str(sweep), "1", "--out", str(tmp_path), "--no-commands"]) == 0
    assert "; not escapable (a fixed link is hit): 1" in capsys.readouterr().out
    runs = json.loads(out.read_text())["runs"]
    assert [(r["run"], r["verdict"]) for r in runs] == [(0, ESCAPE_SHOWN), (1, NOT_ESCAPABLE)]  # merged, in DIR/escape.json
    assert main(["escape", str(sweep), "1", "--out", str(tmp_path), "--guesses", "rest", "--robot-model", "points"]) == 0
    points = json.loads((tmp_path / "escape-points.json").read_text())["runs"]
    assert [(r["run"], r["robot_model"]) for r in points] == [(1, "points")]
    assert main(["escape", str(sweep), "5", "--out", str(tmp_path)]) == 2  # not a run of the sweep
    assert main(["escape", str(sweep), "--out", str(tmp_path)]) == 2  # no runs at all
    table = tmp_path / "runs.csv"
    table.write_text("run,controller,escapable,collided,collided_points\n0,fasm,1,0,1\n1,fasm,1,1,0\n0,other,1,0,0\n")
    assert collided_runs(table, ["fasm"]) == [1] and collided_runs(table, ["fasm"], "points") == [0]
    assert main(["escape", str(sweep), "--collided-in", "fasm", "--table", str(table), "--out", str(tmp_path),
                 "--no-commands"]) == 0
    assert "escape shown in 0 of 1 runs" in capsys.readouterr().out
    assert main(["escape", str(sweep), "--collided-in", "nobody", "--table", str(table)]) == 2
    assert main(["escape", str(sweep), "0", "--guesses", "nearest"]) == 2


def test_holding_until_the_first_measurement_keeps_the_arm_at_rest_that_long(robot):
    scenario = _scenario(_approaching_end_effector, 0)
    scenario = scenario.replace(sensor=dataclasses.replace(scenario.sensor, latency_s=0.1))
    result = find_escape(scenario, robot, EscapeSettings(guesses=("rest",), hold_until_seen=True, robot_model="points"))
    assert result.held_s == pytest.approx(0.12)  # the steps at 0, 0.04 and 0.08 s come before the 0.1 s arrival
    np.testing.assert_array_equal(result.commands_rad_s[:3], 0.0)
    assert np.abs(result.commands_rad_s[3]).max() > 0.0
    assert result.verdict == ESCAPE_SHOWN  # the sphere reaches a resting arm only after 0.7 s
