"""`fasm experiment S` and `fasm up S` (lockstep) run one system: the same supervisor, controller and joint model
(fasm.plant), so a paper scenario gives the same clearance both ways."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from fasm.scenario import load_scenario
from fasm.evaluation.experiment import simulate
from stack_helpers import FASM, time_limit


DURATION_S = 3.0  # the obstacle's closest approach to the forearm comes within the first 3 s of exp1-large-fast


@pytest.fixture(scope="module")
def both_ways(tmp_path_factory):
    """exp1-large-fast cut to DURATION_S, by `fasm up` (router, observer, controller, MuJoCo sim, recorder as
    processes, lockstep) and by the evaluation loop."""
    out = tmp_path_factory.mktemp("up")
    with time_limit(150):
        done = subprocess.run(FASM + ["up", "exp1-large-fast", "--duration-s", str(DURATION_S), "--no-figures", "--out", str(out)],
                              capture_output=True, text=True, timeout=140)
    assert done.returncode == 0, done.stdout + done.stderr
    scenario = load_scenario("exp1-large-fast")
    trace = simulate(scenario.replace(task=scenario.task.cut(DURATION_S)))
    return json.loads((out / "metrics.json").read_text()), trace, scenario


def test_the_stack_and_the_loop_agree_on_min_h_within_a_millimetre(both_ways):
    stack, trace, _ = both_ways
    assert stack["steps"] == len(trace.t_s) + 1  # the sim's last state is answered too
    # The recorder judges h on the joint states (one per control period in lockstep), the loop's trace on the
    # same instants; the loop's fine minimum (every 2 ms substep) may lie just below both.
    assert stack["min_h_m"] == pytest.approx(float(trace.h_true_m.min()), abs=1e-3)
    assert stack["min_h_m"] == pytest.approx(trace.min_h_fine_m, abs=1e-3)
    assert stack["min_h_m"] < 0.1  # the obstacle does come close: the comparison is not of two idle arms
    assert not stack["collided"] and not trace.collided


def test_the_stack_and_the_loop_agree_on_the_body_clearance_within_2_mm(both_ways):
    """The link shapes (MuJoCo on the collision meshes): the stack's sim measures them at its states, the loop at
    every substep; the same motion gives the same clearance to 2 mm."""
    stack, trace, _ = both_ways
    assert stack["min_body_clearance_m"] == pytest.approx(trace.min_body_clearance_m, abs=2e-3)
    assert stack["closest_link"] == trace.closest_link
    assert stack["min_body_clearance_m"] < stack["min_h_m"]  # the links come nearer than the points


def test_the_joint_box_is_judged_on_every_substep_of_the_shared_plant(robot):
    """A joint that reverses under the lag peaks between two control instants: the loop's verdict sees the peak
    the trace's control-step samples miss, on the substeps of fasm.plant."""
    import dataclasses

    from fasm.evaluation.escape import Playback
    from fasm.metrics import JOINT_BOX_TOL_RAD
    from fasm.plant import JointVelocityPlant
    from fasm.scenario import initial_configuration

    base = load_scenario("exp1-large-fast")
    scenario = base.replace(obstacles=(), task=base.task.cut(0.4))
    ts, n_sub = scenario.cell.controller.ts_s, int(round(scenario.cell.controller.ts_s / scenario.plant.substep_s))
    n_steps = int(round(0.4 / ts))
    u = np.zeros((n_steps, 6))
    u[:1, 0], u[1:, 0] = 0.1, -0.1  # joint 0 out, then back: the lag (not the cap) shapes the turn
    q0 = initial_configuration(scenario, robot)
    plant = JointVelocityPlant(scenario.plant, q0)
    sampled, fine = [], []
    for k in range(n_steps):
        sampled.append(plant.q[0])
        plant.command(k * ts, u[k])
        for _ in range(n_sub):
            plant.substep()
            fine.append(plant.q[0])
    assert max(fine) - max(sampled) > 10 * JOINT_BOX_TOL_RAD  # the peak lies between control instants
    upper = 0.5 * (max(fine) + max(sampled))
    box = list(scenario.cell.controller.joint_max_rad)
    box[0] = upper
    scenario = scenario.replace(controller=dataclasses.replace(scenario.cell.controller, joint_max_rad=tuple(box)))
    trace = simulate(scenario, robot, controller_factory=lambda cfg, rob: Playback(u, cfg, rob.n_points))
    np.testing.assert_array_equal(trace.q_rad[:, 0], sampled)  # the loop's plant is the one above
    assert trace.q_rad[:, 0].max() < upper and trace.joint_limits_violated
