"""`fasm bench TARGET`: the controller step, the realtime stack, the gateway, the transport and the reference."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from fasm.cli.common import add_stack_rt_priority, controller_kinds


def _bench_reference(args: argparse.Namespace) -> dict[str, Any]:
    """Our controller beside the nonlinear reference; reference.json and reference.md written, the table printed."""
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
    return result


def cmd_bench(args: argparse.Namespace) -> int:
    """Run the benchmark `args.target` names and print its JSON (the reference: its table)."""
    if args.target == "reference":
        _bench_reference(args)
        return 0
    if args.target == "gateway":
        from fasm.evaluation.gateway_bench import bench_gateway

        result = bench_gateway(args.seconds, args.robot_ip, Path(args.out))
    elif args.target == "transport":
        from fasm.stack import bench_transport

        result = bench_transport(args.count)
    elif args.target == "stack":
        from fasm.stack import bench_stack

        def progress(row: dict) -> None:
            print(f"fasm bench stack: run {row['run']} of {args.runs}: {row.get('missed_deadlines')} of "
                  f"{row.get('control_periods')} deadlines missed, {row.get('repeat_answers')} stale-state brakes in the "
                  f"run, load average {row['load_average_before'][0]:.2f}", file=sys.stderr, flush=True)

        result = bench_stack(args.scenario, args.seconds, Path(args.out), rate_hz=args.rate_hz,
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

        result = bench_controller(args.scenario, args.horizon, args.controller, args.repeat)
    print(json.dumps(result, indent=2))
    return 0


def _add_controller_and_stack(bench_sub: Any) -> None:
    pb = bench_sub.add_parser("controller", help="time FasmController.step")
    pb.add_argument("--horizon", type=int, default=1, metavar="N")
    pb.add_argument("--controller", choices=controller_kinds(), default="fasm")
    pb.add_argument("--scenario", default="exp1-large-fast")
    pb.add_argument("--repeat", type=int, default=3, help="closed-loop runs to time (default 3)")
    pb.set_defaults(func=cmd_bench)
    pb = bench_sub.add_parser("stack", help="the realtime stack as `fasm up --realtime` runs it: missed deadlines, latency",
                              description="The stack `fasm up SCENARIO --realtime` starts (router, observer, controller, "
                              "the MuJoCo sim publishing joint state at 500 Hz and, unless --no-recorder, the "
                              "recorder), as processes on the wall clock. The controller plans at its rate; the sim "
                              "times each state to the command that answers it and counts the control periods whose "
                              "command came more than a period after its state, or not at all (missed deadlines). "
                              "Writes DIR/runs.json and DIR/runs.md (one row a run, the load average beside it).")
    pb.add_argument("--seconds", type=float, default=60.0)
    pb.add_argument("--scenario", default="exp1-large-fast")
    pb.add_argument("--rate-hz", type=float, metavar="HZ", help="the controller's rate (default 1 / ts_s: 25 Hz)")
    pb.add_argument("--recorder", action=argparse.BooleanOptionalAction, default=True,
                    help="run the recorder, as `fasm up` does (default); --no-recorder leaves it out")
    pb.add_argument("--runs", type=int, default=1, metavar="N", help="runs one after the other, DIR/run-K each (default 1)")
    pb.add_argument("--out", default="out/bench-stack", metavar="DIR", help="folder for the services' logs")
    add_stack_rt_priority(pb)
    pb.set_defaults(func=cmd_bench)


def _add_gateway_reference_transport(bench_sub: Any) -> None:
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


def add_bench(sub: Any) -> None:
    """`fasm bench` and its targets."""
    p = sub.add_parser("bench", help="benchmark the controller step; print JSON timings",
                       description="Time the full controller step (kinematics, QP build, ProxQP solve) over every "
                       "step of a closed-loop paper scenario.")
    bench_sub = p.add_subparsers(dest="target", required=True, metavar="TARGET")
    _add_controller_and_stack(bench_sub)
    _add_gateway_reference_transport(bench_sub)
    from fasm.cli.qp_corpus import add_bench_solvers_parser

    add_bench_solvers_parser(bench_sub)
