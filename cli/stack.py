"""`fasm up`: the whole distributed stack, router and services as processes, on the sim or a UR."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from fasm.cli.common import add_overrides, add_stack_rt_priority, deprecated, overrides, summary_text


def _print_metrics(metrics: dict[str, Any], wall_s: float, out: Path, figures: bool = True) -> None:
    """The run's summary (the body's clearance with its link, the points' min h), the controller's latency and the
    deadlines (realtime)."""
    from fasm.evaluation.launcher import stack_reports

    print(summary_text(metrics, wall_s))
    lat = metrics.get("state_to_command_latency_ms")
    if lat:
        print(f"  controller latency (state taken to command put): median {lat['median']:.3f} ms, p99 {lat['p99']:.3f} ms, "
              f"max {lat['max']:.3f} ms")
    sim = stack_reports(out).get("sim") or {}
    if "control_periods" in sim:  # realtime: the deadlines of the controller's rate, as the plant saw them
        rt = sim.get("state_to_command_ms") or {}
        print(f"  deadlines at {sim['control_rate_hz']:g} Hz: {sim['missed_deadlines']} of {sim['control_periods']} missed "
              f"({100 * sim['missed_share']:.2f} %: {sim['late_commands']} late, {sim['skipped_periods']} without a "
              f"command); state to command at the plant: median {rt.get('median', float('nan')):.2f} ms, "
              f"p99 {rt.get('p99', float('nan')):.2f} ms")
    controller = stack_reports(out).get("controller") or {}
    if controller.get("stale_state"):
        print(f"  the controller braked {controller['stale_state']} times on a joint state older than its limit")
    print(f"wrote {out}/recording.rrd, {out}/metrics.json{', figures' if figures else ''} and one log per service")


def cmd_up(args: argparse.Namespace) -> int:
    """Start the stack, show its progress, stop it and summarise the run."""
    from fasm.cli.services import live_view
    from fasm.evaluation.launcher import UpSettings, caps_text, listening, plays_phantoms, resolve, run_path, up

    out = Path(args.out or f"out/up-{Path(args.scenario).stem}")
    view = live_view(args.view)
    settings = UpSettings(args.scenario, args.plant, overrides(args), not args.realtime, out, args.robot_ip,
                          rt_priority=args.stack_rt_priority, dry_run=args.dry_run,
                          accel_limit_rad_s2=args.accel_limit_rad_s2, max_speed_rad_s=args.max_speed_rad_s,
                          obstacles=args.obstacles, phantom_clock_offset_s=args.phantom_clock_offset_s,
                          duration_s=args.duration_s, rate_hz=args.rate_hz,
                          view=None if view is None else view.flag(), figures=args.figures)
    resolved = resolve(settings)  # the file read once: what is printed here is what the services are started with
    scenario = str(run_path(settings, resolved))
    given = f" with {' '.join(settings.settings)}" if settings.settings else ""
    print(f"fasm up: {args.scenario}{given} resolved with the caps in force: every service reads {scenario}", flush=True)
    for line in caps_text(settings, resolved):
        print(f"fasm up: {line}", flush=True)
    if view is not None and not view.serves:
        print(f"fasm up: {view.describe()}", flush=True)
    if args.plant in ("ur", "ros2") and not plays_phantoms(settings, resolved):
        print("fasm up: WARNING: no phantom obstacles (--obstacles none, or nothing to play): unless a tracker of yours "
              "puts measurements (docs/PERCEPTION.md), nothing senses obstacles and the arm avoids nothing",
              file=sys.stderr)
    tty = sys.stderr.isatty()
    relay = view.port if view is not None else None  # a served live view is announced once the recorder serves it
    watch = f"fasm up: {view.describe()}" if view is not None else ""

    def on_router(endpoint: str) -> None:
        if args.plant in ("ur", "ros2") and resolved.scenario is None:  # the arm holds its pose: say where a goal goes
            print(f"fasm up: the router listens on {endpoint}; give the arm a goal with `fasm goto X Y Z --cell "
                  f"{scenario} --connect {endpoint}` (identity operator: its password by --password or "
                  "FASM_ZENOH_PASSWORD, the demo's in services/router/credentials.txt)", flush=True)

    def progress(elapsed: float) -> None:
        nonlocal relay
        if relay is not None and listening(relay):
            relay = None
            print(("\n" if tty else "") + watch, flush=True)
        line = f"fasm up: running {args.scenario} ({'realtime' if args.realtime else 'lockstep'}), {elapsed:5.1f} s"
        sys.stderr.write(("\r" + line) if tty else "")
        sys.stderr.flush()

    t0 = time.perf_counter()
    metrics = up(settings, progress, on_router, resolved)
    if tty:
        sys.stderr.write("\n")
    if not metrics:  # a cell alone: no task to judge
        print(f"fasm up: stopped; one log per service in {out}")
        return 0
    _print_metrics(metrics, time.perf_counter() - t0, out, args.figures)
    return 0


def add_up(sub: Any) -> None:
    """`fasm up`."""
    from fasm.cell import GATEWAY_DEFAULT_ACCEL_RAD_S2, GATEWAY_DEFAULT_MAX_SPEED_RAD_S
    from fasm.cli.services import add_figures_flag, add_view_flag

    p = sub.add_parser("up", help="run the whole distributed stack (router + services as processes)",
                       description="Start the Zenoh router and every service as separate processes, show progress, "
                       "stop them all at the end (or on Ctrl-C) and write DIR/recording.rrd, DIR/metrics.json "
                       "(the same metrics as `fasm experiment`), the figures and one log per service. --controller, "
                       "--horizon, --p-gamma and --set override the file's keys as `fasm experiment`'s do. The "
                       "configuration is resolved once and written to DIR/scenario.toml (a cell: DIR/cell.toml) with "
                       "every key and, in [caps], the caps in force and where each came from; every service is given "
                       "that file.")
    p.add_argument("scenario", metavar="CELL_OR_SCENARIO", help="a scenario (the sim, or a UR with the scenario's "
                   "task), or with --plant ur a cell alone (the arm holds its pose until `fasm goto` puts a reference "
                   "pose; stop with Ctrl-C)")
    p.add_argument("--plant", choices=["sim", "ur", "ros2"], default="sim", help="the MuJoCo simulator, the UR5 "
                   "gateway, or the ROS 2 bridge to a UR5 that ur_robot_driver drives (docs/ROS2.md)")
    add_overrides(p, "the scenario's or cell's")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", action="store_true", default=True,
                   help="the sim advances only when the command for its latest state has arrived (default: "
                   "deterministic, faster than real time)")
    g.add_argument("--realtime", action="store_true", help="the sim runs on the wall clock at 500 Hz")
    p.add_argument("--robot-ip", metavar="IP",
                   help="with --plant ur: the robot's address (a UR controller, or `fasm ur-emulator`)")
    p.add_argument("--obstacles", choices=["phantom", "none"],
                   help="with --plant ur: phantom (default) plays the scenario's obstacles as measurements (`fasm "
                   "obstacles`), none starts no obstacle source (a tracker of your own, or none at all: a warning)")
    p.add_argument("--dry-run", action="store_true", help="with --plant ur: the gateway streams state and logs the "
                   "commands, never calls speedJ (the first bring-up step of docs/REAL_CELL.md)")
    p.add_argument("--accel-limit-rad-s2", type=float, metavar="A", help="with --plant ur: the acceleration cap of "
                   "the gateway's speedJ and of the controller's QP [rad/s^2] (default: the cell's [limits], else "
                   f"{GATEWAY_DEFAULT_ACCEL_RAD_S2:g})")
    deprecated(p, "--acceleration-rad-s2", "--accel-limit-rad-s2", "accel_limit_rad_s2", type=float)
    p.add_argument("--max-speed-rad-s", type=float, metavar="V", help="with --plant ur: the joint speed cap of the "
                   "gateway and of the controller's QP [rad/s] (default: the cell's [limits], else "
                   f"{GATEWAY_DEFAULT_MAX_SPEED_RAD_S:g})")
    p.add_argument("--duration-s", type=float, metavar="S", help="run the plant this long instead of the task's "
                   "duration [s] (default: the task's; a cell alone runs until Ctrl-C)")
    p.add_argument("--phantom-clock-offset-s", type=float, default=0.0, metavar="S",
                   help="with --plant ur: stamp the phantom measurements S seconds ahead of the host clock, as a sensor "
                   "with an offset clock would, to commission the cell's [[perception]] clock_offset_s [s]")
    p.add_argument("--rate-hz", type=float, metavar="HZ", help="the controller's planning rate, from 1 / ts_s to the "
                   "plant's 500 Hz; in realtime its periods are the deadlines [Hz] (default: 1 / ts_s, 25 Hz at "
                   "ts_s = 0.04)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: out/up-SCENARIO)")
    add_view_flag(p)
    add_figures_flag(p)
    add_stack_rt_priority(p)
    p.set_defaults(func=cmd_up)
