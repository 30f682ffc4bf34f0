"""The house rules a reviewer would otherwise check by hand: ruff (with its docstring rules) and mypy pass, no
function in shared/ or services/ is longer than 80 lines, and no file outside tests/ longer than 600."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

from source_tree import ROOT, assemble

BIN = Path(sys.executable).parent
SOURCE_FOLDERS = ("shared", "services", "evaluation", "cli", "tools")
MAX_FUNCTION_LINES = 80  # in shared/ and services/: the cores and their service shells
MAX_FILE_LINES = 600  # everywhere but tests/


def python_files(*folders: str) -> list[Path]:
    return sorted(p for folder in folders for p in (ROOT / folder).rglob("*.py") if "__pycache__" not in p.parts)


def test_ruff_passes():
    result = subprocess.run([str(BIN / "ruff"), "check", "--no-cache", *SOURCE_FOLDERS, "tests"], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr


def test_mypy_passes_on_shared_and_the_services(tmp_path):
    tree = assemble(tmp_path)
    services = [f"fasm/{p.name}" for p in sorted((ROOT / "services").iterdir()) if (p / "__init__.py").exists()]
    shared = [f"fasm/{p.name}" for p in sorted((ROOT / "shared").glob("*.py"))]
    args = [str(BIN / "mypy"), "--config-file", str(ROOT / "pyproject.toml"), "--cache-dir", str(tmp_path / "cache"),
            *shared, *services]
    result = subprocess.run(args, cwd=tree, env={**os.environ, "MYPYPATH": str(tree)}, capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr


def test_no_function_in_shared_or_the_services_is_longer_than_80_lines():
    long = []
    for path in python_files("shared", "services"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({lines} lines)")
    assert not long, "functions over 80 lines: " + ", ".join(long)


def test_no_file_outside_tests_is_longer_than_600_lines():
    long = [f"{p.relative_to(ROOT)} ({n} lines)" for p in python_files(*SOURCE_FOLDERS)
            if (n := p.read_text().count("\n")) > MAX_FILE_LINES]
    assert not long, "files over 600 lines: " + ", ".join(long)
