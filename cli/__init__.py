"""The `fasm` command: run the paper's experiments, compute observer bounds, benchmark the controller."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from fasm.errors import FasmError

CONTROLLERS = ("fasm", "mpc-dc", "cbf-fixed")


def _progress(label: str):
    """A progress callback printing to stderr: a live bar on a terminal, a line every 25 % otherwise."""
    tty = sys.stderr.isatty()
    state = {"last": -1}

    def report(done: int, total: int) -> None:
        pct = int(100 * done / max(total, 1))
        if tty:
            bar = "#" * (pct // 4)
            sys.stderr.write(f"\r{label} [{bar:<25}] {pct:3d}%")
            if done >= total:
                sys.stderr.write("\n")
        elif pct // 25 != state["last"] // 25 or done >= total:
            sys.stderr.write(f"{label}: {pct}%\n")
        state["last"] = pct
        sys.stderr.flush()

    return report


def cmd_experiment(args: argparse.Namespace) -> int:
    from fasm.scenario import load_scenario
    from fasm.evaluation.experiment import run_experiment, with_overrides
    from fasm.recorder.figures import write_figures

    scenario = with_overrides(
        load_scenario(args.scenario, args.set or ()), controller=args.controller, horizon=args.horizon, p_gamma=args.p_gamma, delay_s=args.delay_s
    )
    out = Path(args.out or f"out/{scenario.name}")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    result = run_experiment(scenario, progress=_progress(f"{scenario.name} ({scenario.controller.kind}, N={scenario.controller.horizon})"))
    (out / "metrics.json").write_text(json.dumps(result.metrics, indent=2) + "\n")
    figures = write_figures(result, out)
    print(summary_text(result.metrics, time.perf_counter() - t0))
    print(f"wrote {out / 'metrics.json'} and {len(figures)} figures in {out}/")
    return 0


def summary_text(m: dict, wall_s: float | None = None) -> str:
    c = m["controller"]
    trig = "-" if m["trigger_time_s"] is None else f"{m['trigger_time_s']:.2f} s"
    gmax = "-" if m["max_gamma_e"] is None else f"{m['max_gamma_e']:.4f}"
    min_h = "-" if m["min_h_m"] is None else f"{m['min_h_m'] * 100:.2f} cm"
    lines = [
        f"{m['scenario']}: {c['kind']} N={c['horizon']} P_gamma={c['p_gamma']:g}, plant delay {m['plant']['delay_s'] * 1e3:.0f} ms"
        + (f", {m['steps']} steps in {wall_s:.1f} s" if wall_s is not None else ""),
        f"  collision: {'YES' if m['collided'] else 'no'}   min h: {min_h}   infeasible steps: {m['infeasible_steps']}",
        f"  highest end-effector altitude: {m['max_ee_altitude_m']:.4f} m   trigger: {trig}   max gamma_e: {gmax}",
        f"  final error: {m['final_position_error_m'] * 1e3:.2f} mm, {m['final_orientation_error_rad']:.4f} rad   "
        f"max |u|: {m['max_abs_joint_velocity']:.3f} rad/s   joint box violated: {'YES' if m['joint_limits_violated'] else 'no'}",
        f"  controller step: median {m['step_time_ms']['median']:.3f} ms, p99 {m['step_time_ms']['p99']:.3f} ms, max {m['step_time_ms']['max']:.3f} ms",
    ]
    return "\n".join(lines)


def cmd_observer_bound(args: argparse.Namespace) -> int:
    from fasm.gpio_bound import GpioGains, gpio_bound

    bound = gpio_bound(GpioGains(tuple(args.alpha), args.ts, args.eta, args.delta))
    print(json.dumps({
        "alpha": list(args.alpha), "ts_s": args.ts, "eta": args.eta, "delta_cm": args.delta,
        "rho": bound.rho, "c1": bound.c1, "c2": bound.c2, "phi_0": bound.phi_0, "r_d": bound.r_d_m,
        "units": {"r_d": "m", "delta_cm": "cm", "ts_s": "s"},
    }, indent=2))
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.target == "gateway":
        from fasm.evaluation.gateway_bench import bench_gateway

        print(json.dumps(bench_gateway(args.seconds, args.robot_ip, Path(args.out)), indent=2))
        return 0
    if args.target == "transport":
        from fasm.stack import bench_transport

        print(json.dumps(bench_transport(args.count), indent=2))
        return 0
    if args.target == "stack":
        from fasm.stack import bench_stack

        print(json.dumps(bench_stack(args.scenario, args.seconds, Path(args.out), rt_priority=args.stack_rt_priority), indent=2))
        return 0
    if args.target == "reference":
        from fasm.evaluation.reference import compare_with_reference, format_comparison

        result = compare_with_reference(tuple(args.scenario or ("exp1-large-fast", "exp1-small-fast")),
                                        tuple(args.horizon or (1, 5, 10)), args.duration_s,
                                        progress=lambda what: print(f"fasm bench reference: running {what}", file=sys.stderr, flush=True))
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "reference.json").write_text(json.dumps(result, indent=2) + "\n")
        (out / "reference.md").write_text(format_comparison(result) + "\n")
        print(format_comparison(result))
        print(f"wrote {out}/reference.json and reference.md")
        return 0
    from fasm.evaluation.controller_bench import bench_controller

    print(json.dumps(bench_controller(args.scenario, args.horizon, args.controller, args.repeat), indent=2))
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    import dataclasses
    import importlib.resources
    import shutil

    from fasm.errors import ConfigError
    from fasm.recorder.figures import write_figures
    from fasm.evaluation.sweep import builtin_sweeps, load_sweep, print_progress, run_sweep
    from fasm.evaluation.sweep_report import write_report

    if args.list:
        for name in builtin_sweeps():
            print(f"{name:12s} {' '.join(load_sweep(name).description.split())}")
        return 0
    if args.sweep is None:
        raise ConfigError("name a sweep: a built-in one (`fasm sweep --list`) or a .toml file")
    if args.show:
        load_sweep(args.sweep)  # the same error for an unknown name
        print((importlib.resources.files("fasm.scenarios") / "sweeps" / f"{args.sweep}.toml").read_text(), end="")
        return 0
    spec = load_sweep(args.sweep)
    if args.runs is not None:
        if args.runs < 1:
            raise ConfigError(f"--runs {args.runs}: expected a whole number >= 1")
        spec = dataclasses.replace(spec, runs=args.runs)
    out = Path(args.out or f"out/sweep-{spec.name}")
    label = args.controller or spec.controllers[0].label  # of the one run --export or --replay names
    if args.export is not None:
        from fasm.evaluation.sweep import export_run

        text = export_run(spec, args.export, label, args.sweep)
        out.mkdir(parents=True, exist_ok=True)
        path = out / f"run-{args.export}-{label}.toml"
        path.write_text(text)
        print(f"wrote {path}: run it with `fasm experiment {path}`, or edit it first")
        return 0
    if args.replay is not None:
        from fasm.evaluation.sweep import replay

        result = replay(spec, args.replay, label)
        folder = out / f"replay-{args.replay}-{label}"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "metrics.json").write_text(json.dumps(result.metrics, indent=2) + "\n")
        figures = write_figures(result, folder)
        print(summary_text(result.metrics))
        print(f"wrote {folder / 'metrics.json'} and {len(figures)} figures in {folder}/")
        return 0
    if args.fresh and out.exists():
        shutil.rmtree(out)
    which = " (the escapable ones only)" if spec.escapable_only else ""
    print(f"fasm sweep: {spec.name}, {spec.runs} runs{which} x {len(spec.controllers)} controllers, seed {spec.seed}, "
          f"into {out}/", flush=True)
    try:
        outcome = run_sweep(spec, out, args.workers, print_progress)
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


def cmd_sweep_diff(args: argparse.Namespace) -> int:
    from fasm.evaluation.sweep_report import compare_sweeps

    text, differing = compare_sweeps(Path(args.a), Path(args.b))
    print(text, end="")
    if args.fail_on_diff and differing:
        print(f"fasm sweep-diff: {differing} collision verdicts differ between {args.a} and {args.b}", file=sys.stderr)
        return 1
    return 0


def cmd_escape(args: argparse.Namespace) -> int:
    from fasm.errors import ConfigError
    from fasm.evaluation.escape import ESCAPE_SHOWN, EscapeSettings, collided_runs, escape_runs
    from fasm.evaluation.sweep import load_sweep

    spec = load_sweep(args.sweep)
    runs = sorted(set(args.runs) | set(collided_runs(Path(args.table or f"out/sweep-{spec.name}/runs.csv"), args.collided_in)
                                      if args.collided_in else set()))
    if not runs:
        raise ConfigError("no runs: give run indices, or --collided-in LABEL for the escapable runs where LABEL collided")
    settings = EscapeSettings(guesses=tuple(args.guesses.split(",")), max_cpu_time_s=args.max_cpu_s,
                              hold_until_seen=args.hold_until_seen)
    out = Path(args.out or f"out/sweep-{spec.name}/escape{'-held' if args.hold_until_seen else ''}.json")
    # Results accumulate in one file, a run's newest result replacing its older one.
    old = json.loads(out.read_text())["runs"] if out.exists() else []
    print(f"fasm escape: {spec.name}, {len(runs)} runs: {' '.join(map(str, runs))}; an escape is shown only by a clean replay", flush=True)
    results = escape_runs(spec, runs, settings, lambda r: print(r.line(), flush=True))
    new = {r.run: r.to_json(not args.no_commands) for r in results}
    records = sorted([r for r in old if r["run"] not in new] + list(new.values()), key=lambda r: r["run"])
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"sweep": spec.name, "seed": spec.seed, "runs": records}, indent=1) + "\n")
    shown = [r.run for r in results if r.verdict == ESCAPE_SHOWN]
    undecided = [r.run for r in results if r.verdict != ESCAPE_SHOWN]
    print(f"fasm escape: escape shown in {len(shown)} of {len(results)} runs; undecided: {' '.join(map(str, undecided)) or 'none'}")
    print(f"wrote {out}")
    return 0


def cmd_scenarios(args: argparse.Namespace) -> int:
    import importlib.resources

    from fasm.cell import load_cell
    from fasm.scenario import builtin_names, builtin_scenarios, load_scenario

    root = importlib.resources.files("fasm.scenarios")
    if args.show:
        if args.show in builtin_names("cells") and args.show not in builtin_scenarios():
            load_cell(args.show)
            print((root / "cells" / f"{args.show}.toml").read_text(), end="")
            return 0
        load_scenario(args.show)  # the same error for an unknown name
        print((root / f"{args.show}.toml").read_text(), end="")
        return 0
    for name in builtin_scenarios():
        print(f"{name:26s} {load_scenario(name).description}")
    print("\ncells (the deployment of a real cell; `fasm controller CELL`, `cell = \"NAME\"` in a scenario):")
    for name in builtin_names("cells"):
        print(f"{name:26s} {load_cell(name).description}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from fasm.errors import ConfigError
    from fasm.evaluation.paper import RUNS, reproduce

    unknown = [w for w in args.which if w not in RUNS]
    if unknown:
        raise ConfigError(f"unknown experiment(s) {', '.join(unknown)}; choose from {', '.join(RUNS)}")
    reproduce(Path(args.out), args.which, progress_factory=_progress)
    return 0


def _keys(args, cell=None):
    from fasm.keys import Keys

    return Keys(args.robot or (cell.robot if cell is not None else "ur5"))


def _cap_flags(args, accel_flag: str):
    """The caps given on the command line as fasm.cell.Cap (None where not given), named by their flag or by
    --accel-source / --max-speed-source (where `fasm up` resolved them from)."""
    from fasm.cell import Cap

    accel, speed = getattr(args, accel_flag.strip("-").replace("-", "_")), args.max_speed_rad_s
    return (None if accel is None else Cap(accel, args.accel_source or accel_flag),
            None if speed is None else Cap(speed, args.max_speed_source or "--max-speed-rad-s"))


def cmd_router(args: argparse.Namespace) -> int:
    from fasm.router.node import RouterTls, main
    from fasm.transport import router_config_path

    if args.config:
        config = Path(args.config)
    else:
        config = router_config_path().with_name("router-tls.json5") if args.tls else router_config_path()
    return main(config, args.listen, tls=RouterTls(args.tls_ca, args.tls_cert, args.tls_key))


def cmd_observer(args: argparse.Namespace) -> int:
    from fasm.cell import load_cell, observer_gains
    from fasm.observer.node import main
    from fasm.transport import connection_from_args

    from fasm.observer.tracks import Tracks

    cell = load_cell(args.scenario)
    tracks = Tracks(observer_gains(cell), cell.perception, clock=args.clock or cell.clock,
                    clock_tolerance_s=cell.clock_tolerance_s, track_timeout_s=cell.track_timeout_s,
                    use_margin=cell.observer.use_margin, start_at_rest=cell.observer.start_at_rest)
    return main(connection_from_args(args), _keys(args, cell), tracks)


def cmd_controller(args: argparse.Namespace) -> int:
    import dataclasses

    from fasm.cell import controller_caps, load_cell_or_scenario
    from fasm.controller.node import ControllerNodeSettings, main
    from fasm.evaluation.experiment import with_overrides
    from fasm.transport import connection_from_args

    cell, sc = load_cell_or_scenario(args.scenario)
    overrides = dict(controller=args.controller, horizon=args.horizon, p_gamma=args.p_gamma)
    accel, speed = _cap_flags(args, "--accel-limit-rad-s2")
    if sc is not None:
        sc = with_overrides(sc, **overrides)
        cell, caps = sc.cell, sc.controller_caps(accel, speed)
    else:
        changes = {k: v for k, v in (("kind", args.controller), ("horizon", args.horizon), ("p_gamma", args.p_gamma)) if v is not None}
        cell = dataclasses.replace(cell, controller=dataclasses.replace(cell.controller, **changes))
        caps = controller_caps(cell, accel=accel, max_speed=speed)
    if not 0 < args.rate_hz <= 500:
        raise FasmError(f"--rate-hz {args.rate_hz}: expected a rate in (0, 500] Hz")
    settings = ControllerNodeSettings(args.rate_hz, args.state_max_age_s, args.estimate_max_age_s, realtime=not args.lockstep)
    return main(connection_from_args(args), _keys(args, cell), cell, settings, sc.task if sc is not None else None, caps,
                len(sc.obstacles) if sc is not None else 0)


def cmd_sim(args: argparse.Namespace) -> int:
    from fasm.scenario import load_scenario
    from fasm.sim.node import SimSettings, main
    from fasm.evaluation.experiment import with_overrides
    from fasm.transport import connection_from_args

    sc = with_overrides(load_scenario(args.scenario), delay_s=args.delay_s)
    wait_for = tuple(n for n in args.wait_for.split(",") if n)
    settings = SimSettings(args.lockstep, args.command_timeout_s, wait_for, duration_s=args.duration_s)
    return main(connection_from_args(args), _keys(args), sc, settings)


def cmd_obstacles(args: argparse.Namespace) -> int:
    from fasm.perception.node import PhantomSettings, main
    from fasm.scenario import load_scenario
    from fasm.transport import connection_from_args

    settings = PhantomSettings(args.clock_offset_s, args.sensor_id, args.duration_s)
    return main(connection_from_args(args), _keys(args), load_scenario(args.scenario), settings)


def cmd_recorder(args: argparse.Namespace) -> int:
    from fasm.recorder.node import main
    from fasm.scenario import load_scenario
    from fasm.transport import connection_from_args

    return main(connection_from_args(args), _keys(args), load_scenario(args.scenario), Path(args.out))


def cmd_ur_gateway(args: argparse.Namespace) -> int:
    from fasm.cell import gateway_caps, load_cell
    from fasm.transport import connection_from_args
    from fasm.ur_gateway.node import GatewaySettings, main

    from fasm.errors import ConfigError

    if args.cell and args.scenario and args.cell != args.scenario:
        raise ConfigError(f"ur-gateway: {args.cell} and --scenario {args.scenario}: give the cell or scenario once")
    name = args.cell or args.scenario
    cell = load_cell(name) if name else None
    caps = gateway_caps(cell, *_cap_flags(args, "--acceleration-rad-s2"))
    settings = GatewaySettings(
        robot_ip=args.robot_ip, dry_run=args.dry_run, acceleration_rad_s2=caps.accel.value,
        max_speed_rad_s=caps.max_speed.value, command_timeout_s=args.command_timeout_s,
        state_timeout_s=args.state_timeout_s, frequency_hz=args.frequency_hz, duration_s=args.duration_s,
        scenario=name,
    )
    return main(connection_from_args(args), _keys(args, cell), settings, caps)


def cmd_ur_emulator(args: argparse.Namespace) -> int:
    from fasm.ur_emulator.process import main

    return main(args.emulator_args)


def cmd_up(args: argparse.Namespace) -> int:
    from fasm.stack import UpSettings, caps_text, plays_phantoms, up

    out = Path(args.out or f"out/up-{Path(args.scenario).stem}")
    settings = UpSettings(args.scenario, args.plant, not args.realtime, out, args.robot_ip,
                          rt_priority=args.stack_rt_priority, dry_run=args.dry_run,
                          acceleration_rad_s2=args.acceleration_rad_s2, max_speed_rad_s=args.max_speed_rad_s,
                          obstacles=args.obstacles, phantom_clock_offset_s=args.phantom_clock_offset_s,
                          duration_s=args.duration_s)
    for line in caps_text(settings):
        print(f"fasm up: {line}", flush=True)
    if args.plant == "ur" and not plays_phantoms(settings):
        print("fasm up: WARNING: no phantom obstacles (--obstacles none, or nothing to play): unless a tracker of yours "
              "puts measurements (docs/PERCEPTION.md), nothing senses obstacles and the arm avoids nothing",
              file=sys.stderr)
    tty = sys.stderr.isatty()

    def progress(elapsed: float) -> None:
        line = f"fasm up: running {args.scenario} ({'realtime' if args.realtime else 'lockstep'}), {elapsed:5.1f} s"
        sys.stderr.write(("\r" + line) if tty else "")
        sys.stderr.flush()

    t0 = time.perf_counter()
    metrics = up(settings, progress)
    if tty:
        sys.stderr.write("\n")
    if not metrics:  # a cell alone: no task to judge
        print(f"fasm up: stopped; one log per service in {out}")
        return 0
    print(summary_text(metrics, time.perf_counter() - t0))
    lat = metrics.get("state_to_command_latency_ms")
    if lat:
        print(f"  controller latency (state arrival to command put): median {lat['median']:.3f} ms, p99 {lat['p99']:.3f} ms, "
              f"max {lat['max']:.3f} ms")
    if metrics.get("min_geometry_distance_m") is not None:
        print(f"  closest approach of the real link shapes (MuJoCo): {metrics['min_geometry_distance_m'] * 100:.2f} cm")
    print(f"wrote {out}/recording.rrd, {out}/metrics.json, figures and one log per service")
    return 0


def add_stack_rt_priority(parser: argparse.ArgumentParser) -> None:
    """--rt-priority for a command that starts the stack: it goes to the 500 Hz path's processes, not to this one."""
    parser.add_argument("--rt-priority", type=int, default=0, metavar="P", dest="stack_rt_priority",
                        help="run router, controller and plant under SCHED_FIFO at priority P (1-99; needs root or "
                        "CAP_SYS_NICE; default 0, the normal scheduler)")


def build_parser() -> argparse.ArgumentParser:
    from fasm.messages import PHANTOM_SENSOR

    parser = argparse.ArgumentParser(
        prog="fasm",
        description="FASM: flexible active safety motion control of a UR5 among moving obstacles, a CBF-guided MPC "
        "(decay rates optimised online, GPIO obstacle observer, ProxQP). SI units; world frame = URDF base_link.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("experiment", help="run one scenario in the simulator; write metrics.json and figures",
                       description="Run one scenario closed loop in the deterministic kinematic simulator, with an "
                       "obstacle-free twin run for the trigger moment, and write DIR/metrics.json and PNG figures.")
    p.add_argument("scenario", metavar="SCENARIO", help="a built-in scenario name (see `fasm scenarios`) or a .toml file")
    p.add_argument("--controller", choices=CONTROLLERS, help="override the scenario's controller: fasm (flexible "
                   "decay rates), mpc-dc (distance constraint H >= 0), cbf-fixed (CBF with a fixed decay rate)")
    p.add_argument("--horizon", type=int, metavar="N", help="prediction horizon in steps of ts")
    p.add_argument("--p-gamma", type=float, metavar="P", help="penalty P_gamma on the end-effector decay rate")
    p.add_argument("--delay-s", type=float, metavar="D", help="actuation delay of the plant [s]")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="set one key of the scenario's task, controller, observer, plant or sensor table, the value "
                   "in TOML (e.g. --set sensor.noise_std_m=0 --set controller.fallback='\"brake\"'); repeatable")
    p.add_argument("--out", metavar="DIR", help="output folder (default out/SCENARIO)")
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser("reproduce", help="run the paper's experiments and write the comparison tables",
                       description="Run Experiments 1-3 as docs/RESULTS.md reports them and write summary.json and "
                       "summary.md in DIR, with one sub-folder of metrics and figures per run.")
    p.add_argument("which", nargs="*", default=[], metavar="EXP",
                   help="which experiments: exp1, exp2, exp3 (default all)")
    p.add_argument("--out", default="out/paper", metavar="DIR", help="output folder (default out/paper)")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("observer-bound", help="print the GPIO error bound (rho, c1, c2, phi_0, r_d) as JSON",
                       description="Spectral radius of the GPIO error matrix Phi and the bound of the paper's eq. "
                       "(ineq) with W from (Phi/eta)^T W (Phi/eta) - W = -I. r_d = delta * phi_0 is printed in metres.")
    p.add_argument("--alpha", type=float, nargs="+", default=[5.0, 10.0, 2.0], help="gains alpha_1..alpha_m")
    p.add_argument("--ts", type=float, default=0.04, help="sampling period [s]")
    p.add_argument("--eta", type=float, default=0.9999, help="decay bound, rho(Phi) < eta < 1")
    p.add_argument("--delta", type=float, default=0.8, help="bound on the initial error ||E_0|| [cm, the paper's unit]")
    p.set_defaults(func=cmd_observer_bound)

    p = sub.add_parser("bench", help="benchmark the controller step; print JSON timings",
                       description="Time the full controller step (kinematics, QP build, ProxQP solve) over every "
                       "step of a closed-loop paper scenario.")
    bench_sub = p.add_subparsers(dest="target", required=True, metavar="TARGET")
    pb = bench_sub.add_parser("controller", help="time FasmController.step")
    pb.add_argument("--horizon", type=int, default=1, metavar="N")
    pb.add_argument("--controller", choices=CONTROLLERS, default="fasm")
    pb.add_argument("--scenario", default="exp1-large-fast")
    pb.add_argument("--repeat", type=int, default=3, help="closed-loop runs to time (default 3)")
    pb.set_defaults(func=cmd_bench)
    pb = bench_sub.add_parser("stack", help="the realtime stack at 500 Hz: state-to-command latency, missed deadlines",
                              description="Router, observer, controller and the MuJoCo sim as processes, the sim on the "
                              "wall clock publishing joint state at 500 Hz; the sim times each state to the command "
                              "that answers it and counts states left unanswered when the next one is due.")
    pb.add_argument("--seconds", type=float, default=60.0)
    pb.add_argument("--scenario", default="exp1-large-fast")
    pb.add_argument("--out", default="out/bench-stack", metavar="DIR", help="folder for the services' logs")
    add_stack_rt_priority(pb)
    pb.set_defaults(func=cmd_bench)
    pb = bench_sub.add_parser("gateway", help="UR gateway: command arrival to the return of speedJ, against the emulator",
                              description="Start `fasm ur-emulator` on a loopback address, a router, the gateway and a "
                              "client sending joint-velocity commands at 500 Hz; the gateway times each command from "
                              "its arrival to the return of speedJ.")
    pb.add_argument("--seconds", type=float, default=30.0)
    pb.add_argument("--robot-ip", default="127.0.0.2", help="loopback address for the emulator (127.0.0.0/8 only)")
    pb.add_argument("--out", default="out/bench-gateway", metavar="DIR", help="folder for the processes' logs")
    pb.set_defaults(func=cmd_bench)
    pb = bench_sub.add_parser("reference", help="our controller against the nonlinear CasADi/IPOPT reference, same runs",
                              description="Run each scenario closed loop with FASM's one-QP-per-step controller and "
                              "then with the nonlinear reference (the same problem with exact kinematics and distances, "
                              "CasADi + IPOPT), at each horizon; print safety, tracking and step times side by side "
                              "and the step-time ratio (reference over ours).")
    pb.add_argument("--scenario", action="append", metavar="SCENARIO", help="repeatable (default exp1-large-fast, exp1-small-fast)")
    pb.add_argument("--horizon", action="append", type=int, metavar="N", help="repeatable (default 1, 5, 10)")
    pb.add_argument("--duration-s", type=float, metavar="S", help="cut each scenario to its first S seconds")
    pb.add_argument("--out", default="out/bench-reference", metavar="DIR", help="where reference.json and reference.md go")
    pb.set_defaults(func=cmd_bench)
    pb = bench_sub.add_parser("transport", help="the floor: a round trip through the router with no computation",
                              description="Joint-state-sized samples every 2 ms from a plant client to an echoing "
                              "controller client and back, through a `fasm router` process.")
    pb.add_argument("--count", type=int, default=2000)
    pb.set_defaults(func=cmd_bench)

    from fasm.transport import add_connection_args

    def add_rt_priority(sp) -> None:
        sp.add_argument("--rt-priority", type=int, default=None, metavar="P",
                        help="run this process under SCHED_FIFO at priority P (1-99; needs root or CAP_SYS_NICE), so "
                        "the 500 Hz path preempts other work; default $FASM_RT_PRIORITY or 0, the normal scheduler")

    def service(name: str, help_text: str, description: str, user: str | None, scenario: bool = True,
                cell: bool = False):
        sp = sub.add_parser(name, help=help_text, description=description)
        if cell:
            sp.add_argument("scenario", metavar="CELL_OR_SCENARIO", help="a built-in cell or scenario name (see `fasm "
                            "scenarios`) or a cell or scenario .toml file")
        elif scenario:
            sp.add_argument("scenario", metavar="SCENARIO", help="a built-in scenario name or a .toml file")
        sp.add_argument("--robot", help="robot name in the key expressions (default the cell's robot, ur5)")
        add_connection_args(sp, user)
        add_rt_priority(sp)
        return sp

    p = sub.add_parser("up", help="run the whole distributed stack (router + services as processes)",
                       description="Start the Zenoh router and every service as separate processes, show progress, "
                       "stop them all at the end (or on Ctrl-C) and write DIR/recording.rrd, DIR/metrics.json "
                       "(the same metrics as `fasm experiment`), the figures and one log per service.")
    p.add_argument("scenario", metavar="CELL_OR_SCENARIO", help="a scenario (the sim, or a UR with the scenario's "
                   "task), or with --plant ur a cell alone (the arm holds its pose until a reference pose comes; "
                   "stop with Ctrl-C)")
    p.add_argument("--plant", choices=["sim", "ur"], default="sim", help="MuJoCo simulator or the UR5 gateway")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", action="store_true", default=True,
                   help="the sim advances only when the command for its latest state has arrived (default: "
                   "deterministic, faster than real time)")
    g.add_argument("--realtime", action="store_true", help="the sim runs on the wall clock at 500 Hz")
    p.add_argument("--robot-ip", help="with --plant ur: the robot's (or emulator's) address")
    p.add_argument("--obstacles", choices=["phantom", "none"],
                   help="with --plant ur: phantom (default) plays the scenario's obstacles as measurements (`fasm "
                   "obstacles`), none starts no obstacle source (a tracker of your own, or none at all: a warning)")
    p.add_argument("--dry-run", action="store_true", help="with --plant ur: the gateway streams state and logs the "
                   "commands, never calls speedJ (the README's first bring-up step)")
    p.add_argument("--acceleration-rad-s2", type=float, metavar="A", help="with --plant ur: the acceleration cap of "
                   "the gateway's speedJ and of the controller's QP [rad/s^2] (default the cell's [limits], else 1.4)")
    p.add_argument("--max-speed-rad-s", type=float, metavar="V", help="with --plant ur: the joint speed cap of the "
                   "gateway and of the controller's QP [rad/s] (default the cell's [limits], else 0.6)")
    p.add_argument("--duration-s", type=float, metavar="S", help="run the plant this long instead of the task's "
                   "duration (default the task's; a cell alone runs until Ctrl-C)")
    p.add_argument("--phantom-clock-offset-s", type=float, default=0.0, metavar="S",
                   help="with --plant ur: stamp the phantom measurements S seconds ahead of the host clock, as a sensor "
                   "with an offset clock would, to commission the cell's [[perception]] clock_offset_s (default 0)")
    p.add_argument("--out", metavar="DIR", help="output folder (default out/up-SCENARIO)")
    add_stack_rt_priority(p)
    p.set_defaults(func=cmd_up)

    p = sub.add_parser("router", help="the Zenoh router with authentication and access control",
                       description="Open a Zenoh session in router mode from a JSON5 file that zenohd reads unchanged "
                       "(default: the one shipped in fasm.router, the same as docker-compose.yml mounts).")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--config", metavar="FILE", help="router JSON5 configuration")
    g.add_argument("--tls", action="store_true", help="the shipped router-tls.json5: mutual TLS on tls/0.0.0.0:7447, "
                   "identities from client certificates, the same access control (give --tls-ca, --tls-cert, --tls-key)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="override the listen endpoints (the shipped "
                   "router.json5 listens on tcp/127.0.0.1:7447 only)")
    p.add_argument("--tls-ca", metavar="PEM", help="with a TLS configuration (router-tls.json5): the CA that signs the "
                   "clients' certificates (overrides the file's root_ca_certificate)")
    p.add_argument("--tls-cert", metavar="PEM", help="with a TLS configuration: the router's certificate")
    p.add_argument("--tls-key", metavar="PEM", help="with a TLS configuration: the router's private key")
    add_rt_priority(p)
    p.set_defaults(func=cmd_router)

    p = service("observer", "the GPIO obstacle observer service", "Obstacle measurements in, one GPIO estimate per "
                "obstacle out (gains from the cell's or scenario's [observer]); the sensors and their clocks from "
                "its [[perception]] (docs/PERCEPTION.md).", "observer", cell=True)
    p.add_argument("--clock", choices=["host", "sim"],
                   help="the stack clock: host (Unix time, checked against each sensor's; a real cell) or sim (the "
                   "simulation's time, not checked); default the cell's (a cell file: host, a scenario: sim)")
    p.set_defaults(func=cmd_observer)

    p = service("controller", "the FASM controller service", "Joint state, obstacle estimates and the reference in; "
                "joint-velocity commands and per-step diagnostics out. The QP has the cell's obstacle slots and plans "
                "with its caps (a scenario's own cell: one slot per obstacle, the [controller] caps); it follows "
                "the reference pose, else the scenario's task, else (a cell alone) holds the pose of the first "
                "joint state.", "controller", cell=True)
    p.add_argument("--accel-limit-rad-s2", type=float, metavar="A",
                   help="plan with this acceleration cap [rad/s^2] instead of the cell's (a UR: the gateway's speedJ "
                   "acceleration, which `fasm up --plant ur` passes)")
    p.add_argument("--max-speed-rad-s", type=float, metavar="V", help="plan with this joint speed cap [rad/s] instead "
                   "of the cell's")
    p.add_argument("--accel-source", help=argparse.SUPPRESS)  # where `fasm up` took the caps it passes from
    p.add_argument("--max-speed-source", help=argparse.SUPPRESS)
    p.add_argument("--controller", choices=CONTROLLERS)
    p.add_argument("--horizon", type=int, metavar="N")
    p.add_argument("--p-gamma", type=float, metavar="P")
    p.add_argument("--rate-hz", type=float, default=500.0, help="most control steps per second of plant time (<= 500)")
    p.add_argument("--state-max-age-s", type=float, default=0.05, help="brake when no joint state came for this long [s]")
    p.add_argument("--estimate-max-age-s", type=float, default=0.25, help="brake when an obstacle estimate is older [s]")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", action="store_true", help="plant time only: no wall-clock staleness check of the state")
    g.add_argument("--realtime", action="store_true", help="(default)")
    p.set_defaults(func=cmd_controller)

    p = service("sim", "the MuJoCo UR5 plant service", "The MuJoCo UR5, the scenario's moving obstacles and the "
                "obstacle sensor; joint state at 500 Hz.", "sim")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", action="store_true", help="advance only when the command for the latest state came")
    g.add_argument("--realtime", action="store_true", help="(default) run on the wall clock")
    p.add_argument("--delay-s", type=float, help="override the scenario's actuation delay [s]")
    p.add_argument("--command-timeout-s", type=float, default=0.1, help="brake to rest without commands this long [s]")
    p.add_argument("--wait-for", default="controller,observer", help="services to wait for before starting")
    p.add_argument("--duration-s", type=float, help="run this long instead of the scenario's task duration [s]")
    p.set_defaults(func=cmd_sim)

    p = service("obstacles", "play a scenario's obstacles as phantom measurements to a real arm (perception)",
                "Wait for the plant's first joint state, then put the scenario's moving obstacles as obstacle "
                "measurements at its sensor's rate, stamped on this host's clock (the stack clock of a real cell), "
                "so the real arm avoids obstacles that are not there before any real one comes near. The recorder "
                "shows them as phantom obstacles. Measurements of a real tracker use the same key and message "
                "(docs/PERCEPTION.md).", "perception")
    p.add_argument("--sensor-id", default=PHANTOM_SENSOR, help="the sensor id the measurements carry (default phantom; "
                   "the cell's [[perception]] must list it)")
    p.add_argument("--clock-offset-s", type=float, default=0.0,
                   help="stamp every measurement this far ahead of the host clock: a sensor with an offset clock, to "
                   "check the cell's clock_offset_s (default 0)")
    p.add_argument("--duration-s", type=float, help="stop after this long from the first joint state (default: until stopped)")
    p.set_defaults(func=cmd_obstacles)

    p = service("recorder", "the rerun recorder service", "Subscribe to everything; write DIR/recording.rrd and, "
                "when the sim is done, DIR/metrics.json and the figures.", "recorder")
    p.add_argument("--out", default="out/recording", metavar="DIR")
    p.set_defaults(func=cmd_recorder)

    p = service("ur-gateway", "the UR5 gateway over RTDE (same keys as the sim)",
                "Joint state from the robot (RTDEReceive) on the sim's keys at the robot's rate; commands applied with "
                "speedJ after clamping and checks; speedStop on shutdown, stale commands and faults. Start with "
                "--dry-run on a real robot: state streams, commands are logged, nothing moves.", "gateway", scenario=False)
    p.add_argument("cell", nargs="?", metavar="CELL_OR_SCENARIO",
                   help="the cell or scenario the stack runs: its [limits] are the caps, a scenario's start pose is "
                   "checked and its task sets the run's length; the gateway waits for the controller and refuses one "
                   "that plans with another acceleration cap")
    p.add_argument("--robot-ip", required=True, help="the UR controller (or `fasm ur-emulator`) address")
    p.add_argument("--scenario", help="the same as CELL_OR_SCENARIO")
    p.add_argument("--dry-run", action="store_true", help="stream state and log commands, never call speedJ")
    p.add_argument("--acceleration-rad-s2", type=float, help="speedJ acceleration [rad/s^2] (default the cell's "
                   "[limits] accel_limit_rad_s2, else 1.4)")
    p.add_argument("--max-speed-rad-s", type=float, help="clamp every joint command to this [rad/s] (default the "
                   "cell's [limits] max_speed_rad_s, else 0.6)")
    p.add_argument("--accel-source", help=argparse.SUPPRESS)  # where `fasm up` took the caps it passes from
    p.add_argument("--max-speed-source", help=argparse.SUPPRESS)
    p.add_argument("--command-timeout-s", type=float, default=0.1, help="stop when no fresh command came this long [s]")
    p.add_argument("--state-timeout-s", type=float, default=0.05, help="stop when the robot's timestamp stands this long [s]")
    p.add_argument("--frequency-hz", type=float, default=-1.0, help="RTDE rate; -1: 500 Hz e-Series, 125 Hz CB3")
    p.add_argument("--duration-s", type=float, help="stop the arm and finish after this long (used by fasm up)")
    p.set_defaults(func=cmd_ur_gateway)

    p = sub.add_parser("ur-emulator", help="a wire-level UR controller emulator (RTDE, dashboard, script) for tests",
                       description="Emulate a UR e-Series controller on a loopback address: RTDE on 30004, dashboard "
                       "on 29999, script on 30003, faults injected on a control port. `fasm ur-emulator --help` "
                       "after the subcommand lists its own options.", add_help=False)
    p.add_argument("emulator_args", nargs=argparse.REMAINDER, help="options of the emulator (e.g. --ip 127.0.0.2)")
    p.set_defaults(func=cmd_ur_emulator)

    p = sub.add_parser("sweep", help="Monte-Carlo safety sweep: many random scenarios, every controller on each",
                       description="Run a sweep file's randomised scenarios (obstacle speed, direction, size, number, "
                       "timing, sensor rate/noise/latency, actuation delay, plant) with every controller it names, in "
                       "parallel, and write DIR/runs.csv (one row a run; the same seed gives the same table), "
                       "timing.csv, summary.md/json (collision rate by obstacle-speed band with 95 % intervals, the "
                       "recommended FASM configuration, the runs that collided) and figures. Stopped (Ctrl-C), it "
                       "resumes from DIR on the same command.")
    p.add_argument("sweep", nargs="?", metavar="SWEEP", help="a built-in sweep (see --list) or a sweep .toml file")
    p.add_argument("--list", action="store_true", help="list the built-in sweeps")
    p.add_argument("--show", action="store_true", help="print the built-in sweep's TOML (to copy and edit)")
    p.add_argument("--runs", type=int, metavar="N", help="override the number of runs")
    p.add_argument("--workers", type=int, metavar="N", help="processes (default: one per core)")
    p.add_argument("--out", metavar="DIR", help="output folder (default out/sweep-NAME)")
    p.add_argument("--fresh", action="store_true", help="discard what DIR holds instead of resuming")
    one_run = p.add_mutually_exclusive_group()
    one_run.add_argument("--replay", type=int, metavar="RUN", help="rerun one run of the sweep with figures, as `fasm experiment` does")
    one_run.add_argument("--export", type=int, metavar="RUN", help="write one run of the sweep as a scenario file, "
                         "DIR/run-RUN-LABEL.toml, that `fasm experiment` runs as the sweep did: to edit and rerun")
    p.add_argument("--controller", metavar="LABEL", help="with --replay or --export: the controller label (default the first)")
    p.set_defaults(func=cmd_sweep)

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

    p = sub.add_parser("escape", help="show by construction that sweep runs are escapable (CasADi/IPOPT, perfect foresight)",
                       description="For each RUN of SWEEP (the row index of runs.csv), search for joint-velocity commands "
                       "that keep every barrier point outside every obstacle's true sphere for the whole run, within "
                       "|u| <= u_max, the joint box and the acceleration limits, knowing the obstacle paths from t = 0 "
                       "and ignoring the task. A run is 'escape shown' only when the commands, replayed through the "
                       "sweep's own plant and judge, collide nowhere and keep the joint box: a proof by construction. "
                       "Otherwise it is 'undecided' (not proven either way; the sweep's own test, the escapable column of runs.csv, "
                       "proves the other way). "
                       "Prints one line a run and writes JSON (with the commands, to replay them).")
    p.add_argument("sweep", metavar="SWEEP", help="a built-in sweep (see `fasm sweep --list`) or a sweep .toml file")
    p.add_argument("runs", type=int, nargs="*", metavar="RUN", help="run indices of the sweep")
    p.add_argument("--collided-in", action="append", default=[], metavar="LABEL",
                   help="add every run not proven inescapable where controller LABEL collided (repeatable; read from "
                   "the sweep's runs.csv)")
    p.add_argument("--table", metavar="FILE", help="with --collided-in: the sweep's table (default out/sweep-NAME/runs.csv)")
    p.add_argument("--out", metavar="FILE", help="JSON file, merged run by run (default out/sweep-NAME/escape.json)")
    p.add_argument("--guesses", default="rest,repulse,random", metavar="LIST",
                   help="IPOPT's initial guesses, tried in order until one escapes: rest, repulse (a potential field "
                   "with foresight), random (default rest,repulse,random)")
    p.add_argument("--max-cpu-s", type=float, default=300.0, metavar="S", help="IPOPT's CPU time cap per solve (default 300)")
    p.add_argument("--no-commands", action="store_true", help="leave the command sequences out of the JSON")
    p.add_argument("--hold-until-seen", action="store_true",
                   help="keep the arm at rest until the first obstacle measurement arrives (the sensor's latency), as a "
                   "controller that waits for the sensor must; by default the oracle moves from t = 0 (default file "
                   "out/sweep-NAME/escape-held.json with this flag)")
    p.set_defaults(func=cmd_escape)

    p = sub.add_parser("scenarios", help="list the built-in scenarios and cells, or print one to edit",
                       description="List the built-in scenarios and cells; `--show NAME > my.toml` gives a file to "
                       "edit and run with `fasm experiment my.toml` (a scenario) or `fasm up my.toml --plant ur` "
                       "(a cell: the deployment configuration every service of a real cell reads).")
    p.add_argument("--show", metavar="NAME", help="print the TOML of a built-in scenario or cell")
    p.set_defaults(func=cmd_scenarios)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["ur-emulator"]:  # its options are the emulator's own, --help included
        from fasm.ur_emulator.process import main as emulator_main

        return emulator_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        if hasattr(args, "rt_priority"):
            from fasm.realtime import use_realtime_priority

            use_realtime_priority(args.rt_priority)  # before any session opens: Zenoh's threads inherit it
        return args.func(args)
    except FasmError as e:
        print(f"fasm: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fasm: interrupted", file=sys.stderr)
        return 130

