"""The command-line convention every FASM program follows: help that shows each option's default, and the old
spellings of renamed options, kept for one release with a deprecation message.

The convention itself: a numeric option with a unit names it (`--duration-s`, `--rate-hz`, `--max-speed-rad-s`),
counts of runs are `--runs`, the robot's address is `--robot-ip`, the output folder is `--out DIR`, a scenario is
the positional SCENARIO. `tests/test_cli_convention.py` walks every parser of `fasm` and checks it.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any

REMOVAL = "it will be removed in the next release"


def warn_deprecated(old: str, new: str, hint: str = "") -> None:
    """Tell the user on stderr that `old` is deprecated and `new` replaces it."""
    print(f"fasm: {old} is deprecated, use {new} ({REMOVAL}){hint}", file=sys.stderr, flush=True)


def _default_text(default: Any) -> str | None:
    """A default as the help shows it, or None where there is nothing worth showing."""
    if default is None or default is argparse.SUPPRESS or isinstance(default, bool):
        return None
    if isinstance(default, (list, tuple)):
        return " ".join(_default_text(v) or "" for v in default) if default else None
    return f"{default:g}" if isinstance(default, float) else str(default)


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Help that ends each option's text with its default, unless the default is None, False or empty (nothing to
    show) or the text places it itself with %(default)s."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help
        if text is None or text is argparse.SUPPRESS or "%(default)" in text:
            return text
        shown = _default_text(action.default)
        return text if shown is None else f"{text} (default: {shown.replace('%', '%%')})"


class Parser(argparse.ArgumentParser):
    """An ArgumentParser with DefaultsHelpFormatter; its sub-parsers are Parsers too."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)


class DeprecatedAlias(argparse.Action):
    """An old spelling of an option: stores into the new option's dest (through `convert` if given, appended with
    `append`) and warns on stderr the first time it is used. Hidden from --help."""

    def __init__(self, option_strings: Sequence[str], dest: str, new: str, append: bool = False,
                 convert: Callable[[Any], Any] | None = None, hint: str = "", **kwargs: Any) -> None:
        kwargs.setdefault("default", argparse.SUPPRESS)
        kwargs["help"] = argparse.SUPPRESS
        super().__init__(option_strings, dest, **kwargs)
        self.new, self.append, self.convert, self.hint = new, append, convert, hint
        self.warned = False

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        if not self.warned:
            warn_deprecated(option_string or self.option_strings[0], self.new, self.hint)
            self.warned = True
        value = self.const if self.nargs == 0 else values
        if self.convert is not None:
            value = self.convert(value)
        if self.append:
            value = [*(getattr(namespace, self.dest, None) or []), value]
        setattr(namespace, self.dest, value)


def deprecated(parser: Any, old: str, new: str, dest: str, **kwargs: Any) -> argparse.Action:
    """Add `old` to `parser` (or an argument group) as a deprecated spelling of `new` that stores into `dest` (a
    flag without a value: nargs=0 and const; a value's type, append, convert and hint as DeprecatedAlias takes them)."""
    return parser.add_argument(old, action=DeprecatedAlias, new=new, dest=dest, **kwargs)


def scenario_argument(parser: argparse.ArgumentParser, help_text: str, default: str | None = None,
                      many: bool = False, metavar: str = "SCENARIO") -> None:
    """An optional positional SCENARIO (several with `many`, the command's fallback then the default), and
    --scenario as its deprecated spelling.

    The positional's own default is SUPPRESS and the alias carries the default, so that a --scenario given anywhere
    on the line is not overwritten by the empty positional argparse fills in at the end."""
    if default is not None:
        help_text = f"{help_text} (default: {default})"
    parser.add_argument("scenario", nargs="*" if many else "?", default=argparse.SUPPRESS, metavar=metavar,
                        help=help_text)
    deprecated(parser, "--scenario", f"the positional {metavar}", "scenario", append=many,
               default=None if many else default)
