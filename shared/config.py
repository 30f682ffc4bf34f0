"""Typed, validated tables: frozen dataclasses built from TOML with clear errors for unknown keys and bad values."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import json
import math
import textwrap
import tokenize
import types
import typing
from typing import Any, NamedTuple, TypeVar

from fasm.errors import ConfigError

T = TypeVar("T")


def _describe(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin is tuple:
        inner = typing.get_args(hint)
        if inner and typing.get_origin(inner[0]) is tuple:
            return "a list of lists of numbers"
        return "a list of strings" if inner and inner[0] is str else "a list of numbers"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(hint) if a is not type(None))
    return {float: "a number", int: "a whole number", bool: "true or false", str: "a string"}.get(hint, str(hint))


def coerce(value: Any, hint: Any, where: str) -> Any:
    """`value` as the type `hint` names (float, int, bool, str, tuple[X, ...], X | None, or a class with a
    `from_toml(value, where)` of its own, such as a sweep's ranges), or ConfigError."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return coerce(value, args[0], where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} = {value!r}: expected {_describe(hint)}")
        inner = typing.get_args(hint)[0] if typing.get_args(hint) else float
        return tuple(coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value))
    if callable(getattr(hint, "from_toml", None)):
        return hint.from_toml(value, where)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r}: expected true or false")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} = {value!r}: expected a whole number")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{where} = {value!r}: expected a finite number")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r}: expected a string")
        return value
    raise ConfigError(f"{where}: unsupported type {hint}")


def from_table(cls: type[T], table: dict[str, Any], where: str, skip: tuple[str, ...] = (), **parsed: Any) -> T:
    """An instance of the dataclass `cls` from a TOML table; unknown keys and bad values raise ConfigError.

    Fields in `skip` are not read from the table; `parsed` gives values already built by the caller."""
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] must be a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    fields = [f.name for f in dataclasses.fields(typing.cast(Any, cls)) if f.name not in skip and f.name not in parsed and f.init]
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(f"unknown key(s) {', '.join(unknown)} in [{where}]; valid keys are: {', '.join(fields)}")
    values = {name: coerce(table[name], hints[name], f"{where}.{name}") for name in fields if name in table}
    try:
        return cls(**values, **parsed)
    except ConfigError as e:
        raise ConfigError(f"[{where}] {e}") from e


# -- what a table's keys are, for docs/CONFIGURATION.md ---------------------------------------------------------

# The unit a key's name ends in (the names carry SI units), longest suffix first.
UNIT_SUFFIXES = (("_rad_s2", "rad/s^2"), ("_rad_s", "rad/s"), ("_m_s", "m/s"), ("_rad", "rad"), ("_ms", "ms"),
                 ("_hz", "Hz"), ("_cm", "cm"), ("_m", "m"), ("_s", "s"))


class KeyDoc(NamedTuple):
    """One key of a configuration file: its name, the values it takes, its unit, its default (a TOML value; "" for
    a key without one) and what it means."""

    name: str
    type: str
    unit: str
    default: str
    meaning: str


def unit_of(name: str) -> str:
    """The unit a key's name states ("accel_limit_rad_s2" -> "rad/s^2"), "" for a name that states none."""
    return next((unit for suffix, unit in UNIT_SUFFIXES if name.endswith(suffix)), "")


def toml_text(value: Any) -> str:
    """A default as a TOML value (true, 0.04, "brake", [1.0, 0.0]); "" for None, a key left out by default, and for
    a table (a dataclass), whose keys have their own defaults."""
    if value is None or dataclasses.is_dataclass(value):
        return ""
    if isinstance(value, tuple):
        value = [list(v) if isinstance(v, tuple) else v for v in value]
    return json.dumps(value)


def field_docs(cls: type) -> dict[str, str]:
    """The comment of each field of the dataclass `cls` in its source: the comment lines right above the field
    (no blank line between) and the comment at the end of its line, joined."""
    source = textwrap.dedent(inspect.getsource(cls))
    lines = source.splitlines()
    comments = {tok.start[0]: tok.string.lstrip("#").strip()
                for tok in tokenize.generate_tokens(io.StringIO(source).readline) if tok.type == tokenize.COMMENT}
    docs = {}
    for node in typing.cast(ast.ClassDef, ast.parse(source).body[0]).body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        above: list[str] = []
        n = node.lineno - 1
        while n >= 1 and n in comments and lines[n - 1].lstrip().startswith("#"):
            above.insert(0, comments[n])
            n -= 1
        trailing = [comments[node.lineno]] if node.lineno in comments else []
        docs[node.target.id] = " ".join(above + trailing)
    return docs


def dataclass_keys(cls: type, skip: tuple[str, ...] = (), choices: dict[str, tuple[str, ...]] | None = None,
                   types_: dict[str, str] | None = None, defaults: dict[str, str] | None = None) -> tuple[KeyDoc, ...]:
    """The keys a table read by `from_table(cls, ...)` takes: every init field of `cls` but `skip`, its type from
    its annotation (or `choices`' values, or `types_`), its unit from its name, its default from the dataclass (or
    `defaults`, as text) and its meaning from its comment (field_docs)."""
    hints, docs = typing.get_type_hints(cls), field_docs(cls)
    rows = []
    for f in dataclasses.fields(typing.cast(Any, cls)):
        if not f.init or f.name in skip:
            continue
        if f.default is not dataclasses.MISSING:
            default = toml_text(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            default = toml_text(f.default_factory())
        else:
            default = ""
        kind = (" or ".join(json.dumps(c) for c in (choices or {})[f.name]) if f.name in (choices or {})
                else (types_ or {}).get(f.name, _describe(hints[f.name])))
        rows.append(KeyDoc(f.name, kind, unit_of(f.name), (defaults or {}).get(f.name, default), docs.get(f.name, "")))
    return tuple(rows)
