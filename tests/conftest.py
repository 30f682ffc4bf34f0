"""Shared fixtures: the cached UR5 model, the paper's Experiment-1 scenario and its start configuration."""

from __future__ import annotations

import numpy as np
import pytest

from fasm.robot import RobotModel, ur5
from fasm.scenario import Scenario, load_scenario


@pytest.fixture(scope="session")
def robot() -> RobotModel:
    """The UR5 with the default critical points (`ur5()` is cached, so every test shares one model)."""
    return ur5()


@pytest.fixture(scope="session")
def exp1_scenario() -> Scenario:
    return load_scenario("exp1-small-fast")


@pytest.fixture(scope="session")
def start_q(robot: RobotModel, exp1_scenario: Scenario) -> np.ndarray:
    """Joint angles [rad] of Point A (exp1-small-fast's start pose), the IK branch picked by its ik_seed_rad."""
    task = exp1_scenario.task
    quat = np.asarray(task.quat_wxyz) / np.linalg.norm(task.quat_wxyz)
    q = robot.inverse_kinematics(np.asarray(task.start_position_m), quat, np.asarray(task.ik_seed_rad))
    q.setflags(write=False)
    return q


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240613)
