"""The `fasm` package laid out as an installed wheel lays it out, for the tools that walk one folder per package
(import-linter, mypy): an editable install maps the packages onto the repository's folders instead."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PACKAGE_DIR: dict[str, str] = PYPROJECT["tool"]["setuptools"]["package-dir"]


def assemble(tmp: Path) -> Path:
    """tmp/fasm/... with links to the source folders (package-dir of pyproject.toml); returns tmp."""
    fasm = tmp / "fasm"
    fasm.mkdir()
    for entry in (ROOT / PACKAGE_DIR["fasm"]).iterdir():
        if entry.name != "__pycache__":
            (fasm / entry.name).symlink_to(entry)
    for package, folder in PACKAGE_DIR.items():
        if package != "fasm":
            (fasm / package.removeprefix("fasm.")).symlink_to(ROOT / folder)
    return tmp
