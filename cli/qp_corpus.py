"""`fasm corpus` (record the hard steps' QPs of closed-loop runs) and `fasm bench solvers` (compare QP solvers on
such a corpus). `add_corpus_parser` and `add_bench_solvers_parser` add them to `fasm`'s parser and to its `bench`
targets; `python -m fasm.cli.qp_corpus corpus|bench-solvers ...` runs them on their own."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fasm.command_line import Parser, deprecated
from fasm.errors import FasmError

DEFAULT_CORPUS = "tests/corpus/hard.npz"


def add_corpus_parser(sub: argparse._SubParsersAction, name: str = "corpus") -> None:
    """The `corpus` command."""
    from fasm.evaluation.corpus_runs import DEFAULT_RUNS

    p = sub.add_parser(name, help="record the controller's QPs of sweep runs; keep the hard steps",
                       description="Run sweep runs in closed loop, record every QP the controller solved (matrices, "
                       "bounds, warm start, settings, outcome) and each step's time split into OUT/corpus.npz, and "
                       "keep the hard steps (slowest, most iterations, infeasible, and a few ordinary ones) in "
                       "OUT/hard.npz; OUT/summary.json says what they hold. tests/corpus/ is built with the defaults.")
    p.add_argument("--run", action="append", metavar="SWEEP:INDEX:LABEL",
                   help="a sweep run, as `fasm sweep SWEEP --export INDEX --controller LABEL` names it (repeatable; "
                   f"default: {' '.join(str(r) for r in DEFAULT_RUNS)})")
    p.add_argument("--out", default="out/corpus", metavar="DIR", help="the folder to write")
    p.add_argument("--keep", type=int, default=12, metavar="K",
                   help="steps of each run kept per reason: slowest, most iterations, infeasible, ordinary")
    p.set_defaults(func=cmd_corpus)


def add_bench_solvers_parser(bench_sub: argparse._SubParsersAction, name: str = "solvers") -> None:
    """The `bench solvers` target."""
    p = bench_sub.add_parser(name, help="ProxQP, DAQP, PIQP and OSQP on a QP corpus: time, iterations, agreement",
                             description="Solve every QP of a corpus (`fasm corpus`) with each solver from the warm "
                             "start the controller had, and compare with a high-accuracy reference: time (median, p99, "
                             "max), iterations, objective gap, violation, infeasible QPs found infeasible. Needs the "
                             "optional extra `solvers` (pip install -e '.[solvers]').")
    p.add_argument("corpus", nargs="?", default=DEFAULT_CORPUS, metavar="CORPUS", help="the corpus file")
    p.add_argument("--solver", action="append", metavar="NAME",
                   help="a solver to compare (repeatable; default: all, proxqp-fasm proxqp-default daqp piqp osqp)")
    p.add_argument("--runs", type=int, default=3, metavar="N", help="solves of each QP by each solver, the fastest kept")
    deprecated(p, "--repeat", "--runs", "runs", type=int)
    p.add_argument("--out", default="out/bench-solvers", metavar="DIR", help="where solvers.json and solvers.md go")
    p.set_defaults(func=cmd_bench_solvers)


def cmd_corpus(args: argparse.Namespace) -> int:
    """Record the runs, keep their hard steps, print the summary."""
    from fasm.evaluation.qp_corpus import DEFAULT_RUNS, HardSelection, SweepRun, build_corpus

    runs = [SweepRun.parse(r) for r in args.run] if args.run else list(DEFAULT_RUNS)
    k = args.keep
    summary = build_corpus(Path(args.out), runs, HardSelection(k, k, k, k),
                           progress=lambda what: print(f"fasm corpus: recording {what}", file=sys.stderr, flush=True))
    print(json.dumps({key: v for key, v in summary.items() if key != "kept"}, indent=2))
    return 0


def cmd_bench_solvers(args: argparse.Namespace) -> int:
    """Compare the solvers on the corpus; print the table, write it and the figures as JSON."""
    from fasm.errors import ConfigError
    from fasm.evaluation.qp_solvers import default_adapters
    from fasm.evaluation.solver_comparison import compare_solvers, format_comparison

    adapters = default_adapters()
    if args.solver:
        names = [a.name for a in adapters]
        unknown = sorted(set(args.solver) - set(names))
        if unknown:
            raise ConfigError(f"--solver {', '.join(unknown)}: unknown; choose from {', '.join(names)}")
        adapters = [a for a in adapters if a.name in args.solver]

    def progress(done: int, total: int) -> None:
        if done % 20 == 0:
            print(f"fasm bench solvers: {done}/{total} QPs", file=sys.stderr, flush=True)

    result = compare_solvers(Path(args.corpus), adapters, args.runs, progress)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "solvers.json").write_text(json.dumps(result, indent=2) + "\n")
    table = format_comparison(result)
    (out / "solvers.md").write_text(table + "\n")
    print(table)
    print(f"wrote {out}/solvers.json and solvers.md")
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m fasm.cli.qp_corpus corpus ...` or `... bench-solvers ...`."""
    parser = Parser(prog="python -m fasm.cli.qp_corpus", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_corpus_parser(sub)
    add_bench_solvers_parser(sub, "bench-solvers")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        return args.func(args)
    except FasmError as e:
        print(f"fasm: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
