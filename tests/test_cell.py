"""Cell files (shared/cell.py): the deployment configuration, the cell of a scenario and the caps' sources."""

from __future__ import annotations

import dataclasses
import importlib.resources
import re
import subprocess
import sys

import pytest

from fasm.cell import Cap, PerceptionSensor, controller_caps, gateway_caps, load_cell, load_cell_or_scenario, with_caps
from fasm.errors import ConfigError
from fasm.scenario import load_scenario, scenario_to_toml

CELL = (importlib.resources.files("fasm.scenarios") / "cells" / "ur5-cell.toml").read_text()


def write(path, text: str) -> str:
    path.write_text(text)
    return str(path)


def test_the_shipped_cell_has_the_recommended_safety_configuration():
    cell = load_cell("ur5-cell")
    c = cell.controller
    assert (cell.name, cell.robot, cell.clock, cell.obstacle_slots) == ("ur5-cell", "ur5", "host", 3)
    assert (c.kind, c.horizon, c.p_gamma, c.robot_model) == ("fasm", 5, 1000.0, "body")
    assert (c.fallback, c.gamma_floor_inside, c.joint_stop_s, c.obstacle_lookahead_s) == ("least-violation", 0.5, 0.3, 3.0)
    assert cell.observer.start_at_rest and not c.accel_limit_from_plant
    # the [limits] are what the QP plans with
    assert (cell.limits.accel_limit_rad_s2, cell.limits.max_speed_rad_s) == (1.4, 0.6)
    assert (c.accel_limit_rad_s2, c.u_max_rad_s) == (1.4, 0.6)
    assert cell.perception == (PerceptionSensor("phantom", 0.0, cell.perception[0].description),)
    assert (cell.track_timeout_s, cell.clock_tolerance_s) == (0.5, 0.1)
    assert load_cell(str(importlib.resources.files("fasm.scenarios") / "cells" / "ur5-cell.toml")) == cell


def test_a_cell_names_where_its_caps_come_from():
    cell = load_cell("ur5-cell")
    caps = controller_caps(cell)
    assert caps.accel == Cap(1.4, "ur5-cell.toml [limits]") and caps.max_speed == Cap(0.6, "ur5-cell.toml [limits]")
    assert gateway_caps(cell) == caps
    assert gateway_caps(None).accel == Cap(1.4, "the UR gateway's default")
    flag = Cap(1.0, "--accel-limit-rad-s2")
    assert controller_caps(cell, accel=flag).accel == flag
    assert with_caps(cell.controller, controller_caps(cell, accel=flag)).accel_limit_rad_s2 == 1.0
    assert caps.to_json() == {"accel_limit_rad_s2": 1.4, "accel_limit_source": "ur5-cell.toml [limits]",
                              "max_speed_rad_s": 0.6, "max_speed_source": "ur5-cell.toml [limits]"}


@pytest.mark.parametrize("change, new, message", [
    ("obstacle_slots = 3", "obstacle_slots = 3\nslots = 2", "unknown key(s) slots"),
    ("max_speed_rad_s = 0.6", "max_speed_rad_s = 0.6\nmax_accel = 2.0", "unknown key(s) max_accel in [limits]"),
    ("obstacle_slots = 3", "obstacle_slots = 0", "obstacle_slots=0: expected a whole number >= 1"),
    ("sensor_id = \"phantom\"", "sensor_id = \"a/b\"", "sensor_id='a/b'"),
    ("accel_limit_from_plant = false", "accel_limit_from_plant = false\naccel_limit_rad_s2 = 4.0",
     "[controller] accel_limit_rad_s2 = 4.0 and [limits] accel_limit_rad_s2 = 1.4 disagree"),
    ("p_gamma = 1000.0", "p_gamma = 1000.0\nu_max_rad_s = 1.0",
     "[controller] u_max_rad_s = 1.0 and [limits] max_speed_rad_s = 0.6 disagree"),
    ("accel_limit_from_plant = false", "accel_limit_from_plant = true",
     "accel_limit_from_plant = true and [limits] accel_limit_rad_s2 = 1.4"),
    ("clock_tolerance_s = 0.1", "clock_tolerance_s = 0.0", "clock_tolerance_s=0.0: expected a positive"),
])
def test_bad_cell_files_say_what_is_wrong(tmp_path, change, new, message):
    assert change in CELL
    with pytest.raises(ConfigError) as e:
        load_cell(write(tmp_path / "bad-cell.toml", CELL.replace(change, new, 1)))
    assert message in str(e.value) and "bad-cell.toml" in str(e.value)


def test_two_sensors_with_one_id_are_refused(tmp_path):
    text = CELL + '\n[[perception]]\nsensor_id = "phantom"\n'
    with pytest.raises(ConfigError, match="perception sensor_id phantom given more than once"):
        load_cell(write(tmp_path / "c.toml", text))


def test_a_cell_without_a_plant_cannot_take_the_plants_cap(tmp_path):
    text = CELL.replace("[limits]\n", "[old]\n").replace("accel_limit_from_plant = false", "accel_limit_from_plant = true")
    text = text.replace("[old]\n", "[limits]\n").replace("accel_limit_rad_s2 = 1.4\n", "")
    cell = load_cell(write(tmp_path / "c.toml", text))
    with pytest.raises(ConfigError, match="a cell has no simulated plant: set \\[limits\\] accel_limit_rad_s2"):
        controller_caps(cell)


@pytest.mark.parametrize("name", ["exp1-large-fast", "exp1-large-fast-remedies", "exp2-small-slow"])
def test_a_scenarios_own_cell_is_its_controller_and_observer(name):
    sc = load_scenario(name)
    cell = sc.cell
    assert cell is sc.cell and not hasattr(sc, "controller") and not hasattr(sc, "observer")  # one copy, made once
    assert cell.obstacle_slots == max(1, len(sc.obstacles)) and cell.clock == "sim"
    assert cell.limits.accel_limit_rad_s2 is None and cell.limits.max_speed_rad_s is None
    assert sc.controller_settings() == sc.controller_settings(max_obstacles=len(sc.obstacles))
    assert load_cell(name) == cell and load_cell_or_scenario(name) == (cell, sc)
    assert sc.replace(obstacles=()).cell.obstacle_slots == 1


def test_the_caps_of_a_scenario_name_the_plant_when_they_come_from_it():
    caps = load_scenario("exp1-large-fast-remedies").controller_caps()
    assert caps.accel == Cap(4.0, "exp1-large-fast-remedies.toml [plant] via accel_limit_from_plant")
    assert load_scenario("exp1-large-fast").controller_caps().accel == Cap(None, "exp1-large-fast.toml [controller]")


def test_a_scenario_on_a_cell_file_takes_it_and_overrides_it_key_by_key(tmp_path):
    base = (importlib.resources.files("fasm.scenarios") / "exp1-large-fast.toml").read_text()
    keep = base.split("[controller]")[0] + "[plant]" + base.split("[plant]")[1].split("[observer]")[0]
    keep += "[[obstacles]]" + base.split("[[obstacles]]")[1]
    text = keep.replace('description = ', 'cell = "ur5-cell"\nobstacle_slots = 2\ndescription = ', 1)
    text += "\n[controller]\nhorizon = 3\n\n[observer]\neta = 0.999\n\n[limits]\nmax_speed_rad_s = 0.5\n"
    sc = load_scenario(write(tmp_path / "on-cell.toml", text))
    cell, ur5 = sc.cell, load_cell("ur5-cell")
    assert (cell.name, cell.clock, cell.obstacle_slots, sc.cell_file) == ("ur5-cell", "sim", 2, "ur5-cell")
    assert sc.cell.controller == dataclasses.replace(ur5.controller, horizon=3, u_max_rad_s=0.5)
    assert sc.cell.observer == dataclasses.replace(ur5.observer, eta=0.999)
    # the cell's sensors, and the simulator's, which the experiment runs
    assert [p.sensor_id for p in cell.perception] == [p.sensor_id for p in ur5.perception] + ["sim"]
    assert sc.controller_settings().max_obstacles == 2
    caps = sc.controller_caps()
    assert caps.accel == Cap(1.4, "ur5-cell.toml [limits]") and caps.max_speed == Cap(0.5, "on-cell.toml [limits]")
    again = load_scenario(write(tmp_path / "again.toml", scenario_to_toml(sc)))
    assert again == sc and again.cell == sc.cell


def test_a_scenario_cannot_name_a_scenario_as_its_cell(tmp_path):
    text = (importlib.resources.files("fasm.scenarios") / "exp1-large-fast.toml").read_text()
    text = text.replace('description = ', 'cell = "exp1-small-fast"\ndescription = ', 1)
    with pytest.raises(ConfigError, match="no built-in cell named 'exp1-small-fast'"):
        load_scenario(write(tmp_path / "s.toml", text))


def test_fasm_scenarios_lists_and_shows_the_cells():
    out = subprocess.run([sys.executable, "-m", "fasm.cli", "scenarios"], capture_output=True, text=True, check=True).stdout
    assert "exp1-large-fast " in out and "\nur5-cell " in out.split("cells (")[1]
    shown = subprocess.run([sys.executable, "-m", "fasm.cli", "scenarios", "show", "ur5-cell"], capture_output=True,
                           text=True, check=True).stdout
    assert shown == CELL


def test_a_scenario_of_its_own_cell_may_set_its_limits_and_slots(tmp_path):
    text = (importlib.resources.files("fasm.scenarios") / "exp1-large-fast.toml").read_text()
    text = text.replace('description = ', 'obstacle_slots = 2\ndescription = ', 1) + "\n[limits]\naccel_limit_rad_s2 = 1.4\n"
    sc = load_scenario(write(tmp_path / "own.toml", text))
    assert sc.cell_file == "" and sc.cell.name == "exp1-large-fast" and sc.cell.obstacle_slots == 2
    assert sc.cell.controller.accel_limit_rad_s2 == 1.4 and sc.controller_caps().accel == Cap(1.4, "own.toml [limits]")
    assert sc.controller_settings().accel_limit_rad_s2 == 1.4
    assert load_scenario(write(tmp_path / "again.toml", scenario_to_toml(sc))) == sc


@pytest.mark.parametrize("name", ["exp1-large-fast", "exp2-small-slow"])
def test_the_observer_of_a_scenarios_cell_runs_at_the_sensors_rate(name):
    from fasm.cell import observer_gains, observer_margin_m
    from fasm.gpio_bound import GpioGains, gpio_bound

    sc = load_scenario(name)
    o = sc.cell.observer
    assert observer_gains(sc.cell) == GpioGains(tuple(o.alpha), 1.0 / sc.sensor.rate_hz, o.eta, o.delta_cm)
    slow = sc.replace(sensor=dataclasses.replace(sc.sensor, rate_hz=10.0))
    assert observer_gains(slow.cell).ts_s == pytest.approx(0.1)
    assert observer_margin_m(sc.cell) == gpio_bound(observer_gains(sc.cell)).r_d_m > 0
    unmarked = sc.replace(observer=dataclasses.replace(o, use_margin=False))
    assert observer_margin_m(unmarked.cell) == 0.0


def test_a_cell_whose_observer_gives_no_bound_at_its_rate_is_refused(tmp_path):
    """The paper's gains at 25 Hz, but measurements at 1 Hz: rho(Phi) >= 1, in a cell file and in a scenario."""
    path = write(tmp_path / "c.toml", 'name = "c"\nmeasurement_rate_hz = 1.0\n')
    with pytest.raises(ConfigError, match=rf"^{re.escape(path)}: .*\[observer\] gives no error bound at 1 Hz "
                                          r"measurements .*rho\(Phi\)=.* >= 1"):
        load_cell(path)
    with pytest.raises(ConfigError, match=r"^exp1-large-fast\.toml with --set sensor\.rate_hz=1\.0: \[observer\] "
                                          r"gives no error bound at 1 Hz measurements"):
        load_scenario("exp1-large-fast", ["sensor.rate_hz=1.0"])


def test_a_track_must_outlive_the_controllers_trust_in_its_estimate(tmp_path):
    """A sensor that stops: the controller brakes once its estimate is estimate_max_age_s old; a track that ends
    sooner takes the obstacle out of the QP first. Refused, saying why and what to change."""
    ok = load_cell(write(tmp_path / "ok.toml", 'name = "ok"\ntrack_timeout_s = 0.3\n'))
    assert ok.track_timeout_s > ok.controller.estimate_max_age_s == 0.25
    for text in ('track_timeout_s = 0.25\n', 'track_timeout_s = 0.3\n[controller]\nestimate_max_age_s = 0.4\n'):
        with pytest.raises(ConfigError) as e:
            load_cell(write(tmp_path / "c.toml", 'name = "c"\n' + text))
        message = str(e.value)
        assert message.startswith(f"{tmp_path / 'c.toml'}: "), message
        assert "does not exceed the controller's estimate_max_age_s" in message
        assert "a sensor that stops would end its track before the controller brakes" in message
        assert "set track_timeout_s above estimate_max_age_s" in message
    with pytest.raises(ConfigError, match="estimate_max_age_s"):
        load_scenario("exp1-large-fast", ["controller.estimate_max_age_s=0.6"]).cell


def test_a_scenario_may_list_its_cells_sensors_and_round_trips_them(tmp_path):
    """An experiment commissions a sensor's clock offset: its [[perception]] replaces the cell's list (the
    simulator's sensor is added, as every scenario's cell listens to it), and its file is written back whole."""
    import tomllib

    from fasm.scenario import load_scenario, read_toml, scenario_from_dict, scenario_to_toml

    data, _ = read_toml("exp1-large-fast")
    data["perception"] = [{"sensor_id": "phantom", "clock_offset_s": 2.0, "default_radius_m": 0.1}]
    data["track_timeout_s"] = 0.8
    sc = scenario_from_dict(data, "offset.toml")
    assert sc.cell.controller == load_scenario("exp1-large-fast").cell.controller  # the experiment's own controller still
    cell = sc.cell
    assert [(p.sensor_id, p.clock_offset_s) for p in cell.perception] == [("phantom", 2.0), ("sim", 0.0)]
    assert cell.track_timeout_s == 0.8 and cell.clock == "sim" and cell.obstacle_slots == 1
    again = scenario_from_dict(tomllib.loads(scenario_to_toml(sc)), "again.toml")
    assert again == sc and again.cell.perception == cell.perception
