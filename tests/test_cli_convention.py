"""One command-line convention for every parser of `fasm` (fasm.command_line): every option explains itself, a
numeric option names its unit, every --help shows the defaults, the old spellings still parse and warn, and `fasm
--version` names the build."""

from __future__ import annotations

import argparse
from collections.abc import Iterator

import pytest

from fasm.command_line import DefaultsHelpFormatter, DeprecatedAlias, Parser, warn_deprecated

# The units a numeric option's name may end in.
UNIT_SUFFIXES = ("-s", "-ms", "-hz", "-m", "-rad", "-rad-s", "-rad-s2",
                 "-cm")  # -cm: observer-bound's --delta-cm, in the paper's unit as its output's delta_cm
# Numeric options without a unit, and why.
DIMENSIONLESS = {
    "--horizon": "a number of steps of ts",
    "--p-gamma": "a cost weight",
    "--alpha": "the observer's gains, per sample",
    "--eta": "a bound on a spectral radius",
    "--runs": "a number of runs (closed-loop runs, sweep runs, solves of a QP)",
    "--workers": "a number of processes",
    "--keep": "a number of steps",
    "--replay": "a run index",
    "--export": "a run index",
    "--rt-priority": "a SCHED_FIFO priority",
    "--control-port": "a TCP port number",
    "--obstacles": "a number of obstacles",
}
# Spellings the convention replaced: only deprecated aliases may still carry them.
OLD = {"--seconds", "--frequency", "--frequency-hz", "--ip", "--count", "--repeat", "--scenario", "--ts", "--delta",
       "--q0", "--acceleration-rad-s2"}


def fasm_parser() -> argparse.ArgumentParser:
    from fasm.cli import build_parser

    return build_parser()


def standalone_parsers() -> dict[str, argparse.ArgumentParser]:
    """`fasm` and the programs that have a command line of their own besides it."""
    from fasm.evaluation.gateway_bench import build_parser as gateway_bench_parser
    from fasm.ur_emulator.process import build_parser as emulator_parser

    return {"fasm": fasm_parser(), "python -m fasm.ur_emulator": emulator_parser(),
            "python -m fasm.evaluation.gateway_bench": gateway_bench_parser()}


def walk(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    """Every parser under `parser`, by its command path."""
    yield " ".join(path) or "(top)", parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from walk(sub, (*path, name))


def options() -> Iterator[tuple[str, argparse.Action]]:
    for program, top in standalone_parsers().items():
        for where, parser in walk(top):
            for action in parser._actions:
                if action.option_strings and not isinstance(action, argparse._HelpAction):
                    yield f"{program} {where}", action


def test_every_option_and_argument_has_help():
    missing = []
    for program, top in standalone_parsers().items():
        for where, parser in walk(top):
            for action in parser._actions:
                name = action.option_strings[-1] if action.option_strings else action.metavar or action.dest
                hidden = action.help is argparse.SUPPRESS
                if isinstance(action, DeprecatedAlias):
                    continue
                if isinstance(action, argparse._SubParsersAction):
                    continue
                if hidden or not (action.help or "").strip():
                    missing.append(f"{program} {where} {name}")
    assert not missing, "options without help: " + ", ".join(missing)


def test_every_numeric_option_names_its_unit_or_is_a_plain_number():
    wrong = []
    for where, action in options():
        if isinstance(action, DeprecatedAlias) or action.type not in (int, float):
            continue
        name = max(action.option_strings, key=len)
        if not name.endswith(UNIT_SUFFIXES) and name not in DIMENSIONLESS:
            wrong.append(f"{where} {name}")
    assert not wrong, f"numeric options without a unit suffix {UNIT_SUFFIXES} or a reason in DIMENSIONLESS: {wrong}"


def test_the_old_spellings_are_only_deprecated_aliases():
    live = [f"{where} {flag}" for where, action in options() if not isinstance(action, DeprecatedAlias)
            for flag in action.option_strings if flag in OLD]
    assert not live, f"old spellings still options of their own: {live}"


def test_every_help_shows_its_defaults():
    plain = [f"{program} {where}" for program, top in standalone_parsers().items() for where, parser in walk(top)
             if not issubclass(parser.formatter_class, DefaultsHelpFormatter)]  # type: ignore[arg-type]
    assert not plain, f"parsers whose --help hides the defaults: {plain}"
    help_text = fasm_parser()._subparsers._group_actions[0].choices["ur-gateway"].format_help()  # type: ignore
    flat = " ".join(help_text.split())
    for shown in ("(default: 0.1)", "(default: 0.05)", "else 1.4)", "else 0.6)"):  # the gateway's safety defaults
        assert shown in flat, shown


def test_the_formatter_shows_a_default_only_where_there_is_one():
    parser = Parser(prog="p")
    parser.add_argument("--a-s", type=float, default=0.25, help="a")
    parser.add_argument("--b", help="b")
    parser.add_argument("--c", action="store_true", help="c")
    parser.add_argument("--d-rad", type=float, nargs=2, default=[1.0, 1.5707963267948966], help="d")
    parser.add_argument("--e", default="x", help="e, %(default)s first")
    parser.add_argument("--f", action="append", default=[], help="f")
    flat = " ".join(parser.format_help().split())
    assert "a (default: 0.25)" in flat and "d (default: 1 1.5708)" in flat and "e, x first --f" in flat
    assert flat.count("default") == 2 and "None" not in flat and "False" not in flat and "[]" not in flat


# Every deprecated alias: the command line with the old spelling, the new dest and the value it must hold.
ALIASES = [
    (["bench", "stack", "--seconds", "5"], "duration_s", 5.0),
    (["bench", "stack", "--scenario", "exp1-small-fast"], "scenario", "exp1-small-fast"),
    (["bench", "gateway", "--seconds", "5"], "duration_s", 5.0),
    (["bench", "transport", "--count", "500"], "duration_s", 1.0),
    (["bench", "controller", "--repeat", "2"], "runs", 2),
    (["bench", "controller", "--scenario", "exp1-small-fast", "--horizon", "3"], "scenario", "exp1-small-fast"),
    (["bench", "reference", "--scenario", "a", "--scenario", "b"], "scenario", ["a", "b"]),
    (["bench", "solvers", "--repeat", "1"], "runs", 1),
    (["ur-gateway", "--robot-ip", "127.0.0.2", "--scenario", "ur5-cell"], "scenario", "ur5-cell"),
    (["ur-gateway", "--robot-ip", "127.0.0.2", "--frequency-hz", "125"], "rate_hz", 125.0),
    (["ur-gateway", "--robot-ip", "127.0.0.2", "--acceleration-rad-s2", "0.5"], "accel_limit_rad_s2", 0.5),
    (["up", "ur5-cell", "--plant", "ur", "--acceleration-rad-s2", "0.5"], "accel_limit_rad_s2", 0.5),
    (["ur-emulator", "--ip", "127.0.0.9"], "robot_ip", "127.0.0.9"),
    (["ur-emulator", "--frequency", "125"], "rate_hz", 125.0),
    (["ur-emulator", "--q0", "0", "1", "2", "3", "4", "5"], "q0_rad", [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]),
    (["observer-bound", "--ts", "0.02"], "ts_s", 0.02),
    (["observer-bound", "--delta", "0.5"], "delta_cm", 0.5),
    (["scenarios", "--show", "ur5-cell"], "name", "ur5-cell"),
    (["sweep", "safety", "--show"], "show", True),
    (["sweep", "--list"], "list", True),
]


def test_every_deprecated_alias_has_a_case():
    aliases = {(where, flag) for where, parser in walk(fasm_parser()) for action in parser._actions
               if isinstance(action, DeprecatedAlias) for flag in action.option_strings}
    tested = {(_command(argv), _old(argv)) for argv, _, _ in ALIASES}
    assert aliases == tested, f"deprecated aliases without a case in ALIASES: {sorted(aliases - tested)}"


def _command(argv: list[str]) -> str:
    """The command path `argv` starts with (the words that name sub-parsers), as walk() names it."""
    words, parser = [], fasm_parser()
    for word in argv:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or word not in subs[0].choices:
            break
        words.append(word)
        parser = subs[0].choices[word]
    return " ".join(words)


def _old(argv: list[str]) -> str:
    return next(a for a in argv if a in OLD | {"--show", "--list"})


@pytest.mark.parametrize("argv,dest,value", ALIASES, ids=[" ".join(a) for a, _, _ in ALIASES])
def test_a_deprecated_alias_parses_to_the_new_option_and_warns_once(argv, dest, value, capsys):
    args = fasm_parser().parse_args(argv)
    assert getattr(args, dest) == pytest.approx(value) if isinstance(value, float) else getattr(args, dest) == value
    err = capsys.readouterr().err
    old = _old(argv)
    assert err.count("is deprecated") == 1 and f"fasm: {old} is deprecated, use " in err
    assert "(it will be removed in the next release)" in err


def test_the_standalone_emulator_takes_the_old_spellings_too(capsys):
    from fasm.ur_emulator.process import build_parser

    args = build_parser().parse_args(["--ip", "127.0.0.4", "--frequency", "125"])
    assert (args.robot_ip, args.rate_hz) == ("127.0.0.4", 125.0)
    assert capsys.readouterr().err.count("is deprecated") == 2


def test_the_new_spellings_parse_without_a_warning(capsys):
    parser = fasm_parser()
    assert parser.parse_args(["bench", "controller", "exp1-small-fast", "--runs", "2"]).scenario == "exp1-small-fast"
    assert parser.parse_args(["bench", "controller"]).scenario == "exp1-large-fast"
    assert parser.parse_args(["bench", "stack", "--duration-s", "3"]).duration_s == 3.0
    assert parser.parse_args(["bench", "reference"]).scenario is None  # the command's two scenarios
    assert parser.parse_args(["bench", "reference", "a", "b"]).scenario == ["a", "b"]
    assert parser.parse_args(["ur-gateway", "ur5-cell", "--robot-ip", "127.0.0.2"]).scenario == "ur5-cell"
    assert parser.parse_args(["ur-emulator", "--robot-ip", "127.0.0.5", "--rate-hz", "125"]).rate_hz == 125.0
    assert capsys.readouterr().err == ""


def test_scenarios_and_sweeps_list_and_show_the_same_way(capsys):
    from fasm.cli import main

    assert main(["scenarios", "show", "ur5-cell"]) == 0
    out = capsys.readouterr()
    assert "[limits]" in out.out and out.err == ""
    assert main(["scenarios", "--show", "ur5-cell"]) == 0
    old = capsys.readouterr()
    assert old.out == out.out and "--show is deprecated, use fasm scenarios show NAME" in old.err
    assert main(["sweeps", "show", "safety"]) == 0
    out = capsys.readouterr()
    assert "[[controllers]]" in out.out and out.err == ""
    assert main(["sweep", "safety", "--show"]) == 0
    old = capsys.readouterr()
    assert old.out == out.out and "--show is deprecated, use fasm sweeps show NAME" in old.err
    assert main(["sweeps", "list"]) == 0
    out = capsys.readouterr()
    assert "safety" in out.out and out.err == ""
    assert main(["sweep", "--list"]) == 0
    assert capsys.readouterr().out == out.out


def test_bare_scenarios_lists_them_with_a_deprecation(capsys):
    from fasm.cli import main

    assert main(["scenarios", "list"]) == 0
    new = capsys.readouterr()
    assert "exp1-large-fast" in new.out and "ur5-cell" in new.out and new.err == ""
    assert main(["scenarios"]) == 0
    old = capsys.readouterr()
    assert old.out == new.out
    assert "fasm: `fasm scenarios` alone is deprecated, use `fasm scenarios list`" in old.err


def test_warn_deprecated_says_what_replaces_the_old_spelling(capsys):
    warn_deprecated("--seconds", "--duration-s")
    assert capsys.readouterr().err == \
        "fasm: --seconds is deprecated, use --duration-s (it will be removed in the next release)\n"


def test_version_prints_the_version_and_the_provenance_line(capsys):
    from fasm.cli import main
    from fasm.provenance import fasm_version, git_commit, machine_line

    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    version, provenance = capsys.readouterr().out.splitlines()
    assert version == f"fasm {fasm_version()}"
    assert provenance == f"commit {git_commit()}; {machine_line()}"


def test_help_shows_no_password_and_the_environment_still_gives_it(monkeypatch):
    from fasm.transport import connection_from_args

    monkeypatch.setenv("FASM_ZENOH_PASSWORD", "s3cret-from-env")
    parser = fasm_parser()
    sub = parser._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    assert "s3cret" not in sub["observer"].format_help()
    assert connection_from_args(parser.parse_args(["observer", "ur5-cell"])).password == "s3cret-from-env"
    given = parser.parse_args(["observer", "ur5-cell", "--password", "typed"])
    assert connection_from_args(given).password == "typed"


def documented_lines() -> Iterator[tuple[str, str, bool]]:
    """Every line of the shell blocks of README.md and docs/*.md and of the Makefile, and every inline `code` span
    of those documents outside the blocks (its words joined onto one line): where, the text, and whether it is an
    inline span (a mention, which may leave out a command's required arguments)."""
    import re

    from source_tree import ROOT

    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        state, prose = "prose", []  # prose, a shell block ("sh") or a block in another language ("other")
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if line.startswith("```"):
                opens = state == "prose"
                state = ("sh" if line.strip() in ("```sh", "```bash") else "other") if opens else "prose"
            elif state == "sh":
                yield f"{path.name}:{n}", line, False
            prose.append(line if state == "prose" and not line.startswith("```") else "")
        text = "\n".join(prose)
        for span in re.finditer(r"`([^`]+)`", text):
            words = " ".join(span.group(1).split())
            if words.startswith("fasm "):
                yield f"{path.name}:{text.count(chr(10), 0, span.start()) + 1}", words, True
    for n, line in enumerate((ROOT / "Makefile").read_text().splitlines(), 1):
        yield f"Makefile:{n}", line.replace("$(BIN)/", ""), False


def documented_commands() -> Iterator[tuple[str, list[str], bool]]:
    """Every `fasm ...` command of documented_lines(): where, its arguments up to a pipe, a redirection or a comment
    (an optional `[--flag]` taken as given), and whether it is an inline mention."""
    import re
    import shlex

    for where, line, inline in documented_lines():
        found = re.match(r"\s*(?:\.venv/bin/)?fasm\s+(.*)", line)
        if found:
            text = re.split(r"\s[|>]", found.group(1).split(" #")[0])[0]
            yield where, [a.strip("[]") for a in shlex.split(text)], inline


# What an inline mention may leave out or write as a placeholder: a command's required arguments, and a value
# written as its metavar (`--horizon N`, `--controller KIND`, `RUN...`).
PLACEHOLDER = r"'[A-Z][A-Z0-9_]*(?:\.\.\.)?'"
MENTION_ERRORS = (r"the following arguments are required", rf"invalid \w+ value: {PLACEHOLDER}",
                  rf"invalid choice: {PLACEHOLDER}")


def command_errors(commands: list[tuple[str, list[str], bool]], capsys) -> list[str]:
    """What is wrong with each documented command: a parse error (an inline mention's missing arguments and
    placeholders aside) or a deprecated spelling."""
    import re

    wrong = []
    for where, argv, inline in commands:
        try:
            fasm_parser().parse_args(argv)
        except SystemExit as stop:
            if stop.code != 0:  # --help and --version exit 0
                error = capsys.readouterr().err.strip().splitlines()[-1]
                if not (inline and any(re.search(allowed, error) for allowed in MENTION_ERRORS)):
                    wrong.append(f"{where}: fasm {' '.join(argv)}: {error}")
                continue
        err = capsys.readouterr().err
        if "deprecated" in err:
            wrong.append(f"{where}: fasm {' '.join(argv)}: {' '.join(err.split())}")
    return wrong


def test_the_documented_commands_parse_in_the_new_spellings(capsys):
    commands = list(documented_commands())
    assert len([c for c in commands if not c[2]]) > 20 and len([c for c in commands if c[2]]) > 50
    wrong = command_errors(commands, capsys)
    assert not wrong, "\n".join(wrong)


def test_an_inline_command_with_an_old_or_unknown_flag_is_caught(tmp_path, monkeypatch, capsys):
    import source_tree

    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("Run `fasm observer-bound --ts 0.02` or\n`fasm up exp1-large-fast\n--no-such-flag`"
                                        ", `fasm escape SWEEP RUN...` or `fasm experiment`.\n"
                                        "```python\nx = '`fasm up --bogus`'\n```\n")
    (tmp_path / "Makefile").write_text("")
    monkeypatch.setattr(source_tree, "ROOT", tmp_path)
    found = list(documented_commands())
    assert found == [("README.md:1", ["observer-bound", "--ts", "0.02"], True),
                     ("README.md:2", ["up", "exp1-large-fast", "--no-such-flag"], True),
                     ("README.md:3", ["escape", "SWEEP", "RUN..."], True), ("README.md:3", ["experiment"], True)]
    assert command_errors(found, capsys) == [
        "README.md:1: fasm observer-bound --ts 0.02: fasm: --ts is deprecated, use --ts-s (it will be removed in "
        "the next release)",
        "README.md:2: fasm up exp1-large-fast --no-such-flag: fasm: error: unrecognized arguments: --no-such-flag"]
