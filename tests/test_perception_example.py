"""docs/PERCEPTION.md's minimal tracker publisher, run as it is written (its endpoint and password set to this test's
router), against a `fasm observer` whose cell lists its sensor: its measurements become estimates."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

from zenoh_fixtures import Inbox, client, credentials, hard_timeout, router, service  # noqa: F401

from fasm.keys import Keys
from fasm.messages import ObstacleEstimateMessage

TEST_TIMEOUT_S = 40.0
PERCEPTION = Path(__file__).resolve().parents[1] / "docs" / "PERCEPTION.md"
CELL = """name = "perception-example-cell"
robot = "ur5"
[controller]
horizon = 1
[[perception]]
sensor_id = "cam0"
"""


def documented_publisher() -> str:
    text = PERCEPTION.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    [block] = [b for b in blocks if "ObstacleMeasurement(" in b and "sensor_id=\"cam0\"" in b]
    return block


def test_the_documented_publisher_feeds_the_observer_of_a_cell_that_lists_it(router, client, service, tmp_path):
    code = documented_publisher()
    assert len([ln for ln in code.splitlines() if ln.strip()]) <= 16, "no longer a dozen lines"
    code = code.replace('"tcp/127.0.0.1:7447"', repr(router.endpoint))
    assert f'password="{credentials()["perception"]}"' in code  # the shipped demo password, as docs/SECURITY.md says
    cell = tmp_path / "perception-example-cell.toml"
    cell.write_text(CELL)
    keys = Keys("ur5")
    listener = client("recorder")
    estimates = Inbox(listener, keys.estimate(1), ObstacleEstimateMessage)
    obs = service("observer", str(cell), keys=keys, user="observer")
    publisher = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        assert estimates.wait_count(10, 15.0), f"{len(estimates.messages)} estimates; observer log:\n{obs.log()}"
    finally:
        publisher.kill()
        out = publisher.communicate(timeout=10)[0].decode(errors="replace")
    e = estimates.messages[-1]
    assert e.obstacle_id == 1 and e.radius_m == 0.1, out
    assert abs(e.D.reshape(-1, 3)[0] - [0.6, 0.0, 0.4]).max() < 1e-9  # the tracker's (still) obstacle
    assert obs.stop() == 0
    dropped = next(ln for ln in reversed(obs.log().splitlines()) if "stopped; dropped" in ln).split("dropped ", 1)[1]
    assert dropped in ("nothing", "1 track ended: no measurement for track_timeout_s"), dropped  # the publisher went first
