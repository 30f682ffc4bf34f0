"""The outcome of one control step, as an enum with a message each (in the manner of MoveIt Servo's StatusCode)."""

from __future__ import annotations

import enum


class StepStatus(enum.Enum):
    """What a control step did with its QP and what that means for the arm. The value is the name: it is what the
    diagnostics message carries. The solver's own exit word (DAQP's, ProxQP's, IPOPT's) is not a status: it
    travels beside it (StepDiagnostics.qp_status), and so does the why of a refused input (.detail)."""

    SOLVED = "SOLVED"
    LEAST_VIOLATION = "LEAST_VIOLATION"
    BUDGET_PLAN = "BUDGET_PLAN"
    BUDGET_BRAKE = "BUDGET_BRAKE"
    NO_SOLUTION = "NO_SOLUTION"
    INVALID_INPUT = "INVALID_INPUT"
    WAITING_FOR_OBSTACLES = "WAITING_FOR_OBSTACLES"

    @property
    def message(self) -> str:
        """What the status means for the arm, in a sentence."""
        return STEP_STATUS_MESSAGES[self]

    @property
    def braking(self) -> bool:
        """The arm is not following a plan that keeps every row of the step's QP (it brakes, or makes the least
        violating motion)."""
        return self not in (StepStatus.SOLVED, StepStatus.BUDGET_PLAN)

    @property
    def over_budget(self) -> bool:
        """The step's solve stopped at its time or iteration budget."""
        return self in (StepStatus.BUDGET_PLAN, StepStatus.BUDGET_BRAKE)


STEP_STATUS_MESSAGES = {
    StepStatus.SOLVED: "the QP's solution is applied: the arm follows its target and keeps every barrier",
    StepStatus.LEAST_VIOLATION: "no command keeps every barrier row: the arm makes the motion that breaks them least",
    StepStatus.BUDGET_PLAN: "the solve stopped at its budget: the arm applies the previous plan's next command, "
                            "which keeps every row of this step's QP",
    StepStatus.BUDGET_BRAKE: "the solve stopped at its budget and the previous plan breaks a row of this step's QP: "
                             "the arm brakes",
    StepStatus.NO_SOLUTION: "the solver found no solution (infeasible, or stopped by its iteration caps): the arm "
                            "brakes",
    StepStatus.INVALID_INPUT: "the state, the reference or an obstacle estimate holds a number the QP cannot take: "
                              "the arm brakes",
    StepStatus.WAITING_FOR_OBSTACLES: "fewer obstacles have an estimate than the cell expects: the arm brakes to "
                                      "rest and waits",
}
