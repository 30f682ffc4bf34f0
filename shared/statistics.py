"""The one summary of a distribution FASM reports everywhere (step times, latencies, iterations)."""

from __future__ import annotations

from typing import Iterable

import numpy as np

from fasm.errors import InputError


def median_p99_max(values: Iterable[float] | np.ndarray, digits: int | None = None) -> dict[str, float]:
    """{"median", "p99", "max"} of the values (at least one), rounded to `digits` decimals if given."""
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        raise InputError("median_p99_max needs at least one value")
    out = {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}
    return {k: round(v, digits) for k, v in out.items()} if digits is not None else out
