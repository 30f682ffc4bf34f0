"""Compile the numba kernels into their on-disk cache once, at install time.

Every kernel is `@njit(cache=True)`: compiled on its first call and then loaded from `__pycache__`. Without this
step the first run compiles them in every process that starts before a cache exists (the controller, the sim and
the recorder of `fasm up` all at once, each for about 25 s of CPU), and a container that was not given a cache
compiles them again at every start. `make venv` and the Dockerfile run `fasm precompile`.
"""

from __future__ import annotations

import dataclasses
import importlib
import time
from typing import Callable

KERNEL_MODULES = ("fasm.robot", "fasm.plant", "fasm.controller.kernels")
RUN_S = 0.4  # of the task: enough steps for every kernel's first call
# The controller paths whose kernels differ: the paper's controller (points, N = 1), the recommended one (the body,
# N = 5, the safety options) and that one on ProxQP (its objective scaling).
VARIANTS = (("exp1-large-fast", {}), ("exp1-large-fast-recommended", {}),
            ("exp1-large-fast-recommended", {"qp_solver": "proxqp"}))


def kernels() -> dict[str, object]:
    """Every numba dispatcher of the kernel modules, by qualified name."""
    from numba.core.registry import CPUDispatcher

    found = {}
    for name in KERNEL_MODULES:
        module = importlib.import_module(name)
        for attr, value in vars(module).items():
            if isinstance(value, CPUDispatcher) and value.__module__ == module.__name__:
                found[f"{name}.{attr}"] = value
    return found


def precompile(say: Callable[[str], None] = print) -> int:
    """Run each variant's controller for RUN_S of its task, so that the kernels it calls are compiled (or loaded
    from the cache); how many kernels are ready. Kernels called only by other kernels are compiled into their
    caller's code, and the escape oracle's braking kernels at its first use."""
    from fasm.evaluation.experiment import simulate
    from fasm.scenario import load_scenario

    t0 = time.perf_counter()
    for name, settings in VARIANTS:
        base = load_scenario(name)
        controller = dataclasses.replace(base.cell.controller, **settings)
        simulate(base.replace(controller=controller, task=base.task.cut(RUN_S)))
    found = kernels()
    ready = sum(1 for d in found.values() if d.signatures)
    say(f"fasm precompile: {ready} of {len(found)} kernels ready in their cache ({time.perf_counter() - t0:.1f} s; the "
        "rest run inside these)")
    return ready
