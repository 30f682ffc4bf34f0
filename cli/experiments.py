"""`fasm experiment`, `fasm reproduce` and `fasm scenarios`: runs of the deterministic simulator and its scenarios."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from fasm.cli.common import add_overrides, deprecated, overrides, progress, summary_text, warn_deprecated
from fasm.provenance import write_metrics


def cmd_experiment(args: argparse.Namespace) -> int:
    """Run one scenario closed loop and write its metrics and figures."""
    from fasm.evaluation.experiment import run_experiment
    from fasm.recorder.figures import write_figures
    from fasm.scenario import load_scenario

    scenario = load_scenario(args.scenario, overrides(args))
    out = Path(args.out or f"out/{scenario.name}")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = run_experiment(scenario, progress=progress(f"{scenario.name} ({scenario.cell.controller.kind}, N={scenario.cell.controller.horizon})"))
    write_metrics(out / "metrics.json", result.metrics, scenario)
    figures = write_figures(result, out)
    print(summary_text(result.metrics, time.perf_counter() - t0))
    print(f"wrote {out / 'metrics.json'} and {len(figures)} figures in {out}/")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    """Run the paper's experiments and write their tables."""
    from fasm.errors import ConfigError
    from fasm.evaluation.paper import RUNS, reproduce

    unknown = [w for w in args.which if w not in RUNS]
    if unknown:
        raise ConfigError(f"unknown experiment(s) {', '.join(unknown)}; choose from {', '.join(RUNS)}")
    reproduce(Path(args.out), args.which, progress_factory=progress)
    return 0


POLYSCOPE_JOINTS = ("Base", "Shoulder", "Elbow", "Wrist 1", "Wrist 2", "Wrist 3")


def start_joints_text(scenario: Any) -> str:
    """The joint angles to jog the arm to before `fasm up SCENARIO --plant ur` (the start pose the gateway checks),
    in degrees as PolyScope shows them and in radians, and the flange's pose in UR's base frame as PolyScope's Move
    tab shows it with no TCP offset (fasm.rotations: base is base_link turned by pi about z; joint angles
    are the same in both)."""
    import numpy as np

    from fasm.robot import JOINT_NAMES, ur5
    from fasm.scenario import initial_configuration
    from fasm.rotations import rotvec_from_rotation_matrix, ur_base_from_base_link

    robot = ur5()
    q = initial_configuration(scenario, robot)
    p_W, R_W = robot.frame_pose_W(q, "tool0")
    p_base, rotvec_base = ur_base_from_base_link(p_W, rotvec_from_rotation_matrix(R_W))
    task = scenario.task
    lines = [f"{scenario.name}: jog the arm to these joint angles before `fasm up {scenario.name} --plant ur`",
             f"(the task's start pose p_W = {list(task.start_position_m)} m, q_wxyz = {list(task.quat_wxyz)}, on the "
             "branch ik_seed_rad picks; the UR gateway checks the arm is there)",
             f"  {'PolyScope':9s} {'URDF joint':20s} {'[deg]':>9s} {'[rad]':>9s}"]
    lines += [f"  {ui:9s} {name:20s} {deg:9.2f} {rad:9.4f}"
              for ui, name, deg, rad in zip(POLYSCOPE_JOINTS, JOINT_NAMES, np.degrees(q), q)]
    x, y, z = (1e3 * p_base).tolist()
    rx, ry, rz = rotvec_base.tolist()
    lines.append(f"  tool flange (tool0) in UR base, as PolyScope's Move tab shows it with no TCP offset: X {x:.1f} mm, "
                 f"Y {y:.1f} mm, Z {z:.1f} mm, RX {rx:.4f} rad, RY {ry:.4f} rad, RZ {rz:.4f} rad")
    return "\n".join(lines)


def cmd_scenarios(args: argparse.Namespace) -> int:
    """`fasm scenarios list`: the built-in scenarios and cells; `fasm scenarios show NAME`: one's TOML."""
    import importlib.resources

    from fasm.cell import load_cell, load_cell_or_scenario
    from fasm.errors import ConfigError
    from fasm.scenario import builtin_names, builtin_scenarios, load_scenario

    root = importlib.resources.files("fasm.scenarios")
    name = getattr(args, "name", None)  # `show NAME`, or the deprecated --show NAME
    if name is not None and getattr(args, "start_joints", False):
        scenario = load_cell_or_scenario(name)[1]
        if scenario is None:
            raise ConfigError(f"{name} is a cell: it has no start pose (a scenario's [task] has one); the arm holds "
                              "the pose it is in, and `fasm goto X Y Z` gives it a goal")
        print(start_joints_text(scenario))
        return 0
    if name is not None:
        if name in builtin_names("cells") and name not in builtin_scenarios():
            load_cell(name)
            print((root / "cells" / f"{name}.toml").read_text(), end="")
            return 0
        load_scenario(name)  # the same error for an unknown name
        print((root / f"{name}.toml").read_text(), end="")
        return 0
    if args.action is None:
        warn_deprecated("`fasm scenarios` alone", "`fasm scenarios list`")
    for name in builtin_scenarios():
        print(f"{name:26s} {load_scenario(name).description}")
    print("\ncells (the deployment of a real cell; `fasm controller CELL`, `cell = \"NAME\"` in a scenario):")
    for name in builtin_names("cells"):
        print(f"{name:26s} {load_cell(name).description}")
    return 0


def add_experiment(sub: Any) -> None:
    """`fasm experiment` and `fasm reproduce`."""
    p = sub.add_parser("experiment", help="run one scenario in the simulator; write metrics.json and figures",
                       description="Run one scenario closed loop in the deterministic kinematic simulator, with an "
                       "obstacle-free twin run for the trigger moment, and write DIR/metrics.json and PNG figures.")
    p.add_argument("scenario", metavar="SCENARIO", help="a built-in scenario (`fasm scenarios list`) or a .toml file")
    add_overrides(p)
    p.add_argument("--delay-s", type=float, metavar="S", help="override the plant's actuation delay [s]")
    p.add_argument("--out", metavar="DIR", help="output folder (default: out/SCENARIO)")
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser("reproduce", help="run the paper's experiments and write the comparison tables",
                       description="Run Experiments 1-3 as docs/RESULTS.md reports them and write summary.json (with "
                       "its provenance), summary.md and the paper's figures side by side (exp1_h.png, "
                       "exp2_altitude_gamma.png, exp3_altitude_gamma.png) in DIR, with one sub-folder of metrics and "
                       "figures per run.")
    p.add_argument("which", nargs="*", default=[], metavar="EXP",
                   help="which experiments: exp1, exp2, exp3 (default: all)")
    p.add_argument("--out", default="out/paper", metavar="DIR", help="output folder")
    p.set_defaults(func=cmd_reproduce)


def add_scenarios(sub: Any) -> None:
    """`fasm scenarios list` and `fasm scenarios show NAME` (bare and with --show NAME: deprecated)."""
    p = sub.add_parser("scenarios", help="list the built-in scenarios and cells, or print one to edit",
                       description="List the built-in scenarios and cells; `fasm scenarios show NAME > my.toml` gives "
                       "a file to edit and run with `fasm experiment my.toml` (a scenario) or `fasm up my.toml "
                       "--plant ur` (a cell: the deployment configuration every service of a real cell reads).")
    actions = p.add_subparsers(dest="action", metavar="ACTION")
    actions.add_parser("list", help="the built-in scenarios and cells, one line each",
                       description="The built-in scenarios and cells, one line each.")
    show = actions.add_parser("show", help="print a built-in scenario's or cell's TOML, or a scenario's start joints",
                              description="Print a built-in scenario's or cell's TOML; with --start-joints, the joint "
                              "angles to jog a real arm to before `fasm up SCENARIO --plant ur`.")
    show.add_argument("name", metavar="NAME", help="a built-in scenario or cell (`fasm scenarios list`); with "
                      "--start-joints also a scenario .toml file")
    show.add_argument("--start-joints", action="store_true", help="print the scenario's start joint angles instead "
                      "(its task's start pose on the branch ik_seed_rad picks, which the UR gateway checks the arm "
                      "is at), in degrees as PolyScope shows them and in radians, and the flange's pose in UR's base "
                      "frame")
    deprecated(p, "--show", "fasm scenarios show NAME", "name", metavar="NAME")
    p.set_defaults(func=cmd_scenarios)
