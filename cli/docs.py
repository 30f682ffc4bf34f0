"""`fasm docs configuration`: docs/CONFIGURATION.md, every key of a scenario, a cell and a sweep file, written from
the configuration types (their fields, annotations, defaults and comments)."""

from __future__ import annotations

import argparse
import math
from collections.abc import Iterable

from fasm.config import KeyDoc, dataclass_keys

HEADER = """# Configuration reference

Every key of a scenario file, a cell file and a sweep file (TOML): the values it takes, its unit, its default and
what it means. A key left out takes its default; "not set" is a key that is off (or taken from elsewhere, as its
meaning says) unless given. Units are SI; positions and orientations are in the world frame W (the URDF's
`base_link`), quaternions (w, x, y, z). `fasm scenarios show NAME` and `fasm sweeps show NAME` print a built-in
file to start from; a scenario's keys can also be set on the command line, `--set SECTION.KEY=VALUE`. The file
`fasm up` gives its services (DIR/scenario.toml, a cell: DIR/cell.toml) is such a file with every key written out and
one more table, `[caps]`: the caps in force and where each came from (docs/ARCHITECTURE.md, "The configuration's
path").

This file is written by `fasm docs configuration` from the configuration types (`fasm.scenario`, `fasm.cell`,
`fasm.controller_config`, `fasm.evaluation.sweep_file`); `tests/test_configuration_doc.py` checks that it is what
the command writes and that it lists every key the loaders accept.
"""


def _phrase(text: str) -> str:
    """A comment or docstring as a table's phrase: one line, lower case first (but an acronym), no final stop."""
    text = " ".join(text.split()).rstrip(".")
    first = text.split(" ", 1)[0]
    return text if len(first) > 1 and first[:2].isupper() else text[:1].lower() + text[1:]


def _first_sentence(doc: str | None) -> str:
    return _phrase(" ".join((doc or "").split()).split(". ")[0])


def _intro(doc: str | None, more: str = "") -> str:
    """A section's opening sentence: the first sentence of its type's docstring, and `more`."""
    text = _first_sentence(doc) + more
    return text[:1].upper() + text[1:] + "."


def _table(name: str, cls: type, array: bool = False) -> KeyDoc:
    """The row of a key that holds a table (or an array of tables) of the type `cls`."""
    heading = f"[[{name}]]" if array else f"[{name}]"
    return KeyDoc(name, "an array of tables" if array else "a table", "", "",
                  f"{heading}, below: {_first_sentence(cls.__doc__)}")


def _markdown(title: str, rows: Iterable[KeyDoc], intro: str = "") -> str:
    """A section: its title, a sentence or none, and the table of its keys."""
    def cell(text: str) -> str:
        return text.replace("|", "\\|")

    lines = [f"### {title}", ""] + ([intro, ""] if intro else [])
    lines += ["| key | type | unit | default | meaning |", "|---|---|---|---|---|"]
    for r in rows:
        default = r.default if r.default.startswith("(") else f"`{r.default}`" if r.default else "not set"
        lines.append(f"| `{r.name}` | {cell(r.type)} | {r.unit or '-'} | {cell(default)} | {cell(_phrase(r.meaning))} |")
    return "\n".join(lines) + "\n"


def _required(rows: tuple[KeyDoc, ...], cls: type) -> tuple[KeyDoc, ...]:
    """`rows` with the dataclass's fields that have no default marked required."""
    import dataclasses

    required = {f.name for f in dataclasses.fields(cls)  # type: ignore[arg-type]
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING}
    return tuple(r._replace(default="(required)") if r.name in required and not r.default else r for r in rows)


def scenario_sections() -> list[str]:
    """The scenario file's sections, the cell's sections it may set pointing at the cell file's."""
    from fasm.cell import Cell, Limits, ObserverSettings, PerceptionSensor
    from fasm.controller_config import MPCConfig
    from fasm.scenario import OBSTACLE_SHAPES, SECTIONS, Leg, ObstacleSettings, PlantSettings, Scenario, SensorSettings, Task

    cell_rows = {r.name: r for r in dataclass_keys(Cell)}
    own = {r.name: r for r in dataclass_keys(Scenario, defaults={"name": "(the file's name)"})}
    tables = {"task": _table("task", Task), "controller": _table("controller", MPCConfig),
              "observer": _table("observer", ObserverSettings), "limits": _table("limits", Limits),
              "perception": _table("perception", PerceptionSensor, array=True), "plant": _table("plant", PlantSettings),
              "sensor": _table("sensor", SensorSettings), "obstacles": _table("obstacles", ObstacleSettings, array=True)}
    cell_key = KeyDoc("cell", "a string", "", "", "a cell file (a built-in cell's name or a path) whose sections this "
                      "file's override key by key; not set: the scenario's [controller] and [observer] make its cell, "
                      "with one obstacle slot per obstacle")
    rows = []
    for key in SECTIONS:
        if key == "cell":
            rows.append(cell_key)
        elif key in tables:
            row = tables[key]
            cellwise = key in ("controller", "observer", "limits", "perception")
            rows.append(row._replace(meaning=row.meaning.replace(", below:", " as in a cell file (below):"))
                        if cellwise else row)
        elif key in own:
            rows.append(own[key])
        else:
            row = cell_rows[key]
            rows.append(row._replace(meaning=f"as in a cell file: {_phrase(row.meaning)}"))
    task = _required(dataclass_keys(Task, skip=("legs",)), Task) + (_table("legs", Leg, array=True)._replace(
        meaning="[[task.legs]], below: the poses tracked in turn, at least one"),)
    return [
        "## Scenario file\n\nAn experiment on a cell: a task, the plant, the sensor and the obstacles, and the cell's "
        "sections (its own, or a cell file's named by `cell` and overridden here). `fasm scenarios list` lists the "
        "built-in ones.\n",
        _markdown("top level", rows),
        _markdown("`[task]`", task),
        _markdown("`[[task.legs]]`", _required(dataclass_keys(Leg), Leg), _intro(Leg.__doc__)),
        _markdown("`[plant]`", dataclass_keys(PlantSettings), _intro(PlantSettings.__doc__)),
        _markdown("`[sensor]`", dataclass_keys(SensorSettings), _intro(SensorSettings.__doc__)),
        _markdown("`[[obstacles]]`", _required(dataclass_keys(ObstacleSettings, choices={"shape": OBSTACLE_SHAPES}),
                                             ObstacleSettings), _intro(" ".join(ObstacleSettings.__doc__.split()).replace(". ", "; "))),
    ]


def cell_sections() -> list[str]:
    """The cell file's sections: its top level, [limits], [controller], [observer] and [[perception]]."""
    from fasm.cell import CELL_KEYS, CONTROLLER_NOT_IN_FILES, Cell, Limits, ObserverSettings, PerceptionSensor, Ros2Settings
    from fasm.controller_config import CONTROLLER_KINDS, FALLBACKS, QP_SOLVERS, ROBOT_MODELS, MPCConfig

    own = {r.name: r for r in dataclass_keys(Cell, defaults={"name": "(the file's name)"})}
    tables = {"limits": _table("limits", Limits), "controller": _table("controller", MPCConfig),
              "observer": _table("observer", ObserverSettings),
              "perception": _table("perception", PerceptionSensor, array=True), "ros2": _table("ros2", Ros2Settings)}
    rows = [tables.get(key) or own[key] for key in CELL_KEYS]
    choices = {"kind": CONTROLLER_KINDS, "fallback": FALLBACKS, "qp_solver": QP_SOLVERS, "robot_model": ROBOT_MODELS}
    return [
        "## Cell file\n\nWhat a real cell has and every service of it reads (`fasm scenarios show ur5-cell` prints "
        "the shipped one). A scenario may set each of these keys and sections too; its `[controller]` and "
        "`[observer]` are these.\n",
        _markdown("top level", rows),
        _markdown("`[limits]`", dataclass_keys(Limits), _intro(Limits.__doc__, "; a value given here is the "
                  "controller's accel_limit_rad_s2 and u_max_rad_s, and [controller] may not give another")),
        _markdown("`[controller]`", dataclass_keys(MPCConfig, skip=CONTROLLER_NOT_IN_FILES, choices=choices),
                  _intro(MPCConfig.__doc__)),
        _markdown("`[observer]`", dataclass_keys(ObserverSettings), _intro(ObserverSettings.__doc__)),
        _markdown("`[[perception]]`", _required(dataclass_keys(PerceptionSensor), PerceptionSensor),
                  _intro(PerceptionSensor.__doc__)),
        _markdown("`[ros2]`", dataclass_keys(Ros2Settings), _intro(Ros2Settings.__doc__)),
    ]


def _bounds(lo: float, hi: float) -> str:
    return f"from {lo:g}" if hi == math.inf else f"{lo:g} to {hi:g}"


def _sweep_rows(cls: type, **options) -> tuple[KeyDoc, ...]:
    """The keys of a sweep file's section type: a range's type with its bounds (the type's BOUNDS) and its default
    as a file writes it."""
    import dataclasses

    from fasm.evaluation.sweep_file import Count, Range

    types_, defaults = dict(options.pop("types_", {})), dict(options.pop("defaults", {}))
    bounds = getattr(cls, "BOUNDS", {})
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if isinstance(f.default, (Range, Count)):
            number = "a whole number" if isinstance(f.default, Count) else "a number"
            types_.setdefault(f.name, f"{number} or a range [low, high], {_bounds(*bounds.get(f.name, (0.0, math.inf)))}")
            defaults.setdefault(f.name, f.default.toml())
        elif f.name in bounds:
            types_.setdefault(f.name, f"a number, {_bounds(*bounds[f.name])}")
    return dataclass_keys(cls, types_=types_, defaults=defaults, **options)


def sweep_sections() -> list[str]:
    """The sweep file's sections, from its types (fasm.evaluation.sweep_file: SweepFile and its tables' types)."""
    import json

    from fasm.controller_config import CONTROLLER_KINDS, ROBOT_MODELS
    from fasm.evaluation.sweep_file import PLANT_KINDS, SOLVERS, TABLES, ControllerChoice, SweepFile

    tables = {key: _table(key, cls) for key, cls in TABLES.items()}
    tables["controllers"] = _table("controllers", ControllerChoice, array=True)._replace(
        meaning="[[controllers]], below: the controllers every run is run with, at least one")
    top = tuple(tables.get(r.name, r) for r in _sweep_rows(SweepFile))
    kinds = "a list of " + " and ".join(map(json.dumps, PLANT_KINDS))
    choices = {"kind": CONTROLLER_KINDS, "solver": SOLVERS, "robot_model": ROBOT_MODELS}
    return ["## Sweep file\n\nA Monte-Carlo sweep: the runs are drawn around a base scenario from these "
            "distributions (a range [low, high] is drawn uniformly for each run, a number is fixed), and every "
            "controller runs every run. `fasm sweeps list` lists the built-in ones.\n",
            _markdown("top level", top),
            *(_markdown(f"`[{key}]`", _sweep_rows(cls, types_={"kinds": kinds}), _intro(cls.__doc__))
              for key, cls in TABLES.items()),
            _markdown("`[[controllers]]`", _sweep_rows(ControllerChoice, choices=choices, defaults={"label": ""}),
                      _intro(ControllerChoice.__doc__))]


def configuration_reference() -> str:
    """docs/CONFIGURATION.md as `fasm docs configuration` writes it."""
    return "\n".join([HEADER, *scenario_sections(), *cell_sections(), *sweep_sections()])


def cmd_configuration(args: argparse.Namespace) -> int:
    """Print the configuration reference."""
    print(configuration_reference(), end="")
    return 0


def add_docs(sub: argparse._SubParsersAction) -> None:
    """`fasm docs configuration`."""
    docs = sub.add_parser("docs", help="documents written from the code: `fasm docs configuration > "
                          "docs/CONFIGURATION.md`", description="Documents written from the code.")
    which = docs.add_subparsers(dest="document", required=True, metavar="DOCUMENT")
    conf = which.add_parser("configuration", help="every key of a scenario, cell and sweep file, as Markdown "
                            "(docs/CONFIGURATION.md)", description="Print docs/CONFIGURATION.md: every key of a "
                            "scenario, a cell and a sweep file with its type, unit, default and meaning, from the "
                            "configuration types.")
    conf.set_defaults(func=cmd_configuration)
