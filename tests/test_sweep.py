"""Sweeps: the same seed gives the same table, a stopped sweep resumes, escapability and the report's arithmetic."""

from __future__ import annotations

import csv
import dataclasses
import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fasm.cli import main
from fasm.errors import ConfigError
from fasm.robot import ur5
from fasm.scenario import ObstacleSettings
from fasm.scenario import load_scenario
from fasm.metrics import compute_metrics
from fasm.evaluation.experiment import simulate
from fasm.evaluation.escapability import inescapable_reason, point_speed_bounds
from fasm.evaluation.sweep import controller_scenario, draw_run, nominal_motion, read_csv, run_sweep
from fasm.evaluation.sweep_file import Range, load_sweep, sweep_from_dict
from fasm.evaluation.sweep_report import band_of, summarise, summary_markdown, timing_table, wilson_interval
from sweep_helpers import CASES, assert_same_draws, load_case

SMALL = """
name = "small"
base = "exp1-large-fast"
duration_s = 3.0
runs = 3
seed = 7
goal_tolerance_m = 0.2

[obstacles]
count = [1, 2]
speed_m_s = [0.05, 0.4]
radius_m = [0.05, 0.15]
approach_time_s = [0.5, 2.5]
miss_distance_m = [0.0, 0.05]

[sensor]
rate_hz = [20.0, 40.0]
noise_std_m = [0.0, 0.003]
latency_s = [0.0, 0.03]

[plant]
delay_s = [0.0, 0.05]
kinds = ["ideal", "ur"]

[[controllers]]
kind = "fasm"
horizon = 1

[[controllers]]
label = "dc"
kind = "mpc-dc"
horizon = 1
"""


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("sweep") / "small.toml"
    path.write_text(SMALL)
    return path


@pytest.fixture(scope="module")
def first_run(small, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("first")
    outcome = run_sweep(load_sweep(str(small)), out, workers=2)
    assert outcome.complete and outcome.ran == 6
    return out


def test_the_same_seed_gives_the_same_table_whatever_the_workers(small, first_run, tmp_path):
    outcome = run_sweep(load_sweep(str(small)), tmp_path, workers=1)
    assert (tmp_path / "runs.csv").read_bytes() == (first_run / "runs.csv").read_bytes()
    rows = read_csv(tmp_path / "runs.csv")
    assert [(int(r["run"]), r["controller"]) for r in rows] == [(i, c) for i in range(3) for c in ("fasm-N1", "dc")]
    assert {r["seed"] for r in rows} == {"7"}
    assert len(outcome.timings) == 6 and all(t["wall_s"] > 0 for t in outcome.timings)
    # A different seed is a different sweep.
    other = run_sweep(dataclasses.replace(load_sweep(str(small)), seed=8, runs=1), tmp_path / "other", workers=1)
    assert other.rows[0]["max_speed_m_s"] != outcome.rows[0]["max_speed_m_s"]


def test_a_stopped_sweep_resumes_without_redoing_finished_runs(small, first_run, tmp_path):
    spec = load_sweep(str(small))
    partial = run_sweep(spec, tmp_path, workers=1, limit=2)
    assert partial.ran == 2 and not partial.complete
    with (tmp_path / "records.jsonl").open("a") as f:
        f.write('{"row": {"run": 2, "contr')  # a write cut short by the stop
    resumed = run_sweep(spec, tmp_path, workers=2)
    assert resumed.ran == 4 and resumed.complete
    assert (tmp_path / "runs.csv").read_bytes() == (first_run / "runs.csv").read_bytes()
    assert run_sweep(spec, tmp_path, workers=1).ran == 0  # nothing left to do


def test_a_folder_of_another_sweep_is_refused(small, first_run):
    changed = dataclasses.replace(load_sweep(str(small)), seed=99)
    with pytest.raises(ConfigError, match="different sweep"):
        run_sweep(changed, first_run, workers=1)


def test_the_command_writes_table_summary_and_figures(small, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["sweep", str(small), "--runs", "2", "--workers", "1", "--out", str(out)]) == 0
    for name in ("runs.csv", "timing.csv", "summary.md", "summary.json", "collision_rate.png", "distributions.png"):
        assert (out / name).stat().st_size > 0, name
    steal = [t["cpu_steal_percent"] for t in read_csv(out / "timing.csv")]
    assert len(steal) == len(read_csv(out / "runs.csv")) and all(v == "" or 0.0 <= float(v) <= 100.0 for v in steal)
    printed = capsys.readouterr().out
    assert "Recommended FASM configuration" in printed and "| dc |" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["controllers"]["dc"]["runs"] == 2
    assert summary["provenance"]["config_sha256"] and summary["provenance"]["git_commit"]
    assert summary["computed_runs"] == 4 and summary["computed_in_s"] > 0  # 2 runs x 2 controllers, none resumed
    assert " 4 runs computed in " in (out / "summary.md").read_text().splitlines()[0]
    assert main(["sweep", str(small), "--replay", "1", "--controller", "dc", "--out", str(out)]) == 0
    replayed = json.loads((out / "replay-1-dc" / "metrics.json").read_text())
    row = [r for r in read_csv(out / "runs.csv") if r["run"] == "1" and r["controller"] == "dc"][0]
    assert replayed["min_h_m"] == pytest.approx(float(row["min_h_m"]), abs=1e-9)  # the replay is that run


@pytest.mark.parametrize("change, message", [
    ("runs = 3\nrunz = 4", "unknown key"),
    ("[obstacles]\nspeed_m_s = [0.5, 0.1]", "low <= high"),
    ("[[controllers]]\nkind = \"pid\"", "choose one of"),
    ("[obstacles]\napproach_time_s = [1.0, 9.0]", "after the run ends"),
    ("[sensor]\nrate_hz = [0.0, 10.0]", "rate_hz"),
    ("[[controllers]]\nkind = \"fasm\"\nsolver = \"osqp\"", "solver"),
])
def test_bad_sweep_files_say_what_is_wrong(tmp_path, change, message):
    text = SMALL
    section = change.split("\n")[0]
    if section.startswith("[") and section in text:
        text = text.replace(section, change, 1)
        key = change.split("\n")[1].split("=")[0].strip()
        # drop the old line of that key in the section
        lines, seen = [], False
        for line in text.splitlines():
            if line.startswith(key + " ") and seen:
                continue
            seen |= line.startswith(key + " ")
            lines.append(line)
        text = "\n".join(lines)
    else:
        text = text.replace("runs = 3", change, 1) if "runs" in change else text + "\n" + change
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_sweep(str(path))


@pytest.mark.parametrize("section, key, value, message", [
    ("controllers", "horizon", 0, r"\[controllers\[0\]\] horizon=0: expected a whole number of steps from 1 to 50"),
    ("controllers", "p_gamma", -1.0, r"\[controllers\[0\]\] p_gamma=-1\.0: expected a positive finite number"),
    ("controllers", "robot_model", "mesh", r"\[controllers\[0\]\] robot_model='mesh': choose one of points, body"),
    ("controllers", "horizon", 1.5, r"controllers\[0\]\.horizon = 1\.5: expected a whole number"),
    ("obstacles", "count", [1, 9], r"\[obstacles\] count = \[1, 9\]: expected 1 <= low <= high <= 8"),
    ("obstacles", "count", 1.5, r"obstacles\.count = 1\.5: expected a whole number or a range \[low, high\]"),
    ("sensor", "noise_std_m", [0.0, 0.2], r"\[sensor\] noise_std_m = \[0\.0, 0\.2\]: expected 0 <= low <= high <= 0\.1"),
    ("sensor", "rate_hz", 1.0, r"\[observer\] gives no error bound at 1 Hz measurements"),
    ("plant", "kinds", ["ideal", "real"], r"\[plant\] kinds = \['ideal', 'real'\]: expected a list of ideal, ur"),
    ("", "runs", 0, r"\[sweep\] runs = 0: expected a whole number >= 1"),
    ("", "goal_tolerance_m", 2.0, r"\[sweep\] goal_tolerance_m = 2\.0: expected 0\.0001 <= value <= 1"),
])
def test_a_sweep_files_values_are_checked_as_its_runs_use_them(section, key, value, message):
    """Each table read as a scenario's are, each controller checked as the run's MPCConfig, each end of the sensor's
    rates as the base scenario's cell: the message names the file and the key."""
    data = tomllib.loads(SMALL)
    table = data if not section else data["controllers"][0] if section == "controllers" else data[section]
    table[key] = value
    with pytest.raises(ConfigError, match="^w\\.toml: " + message):
        sweep_from_dict(data, "w.toml")


def test_a_sweep_file_of_one_controller_takes_the_documented_defaults():
    spec = sweep_from_dict({"controllers": [{}]}, "sweeps/m.toml")
    assert (spec.name, spec.base, spec.duration_s, spec.runs, spec.seed) == ("m", "exp1-large-fast", 10.0, 100, 0)
    assert spec.obstacle_count == (1, 3) and spec.speed_m_s == Range(0.0, 0.5) and spec.sensor_rate_hz == Range(25.0, 25.0)
    assert spec.plants == ("ideal", "ur") and spec.goal_tolerance_m == 0.1 and not spec.escapable_only
    (choice,) = spec.controllers
    assert (choice.label, choice.kind, choice.horizon, choice.p_gamma, choice.solver) == ("fasm-N1", "fasm", 1, None, "qp")


def test_point_speed_bounds_hold_in_any_configuration():
    robot = ur5()
    bounds = point_speed_bounds(robot, 0.6)
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(200):
        q = rng.uniform(-np.pi, np.pi, 6)
        u = rng.choice([-0.6, 0.6], 6) * rng.uniform(0.5, 1.0, 6)
        speed = np.linalg.norm(robot.point_positions(q + 1e-7 * u) - robot.point_positions(q), axis=1) / 1e-7
        assert np.all(speed <= bounds + 1e-6)
        worst = max(worst, float(np.max(speed / np.maximum(bounds, 1e-9))))
    assert worst > 0.5  # and it is not a uselessly loose bound
    assert bounds[1] == 0.0  # the shoulder point lies on the pan axis: it cannot move


def test_escapability(small):
    spec = load_sweep(str(small))
    robot = ur5()
    nominal = nominal_motion(spec, robot)
    bounds = point_speed_bounds(robot, 0.6)
    run = draw_run(spec, nominal, 0)
    points0 = nominal.points_W[0]
    on_shoulder = run.scenario.replace(obstacles=(ObstacleSettings(0.1, tuple(points0[1] + [0.5, 0, 0]), (-0.5, 0.0, 0.0)),))
    assert "barrier point 1" in inescapable_reason(on_shoulder, points0, bounds)
    far = run.scenario.replace(obstacles=(ObstacleSettings(0.1, (3.0, 3.0, 3.0), (0.0, 0.0, 0.0)),))
    assert inescapable_reason(far, points0, bounds) is None
    at_the_hand = run.scenario.replace(obstacles=(ObstacleSettings(0.05, tuple(points0[0] + [0.5, 0, 0]), (-0.1, 0.0, 0.0)),))
    assert inescapable_reason(at_the_hand, points0, bounds) is None  # the hand moves faster than 0.1 m/s


def test_runs_are_drawn_from_seed_and_index_alone_and_aimed_at_the_arm(small):
    spec = load_sweep(str(small))
    nominal = nominal_motion(spec)
    later = draw_run(spec, nominal, 2)
    for i in (1, 0):
        draw_run(spec, nominal, i)
    assert draw_run(spec, nominal, 2) == later
    for i in range(3):
        run = draw_run(spec, nominal, i)
        assert 1 <= len(run.scenario.obstacles) <= 2
        for o in run.scenario.obstacles:
            centres = o.positions_at(nominal.t_s)
            miss = np.min(np.linalg.norm(nominal.points_W - centres[:, None], axis=-1))
            assert miss <= 0.05 + 0.4 * 0.04  # crosses some point's path within the miss distance (one step apart)
            assert 0.05 - 1e-6 <= np.linalg.norm(o.velocity_m_s) <= 0.4 + 1e-6


def test_report_arithmetic():
    lo, hi = wilson_interval(0, 100)
    assert lo == 0.0 and hi == pytest.approx(0.037, abs=1e-3)
    lo, hi = wilson_interval(50, 100)
    assert (lo, hi) == pytest.approx((0.404, 0.596), abs=1e-3)
    assert [band_of(v) for v in (0.0, 0.05, 0.0501, 0.15, 0.151, 0.5, 0.9)] == [0, 0, 1, 2, 3, 5, 5]
    # The body collides where the points do, and d's body also in run 2 where its points clear; f's base is hit in
    # run 3 (inescapable), and d overshoots the joint box in run 0.
    rows = [{"run": i, "controller": c, "kind": k, "escapable": i != 3, "collided": hit, "max_speed_m_s": v,
             "collided_points": hit and i != 2, "collided_fixed_link": c == "f" and i == 3,
             "joint_box_overshoot": c == "d" and i == 0, "min_body_clearance_m": -0.005 if hit else 0.03,
             "min_h_m": -0.01 if hit else 0.05, "time_to_goal_s": None if hit else 5.0, "infeasible_steps": 0}
            for i, v in enumerate((0.1, 0.1, 0.3, 0.3))
            for c, k, hit in (("f", "fasm", i == 3), ("d", "mpc-dc", i in (1, 2)))]
    s = summarise(rows, [], ["f", "d"])
    assert s["controllers"]["f"]["collisions_escapable"] == 0 and s["controllers"]["f"]["collision_runs_inescapable"] == [3]
    assert s["controllers"]["d"]["collision_runs_escapable"] == [1, 2]
    assert s["controllers"]["d"]["bands"][1] == {"runs": 2, "collisions": 1, "rate": 0.5, "ci95": list(wilson_interval(1, 2)),
                                                 "collisions_points": 1, "rate_points": 0.5,
                                                 "ci95_points": list(wilson_interval(1, 2))}
    assert s["controllers"]["d"]["bands"][4]["collisions"] == 1 and s["controllers"]["d"]["bands"][4]["collisions_points"] == 0
    assert s["controllers"]["d"]["collisions_points_escapable"] == 1 and s["controllers"]["d"]["collisions_escapable"] == 2
    assert s["controllers"]["f"]["collisions_fixed_link"] == 1 and s["controllers"]["d"]["collisions_fixed_link"] == 0
    assert s["controllers"]["d"]["joint_box_overshoots"] == 1 and s["controllers"]["f"]["joint_box_overshoots"] == 0
    assert s["controllers"]["d"]["median_min_body_clearance_m"] == pytest.approx(-0.005)
    factors = {"sensor_noise_m": 0.0, "delay_s": 0.0, "sensor_rate_hz": 25.0, "sensor_latency_s": 0.0, "n_obstacles": 1,
               "plant": "ideal", "starts_inside_margin": False}
    text = summary_markdown("t", 0, s, "fasm sweep t", [{**r, **factors} for r in rows])
    assert "| d | 4 | 3 | 2 | 66.7 % [20.8, 93.9] | 2 | 1 | 0 | 1 | -0.50 |" in text
    assert "the barrier points' verdict" in text
    assert s["recommended"]["controller"] == "f"
    assert s["recommended"]["versus_mpc_dc_by_band"]["0.05-0.10"] == "lower"
    assert s["recommended"]["versus_mpc_dc_by_band"]["0.10-0.15"] == "no runs"


def test_the_timing_table_counts_the_runs_whose_p99_misses_the_period():
    rows = [{"run": i, "controller": "f", "n_obstacles": n} for i, n in enumerate((1, 1, 3, 3, 3))]
    timings = [{"run": i, "controller": "f", "step_p99_ms": p} for i, p in enumerate((1.0, 3.0, 10.0, 50.0, 90.0))]
    lines = timing_table(rows, timings, ["f"])
    assert "| controller | 1 obstacle | 3 obstacles |" in lines
    assert "| f | 2.0 / 2.8 / 3.0; 0 of 2 over | 50.0 / 82.0 / 90.0; 2 of 3 over |" in lines
    # A run without a timing, and a controller without runs, give no numbers rather than NaN.
    timings[0]["step_p99_ms"] = ""
    lines = timing_table(rows + [{"run": 0, "controller": "g", "n_obstacles": 1}], timings, ["f", "g"])
    assert "| f | 3.0 / 3.0 / 3.0; 0 of 1 over | 50.0 / 82.0 / 90.0; 2 of 3 over |" in lines
    assert "| g | - | - |" in lines
    assert not any("hypervisor" in line for line in lines)  # folders of older builds have no steal column


def test_the_timing_table_says_which_runs_the_machine_slowed():
    rows = [{"run": i, "controller": "f", "n_obstacles": 1} for i in range(4)]
    timings = [{"run": i, "controller": "f", "step_p99_ms": 1.0, "cpu_steal_percent": v}
               for i, v in enumerate((0.5, 1.5, 12.0, ""))]
    lines = timing_table(rows, timings, ["f"])
    assert "median 1.5 %, max 12.0 %, 1 of 3 runs over 5 %" in lines[-1]
    assert "| f | 1.0 / 1.0 / 1.0; 0 of 4 over |" in lines  # no step_max_ms column: no longest step
    assert "longest" not in lines[1]
    timings[2]["step_max_ms"] = 61.25
    lines = timing_table(rows, timings, ["f"])
    assert "| f | 1.0 / 1.0 / 1.0; 0 of 4 over; longest step 61.2 |" in lines
    assert "(of the 1 runs whose timing.csv row has it)" in lines[1]  # a folder resumed across builds


def test_sweep_diff_compares_two_folders_run_for_run(first_run, tmp_path, capsys):
    other = tmp_path / "other"
    other.mkdir()
    (other / "timing.csv").write_bytes((first_run / "timing.csv").read_bytes())
    with open(first_run / "runs.csv", newline="") as f:
        reader = csv.DictReader(f)
        columns, rows = reader.fieldnames, list(reader)
    for r in rows:  # run 1 of fasm-N1: a collision verdict flipped and min h moved by 2 mm
        if r["run"] == "1" and r["controller"] == "fasm-N1":
            r["collided"] = str(int(r["collided"] in ("0", "False")))
            r["min_h_m"] = repr(float(r["min_h_m"]) + 0.002)
    with open(other / "runs.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    assert main(["sweep-diff", str(first_run), str(other)]) == 0
    printed = capsys.readouterr().out
    assert "| fasm-N1 | 3 | 1 (runs 1) | 1 / 1 | 2.00 |" in printed
    assert "| dc | 3 | 0 | 0 / 0 | 0.00 |" in printed
    assert main(["sweep-diff", str(first_run), str(other), "--fail-on-diff"]) == 1
    assert "1 collision verdicts differ" in capsys.readouterr().err
    assert main(["sweep-diff", str(first_run), str(first_run), "--fail-on-diff"]) == 0
    capsys.readouterr()
    assert main(["sweep-diff", str(first_run), str(tmp_path / "missing")]) != 0
    assert "missing/runs.csv not found: give two folders written by `fasm sweep`" in capsys.readouterr().err


def test_a_changed_controller_is_run_again_and_the_others_are_kept(small, first_run, tmp_path):
    import shutil

    shutil.copytree(first_run, tmp_path / "out")
    spec = load_sweep(str(small))
    changed = dataclasses.replace(spec, controllers=(spec.controllers[0], dataclasses.replace(spec.controllers[1], horizon=2)))
    outcome = run_sweep(changed, tmp_path / "out", workers=1)
    assert outcome.ran == 3  # "dc" had a new definition: its three runs again, fasm-N1's kept
    assert all(r["horizon"] == 2 for r in outcome.rows if r["controller"] == "dc")
    lines = (tmp_path / "out" / "records.jsonl").read_text().splitlines()
    assert len(lines) == 9  # the old records of "dc" are still in the file


def test_distributions_from_pairs_the_runs_of_two_sweeps_and_runs_the_nonlinear_reference(small, first_run, tmp_path):
    paired = tmp_path / "paired.toml"
    paired.write_text(f'name = "paired"\ndistributions_from = "{small}"\nruns = 1\n\n'
                      '[[controllers]]\nkind = "fasm"\nhorizon = 1\nsolver = "nonlinear"\n')
    spec = load_sweep(str(paired))
    assert spec.fingerprint() == load_sweep(str(small)).fingerprint()
    outcome = run_sweep(spec, tmp_path / "out", workers=1)
    row = outcome.rows[0]
    assert row["controller"] == "fasm-N1-nonlinear" and row["solver"] == "nonlinear"
    ours = [r for r in read_csv(first_run / "runs.csv") if r["run"] == "0" and r["controller"] == "fasm-N1"][0]
    assert row["max_speed_m_s"] == pytest.approx(float(ours["max_speed_m_s"]), abs=1e-9)  # the same scenario
    assert row["max_abs_joint_velocity"] <= 0.6 + 1e-9


def test_ctrl_c_stops_the_sweep_keeping_every_finished_run(small, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    spec_path = tmp_path / "longer.toml"
    spec_path.write_text(small.read_text().replace("runs = 3", "runs = 6"))  # 12 records: stopped after 4
    out = tmp_path / "out"
    # The handler is set explicitly: a shell's background job starts with SIGINT ignored.
    code = "import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); from fasm.cli import main; sys.exit(main(sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", code, "sweep", str(spec_path), "--workers", "2", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    records = out / "records.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not records.exists() or len(records.read_text().splitlines()) < 4):
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "run the same command to resume" in err
    kept = [json.loads(line) for line in records.read_text().splitlines()]
    assert 4 <= len(kept) < 12
    resumed = run_sweep(load_sweep(str(spec_path)), out, workers=2)
    assert resumed.complete and resumed.ran == 12 - len(kept)


def test_the_builtin_sweeps_load_and_share_the_safety_sweeps_scenarios_where_they_say_so():
    from fasm.evaluation.sweep_file import builtin_sweeps

    assert {"safety", "slow", "reference"} <= set(builtin_sweeps())
    safety, slow, reference = (load_sweep(n) for n in ("safety", "slow", "reference"))
    assert safety.runs >= 1000 and slow.runs >= 1000
    assert reference.fingerprint() == safety.fingerprint()  # run i is the same scenario in both
    assert slow.speed_m_s.hi == 0.15 and slow.radius_m == safety.radius_m
    assert {c.solver for c in reference.controllers} == {"qp", "nonlinear"}


def test_escapable_only_runs_the_escapable_runs_alone_and_draws_the_same_scenarios(small, first_run, tmp_path):
    text = small.read_text().replace("runs = 3", "runs = 3\nescapable_only = true", 1)
    only = tmp_path / "only.toml"
    only.write_text(text)
    spec = load_sweep(str(only))
    assert spec.escapable_only and spec.fingerprint() == load_sweep(str(small)).fingerprint()
    everything = read_csv(first_run / "runs.csv")
    escapable = sorted({int(r["run"]) for r in everything if r["escapable"] == "1"})
    outcome = run_sweep(spec, tmp_path / "out", workers=1)
    assert outcome.complete and outcome.ran == 2 * len(escapable)
    assert sorted({int(r["run"]) for r in outcome.rows}) == escapable
    mine = {(r["run"], r["controller"]): r for r in read_csv(tmp_path / "out" / "runs.csv")}
    for r in everything:  # the same run, the same row
        if r["escapable"] == "1":
            assert mine[(r["run"], r["controller"])]["min_h_m"] == r["min_h_m"]
    only.write_text(text.replace("escapable_only = true", "escapable_only = 1"))
    with pytest.raises(ConfigError, match="escapable_only"):
        load_sweep(str(only))


def test_the_n10_sweep_draws_the_slow_remedies_runs():
    n10, remedies = load_sweep("slow-remedies-n10"), load_sweep("slow-remedies")
    assert n10.escapable_only and n10.fingerprint() == remedies.fingerprint()
    assert [c.horizon for c in n10.controllers] == [10]


def test_the_safety_remedies_sweep_draws_the_safety_sweeps_runs():
    safety, remedies = load_sweep("safety"), load_sweep("safety-remedies")
    assert remedies.base == "exp1-large-fast-remedies" and remedies.runs == safety.runs and remedies.seed == safety.seed
    assert_same_draws(safety, remedies)


def test_an_exported_run_is_the_scenario_the_sweep_ran(small, first_run, tmp_path, capsys):
    """`fasm sweep --export RUN` writes a scenario file that `fasm experiment` runs to the sweep's row."""
    rows = {(int(r["run"]), r["controller"]): r for r in read_csv(first_run / "runs.csv")}
    for run, label in ((0, "fasm-N1"), (2, "dc")):
        assert main(["sweep", str(small), "--export", str(run), "--controller", label, "--out", str(tmp_path)]) == 0
        path = tmp_path / f"run-{run}-{label}.toml"
        assert str(path) in capsys.readouterr().out
        scenario = load_scenario(str(path))
        m = compute_metrics(scenario, simulate(scenario), None)
        row = rows[(run, label)]
        assert m["collided"] == bool(int(row["collided"])) and m["min_h_m"] == pytest.approx(float(row["min_h_m"]), abs=1e-8)
    assert main(["sweep", str(small), "--export", "3", "--out", str(tmp_path)]) != 0
    assert "run 3 is not in sweep small (runs 0 to 2)" in capsys.readouterr().err


# The cases of tests/cases/ and the built-in sweep runs they were exported from: (case, sweep, controller label, run).
DRAWN_CASES = {
    "slow-remedies": [("obstacle-at-the-hand-of-a-ur-plant", "fasm-N5-P1000-options", 239),
                      ("joint-box-corner-1", "fasm-N5-P1000-options", 60),
                      ("joint-box-corner-2", "fasm-N5-P1000-options", 528),
                      ("joint-box-corner-3", "fasm-N5-P1000-options", 606),
                      ("joint-box-carried-past", "fasm-N5-P1000-options", 407),
                      ("three-obstacles-hard-stretch", "fasm-N5-P1000-options", 663),
                      ("three-obstacles-infeasible-stretch", "fasm-N5-P1000-options", 368),
                      ("long-fallback-stretch", "fasm-N5-P1000-options", 522),
                      ("fallback-keeps-the-sphere-n1", "fasm-N1-P2000-options", 957)],
    "safety-remedies": [("fallback-keeps-the-sphere-n5", "fasm-N5-P1000-options", 821)],
}


@pytest.mark.parametrize("sweep", sorted(DRAWN_CASES))
def test_the_sweeps_still_draw_the_cases_the_tests_pin(sweep):
    """Each case file is the scenario its sweep run gives its controller (name and description aside): a change to
    the draws shows here, while the tests of the cases keep their case. The cases keep the barrier points (the
    options' tests are of the points' barriers), whatever robot model the sweep's controller has."""
    spec = load_sweep(sweep)
    nominal = nominal_motion(spec)
    choices = {c.label: c for c in spec.controllers}
    for case, label, run in DRAWN_CASES[sweep]:
        pinned = load_case(case)
        drawn = controller_scenario(draw_run(spec, nominal, run), choices[label])
        drawn = drawn.replace(controller=dataclasses.replace(drawn.cell.controller, robot_model=pinned.cell.controller.robot_model))
        assert drawn.replace(name=pinned.name, description=pinned.description) == pinned, case


def test_every_case_file_has_a_header_and_a_draw():
    files = {p.stem for p in CASES.glob("*.toml")}
    drawn = {case for cases in DRAWN_CASES.values() for case, _, _ in cases}
    assert drawn <= files
    for name in drawn:
        text = (CASES / f"{name}.toml").read_text()
        assert text.startswith("# ") and f'name = "{name}"' in text

