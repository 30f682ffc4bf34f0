"""Where an output came from: the FASM version, the git commit of the source, a hash of the resolved configuration
and the machine, written into every metrics.json, summary.json and recording so that a document names its build
once and a reader can tell two results apart."""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import platform
import subprocess
from pathlib import Path
from typing import Any

NOT_A_CHECKOUT = "not a git checkout"
# The libraries a result depends on, by distribution name.
LIBRARIES = ("numpy", "pin", "daqp", "proxsuite", "numba", "mujoco", "eclipse-zenoh", "rerun-sdk", "ur-rtde")


def config_hash(text: str) -> str:
    """The SHA-256 (hex, first 16 digits) of a resolved configuration's canonical text (a scenario's TOML)."""
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@functools.cache
def fasm_version() -> str:
    """The installed FASM's version (pyproject.toml)."""
    try:
        return importlib.metadata.version("fasm")
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


@functools.cache
def git_commit() -> str:
    """The commit of the source tree this module runs from, with "+dirty" if tracked files changed; or
    NOT_A_CHECKOUT (an installed wheel, or git missing)."""
    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        if commit.returncode != 0:
            return NOT_A_CHECKOUT
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                                capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return NOT_A_CHECKOUT
    return commit.stdout.strip() + ("+dirty" if status.stdout.strip() else "")


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), else the platform's processor string."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


@functools.cache
def machine_line() -> str:
    """One line: CPU model, cores, OS, Python and the versions of the libraries a result depends on."""
    versions = []
    for name in LIBRARIES:
        try:
            versions.append(f"{name} {importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            continue
    return (f"{cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}, " + ", ".join(versions))


def provenance(config_text: str | None = None) -> dict[str, Any]:
    """The provenance block of an output: version, commit, configuration hash (None without a configuration), machine."""
    return {"fasm_version": fasm_version(), "git_commit": git_commit(),
            "config_sha256": None if config_text is None else config_hash(config_text), "machine": machine_line()}


def write_metrics(path: Path, metrics: dict[str, Any], scenario: Any) -> None:
    """Write a run's metrics.json with the provenance of the run's scenario (its resolved TOML hashed)."""
    import json

    from fasm.scenario import scenario_to_toml

    path.write_text(json.dumps({**metrics, "provenance": provenance(scenario_to_toml(scenario))}, indent=2) + "\n")
