"""Which sweep runs the QP corpus records: a run named as `fasm sweep SWEEP --export INDEX --controller LABEL` names
it, and the corpus's default runs. Apart from fasm.evaluation.qp_corpus so that `fasm --help` need not load the controller."""

from __future__ import annotations

from typing import NamedTuple

from fasm.errors import ConfigError


class SweepRun(NamedTuple):
    """Run `index` of sweep `sweep` (a built-in name or a file) for controller `label`, as
    `fasm sweep SWEEP --export INDEX --controller LABEL` exports it."""

    sweep: str
    index: int
    label: str

    @classmethod
    def parse(cls, text: str) -> SweepRun:
        """SWEEP:INDEX:LABEL, e.g. "slow-remedies:289:fasm-N5-P1000-options"."""
        parts = text.rsplit(":", 2)
        if len(parts) != 3 or not parts[1].isdigit():
            raise ConfigError(f"run {text!r}: expected SWEEP:INDEX:LABEL, e.g. slow-remedies:289:fasm-N5-P1000-options")
        return cls(parts[0], int(parts[1]), parts[2])

    def __str__(self) -> str:
        return f"{self.sweep}:{self.index}:{self.label}"


# The hard multi-obstacle runs of docs/SAFETY.md's recommended configuration (issue: three obstacles near the arm,
# most steps on the fallback, the longest steps over the control period): tests/corpus/ is built from them.
DEFAULT_RUNS = (SweepRun("slow-remedies", 289, "fasm-N5-P1000-options"),
                SweepRun("slow-remedies", 60, "fasm-N5-P1000-options"),
                SweepRun("slow-remedies", 528, "fasm-N5-P1000-options"),
                SweepRun("slow-remedies-n10", 289, "fasm-N10-P1000-options"))
