"""The layers hold: import-linter's contracts (pyproject.toml, [tool.importlinter]) pass on the source tree and fail
on a deliberate violation."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from source_tree import PACKAGE_DIR, PYPROJECT, ROOT, assemble


def lint(tree: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    code = "import sys; from importlinter.cli import lint_imports; sys.exit(lint_imports(config_filename=sys.argv[1]))"
    return subprocess.run([sys.executable, "-c", code, str(ROOT / "pyproject.toml")], env=env, cwd=tree,
                          capture_output=True, text=True, timeout=300)


def test_the_contracts_hold_on_the_source_tree(tmp_path):
    result = lint(assemble(tmp_path))
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Contracts: 2 kept, 0 broken" in result.stdout


def test_the_shared_contract_names_every_module_of_shared():
    contract = next(c for c in PYPROJECT["tool"]["importlinter"]["contracts"] if c["id"] == "shared")
    shared = ROOT / PACKAGE_DIR["fasm"]
    modules = {f"fasm.{p.stem}" for p in shared.glob("*.py") if p.stem != "__init__"}
    modules |= {f"fasm.{p.name}" for p in shared.iterdir() if (p / "__init__.py").exists()}
    assert set(contract["source_modules"]) == modules
    services = {f"fasm.{p.name}" for p in (ROOT / "services").iterdir() if (p / "__init__.py").exists()}
    layers = next(c for c in PYPROJECT["tool"]["importlinter"]["contracts"] if c["id"] == "layers")["layers"]
    assert set(layers[-1].replace(" ", "").split("|")) == services
    assert services < set(contract["forbidden_modules"])


@pytest.mark.parametrize("importer, imported, broken", [
    ("fasm/rotations.py", "fasm.controller.mpc", "shared/ (the fasm package's own modules)"),  # shared imports a service
    ("fasm/recorder/node.py", "fasm.evaluation.experiment", "cli above evaluation"),  # a service imports evaluation
    ("fasm/sim/node.py", "fasm.controller.qp", "cli above evaluation"),  # one service imports another
])
def test_a_deliberate_violation_breaks_a_contract(tmp_path, importer, imported, broken):
    tree = assemble(tmp_path)
    path = tree / importer
    if path.parent.is_symlink():  # a service's folder: copy it, so the source stays as it is
        target = path.parent.resolve()
        path.parent.unlink()
        subprocess.run(["cp", "-r", str(target), str(path.parent)], check=True)
    source = path.read_text()
    path.unlink()
    path.write_text(source + f"\n\ndef _violation():\n    import {imported}  # noqa\n")
    result = lint(tree)
    assert result.returncode == 1, result.stdout
    assert f"{broken}" in result.stdout and "BROKEN" in result.stdout
    assert imported in result.stdout
