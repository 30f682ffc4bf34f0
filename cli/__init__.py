"""The `fasm` command: one sub-module per command group, each adding its own sub-commands.

experiments (experiment, reproduce, scenarios), tools (observer-bound, ur-emulator), bench, stack (up), goto, services
(router, observer, controller, sim, obstacles, recorder, ur-gateway), sweeps (sweep, sweeps, sweep-diff, escape) and
the QP corpus (corpus, bench solvers) and docs (docs configuration). Every parser follows one convention (fasm.command_line): units in the names
of numeric options, defaults in the help, old spellings kept for one release with a deprecation message.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from fasm.errors import FasmError


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command, in the order `fasm --help` lists them."""
    from fasm.cli import bench, docs, experiments, goto, qp_corpus, services, stack, sweeps, tools
    from fasm.cli.common import VersionAction
    from fasm.command_line import Parser

    parser = Parser(
        prog="fasm",
        description="FASM: flexible active safety motion control of a UR5 among moving obstacles, a CBF-guided MPC "
        "(decay rates optimised online, GPIO obstacle observer, one QP a step: DAQP by default, ProxQP selectable). SI "
        "units; world frame = URDF base_link.",
    )
    parser.add_argument("--version", action=VersionAction, help="print the FASM version, the git commit of the "
                        "source and the machine (the provenance every output carries), and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    experiments.add_experiment(sub)
    tools.add_observer_bound(sub)
    tools.add_body(sub)
    bench.add_bench(sub)
    stack.add_up(sub)
    goto.add_goto(sub)
    services.add_services(sub)
    tools.add_ur_emulator(sub)
    tools.add_precompile(sub)
    sweeps.add_sweep(sub)
    sweeps.add_escape(sub)
    qp_corpus.add_corpus_parser(sub)
    experiments.add_scenarios(sub)
    sweeps.add_sweeps(sub)
    docs.add_docs(sub)
    return parser


def _hear_sigint() -> None:
    """SIGINT is how Ctrl-C and `fasm up` stop every fasm process. A process started in the background of a
    non-interactive shell inherits it ignored, and so would each service `fasm up` starts: the stop unheard, the
    launcher waiting out its timeouts. Restore Python's handler."""
    if threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: list[str] | None = None) -> int:
    """Run the command `argv` names (default the process's arguments); its exit status."""
    _hear_sigint()
    argv = sys.argv[1:] if argv is None else argv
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
