"""The linearisation memory: what a control step keeps of the step before, passed in and returned explicitly.

The barrier rows are tangents at a reference prediction, the previous plan shifted by one stage (docs/DECISIONS.md,
"The bilinear term: one linearised QP a step"), and the acceleration rows are centred on the previous command.
Nothing else of the past enters a step's QP.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fasm.controller_config import N_JOINTS


class Linearisation(NamedTuple):
    """The previous plan and command. Its arrays are never written after it is made."""

    u_reference: np.ndarray  # (N, 6) [rad/s]: the plan the barrier rows are linearised on
    u_prev: np.ndarray  # (6,) [rad/s]: the command applied last, the centre of the acceleration rows


def at_rest(horizon: int, u_prev: np.ndarray | None = None) -> Linearisation:
    """The memory of a start: a plan at rest, and the given command (zero by default) as the previous one."""
    u = np.zeros(N_JOINTS) if u_prev is None else np.array(u_prev, dtype=float)
    return Linearisation(np.zeros((horizon, N_JOINTS)), u)


def after_braking(memory: Linearisation, u: np.ndarray) -> Linearisation:
    """The memory after a step that applied `u` without a plan: every stage of the next reference holds u."""
    return Linearisation(np.repeat(np.asarray(u, dtype=float)[None, :], memory.u_reference.shape[0], axis=0), u)
