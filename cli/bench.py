"""`fasm bench TARGET`: the controller step, the realtime stack, the gateway, the transport and the reference."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from fasm.cli.common import add_stack_rt_priority, controller_kinds, deprecated, scenario_argument

REFERENCE_SCENARIOS = ("exp1-large-fast", "exp1-small-fast")  # `fasm bench reference` without SCENARIO
TRANSPORT_PERIOD_S = 0.002  # `fasm bench transport` sends one sample every 2 ms, as the sim its joint state


def _bench_reference(args: argparse.Namespace) -> dict[str, Any]:
    """Our controller beside the nonlinear reference; reference.json and reference.md written, the table printed."""
    from fasm.evaluation.reference import compare_with_reference, format_comparison

    result = compare_with_reference(tuple(args.scenario or REFERENCE_SCENARIOS),
                                    tuple(args.horizon or ((1, 5, 10) if args.obstacles == 1 else (5, 10))), args.duration_s,
                                    progress=lambda what: print(f"fasm bench reference: running {what}", file=sys.stderr, flush=True),
                                    obstacles=args.obstacles)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "reference.json").write_text(json.dumps(result, indent=2) + "\n")
    (out / "reference.md").write_text(format_comparison(result) + "\n")
    print(format_comparison(result))
    print(f"wrote {out}/reference.json and reference.md")
    return result


def cmd_bench(args: argparse.Namespace) -> int:
    """Run the benchmark `args.target` names and print its JSON (the reference: its table)."""
    if args.target == "reference":
        _bench_reference(args)
        return 0
    if args.target == "gateway":
        from fasm.evaluation.gateway_bench import bench_gateway

        result = bench_gateway(args.duration_s, args.robot_ip, Path(args.out))
    elif args.target == "ros2":
        from fasm.evaluation.ros2_bench import bench_ros2

        result = bench_ros2(args.duration_s, Path(args.out))
    elif args.target == "transport":
        from fasm.evaluation.stack_bench import bench_transport

        result = bench_transport(max(1, round(args.duration_s / TRANSPORT_PERIOD_S)), TRANSPORT_PERIOD_S)
    elif args.target == "stack":
        from fasm.evaluation.stack_bench import bench_stack

        def progress(row: dict) -> None:
            print(f"fasm bench stack: run {row['run']} of {args.runs}: {row.get('missed_deadlines')} of "
                  f"{row.get('control_periods')} deadlines missed, {row.get('repeat_answers')} stale-state brakes in the "
                  f"run, load average {row['load_average_before'][0]:.2f}", file=sys.stderr, flush=True)

        result = bench_stack(args.scenario, args.duration_s, Path(args.out), rate_hz=args.rate_hz,
                             rt_priority=args.stack_rt_priority, recorder=args.recorder, runs=args.runs,
                             progress=progress)
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "runs.json").write_text(json.dumps(result, indent=2) + "\n")
        (Path(args.out) / "runs.md").write_text(result["table"] + "\n")
        print(json.dumps({k: v for k, v in result.items() if k != "table"}, indent=2))
        print(result["table"])
        return 0
    else:
        from fasm.evaluation.controller_bench import bench_controller

        result = bench_controller(args.scenario, args.horizon, args.controller, args.runs, args.obstacles,
                                  args.robot_model)
    print(json.dumps(result, indent=2))
    return 0


def _add_controller_and_stack(bench_sub: Any) -> None:
    pb = bench_sub.add_parser("controller", help="time FasmController.step",
                              description="The controller step timed in closed loop: on a paper scenario (one "
                              "obstacle), or with --obstacles 3 on the hard runs with two and three obstacles the QP "
                              "corpus comes from (horizon 5 or 10, the recommended safety options); median, p99 and "
                              "max step, and the braking, least-violation and over-budget steps.")
    scenario_argument(pb, "a built-in scenario or a .toml file (with --obstacles 1)", default="exp1-large-fast")
    pb.add_argument("--horizon", type=int, default=1, metavar="N", help="prediction horizon, in steps of ts")
    pb.add_argument("--controller", choices=controller_kinds(), default="fasm", help="the controller kind to time")
    pb.add_argument("--runs", type=int, default=3, metavar="N", help="closed-loop runs to time (of each scenario)")
    deprecated(pb, "--repeat", "--runs", "runs", type=int)
    pb.add_argument("--obstacles", type=int, choices=(1, 3), default=1,
                    help="1: the scenario; 3: the hard multi-obstacle runs (their own scenarios and controller)")
    pb.add_argument("--robot-model", choices=("points", "body"),
                    help="what the barriers keep clear: the paper's seven points or the link capsules (default: the "
                    "scenario's; the hard runs' is the body)")
    pb.set_defaults(func=cmd_bench)
    pb = bench_sub.add_parser("stack", help="the realtime stack as `fasm up --realtime` runs it: missed deadlines, latency",
                              description="The stack `fasm up SCENARIO --realtime` starts (router, observer, controller, "
                              "the MuJoCo sim publishing joint state at 500 Hz and, unless --no-recorder, the "
                              "recorder), as processes on the wall clock. The controller plans at its rate; the sim "
                              "times each state to the command that answers it and counts the control periods whose "
                              "command came more than a period after its state, or not at all (missed deadlines). "
                              "Writes DIR/runs.json and DIR/runs.md (one row a run, the load average beside it).")
    scenario_argument(pb, "a built-in scenario or a .toml file", default="exp1-large-fast")
    pb.add_argument("--duration-s", type=float, default=60.0, metavar="S", help="how long the sim runs, each run [s]")
    deprecated(pb, "--seconds", "--duration-s", "duration_s", type=float)
    pb.add_argument("--rate-hz", type=float, metavar="HZ", help="the controller's rate [Hz] (default: 1 / ts_s, 25 Hz "
                    "at ts_s = 0.04)")
    pb.add_argument("--recorder", action=argparse.BooleanOptionalAction, default=True,
                    help="run the recorder (the default), as `fasm up` does; --no-recorder leaves it out")
    pb.add_argument("--runs", type=int, default=1, metavar="N", help="runs one after the other, DIR/run-K each")
    pb.add_argument("--out", default="out/bench-stack", metavar="DIR", help="folder for the services' logs")
    add_stack_rt_priority(pb)
    pb.set_defaults(func=cmd_bench)


def _add_gateway_reference_transport(bench_sub: Any) -> None:
    pb = bench_sub.add_parser("gateway", help="UR gateway: command arrival to the return of speedJ, against the emulator",
                              description="Start `fasm ur-emulator` on a loopback address, a router, the gateway and a "
                              "client sending joint-velocity commands at 500 Hz; the gateway times each command from "
                              "its arrival to the return of speedJ.")
    pb.add_argument("--duration-s", type=float, default=30.0, metavar="S", help="how long the gateway runs [s]")
    deprecated(pb, "--seconds", "--duration-s", "duration_s", type=float)
    pb.add_argument("--robot-ip", default="127.0.0.2", metavar="IP",
                    help="the emulated robot's address: the bench starts `fasm ur-emulator --robot-ip` there and "
                    "points the gateway at it (loopback only, 127.0.0.0/8; the bench never drives a real robot)")
    pb.add_argument("--out", default="out/bench-gateway", metavar="DIR", help="folder for the processes' logs")
    pb.set_defaults(func=cmd_bench)
    pb = bench_sub.add_parser("reference", help="our controller against the nonlinear CasADi/IPOPT reference, same runs",
                              description="Run each scenario closed loop with FASM's one-QP-per-step controller and "
                              "then with the nonlinear reference (the same problem with exact kinematics and distances, "
                              "CasADi + IPOPT), at each horizon; print safety, tracking and step times side by side "
                              "and the step-time ratio (reference over ours).")
    scenario_argument(pb, "built-in scenarios or .toml files", default=" ".join(REFERENCE_SCENARIOS), many=True)
    pb.add_argument("--horizon", action="append", type=int, metavar="N",
                    help="a prediction horizon, in steps of ts (repeatable; default: 1, 5 and 10; 5 and 10 with "
                    "--obstacles 3)")
    pb.add_argument("--duration-s", type=float, metavar="S", help="cut each scenario to its first S seconds [s]")
    pb.add_argument("--obstacles", type=int, choices=(1, 3), default=1,
                    help="1: the scenarios; 3: the hard multi-obstacle runs at N = 5 and 10 instead")
    pb.add_argument("--out", default="out/bench-reference", metavar="DIR", help="where reference.json and reference.md go")
    pb.set_defaults(func=cmd_bench)
    pb = bench_sub.add_parser("transport", help="the floor: a round trip through the router with no computation",
                              description="Joint-state-sized samples every 2 ms from a plant client to an echoing "
                              "controller client and back, through a `fasm router` process.")
    pb.add_argument("--duration-s", type=float, default=4.0, metavar="S",
                    help=f"how long to send, one sample every {TRANSPORT_PERIOD_S * 1e3:g} ms [s]")
    deprecated(pb, "--count", "--duration-s", "duration_s", type=int, convert=lambda n: n * TRANSPORT_PERIOD_S,
               hint=f"; --count N is --duration-s N*{TRANSPORT_PERIOD_S:g}")
    pb.set_defaults(func=cmd_bench)


def _add_ros2(bench_sub: Any) -> None:
    pb = bench_sub.add_parser("ros2", help="the ROS 2 bridge: /joint_states in to the velocity command out, no "
                              "controller step", description="Start a router and `fasm ros2 ur5-cell` as processes, "
                              "a driver putting /joint_states at 500 Hz in rmw_zenoh's contract and a fake controller "
                              "answering each joint state at once; time each joint state from its put to the command "
                              "the bridge puts for it on /forward_velocity_controller/commands (four router hops).")
    pb.add_argument("--duration-s", type=float, default=10.0, metavar="S", help="how long to send joint states [s]")
    pb.add_argument("--out", default="out/bench-ros2", metavar="DIR", help="folder for the processes' logs")
    pb.set_defaults(func=cmd_bench)


def add_bench(sub: Any) -> None:
    """`fasm bench` and its targets."""
    p = sub.add_parser("bench", help="benchmarks: the controller step, the stack, the gateway, the transport, ...",
                       description="Time a part of FASM and print the result as JSON (the reference and the solvers: "
                       "as a table); docs/BENCHMARKS.md reports them.")
    bench_sub = p.add_subparsers(dest="target", required=True, metavar="TARGET")
    _add_controller_and_stack(bench_sub)
    _add_gateway_reference_transport(bench_sub)
    _add_ros2(bench_sub)
    from fasm.cli.qp_corpus import add_bench_solvers_parser

    add_bench_solvers_parser(bench_sub)
