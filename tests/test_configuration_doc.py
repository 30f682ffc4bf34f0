"""docs/CONFIGURATION.md: what `fasm docs configuration` writes from the configuration types, listing exactly the
keys the scenario, cell and sweep loaders accept (asked of the loaders themselves, by the keys their unknown-key
errors name as valid), each with a type and a meaning; and the pieces it is written with."""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass
from typing import Any, Callable

import pytest
from source_tree import ROOT

from fasm.config import dataclass_keys, field_docs, toml_text, unit_of
from fasm.errors import ConfigError

DOC = ROOT / "docs" / "CONFIGURATION.md"
BOGUS = "no_such_key_here"


def documented() -> dict[tuple[str, str], dict[str, list[str]]]:
    """The doc's tables: (file, section) -> key -> its row's cells; file "scenario", "cell" or "sweep", section ""
    for the top level, else the table's name ("task.legs", "controller")."""
    tables: dict[tuple[str, str], dict[str, list[str]]] = {}
    where = ("", "")
    for line in DOC.read_text().splitlines():
        if m := re.match(r"## (\w+) file$", line):
            where = (m.group(1).lower(), "")
        elif line.startswith("### "):
            title = line[4:].strip("`[]")
            where = (where[0], "" if title == "top level" else title)
        elif m := re.match(r"\| `(\w+)` \|(.*)\|$", line):
            tables.setdefault(where, {})[m.group(1)] = [c.strip() for c in m.group(2).split(" | ")]
    return tables


def accepted(load: Callable[[], Any]) -> set[str]:
    """The keys a loader names as valid when it refuses BOGUS."""
    with pytest.raises(ConfigError) as refused:
        load()
    text = str(refused.value)
    assert BOGUS in text, text
    listed = re.search(r"(?:valid keys are|a scenario has|a cell has|a sweep has): ([\w, ]+)$", text)
    assert listed, text
    return set(listed.group(1).split(", "))


def with_bogus(table: dict, *path: str | int) -> dict:
    """A deep copy of `table` with BOGUS added to the table at `path`."""
    table = copy.deepcopy(table)
    inner: Any = table
    for step in path:
        inner = inner.setdefault(step, {}) if isinstance(step, str) else inner[step]
    inner[BOGUS] = 1
    return table


def loaders_keys() -> dict[tuple[str, str], set[str]]:
    """Every section of the three files and the keys its loader accepts."""
    from fasm.cell import cell_from_dict
    from fasm.evaluation.sweep_file import sweep_from_dict
    from fasm.scenario import read_toml, scenario_from_dict

    scenario, _ = read_toml("exp1-large-fast")
    cell, _ = read_toml("ur5-cell", "cells", what="cell")
    sweep, _ = read_toml("safety", "sweeps", what="sweep")
    keys = {}
    for section, path in (("", ()), ("task", ("task",)), ("task.legs", ("task", "legs", 0)), ("plant", ("plant",)),
                          ("sensor", ("sensor",)), ("obstacles", ("obstacles", 0))):
        keys[("scenario", section)] = accepted(lambda p=path: scenario_from_dict(with_bogus(scenario, *p), "s.toml"))
    for section, path in (("", ()), ("limits", ("limits",)), ("controller", ("controller",)),
                          ("observer", ("observer",)), ("perception", ("perception", 0)), ("ros2", ("ros2",))):
        keys[("cell", section)] = accepted(lambda p=path: cell_from_dict(with_bogus(cell, *p), "c.toml"))
    for section, path in (("", ()), ("obstacles", ("obstacles",)), ("sensor", ("sensor",)), ("plant", ("plant",)),
                          ("controllers", ("controllers", 0))):
        keys[("sweep", section)] = accepted(lambda p=path: sweep_from_dict(with_bogus(sweep, *p), "w.toml"))
    # The scenario's cell sections are the cell file's: its own [controller] and [observer], and through a cell.
    for section in ("controller", "observer"):
        assert accepted(lambda s=section: scenario_from_dict(with_bogus(scenario, s), "s.toml")) == keys[("cell", section)]
    assert accepted(lambda: scenario_from_dict(with_bogus(scenario, "limits"), "s.toml")) == keys[("cell", "limits")]
    # Read before the table is: the legs of the task and an obstacle's waypoints (the loads below take them).
    keys[("scenario", "task")].add("legs")
    keys[("scenario", "obstacles")].add("waypoints")
    moving = with_bogus(scenario, "obstacles", 0)
    moving["obstacles"][0] = {"radius_m": 0.1, "waypoints": [[0.0, 1.0, 0.0, 0.5], [2.0, 0.5, 0.0, 0.5]]}
    assert scenario_from_dict(moving, "s.toml").obstacles[0].waypoints[1] == (2.0, 0.5, 0.0, 0.5)
    return keys


def test_the_document_is_what_the_command_writes(capsys):
    from fasm.cli import main

    assert main(["docs", "configuration"]) == 0
    written = capsys.readouterr().out
    assert DOC.read_text() == written, "docs/CONFIGURATION.md is stale: run `fasm docs configuration > docs/CONFIGURATION.md`"


def test_the_document_lists_exactly_the_keys_the_loaders_accept():
    doc = documented()
    loaders = loaders_keys()
    wrong = [f"{file} [{section}]: the loader takes {sorted(keys - set(doc.get((file, section), {})))}, the doc "
             f"lists {sorted(set(doc.get((file, section), {})) - keys)} besides"
             for (file, section), keys in loaders.items() if set(doc.get((file, section), {})) != keys]
    assert not wrong, "\n".join(wrong)
    assert set(doc) == set(loaders), f"sections the loaders do not have: {sorted(set(doc) - set(loaders))}"
    assert sum(len(k) for k in loaders.values()) > 100


def test_every_key_has_a_type_and_a_meaning_and_its_unit_is_its_names():
    for (file, section), rows in documented().items():
        for key, (kind, unit, default, meaning) in rows.items():
            assert kind and len(meaning) > 10, f"{file} [{section}] {key}: type {kind!r}, meaning {meaning!r}"
            assert unit == (unit_of(key) or "-"), f"{file} [{section}] {key}: unit {unit}"


def test_a_default_in_the_document_is_the_types_default():
    from fasm.controller_config import MPCConfig
    from fasm.scenario import PlantSettings

    doc = documented()
    assert doc[("cell", "controller")]["qp_solver"][2] == '`"daqp"`' == f"`{toml_text(MPCConfig().qp_solver)}`"
    assert doc[("cell", "controller")]["fallback"][0] == '"brake" or "least-violation" or "soft-barriers"'
    assert doc[("scenario", "plant")]["substep_s"][2] == f"`{PlantSettings().substep_s}`"
    assert doc[("cell", "controller")]["accel_limit_rad_s2"][2] == "not set"
    assert doc[("scenario", "task")]["start_position_m"][2] == "(required)"
    assert doc[("sweep", "obstacles")]["speed_m_s"][:3] == ["a number or a range [low, high], 0 to 5", "m/s",
                                                            "`[0.0, 0.5]`"]


@dataclass(frozen=True)
class _Example:
    """An example table."""

    # Two lines above
    # the field.
    gap_m: float = 0.5  # and one after it
    plain: int = 1

    rate_hz: float | None = None  # only after
    name: str = "x"


def test_field_docs_join_the_comments_above_and_after_a_field():
    assert field_docs(_Example) == {"gap_m": "Two lines above the field. and one after it", "plain": "",
                                    "rate_hz": "only after", "name": ""}
    rows = {r.name: r for r in dataclass_keys(_Example, choices={"name": ("x", "y")})}
    assert rows["gap_m"][1:4] == ("a number", "m", "0.5")
    assert rows["rate_hz"][1:4] == ("a number", "Hz", "")
    assert rows["name"].type == '"x" or "y"' and rows["plain"].type == "a whole number"


def test_unit_of_reads_the_longest_suffix():
    assert [unit_of(n) for n in ("accel_limit_rad_s2", "u_max_rad_s", "velocity_m_s", "ts_s", "delta_cm",
                                 "solve_budget_ms", "radius_m", "Q", "quat_wxyz")] == \
        ["rad/s^2", "rad/s", "m/s", "s", "cm", "ms", "m", "", ""]
