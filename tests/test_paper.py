"""The paper's experiments reproduced in the simulator: outcomes and trends (docs/RESULTS.md)."""

import pytest

from fasm.evaluation.paper import RUNS, run_many, run_one

TWINNED = set(RUNS["exp2"])  # the runs whose obstacle-free twin is run too: the one test that reads a trigger


def _paper_run(job) -> dict:
    return run_one(job, with_baseline=job[:-1] in TWINNED)


@pytest.fixture(scope="module")
def paper_runs() -> dict[tuple[str, str, int, float | None], dict]:
    """Every run of `fasm reproduce`, in one pool; the obstacle-free twin (the trigger moment) only for experiment
    2's."""
    jobs = RUNS["exp2"] + [job for exp in ("exp1", "exp3") for job in RUNS[exp]]  # the longest first
    return dict(zip(jobs, run_many([(*job, None) for job in jobs], worker=_paper_run)))


def test_exp1_fasm_avoids_both_fast_obstacles_with_horizon_1(paper_runs):
    for scenario in ("exp1-small-fast", "exp1-large-fast"):
        m = paper_runs[(scenario, "fasm", 1, None)]
        assert not m["collided_points"]
        assert m["min_h_m"] > 0.0
        assert m["min_H_m"] > 0.0  # the safety criterion H >= 0 itself holds
        assert m["infeasible_steps"] == 0


def test_exp1_mpc_dc_horizon_1_breaks_safety_under_the_realistic_delay(paper_runs):
    small = paper_runs[("exp1-small-fast", "mpc-dc", 1, None)]
    large = paper_runs[("exp1-large-fast", "mpc-dc", 1, None)]
    assert small["plant"]["delay_s"] == pytest.approx(0.08) and large["plant"]["delay_s"] == pytest.approx(0.08)
    assert large["collided_points"] and large["min_h_m"] < 0.0
    # Against the small obstacle it enters the r_safe boundary, only the observer margin r_d keeps h > 0.
    assert small["min_H_m"] < 0.0
    for scenario in ("exp1-small-fast", "exp1-large-fast"):
        assert paper_runs[(scenario, "fasm", 1, None)]["min_h_m"] > paper_runs[(scenario, "mpc-dc", 1, None)]["min_h_m"]


def test_exp2_larger_p_gamma_lifts_higher_earlier_with_smaller_gamma(paper_runs):
    runs = [paper_runs[("exp2-small-slow", "fasm", 1, p)] for p in (150.0, 1000.0, 2000.0)]
    altitude = [m["max_ee_altitude_m"] for m in runs]
    trigger = [m["trigger_time_s"] for m in runs]
    gamma = [m["max_gamma_e"] for m in runs]
    assert altitude[0] < altitude[1] < altitude[2]
    assert None not in trigger and trigger[0] > trigger[1] > trigger[2]
    assert gamma[0] > gamma[1] > gamma[2]
    assert not any(m["collided_points"] for m in runs)


def test_exp3_fasm_avoids_the_fast_large_obstacle_for_every_p_gamma(paper_runs):
    for p in (200.0, 1000.0, 2000.0):
        m = paper_runs[("exp3-large-fast", "fasm", 1, p)]
        assert not m["collided_points"] and m["min_h_m"] > 0.0


def test_every_fasm_run_respects_limits_and_converges(paper_runs):
    for (scenario, kind, _, _), m in paper_runs.items():
        assert m["max_abs_joint_velocity"] <= 0.6 + 1e-9, (scenario, kind)
        assert not m["joint_limits_violated"], (scenario, kind)
        if kind == "fasm":
            assert m["final_position_error_m"] <= 0.005, scenario
            assert m["final_orientation_error_rad"] <= 0.02, scenario
