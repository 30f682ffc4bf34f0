"""`fasm up` takes --controller, --horizon, --p-gamma and --set as `fasm experiment` does, through one mechanism: the
overridden scenario or cell is written once to the run's folder (the run file, with the caps in force) and every
service reads that file; and the recommended configuration runs by name."""

from __future__ import annotations

import dataclasses
import json
import subprocess

import pytest

from fasm.cell import load_cell, load_cell_or_scenario, load_run
from fasm.provenance import config_hash
from fasm.scenario import load_scenario, scenario_to_toml
from fasm.evaluation.launcher import UpSettings, resolve, run_path, service_commands, write_run_file
from stack_helpers import FASM

FLAGS = ["--controller", "fasm", "--horizon", "5", "--p-gamma", "1500", "--set", 'controller.fallback="least-violation"',
         "--set", "observer.eta=0.999"]
SETTINGS = ('controller.fallback="least-violation"', "observer.eta=0.999", 'controller.kind="fasm"',
            "controller.horizon=5", "controller.p_gamma=1500.0")


def test_up_and_experiment_read_the_same_flags_into_the_same_settings():
    from fasm.cli import build_parser
    from fasm.cli.common import overrides

    parser = build_parser()
    assert overrides(parser.parse_args(["up", "exp1-large-fast", *FLAGS])) == SETTINGS
    assert overrides(parser.parse_args(["experiment", "exp1-large-fast", *FLAGS])) == SETTINGS
    assert overrides(parser.parse_args(["up", "exp1-large-fast"])) == ()


def test_the_overridden_scenario_is_one_file_that_every_service_reads(tmp_path):
    s = UpSettings("exp1-large-fast", settings=SETTINGS, out=tmp_path / "up")
    resolved = resolve(s)
    path = write_run_file(s, resolved)
    assert path == tmp_path / "up" / "scenario.toml" and run_path(s, resolved) == path
    expected = load_scenario("exp1-large-fast", SETTINGS)
    assert load_scenario(str(path)) == expected and expected.cell.controller.horizon == 5 and expected.cell.observer.eta == 0.999
    assert expected.cell.controller.fallback == "least-violation" and load_scenario(str(path)).name == "exp1-large-fast"
    assert load_run(str(path)).caps == expected.controller_caps()
    commands = service_commands(s, "tcp/127.0.0.1:1", resolved)
    assert set(commands) == {"recorder", "observer", "controller", "sim"}
    assert all(argv[argv.index(name) + 1] == str(path) for name, (argv, _) in commands.items())


def test_an_overridden_cell_is_a_cell_file_that_loads_to_the_same_cell(tmp_path):
    settings = ("controller.horizon=1", "controller.p_gamma=2000.0", "observer.eta=0.999")
    s = UpSettings("ur5-cell", plant="ur", robot_ip="127.0.0.9", settings=settings, out=tmp_path)
    resolved = resolve(s)
    path = write_run_file(s, resolved)
    assert path == tmp_path / "cell.toml"
    expected, scenario = load_cell_or_scenario("ur5-cell", settings)
    assert scenario is None and load_cell(str(path)) == expected
    assert (expected.controller.horizon, expected.controller.p_gamma, expected.observer.eta) == (1, 2000.0, 0.999)
    assert expected.limits == load_cell("ur5-cell").limits and expected.perception == load_cell("ur5-cell").perception
    commands = service_commands(s, "tcp/127.0.0.1:1", resolved)
    assert set(commands) == {"observer", "controller", "ur-gateway"}
    assert all(argv[argv.index(name) + 1] == str(path) for name, (argv, _) in commands.items())


def test_a_bad_override_is_refused_before_anything_starts(tmp_path):
    from fasm.errors import ConfigError

    with pytest.raises(ConfigError, match="horizn"):
        resolve(UpSettings("exp1-large-fast", settings=("controller.horizn=5",), out=tmp_path))
    assert not list(tmp_path.iterdir())


def test_the_recommended_scenario_is_the_recommended_configuration():
    """exp1-large-fast-recommended is docs/SAFETY.md's recommendation: the sweeps' fasm-N5-P1000-options (N = 5,
    P_gamma = 1000, the body model) on exp1-large-fast-remedies, the paper's scenario with the seven safety options."""
    recommended = load_scenario("exp1-large-fast-recommended")
    remedies = load_scenario("exp1-large-fast-remedies")
    c = recommended.cell.controller
    assert (c.kind, c.horizon, c.p_gamma, c.robot_model) == ("fasm", 5, 1000.0, "body")
    assert (c.fallback, c.gamma_floor_inside, c.wait_for_obstacles, c.joint_stop_s, c.obstacle_lookahead_s,
            c.accel_limit_from_plant, recommended.cell.observer.start_at_rest) == ("least-violation", 0.5, True, 0.3, 3.0,
                                                                             True, True)
    assert c == dataclasses.replace(remedies.cell.controller, horizon=5, p_gamma=1000.0, robot_model="body")
    assert recommended.experiment == remedies.experiment and recommended.cell.observer == remedies.cell.observer


def test_fasm_up_runs_the_stack_with_the_overrides(tmp_path):
    """A short run (2 s of the task) through the real processes: the controller plans at N = 5 with the
    least-violation fallback, and the recorder's metrics carry the overridden scenario's hash."""
    out = tmp_path / "up"
    argv = ["up", "exp1-large-fast", "--horizon", "5", "--set", 'controller.fallback="least-violation"', "--duration-s",
            "2", "--no-figures", "--out", str(out)]
    run = subprocess.run(FASM + argv, capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"every service reads {out / 'scenario.toml'}" in run.stdout
    assert "fasm N=5" in run.stdout  # the summary's controller line
    assert (out / "metrics.json").is_file() and not list(out.glob("*.png"))  # --no-figures
    assert "exp1-large-fast, fasm N=5" in (out / "controller.log").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    expected = load_scenario("exp1-large-fast", ('controller.fallback="least-violation"', "controller.horizon=5"))
    assert metrics["controller"]["horizon"] == 5 and metrics["scenario"] == "exp1-large-fast"
    assert metrics["provenance"]["config_sha256"] == config_hash(scenario_to_toml(expected))
