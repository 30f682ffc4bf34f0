"""The step's status: a message for every member, what it means for braking and the budget, and its wire form."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fasm.messages import ControllerDiagnostics, MessageError
from fasm.status import STEP_STATUS_MESSAGES, StepStatus


def test_every_status_has_its_own_message():
    assert set(STEP_STATUS_MESSAGES) == set(StepStatus)
    messages = [s.message for s in StepStatus]
    assert len(set(messages)) == len(messages) and all(messages)
    assert all(s.value == s.name for s in StepStatus)


def test_only_a_solution_or_a_plan_within_the_rows_is_not_braking():
    assert {s for s in StepStatus if not s.braking} == {StepStatus.SOLVED, StepStatus.BUDGET_PLAN}
    assert {s for s in StepStatus if s.over_budget} == {StepStatus.BUDGET_PLAN, StepStatus.BUDGET_BRAKE}


def diagnostics(status: StepStatus, **fields) -> ControllerDiagnostics:
    return ControllerDiagnostics(3, 0.5, 3, 1, 2, np.ones(2), np.ones(2), np.zeros(6), status, status.braking, "", 4,
                                 0.1, 0.2, 0.3, **fields)


@pytest.mark.parametrize("status", list(StepStatus), ids=lambda s: s.name)
def test_the_diagnostics_message_carries_the_status_the_solver_word_and_the_detail(status):
    sent = diagnostics(status, qp_status="DAQP_INFEASIBLE", detail="H_m holds NaN")
    got = ControllerDiagnostics.decode(sent.encode())
    assert got.status is status
    assert (got.qp_status, got.detail, got.braking) == ("DAQP_INFEASIBLE", "H_m holds NaN", status.braking)


def test_a_status_the_enum_does_not_know_is_refused_with_the_valid_ones():
    payload = diagnostics(StepStatus.SOLVED).encode()
    word = StepStatus.SOLVED.value.encode()
    i = payload.index(word)
    forged = payload[:i] + b"SOLVEX" + payload[i + len(word):]
    with pytest.raises(MessageError) as e:
        ControllerDiagnostics.decode(forged)
    valid = ", ".join(s.value for s in StepStatus)
    assert str(e.value) == f"ControllerDiagnostics.status = 'SOLVEX' is not a StepStatus; expected one of {valid}"


def test_a_status_given_as_a_string_is_not_a_status():
    with pytest.raises(ValueError):
        dataclasses.replace(diagnostics(StepStatus.SOLVED), status="solved").encode()
