"""`fasm sweep`, `fasm sweep-diff` and `fasm escape`: the Monte-Carlo sweeps, their comparison and the escape oracle."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fasm.cli.common import deprecated, summary_text, warn_deprecated

if TYPE_CHECKING:
    from fasm.evaluation.sweep_file import SweepSpec


def cmd_sweeps(args: argparse.Namespace) -> int:
    """`fasm sweeps list`: the built-in sweeps, one line each; `fasm sweeps show NAME`: that sweep's TOML."""
    import importlib.resources

    from fasm.evaluation.sweep_file import builtin_sweeps, load_sweep

    if args.action == "list":
        for name in builtin_sweeps():
            print(f"{name:12s} {' '.join(load_sweep(name).description.split())}")
        return 0
    load_sweep(args.name)  # the same error for an unknown name
    print((importlib.resources.files("fasm.scenarios") / "sweeps" / f"{args.name}.toml").read_text(), end="")
    return 0


def _export_or_replay(args: argparse.Namespace, spec: SweepSpec, out: Path) -> None:
    """--export RUN: the run as a scenario file; --replay RUN: the run rerun with its figures."""
    from fasm.evaluation.sweep import export_run, replay
    from fasm.recorder.figures import write_figures

    label = args.controller or spec.controllers[0].label  # of the one run --export or --replay names
    if args.export is not None:
        text = export_run(spec, args.export, label, args.sweep)
        out.mkdir(parents=True, exist_ok=True)
        path = out / f"run-{args.export}-{label}.toml"
        path.write_text(text)
        print(f"wrote {path}: run it with `fasm experiment {path}`, or edit it first")
        return
    result = replay(spec, args.replay, label)
    folder = out / f"replay-{args.replay}-{label}"
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "metrics.json").write_text(json.dumps(result.metrics, indent=2) + "\n")
    figures = write_figures(result, folder)
    print(summary_text(result.metrics))
    print(f"wrote {folder / 'metrics.json'} and {len(figures)} figures in {folder}/")


def _run(args: argparse.Namespace, spec: SweepSpec, out: Path) -> int:
    """The whole sweep into `out` (resumed from what it holds unless --fresh), then its report."""
    import shutil

    from fasm.evaluation.sweep import run_sweep
    from fasm.evaluation.sweep_report import write_report

    if args.fresh and out.exists():
        shutil.rmtree(out)
    which = " (the escapable ones only)" if spec.escapable_only else ""
    where = f" on the Dask cluster at {args.scheduler}" if args.scheduler else ""
    print(f"fasm sweep: {spec.name}, {spec.runs} runs{which} x {len(spec.controllers)} controllers, seed {spec.seed}, "
          f"into {out}/{where}", flush=True)
    try:
        outcome = run_sweep(spec, out, args.workers, print_progress, scheduler=args.scheduler)
    except KeyboardInterrupt:
        print(f"fasm sweep: stopped; the finished runs are kept in {out}/records.jsonl; run the same command to resume",
              file=sys.stderr)
        return 130
    command = f"fasm sweep {args.sweep}" + (f" --runs {args.runs}" if args.runs is not None else "")
    summary = write_report(out, spec.name, spec.seed, outcome.rows, outcome.timings, [c.label for c in spec.controllers], command,
                           computed=(outcome.ran, outcome.wall_s))
    report = (out / "summary.md").read_text()
    headline = report.split("\nBy ", 1)[0].rstrip()  # the rates; the factor tables and run lists stay in the file
    recommended = [line for line in report.splitlines() if line.startswith("Recommended")]
    print("\n".join([headline, ""] + recommended))
    print(f"fasm sweep: {outcome.ran} runs computed in {outcome.wall_s:.0f} s ({len(outcome.rows) - outcome.ran} resumed); "
          f"wrote {out}/runs.csv, timing.csv, summary.md, summary.json, collision_rate.png, distributions.png")
    return 0 if summary else 1


def cmd_sweep(args: argparse.Namespace) -> int:
    """List, show, export or replay a sweep's run, or run the sweep."""
    import dataclasses

    from fasm.errors import ConfigError
    from fasm.evaluation.sweep_file import load_sweep

    if args.list or (args.show and args.sweep is not None):  # the deprecated --list and NAME --show
        return cmd_sweeps(argparse.Namespace(action="list" if args.list else "show", name=args.sweep))
    if args.sweep is None:
        raise ConfigError("name a sweep: a built-in one (`fasm sweeps list`) or a .toml file")
    spec = load_sweep(args.sweep)
    if args.runs is not None:
        if args.runs < 1:
            raise ConfigError(f"--runs {args.runs}: expected a whole number >= 1")
        spec = dataclasses.replace(spec, runs=args.runs)
    out = Path(args.out or f"out/sweep-{spec.name}")
    if args.export is not None or args.replay is not None:
        _export_or_replay(args, spec, out)
        return 0
    return _run(args, spec, out)


def cmd_sweep_diff(args: argparse.Namespace) -> int:
    """Compare two sweep folders run for run."""
    from fasm.evaluation.sweep_report import compare_sweeps

    text, differing = compare_sweeps(Path(args.a), Path(args.b))
    print(text, end="")
    if args.fail_on_diff and differing:
        print(f"fasm sweep-diff: {differing} collision verdicts differ between {args.a} and {args.b}", file=sys.stderr)
        return 1
    return 0


def _escape_file(args: argparse.Namespace, sweep: str) -> Path:
    """The JSON file `fasm escape` merges into: escape.json (escape-points.json with --robot-model points,
    -held before .json with --hold-until-seen) in --out DIR,
    or the file --out names (the old spelling, deprecated)."""
    name = f"escape{'-points' if args.robot_model == 'points' else ''}{'-held' if args.hold_until_seen else ''}.json"
    if args.out is None:
        return Path(f"out/sweep-{sweep}") / name
    if args.out.endswith(".json"):
        warn_deprecated("--out FILE.json", f"--out DIR (the file is DIR/{name})")
        return Path(args.out)
    return Path(args.out) / name


def cmd_escape(args: argparse.Namespace) -> int:
    """Search escapes for sweep runs and merge the results into the JSON file."""
    from fasm.errors import ConfigError
    from fasm.evaluation.escape import ESCAPE_SHOWN, NOT_ESCAPABLE, UNDECIDED, EscapeSettings, collided_runs, escape_runs
    from fasm.evaluation.sweep_file import load_sweep

    spec = load_sweep(args.sweep)
    table = Path(args.table or f"out/sweep-{spec.name}/runs.csv")
    runs = sorted(set(args.runs) | set(collided_runs(table, args.collided_in, args.robot_model) if args.collided_in else set()))
    if not runs:
        raise ConfigError("no runs: give run indices, or --collided-in LABEL for the escapable runs where LABEL collided")
    settings = EscapeSettings(guesses=tuple(args.guesses.split(",")), max_cpu_time_s=args.max_cpu_s,
                              hold_until_seen=args.hold_until_seen, robot_model=args.robot_model)
    out = _escape_file(args, spec.name)
    # Results accumulate in one file, a run's newest result replacing its older one.
    old = json.loads(out.read_text())["runs"] if out.exists() else []
    print(f"fasm escape: {spec.name}, {len(runs)} runs: {' '.join(map(str, runs))}; an escape is shown only by a clean replay", flush=True)
    results = escape_runs(spec, runs, settings, lambda r: print(r.line(), flush=True))
    new = {r.run: r.to_json(not args.no_commands) for r in results}
    records = sorted([r for r in old if r["run"] not in new] + list(new.values()), key=lambda r: r["run"])
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"sweep": spec.name, "seed": spec.seed, "runs": records}, indent=1) + "\n")
    shown = [r.run for r in results if r.verdict == ESCAPE_SHOWN]
    undecided = [r.run for r in results if r.verdict == UNDECIDED]
    fixed = [r.run for r in results if r.verdict == NOT_ESCAPABLE]
    print(f"fasm escape: escape shown in {len(shown)} of {len(results)} runs; undecided: {' '.join(map(str, undecided)) or 'none'}"
          + (f"; not escapable (a fixed link is hit): {' '.join(map(str, fixed))}" if fixed else ""))
    print(f"wrote {out}")
    return 0


def add_sweep(sub: Any) -> None:
    """`fasm sweep` and `fasm sweep-diff`."""
    p = sub.add_parser("sweep", help="Monte-Carlo safety sweep: many random scenarios, every controller on each",
                       description="Run a sweep file's randomised scenarios (obstacle speed, direction, size, number, "
                       "timing, sensor rate/noise/latency, actuation delay, plant) with every controller it names, in "
                       "parallel, and write DIR/runs.csv (one row a run; the same seed gives the same table), "
                       "timing.csv, summary.md/json (collision rate by obstacle-speed band with 95 % intervals, the "
                       "recommended FASM configuration, the runs that collided) and figures. Stopped (Ctrl-C), it "
                       "resumes from DIR on the same command. With --scheduler the runs are computed on a Dask "
                       "cluster (`dask scheduler` on one machine, `dask worker tcp://HOST:8786` on each; every "
                       "worker must have the same FASM installed, which the sweep checks before it starts).")
    p.add_argument("sweep", nargs="?", metavar="SWEEP", help="a built-in sweep (`fasm sweeps list`) or a sweep .toml file")
    deprecated(p, "--list", "fasm sweeps list", "list", nargs=0, const=True)
    deprecated(p, "--show", "fasm sweeps show NAME", "show", nargs=0, const=True)
    p.add_argument("--runs", type=int, metavar="N", help="override the sweep file's number of runs")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N", help="local processes (default: one per core)")
    where.add_argument("--scheduler", metavar="ADDRESS", help="compute the runs on the Dask cluster whose scheduler is "
                       "at ADDRESS (tcp://HOST:8786) instead of local processes; its workers must run the same FASM "
                       "(version, source and libraries; install it there with the cluster extra, "
                       "`pip install -e '.[cluster]'`)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: out/sweep-NAME)")
    p.add_argument("--fresh", action="store_true", help="discard what DIR holds instead of resuming")
    one_run = p.add_mutually_exclusive_group()
    one_run.add_argument("--replay", type=int, metavar="RUN", help="rerun one run of the sweep with figures, as `fasm experiment` does")
    one_run.add_argument("--export", type=int, metavar="RUN", help="write one run of the sweep as a scenario file, "
                         "DIR/run-RUN-LABEL.toml, that `fasm experiment` runs as the sweep did: to edit and rerun")
    p.add_argument("--controller", metavar="LABEL", help="with --replay or --export: the controller label (default: the first)")
    p.set_defaults(func=cmd_sweep, list=False, show=False)

    p = sub.add_parser("sweep-diff", help="compare two sweep folders run for run (e.g. one sweep computed by two builds)",
                       description="Read DIR_A and DIR_B (each written by `fasm sweep`) and print, per controller label "
                       "in both: the runs whose collision verdict differs, how many runs' min h moved (by more than "
                       "1 um and 1 mm) and the largest move, the escapable collisions, runs that reached the goal and "
                       "runs that overshot the joint box in each, and each folder's step time by number of obstacles.")
    p.add_argument("a", metavar="DIR_A", help="the baseline folder (e.g. out/sweep-slow at an older commit)")
    p.add_argument("b", metavar="DIR_B", help="the folder to compare with it (e.g. the same sweep from this build)")
    p.add_argument("--fail-on-diff", action="store_true",
                   help="exit with status 1 when any collision verdict differs (to gate a change on a sweep)")
    p.set_defaults(func=cmd_sweep_diff)


def add_sweeps(sub: Any) -> None:
    """`fasm sweeps list` and `fasm sweeps show NAME`."""
    p = sub.add_parser("sweeps", help="list the built-in sweeps, or print one to edit",
                       description="List the built-in sweeps; `fasm sweeps show NAME > my-sweep.toml` gives a sweep "
                       "file to edit (distributions, controllers, runs, seed) and run with `fasm sweep my-sweep.toml`.")
    actions = p.add_subparsers(dest="action", required=True, metavar="ACTION")
    actions.add_parser("list", help="the built-in sweeps, one line each", description="The built-in sweeps, one line each.")
    show = actions.add_parser("show", help="print a built-in sweep's TOML", description="Print a built-in sweep's TOML.")
    show.add_argument("name", metavar="NAME", help="a built-in sweep (`fasm sweeps list`)")
    p.set_defaults(func=cmd_sweeps)


def add_escape(sub: Any) -> None:
    """`fasm escape`."""
    p = sub.add_parser("escape", help="show by construction that sweep runs are escapable (CasADi/IPOPT, perfect foresight)",
                       description="For each RUN of SWEEP (the row index of runs.csv), search for joint-velocity commands "
                       "that keep the arm's body (every moving link's capsule) clear of every obstacle for the whole run, "
                       "within |u| <= u_max, the joint box and the acceleration limits, knowing the obstacle paths from "
                       "t = 0 and ignoring the task. A run is 'escape shown' only when the commands, replayed through the "
                       "sweep's own plant and judge, keep every link's collision mesh clear and the joint box: a proof by "
                       "construction. An obstacle that enters the base, which no joint moves, makes the run 'not "
                       "escapable'. Otherwise it is 'undecided' (not proven either way; the sweep's own test, the "
                       "escapable column of runs.csv, proves the other way). --robot-model points keeps and judges the "
                       "paper's seven barrier points instead. "
                       "Prints one line a run and writes JSON (with the commands, to replay them).")
    p.add_argument("sweep", metavar="SWEEP", help="a built-in sweep (`fasm sweeps list`) or a sweep .toml file")
    p.add_argument("runs", type=int, nargs="*", metavar="RUN", help="run indices of the sweep")
    p.add_argument("--collided-in", action="append", default=[], metavar="LABEL",
                   help="add every run not proven inescapable where controller LABEL collided (repeatable; read from "
                   "the sweep's runs.csv)")
    p.add_argument("--table", metavar="FILE", help="with --collided-in: the sweep's table (default: out/sweep-NAME/runs.csv)")
    p.add_argument("--out", metavar="DIR", help="the folder of the JSON file, escape.json (escape-held.json with "
                   "--hold-until-seen), merged run by run (default: out/sweep-NAME)")
    p.add_argument("--guesses", default="rest,repulse,random", metavar="LIST",
                   help="IPOPT's initial guesses, tried in order until one escapes: rest, repulse (a potential field "
                   "with foresight), random")
    p.add_argument("--max-cpu-s", type=float, default=300.0, metavar="S", help="IPOPT's CPU time cap per solve [s]")
    p.add_argument("--no-commands", action="store_true", help="leave the command sequences out of the JSON")
    p.add_argument("--hold-until-seen", action="store_true",
                   help="keep the arm at rest until the first obstacle measurement arrives (the sensor's latency), as a "
                   "controller that waits for the sensor must; without it the oracle moves from t = 0")
    from fasm.controller_config import ROBOT_MODELS

    p.add_argument("--robot-model", choices=ROBOT_MODELS, default="body",
                   help="what is kept clear and judged: body (the link capsules, judged on the collision meshes; "
                   "default) or points (the paper's barrier points, spheres only; written to escape-points.json, and "
                   "--collided-in reads collided_points)")
    p.set_defaults(func=cmd_escape)


def print_progress(done: int, total: int, ran: int, elapsed_s: float) -> None:
    """One line of progress: on a terminal rewritten in place, in a log every 2 %."""
    rate = ran / elapsed_s if elapsed_s > 0 else 0.0
    left = (total - done) / rate if rate > 0 else math.inf
    eta = "?" if not math.isfinite(left) else (f"{left / 60:.0f} min" if left > 90 else f"{left:.0f} s")
    line = f"fasm sweep: {done}/{total} runs ({100 * done / total:.1f} %), {rate:.2f} runs/s, about {eta} left"
    if sys.stderr.isatty():
        sys.stderr.write("\r" + line.ljust(80) + ("\n" if done == total else ""))
    elif done == total or done % max(1, total // 50) == 0:
        sys.stderr.write(line + "\n")
    sys.stderr.flush()
