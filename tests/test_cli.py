"""The `fasm` command as a user runs it: real subprocesses, exit codes, files written, messages."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from fasm.scenario import builtin_scenarios

METRIC_KEYS = {
    "scenario", "controller", "collided", "min_h_m", "max_ee_altitude_m", "trigger_time_s", "max_gamma_e",
    "final_position_error_m", "final_orientation_error_rad", "max_abs_joint_velocity", "joint_limits_violated",
    "infeasible_steps", "solve_time_ms", "step_time_ms",
}


def fasm(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fasm.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def short_scenario(tmp_path: Path, duration_s: float = 3.0) -> Path:
    text = fasm("scenarios", "show", "exp1-small-fast").stdout
    text = text.replace("duration_s = 45.0", f"duration_s = {duration_s}")
    path = tmp_path / "short.toml"
    path.write_text(text)
    return path


def test_help_explains_every_subcommand():
    out = fasm("--help").stdout
    for command in ("experiment", "reproduce", "observer-bound", "bench", "scenarios"):
        assert command in out
    assert "--controller" in fasm("experiment", "--help").stdout


def test_observer_bound_prints_the_paper_constants():
    r = fasm("observer-bound", "--alpha", "5", "10", "2", "--ts-s", "0.04", "--eta", "0.9999", "--delta-cm", "0.8")
    assert r.returncode == 0, r.stderr
    bound = json.loads(r.stdout)
    assert bound["rho"] < 1
    assert bound["c1"] == pytest.approx(3.23, abs=0.01)
    assert bound["c2"] == pytest.approx(91.68, abs=0.05)
    assert bound["phi_0"] == pytest.approx(5.33, abs=0.005)
    assert bound["r_d"] == pytest.approx(0.0426, abs=1e-4)


def test_observer_bound_refuses_unstable_gains():
    r = fasm("observer-bound", "--alpha", "100", "10", "2")
    assert r.returncode == 2
    assert "rho(Phi)" in r.stderr and ">= 1" in r.stderr


def test_experiment_writes_metrics_and_figures(tmp_path):
    out = tmp_path / "run"
    r = fasm("experiment", str(short_scenario(tmp_path)), "--controller", "mpc-dc", "--horizon", "2", "--p-gamma", "150",
             "--delay-s", "0.04", "--set", "plant.lag_s=0.01", "--set", "plant.accel_limit_rad_s2 = 4", "--out", str(out))
    assert r.returncode == 0, r.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert METRIC_KEYS <= set(metrics)
    assert metrics["controller"] == {"kind": "mpc-dc", "horizon": 2, "p_gamma": 150.0}
    assert metrics["plant"] == {"delay_s": pytest.approx(0.04), "lag_s": 0.01, "accel_limit_rad_s2": 4.0}
    assert {"median", "p99", "max"} <= set(metrics["step_time_ms"])
    assert set(metrics["provenance"]) == {"fasm_version", "git_commit", "config_sha256", "machine"}
    assert metrics["provenance"]["config_sha256"]  # the run's resolved scenario, hashed
    assert len(list(out.glob("*.png"))) >= 6
    assert "min h" in r.stdout


def test_unknown_scenario_key_is_refused_with_the_valid_keys(tmp_path):
    path = short_scenario(tmp_path)
    path.write_text(path.read_text().replace("[controller]\n", "[controller]\nhorizn = 3\n"))
    r = fasm("experiment", str(path), "--out", str(tmp_path / "x"))
    assert r.returncode == 2
    assert "horizn" in r.stderr and "horizon" in r.stderr


def test_unknown_builtin_scenario_lists_the_builtins(tmp_path):
    r = fasm("experiment", "exp9", "--out", str(tmp_path / "x"))
    assert r.returncode == 2
    for name in builtin_scenarios():
        assert name in r.stderr


def test_scenarios_lists_the_paper_experiments():
    out = fasm("scenarios", "list").stdout
    for name in ("exp1-small-fast", "exp1-large-fast", "exp2-small-slow", "exp3-large-fast"):
        assert name in out


def test_bench_reference_runs_both_controllers_side_by_side(tmp_path, capsys):
    from fasm.cli import main

    out = tmp_path / "ref"
    assert main(["bench", "reference", "exp1-large-fast", "--horizon", "1", "--duration-s", "1.0", "--out", str(out)]) == 0
    result = json.loads((out / "reference.json").read_text())
    (run,) = result["runs"]
    assert run["horizon"] == 1 and run["ours"]["steps"] == run["reference"]["steps"] == 25
    assert run["step_time_ratio_median"] > 1.0  # IPOPT's interior point is slower than one warm-started QP
    assert "| exp1-large-fast | 1 | reference |" in capsys.readouterr().out


def test_precompile_leaves_every_kernel_the_controllers_call_compiled(capsys):
    """`fasm precompile` (make venv, the image): the paper's and the recommended controller's kernels compiled or
    loaded from the cache, counted in its line."""
    from fasm.cli import main
    from fasm.evaluation.precompile import kernels

    assert main(["precompile"]) == 0
    ready = {name for name, d in kernels().items() if d.signatures}
    assert {"fasm.robot._chain_kinematics", "fasm.robot._chain_points", "fasm.plant._capped_substep",
            "fasm.controller.kernels.fill_cbf_rows", "fasm.controller.kernels.fill_body_rows",
            "fasm.controller.kernels.fill_tracking", "fasm.controller.kernels.normalised_objective"} <= ready, ready
    assert f"fasm precompile: {len(ready)} of {len(kernels())} kernels ready" in capsys.readouterr().out


def test_the_convenience_flags_are_settings_applied_after_set():
    """--controller, --horizon, --p-gamma and --delay-s stand for --set settings, applied after the --set ones (so a
    flag wins over a --set of the same key), and change the scenario exactly as those settings do."""
    import dataclasses

    from fasm.errors import ConfigError
    from fasm.scenario import flag_settings, load_scenario

    flags = flag_settings(controller="mpc-dc", horizon=3, p_gamma=150, delay_s=0.04)
    assert flags == ('controller.kind="mpc-dc"', "controller.horizon=3", "controller.p_gamma=150.0", "plant.delay_s=0.04")
    assert flag_settings() == () and flag_settings(horizon=2) == ("controller.horizon=2",)
    base = load_scenario("exp1-large-fast")
    changed = load_scenario("exp1-large-fast", ("controller.horizon=7", *flags))
    assert changed.name == base.name == "exp1-large-fast"
    assert changed.cell.controller == dataclasses.replace(base.cell.controller, kind="mpc-dc", horizon=3, p_gamma=150.0)
    assert changed.plant == dataclasses.replace(base.plant, delay_s=0.04)
    with pytest.raises(ConfigError, match=r"--delay-s -0.1: expected a delay >= 0 s"):
        flag_settings(delay_s=-0.1)


def test_a_file_without_a_name_keeps_its_own_with_settings(tmp_path):
    path = short_scenario(tmp_path)
    path.write_text("\n".join(line for line in path.read_text().splitlines() if not line.startswith("name =")) + "\n")
    from fasm.scenario import load_scenario

    assert load_scenario(str(path), ("controller.horizon=2",)).name == "short"


def test_a_cells_controller_takes_the_same_settings():
    from fasm.cell import load_cell_or_scenario
    from fasm.errors import ConfigError

    cell, scenario = load_cell_or_scenario("ur5-cell", ('controller.kind="cbf-fixed"', "controller.horizon=4"))
    plain, _ = load_cell_or_scenario("ur5-cell")
    assert scenario is None and (cell.controller.kind, cell.controller.horizon) == ("cbf-fixed", 4)
    assert cell.name == plain.name and cell.limits == plain.limits
    with pytest.raises(ConfigError, match=r"horizn.*\(with --set controller.horizn=4\)"):
        load_cell_or_scenario("ur5-cell", ("controller.horizn=4",))


def test_the_controller_flag_offers_the_controller_kinds():
    from fasm.cli import build_parser
    from fasm.controller_config import CONTROLLER_KINDS

    parser = build_parser()
    for argv in (["experiment", "exp1-large-fast"], ["bench", "controller"], ["controller", "ur5-cell"]):
        for kind in CONTROLLER_KINDS:
            assert parser.parse_args([*argv, "--controller", kind]).controller == kind
        with pytest.raises(SystemExit):
            parser.parse_args([*argv, "--controller", "pid"])


def test_no_function_of_the_command_line_is_over_80_lines():
    import ast

    import fasm.cli

    folder = Path(fasm.cli.__file__).parent
    long = [f"{path.name}:{node.name} ({node.end_lineno - node.lineno + 1} lines)" for path in sorted(folder.glob("*.py"))
            for node in ast.walk(ast.parse(path.read_text())) if isinstance(node, ast.FunctionDef)
            and node.end_lineno - node.lineno + 1 > 80]
    assert not long
