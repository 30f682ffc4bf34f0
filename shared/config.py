"""Typed, validated tables: frozen dataclasses built from TOML with clear errors for unknown keys and bad values."""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, TypeVar

from fasm.errors import ConfigError

T = TypeVar("T")


def _describe(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin is tuple:
        return "a list of numbers"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(hint) if a is not type(None))
    return {float: "a number", int: "a whole number", bool: "true or false", str: "a string"}.get(hint, str(hint))


def coerce(value: Any, hint: Any, where: str) -> Any:
    """`value` as the type `hint` names (float, int, bool, str, tuple[float, ...], X | None), or ConfigError."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return coerce(value, args[0], where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} = {value!r}: expected {_describe(hint)}")
        return tuple(coerce(v, float, f"{where}[{i}]") for i, v in enumerate(value))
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
