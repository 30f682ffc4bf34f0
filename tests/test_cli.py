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
    text = fasm("scenarios", "--show", "exp1-small-fast").stdout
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
    r = fasm("observer-bound", "--alpha", "5", "10", "2", "--ts", "0.04", "--eta", "0.9999", "--delta", "0.8")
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
    out = fasm("scenarios").stdout
    for name in ("exp1-small-fast", "exp1-large-fast", "exp2-small-slow", "exp3-large-fast"):
        assert name in out


def test_bench_reference_runs_both_controllers_side_by_side(tmp_path, capsys):
    from fasm.cli import main

    out = tmp_path / "ref"
    assert main(["bench", "reference", "--scenario", "exp1-large-fast", "--horizon", "1", "--duration-s", "1.0", "--out", str(out)]) == 0
    result = json.loads((out / "reference.json").read_text())
    (run,) = result["runs"]
    assert run["horizon"] == 1 and run["ours"]["steps"] == run["reference"]["steps"] == 25
    assert run["step_time_ratio_median"] > 1.0  # IPOPT's interior point is slower than one warm-started QP
    assert "| exp1-large-fast | 1 | reference |" in capsys.readouterr().out
