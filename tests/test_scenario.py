"""Scenario files (shared/scenario.py, shared/config.py): the built-ins load, and bad input gets a clear ConfigError."""

from __future__ import annotations

import copy
import dataclasses
import importlib.resources
import re
import tomllib

import numpy as np
import pytest

from fasm.controller_config import MPCConfig
from fasm.errors import ConfigError
from fasm.scenario import Scenario, builtin_scenarios, load_scenario, scenario_from_dict, scenario_to_toml

PAPER_QUAT = (0.6902, -0.1499, 0.6914, 0.1519)


def builtin_dict(name: str = "exp1-small-fast") -> dict:
    return tomllib.loads((importlib.resources.files("fasm.scenarios") / f"{name}.toml").read_text())


def write_toml(path, text: str):
    path.write_text(text)
    return str(path)


def test_the_papers_experiments_are_built_in():
    names = builtin_scenarios()
    assert {"exp1-small-fast", "exp1-large-fast", "exp2-small-slow", "exp3-large-fast"} <= set(names)
    assert names == sorted(names)


@pytest.mark.parametrize("name", builtin_scenarios())
def test_every_builtin_scenario_loads(name):
    sc = load_scenario(name)
    assert isinstance(sc, Scenario) and sc.name == name
    assert isinstance(sc.cell.controller, MPCConfig)
    assert sc.task.legs and sc.task.duration_s > 0
    assert np.linalg.norm(sc.task.quat_wxyz) == pytest.approx(1.0, abs=1e-3)
    assert sc.task.quat_wxyz == pytest.approx(PAPER_QUAT)
    assert sc.cell.controller.ts_s == 0.04 and sc.cell.controller.u_max_rad_s == 0.6
    assert len(sc.obstacles) >= 1
    for obstacle in sc.obstacles:
        assert obstacle.radius_m in (pytest.approx(0.0866), pytest.approx(0.1965))


def test_experiment_1_matches_the_paper():
    sc = load_scenario("exp1-small-fast")
    assert sc.task.start_position_m == pytest.approx((0.620, 0.368, 0.170))  # Point A, small obstacle
    assert sc.task.legs[-1].position_m == pytest.approx((0.580, -0.351, 0.200))  # Point B
    obstacle = sc.obstacles[0]
    assert obstacle.radius_m == pytest.approx(0.0866)
    np.testing.assert_allclose(obstacle.position_at(0.0), [0.60, -0.40, 0.16])
    np.testing.assert_allclose(obstacle.position_at(2.0), [0.60, -0.40 + 2 * 0.145, 0.16])
    assert (sc.cell.controller.kind, sc.cell.controller.horizon, sc.cell.controller.Q, sc.cell.controller.R) == ("fasm", 1, 2000.0, 50.0)


def test_load_scenario_from_a_file_equals_the_builtin(tmp_path):
    text = (importlib.resources.files("fasm.scenarios") / "exp2-small-slow.toml").read_text()
    assert load_scenario(write_toml(tmp_path / "copy.toml", text)) == load_scenario("exp2-small-slow")


def test_task_targets_follow_the_legs():
    data = builtin_dict()
    data["task"]["legs"] = [{"position_m": [0.5, 0.0, 0.2], "duration_s": 1.0}, {"position_m": [0.4, 0.1, 0.3], "duration_s": 2.0, "quat_wxyz": [1.0, 0.0, 0.0, 0.0]}]
    task = scenario_from_dict(data, "legs.toml").task
    assert task.duration_s == 3.0
    np.testing.assert_allclose(task.target_at(0.5)[0], [0.5, 0.0, 0.2])
    np.testing.assert_allclose(task.target_at(1.5)[0], [0.4, 0.1, 0.3])
    np.testing.assert_allclose(task.target_at(99.0)[1], [1.0, 0.0, 0.0, 0.0])  # after the end: the last leg
    np.testing.assert_allclose(np.linalg.norm(task.target_at(0.0)[1]), 1.0)


def test_unknown_key_in_a_table_names_it_and_lists_the_valid_keys():
    data = builtin_dict()
    data["controller"]["horizn"] = 3
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(data, "typo.toml")
    message = str(info.value)
    assert message.startswith("typo.toml: ")
    assert "horizn" in message and "[controller]" in message
    assert re.search(r"valid keys are: .*\bhorizon\b.*\bp_gamma\b", message)


def test_unknown_key_in_an_obstacle_table():
    data = builtin_dict()
    data["obstacles"][0]["colour"] = "red"
    with pytest.raises(ConfigError, match=r"unknown key\(s\) colour in \[obstacles\[0\]\]; valid keys are: radius_m"):
        scenario_from_dict(data, "x.toml")


def test_unknown_top_level_key_names_it_and_lists_the_sections(tmp_path):
    text = (importlib.resources.files("fasm.scenarios") / "exp1-small-fast.toml").read_text()
    path = write_toml(tmp_path / "extra.toml", "planner = 3\n" + text)
    with pytest.raises(ConfigError) as info:
        load_scenario(path)
    message = str(info.value)
    assert "planner" in message
    for section in ("task", "controller", "observer", "plant", "sensor", "obstacles"):
        assert section in message


def test_wrong_type_names_the_value_and_the_expected_type():
    data = builtin_dict()
    data["controller"]["horizon"] = "one"
    with pytest.raises(ConfigError, match=r"controller\.horizon = 'one': expected a whole number"):
        scenario_from_dict(data, "x.toml")


@pytest.mark.parametrize(
    "section, key, value, match",
    [
        ("plant", "delay_s", "fast", r"plant\.delay_s = 'fast': expected a finite number"),
        ("observer", "use_margin", 1, r"observer\.use_margin = 1: expected true or false"),
        ("observer", "alpha", 5.0, r"observer\.alpha = 5\.0: expected a list of numbers"),
        ("controller", "Q", float("nan"), r"controller\.Q = nan: expected a finite number"),
        ("controller", "kind", "classic", r"'classic' is unknown; choose one of fasm, mpc-dc, cbf-fixed"),
        ("sensor", "rate_hz", 0.0, r"rate_hz=0\.0: expected a positive sample rate"),
    ],
)
def test_bad_values_in_sections(section, key, value, match):
    data = builtin_dict()
    data[section][key] = value
    with pytest.raises(ConfigError, match=match):
        scenario_from_dict(data, "x.toml")


def test_negative_radius_names_the_value():
    data = builtin_dict()
    data["obstacles"][0]["radius_m"] = -1
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(data, "x.toml")
    assert "radius_m=-1" in str(info.value)
    assert "positive radius" in str(info.value)


def test_bad_vector_and_quaternion():
    data = builtin_dict()
    data["task"]["start_position_m"] = [0.6, 0.3]
    with pytest.raises(ConfigError, match=r"start_position_m=\[0\.6, 0\.3\]: expected 3 numbers"):
        scenario_from_dict(data, "x.toml")
    data = builtin_dict()
    data["task"]["quat_wxyz"] = [2.0, 0.0, 0.0, 0.0]
    with pytest.raises(ConfigError, match="expected a unit quaternion"):
        scenario_from_dict(data, "x.toml")


def test_missing_task_and_missing_legs():
    data = builtin_dict()
    del data["task"]
    with pytest.raises(ConfigError, match=r"the \[task\] table is missing"):
        scenario_from_dict(data, "x.toml")
    data = builtin_dict()
    del data["task"]["legs"]
    with pytest.raises(ConfigError, match=r"at least one \[\[task.legs\]\]"):
        scenario_from_dict(data, "x.toml")


def test_obstacle_waypoints_are_checked_and_interpolated():
    data = builtin_dict()
    data["obstacles"] = [{"radius_m": 0.1, "waypoints": [[0.0, 0.0, 0.0, 0.0], [2.0, 1.0, 0.0, 0.0]]}]
    obstacle = scenario_from_dict(data, "x.toml").obstacles[0]
    np.testing.assert_allclose(obstacle.position_at(1.0), [0.5, 0.0, 0.0])
    np.testing.assert_allclose(obstacle.position_at(5.0), [1.0, 0.0, 0.0])  # at rest after the last
    bad = copy.deepcopy(data)
    bad["obstacles"][0]["waypoints"] = [[1.0, 0.0, 0.0, 0.0], [0.5, 1.0, 0.0, 0.0]]
    with pytest.raises(ConfigError, match="rising times"):
        scenario_from_dict(bad, "x.toml")
    both = copy.deepcopy(data)
    both["obstacles"][0]["position_m"] = [0.0, 0.0, 0.0]
    with pytest.raises(ConfigError, match="either position_m"):
        scenario_from_dict(both, "x.toml")


def test_unknown_builtin_name_lists_the_available_ones():
    with pytest.raises(ConfigError) as info:
        load_scenario("exp9-huge-slow")
    message = str(info.value)
    assert "'exp9-huge-slow'" in message
    for name in builtin_scenarios():
        assert name in message


def test_missing_file_and_invalid_toml(tmp_path):
    with pytest.raises(ConfigError, match="does not exist; built-in scenarios are: exp1"):
        load_scenario(str(tmp_path / "nope.toml"))
    with pytest.raises(ConfigError, match="is not valid TOML"):
        load_scenario(write_toml(tmp_path / "broken.toml", "[task\nstart = 1"))


@pytest.mark.parametrize("name", builtin_scenarios())
def test_a_scenario_written_out_reads_back_equal(name, tmp_path):
    scenario = load_scenario(name)
    assert load_scenario(write_toml(tmp_path / "out.toml", scenario_to_toml(scenario))) == scenario


def test_a_written_scenario_keeps_waypoints_optional_keys_and_every_digit(tmp_path):
    data = builtin_dict()
    data["obstacles"] = [{"radius_m": 0.1, "waypoints": [[0.0, 0.1, 0.2, 0.3], [2.0, 1.0, 0.0, 0.0]]},
                         {"radius_m": 0.07, "position_m": [0.1 / 3, 0.2, 0.3], "velocity_m_s": [0.0, -0.1, 0.0]}]
    data["controller"]["gamma_floor_inside"] = 0.5
    data["description"] = 'quotes " and \\ backslashes,\na newline, a tab\t, DEL \x7f and an emoji \U0001f600'
    data["task"]["legs"].append({"position_m": [0.5, 0.0, 0.3], "duration_s": 2.0, "quat_wxyz": [1.0, 0.0, 0.0, 0.0]})
    scenario = scenario_from_dict(data, "x.toml")
    text = scenario_to_toml(scenario)
    assert "p_j" not in text  # None, the default, is left out
    assert load_scenario(write_toml(tmp_path / "out.toml", text)) == scenario


def _replaced_as_edited(data: dict, obstacle: dict) -> tuple[Scenario, Scenario]:
    """A scenario varied by `Scenario.replace` and the scenario of its file edited the same way."""
    sc = scenario_from_dict(data, "exp1-large-fast.toml")
    edited = copy.deepcopy(data)
    edited["name"] = "varied"
    edited.setdefault("controller", {})["horizon"] = 3
    edited.setdefault("observer", {})["eta"] = 0.999
    edited["sensor"]["rate_hz"] = 50.0
    edited["plant"]["delay_s"] = 0.0
    edited["obstacles"] = [obstacle, obstacle]
    two = scenario_from_dict({"task": data["task"], "obstacles": [obstacle]}, "x.toml").obstacles * 2
    varied = sc.replace(name="varied", controller=dataclasses.replace(sc.cell.controller, horizon=3),
                        observer=dataclasses.replace(sc.cell.observer, eta=0.999),
                        sensor=dataclasses.replace(sc.sensor, rate_hz=50.0),
                        plant=dataclasses.replace(sc.plant, delay_s=0.0), obstacles=two)
    return varied, scenario_from_dict(edited, "exp1-large-fast.toml")


def test_replace_varies_the_cell_or_the_experiment_as_an_edited_file_does():
    """Scenario.replace changes controller and observer inside the cell, task, plant, sensor and obstacles inside
    the experiment; the cell follows (the sensor's rate; an own cell's name and slots), as a file edited so reads."""
    data = builtin_dict("exp1-large-fast")
    obstacle = {"radius_m": 0.05, "position_m": [0.4, 0.1, 0.3], "velocity_m_s": [0.0, 0.0, 0.0]}
    varied, want = _replaced_as_edited(data, obstacle)
    assert varied == want and varied.own_cell
    assert (varied.cell.name, varied.cell.obstacle_slots, varied.cell.measurement_rate_hz) == ("varied", 2, 50.0)
    assert (varied.cell.controller.horizon, varied.cell.observer.eta) == (3, 0.999)
    on_cell = {k: v for k, v in data.items() if k not in ("controller", "observer")} | {"cell": "ur5-cell"}
    varied, want = _replaced_as_edited(on_cell, obstacle)
    assert varied == want and not varied.own_cell
    assert (varied.cell.name, varied.cell.obstacle_slots, varied.cell.measurement_rate_hz) == ("ur5-cell", 3, 50.0)
    assert varied.cell.limits == want.cell.limits and varied.cell.perception == want.cell.perception
    with pytest.raises(ConfigError, match="no error bound at 1 Hz"):
        varied.replace(sensor=dataclasses.replace(varied.sensor, rate_hz=1.0))


def test_a_scenario_writes_the_sensors_its_file_lists_not_those_its_cell_adds(tmp_path):
    """The cell a scenario runs adds the simulator's sensors after the ones its file lists; the file it is written
    to lists only the latter, and reads back to the same scenario."""
    data = {k: v for k, v in builtin_dict("exp1-large-fast").items() if k not in ("controller", "observer")}
    data |= {"cell": "ur5-cell", "perception": [{"sensor_id": "cam0"}, {"sensor_id": "sim", "clock_offset_s": 1.0}]}
    sc = scenario_from_dict(data, "listed.toml")
    assert [(p.sensor_id, p.clock_offset_s) for p in sc.cell.perception] == [("cam0", 0.0), ("sim", 1.0), ("phantom", 0.0)]
    written = tomllib.loads(scenario_to_toml(sc))["perception"]
    assert [(p["sensor_id"], p["clock_offset_s"]) for p in written] == [("cam0", 0.0), ("sim", 1.0)]
    assert load_scenario(write_toml(tmp_path / "out.toml", scenario_to_toml(sc))) == sc


def test_settings_set_keys_with_toml_values_and_are_checked_as_a_file_is():
    scenario = load_scenario("exp1-large-fast", ["sensor.noise_std_m=0.002", "controller.horizon = 5",
                                                 'controller.fallback="least-violation"', "plant.delay_s=0"])
    assert scenario.sensor.noise_std_m == 0.002 and scenario.cell.controller.horizon == 5
    assert scenario.cell.controller.fallback == "least-violation" and scenario.plant.delay_s == 0.0
    assert load_scenario("exp1-large-fast") == load_scenario("exp1-large-fast", [])  # the built-in is untouched
    with pytest.raises(ConfigError, match=r"unknown key\(s\) foo in \[sensor\].*rate_hz"):
        load_scenario("exp1-large-fast", ["sensor.foo=1"])
    with pytest.raises(ConfigError, match="not one TOML value.*quoted string"):
        load_scenario("exp1-large-fast", ["controller.fallback=brake"])
    with pytest.raises(ConfigError, match="not one TOML value"):  # a second line would be dropped silently
        load_scenario("exp1-large-fast", ["sensor.noise_std_m=0\nrate_hz = 3.0"])
    for key in ("obstacles.radius_m=0.1", "task.legs=[]"):
        with pytest.raises(ConfigError, match="cannot be set.*edit obstacles and legs in the scenario file"):
            load_scenario("exp1-large-fast", [key])
    for key in ("noise_std_m=0", "name=x"):
        with pytest.raises(ConfigError, match="expected SECTION.KEY=VALUE"):
            load_scenario("exp1-large-fast", [key])
    with pytest.raises(ConfigError, match="with --set sensor.rate_hz=-1.*rate_hz"):
        load_scenario("exp1-large-fast", ["sensor.rate_hz=-1"])
