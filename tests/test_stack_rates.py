"""What runs at which rate in `fasm up` and `fasm bench stack`: the controller's rate reaches the controller and the
sim's deadlines, the recorder can be left out, a rate outside 1 / ts_s .. 500 Hz is refused, the runs' table."""

from __future__ import annotations

import pytest

from fasm.cell import control_rate_hz
from fasm.errors import ConfigError
from fasm.evaluation.launcher import UpSettings, service_commands
from fasm.evaluation.stack_bench import runs_table

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`

ENDPOINT = "tcp/127.0.0.1:7447"


def flag(argv: list[str], name: str) -> str | None:
    return argv[argv.index(name) + 1] if name in argv else None


def test_the_rate_goes_to_the_controller_and_to_the_sims_deadlines():
    cmds = service_commands(UpSettings("exp1-large-fast", lockstep=False, rate_hz=50.0), ENDPOINT)
    assert flag(cmds["controller"][0], "--rate-hz") == "50.0"
    assert flag(cmds["sim"][0], "--control-rate-hz") == "50.0"
    default = service_commands(UpSettings("exp1-large-fast", lockstep=False), ENDPOINT)
    assert "--rate-hz" not in default["controller"][0] and "--control-rate-hz" not in default["sim"][0]  # 1 / ts_s


def test_the_recorder_runs_unless_left_out_and_the_sim_waits_only_for_what_runs():
    with_recorder = service_commands(UpSettings("exp1-large-fast", lockstep=False), ENDPOINT)
    assert "recorder" in with_recorder
    assert flag(with_recorder["sim"][0], "--wait-for") == "controller,observer,recorder"
    without = service_commands(UpSettings("exp1-large-fast", lockstep=False, recorder=False), ENDPOINT)
    assert "recorder" not in without and flag(without["sim"][0], "--wait-for") == "controller,observer"


def test_the_default_rate_is_one_step_per_prediction_step_and_the_range_is_checked():
    assert control_rate_hz(None, 0.04) == 25.0
    assert control_rate_hz(100.0, 0.04) == 100.0
    for bad in (10.0, 1000.0, float("nan")):
        with pytest.raises(ConfigError, match=r"from 1 / ts_s = 25 Hz \(ts_s = 0.04 s\) to the plant's 500 Hz"):
            control_rate_hz(bad, 0.04)
    with pytest.raises(ConfigError, match="--rate-hz 10.0"):
        service_commands(UpSettings("exp1-large-fast", lockstep=False, rate_hz=10.0), ENDPOINT)


def test_the_runs_table_has_the_load_beside_each_run():
    row = {"run": 1, "start_utc": "01:02:03", "control_periods": 1125, "missed_deadlines": 9, "repeat_answers": 0,
           "state_to_command_ms": {"median": 1.5, "p99": 4.25, "max": 12.0},
           "controller": {"stale_state": 0, "periods_overrun": 2},
           "load_average_before": [0.31, 0.52, 0.9], "machine": {"load_average_1min": 1.25}}
    lines = runs_table([row]).splitlines()
    assert len(lines) == 3 and "load average before" in lines[0]
    assert lines[2] == "| 1 | 01:02:03 | 1125 | 9 (0.80 %) | 1.50 ms | 4.25 ms | 12.0 ms | 0 | 2 | 0.31, 0.52, 0.90 | 1.25 |"
