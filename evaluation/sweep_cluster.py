"""A sweep's Dask cluster: the connection to its scheduler, and the check that every worker runs this build."""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import importlib.metadata
import platform
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FuturesTimeout
from pathlib import Path
from typing import Any, Iterator

from fasm.errors import ConfigError

CONNECT_TIMEOUT_S = 5.0  # how long the scheduler, and then a first worker, may take to answer
BUILD_CHECK_TIMEOUT_S = 60.0  # how long the workers may take to say their build (a fresh worker imports FASM first)
# The packages whose source decides a sweep's rows, and the libraries whose versions do (casadi: the reference).
SWEEP_PACKAGES = ("fasm", "fasm.controller", "fasm.observer", "fasm.evaluation")
SWEEP_LIBRARIES = ("numpy", "pin", "proxsuite", "daqp", "numba", "casadi")
INSTALL = "`pip install -e '.[cluster]'` in a checkout of the same commit"


def sweep_build() -> dict[str, str]:
    """What decides a judged row besides its inputs, as text: FASM's version, a hash (SHA-256, first 16 hex digits)
    of the source and scenario files of SWEEP_PACKAGES, and the versions of Python and SWEEP_LIBRARIES."""
    digest = hashlib.sha256()
    for name in SWEEP_PACKAGES:
        for folder in importlib.import_module(name).__path__:
            root = Path(folder)
            for path in sorted(p for p in root.rglob("*") if p.suffix in (".py", ".toml") and p.is_file()):
                digest.update(f"{name}/{path.relative_to(root).as_posix()}\0".encode() + path.read_bytes() + b"\0")
    build = {"fasm": importlib.metadata.version("fasm"), "fasm source": digest.hexdigest()[:16],
             "python": platform.python_version()}
    for library in SWEEP_LIBRARIES:
        try:
            build[library] = importlib.metadata.version(library)
        except importlib.metadata.PackageNotFoundError:
            build[library] = "not installed"
    return build


def build_mismatch(address: str, here: dict[str, str], workers: dict[str, Any]) -> str | None:
    """Why the workers of the scheduler at `address` (worker address -> its `sweep_build()`, or the exception that
    raised) cannot compute this machine's sweep (`here`: its build); None when every one runs the same build."""
    problems = []
    for worker, build in sorted(workers.items()):
        if isinstance(build, BaseException):
            problems.append(f"worker {worker} cannot run FASM ({type(build).__name__}: {build})")
            continue
        differ = [f"{key} {here.get(key)} here, {build.get(key)} there" for key in sorted(set(here) | set(build))
                  if here.get(key) != build.get(key)]
        if differ:
            problems.append(f"worker {worker} runs another build ({'; '.join(differ)})")
    if not problems:
        return None
    return (f"--scheduler {address}: " + "; ".join(problems) + ". Every worker must run the FASM this machine runs, "
            f"with the same Python and libraries ({INSTALL}), so that a row is the same whichever machine computes it")


def _worker_builds(client: Any, address: str, timeout_s: float) -> dict[str, Any]:
    """Every worker's `sweep_build()` (or the exception it raised), asked out of band; a ConfigError when the workers
    do not all answer within `timeout_s` (a worker whose event loop is blocked answers nothing: `Client.run` alone
    would wait for ever)."""
    asking = ThreadPoolExecutor(1, thread_name_prefix="fasm-build-check")
    try:
        return asking.submit(client.run, sweep_build, on_error="return").result(timeout=timeout_s)
    except FuturesTimeout as e:
        raise ConfigError(f"--scheduler {address}: the workers did not say which build they run within {timeout_s:g} s; "
                          f"a worker may be stuck: restart the workers (`dask worker {address}`) and try again") from e
    finally:
        asking.shutdown(wait=False)


@contextlib.contextmanager
def cluster_client(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> Iterator[Any]:
    """A `distributed.Client` of the Dask scheduler at `address` (tcp://HOST:PORT), once it has a worker and every
    worker runs this machine's `sweep_build()`; closed on leaving. Every problem is a ConfigError saying what to do."""
    try:
        from distributed import Client
    except ImportError as e:
        raise ConfigError(f"--scheduler {address}: the Dask client is not installed; install FASM with its cluster "
                          "extra (`pip install -e '.[cluster]'`; `make venv` does)") from e
    try:
        client = Client(address, timeout=f"{timeout_s:g}s", set_as_default=False)
    except ValueError as e:
        raise ConfigError(f"--scheduler {address}: not a scheduler's address ({e}); give it as tcp://HOST:PORT, the "
                          "address `dask scheduler` prints (port 8786 unless it was given another)") from e
    except OSError as e:  # nobody answers: refused, no such host, or timed out (TimeoutError is an OSError)
        raise ConfigError(f"--scheduler {address}: no Dask scheduler answered within {timeout_s:g} s ({e}). Start one "
                          "on that machine with `dask scheduler` (it listens on tcp://HOST:8786) and workers with "
                          "`dask worker tcp://HOST:8786`, each with this FASM installed, or correct the address") from e
    try:
        try:
            client.wait_for_workers(1, timeout=timeout_s)
        except TimeoutError as e:
            raise ConfigError(f"--scheduler {address}: the scheduler has no worker after {timeout_s:g} s; start "
                              f"workers with `dask worker {address}` on each machine, each with this FASM installed "
                              f"({INSTALL})") from e
        mismatch = build_mismatch(address, sweep_build(), _worker_builds(client, address, BUILD_CHECK_TIMEOUT_S))
        if mismatch:
            raise ConfigError(mismatch)
        yield client
    finally:
        client.close()
