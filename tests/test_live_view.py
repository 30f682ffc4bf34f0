"""Live viewing: the recorder streams the run to a rerun viewer endpoint while it runs, over rerun's own gRPC, and
still writes an `.rrd` that `rerun rrd verify` accepts. The viewer endpoints are rerun's own CLI saving what it
receives (`rerun --save`), on 127.0.0.1."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import warnings
from collections import Counter
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from zenoh_fixtures import client, hard_timeout, keys, put_reliably, router, service  # noqa: F401

from fasm.errors import ConfigError
from fasm.messages import JointState
from fasm.recorder.live_view import LiveView
from fasm.evaluation.launcher import UpSettings, free_port, service_commands

TEST_TIMEOUT_S = 40.0
RERUN = str(Path(sys.executable).with_name("rerun"))
SCENARIO = "exp1-small-fast"
ARRIVAL_S = 15.0  # how long rows may take from the recorder to the viewer's file on a loaded machine
PLOT = "/plots/q/elbow_joint"  # one row per recorded joint state
LINK = "/world/robot/wrist_3_link"  # a link pose: one row per recorded joint state


@contextmanager
def viewer_endpoint(*args: str, log: Path):
    """A headless rerun viewer (`rerun ARGS`) that saves what it receives; stopped on the way out."""
    env = {**os.environ, "CI": "1"}  # rerun's CLI sends no usage data on CI
    proc = subprocess.Popen([RERUN, *args], env=env, stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)


def received(path: Path) -> tuple[Counter, int]:
    """(time-stamped rows per entity, blueprints) in a viewer's file so far; the file is still being written, so a
    read that fails counts as nothing yet."""
    from rerun.chunk import RrdReader

    rows: Counter = Counter()
    if not path.is_file():
        return rows, 0
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a file still being written has no footer yet
            reader = RrdReader(path)
            for chunk in reader.stream().to_chunks():
                if not chunk.is_static:
                    rows[chunk.entity_path] += chunk.num_rows
            return rows, len(reader.blueprints())
    except Exception:  # a message cut off at the end of a growing file
        return Counter(), 0


def wait_for_rows(path: Path, n: int, still_running) -> Counter:
    """Wait until the viewer's file holds `n` rows of the plot and of the link pose, failing if `still_running()`
    turns false first: the rows must arrive while the run goes on."""
    deadline = time.monotonic() + ARRIVAL_S
    while time.monotonic() < deadline:
        assert still_running(), "the recording ended before the viewer received its rows"
        rows, blueprints = received(path)
        if rows[PLOT] >= n and rows[LINK] >= n and blueprints:
            return rows
        time.sleep(0.1)
    raise AssertionError(f"after {ARRIVAL_S} s the viewer holds {rows[PLOT]} of {n} rows of {PLOT}: {dict(rows)}")


def verify(*paths: Path) -> None:
    done = subprocess.run([RERUN, "rrd", "verify", *map(str, paths)], capture_output=True, text=True,
                          env={**os.environ, "CI": "1"}, timeout=60)
    assert done.returncode == 0, done.stderr


def file_rows(path: Path) -> Counter:
    rows, _ = received(path)
    return rows


def states(first: int, n: int, dt_s: float = 0.03):
    """JointStates seq first..first+n-1, `dt_s` apart (the recorder logs one per 20 ms of plant time: all of these)."""
    q0 = np.array([0.0, -1.2, 1.2, -1.5, -1.57, 0.0])
    return [JointState(k, k * dt_s, q0 + 0.01 * k, np.full(6, 0.5)) for k in range(first, first + n)]


def test_a_viewer_started_first_receives_the_recorder_process_run_while_it_runs(client, keys, service, tmp_path):
    """`fasm recorder --view URL` connects to the viewer the user started; each batch of joint states reaches the
    viewer while the recorder still runs, and the recorder's own .rrd holds the same rows and verifies."""
    port = free_port()
    live, out = tmp_path / "viewer.rrd", tmp_path / "rec"
    with viewer_endpoint("--port", str(port), "--save", str(live), log=tmp_path / "viewer.log"):
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        rec = service("recorder", SCENARIO, "--out", str(out), "--view", url, keys=keys, user="recorder")
        plant = client("sim")
        for batch in (states(1, 20), states(21, 20)):
            for msg in batch:
                put_reliably(plant, keys.joint_state, msg.encode())
            wait_for_rows(live, batch[-1].seq, rec.alive)
        assert rec.stop() == 0, rec.log()
    assert f"live view streamed to the viewer at {url}" in rec.log()
    verify(out / "recording.rrd")
    assert file_rows(out / "recording.rrd")[PLOT] == 40


def test_a_viewer_connecting_to_the_served_relay_receives_the_run_while_it_runs(tmp_path, robot):
    """With a port the recorder serves a Rerun Relay on 127.0.0.1; `rerun --connect` gets the blueprint, the
    static scene and every row as it is logged, and the file gets exactly the same rows."""
    from fasm.recorder.rerun_log import RerunRecorder

    view = LiveView(port=free_port())
    live, path = tmp_path / "viewer.rrd", tmp_path / "recording.rrd"
    rec = RerunRecorder(path, robot, view=view)
    try:
        with viewer_endpoint("--connect", view.viewer_url, "--save", str(live), log=tmp_path / "viewer.log"):
            for batch in (states(1, 15), states(16, 15)):
                for msg in batch:
                    rec.log_joint_state(msg.t_s, msg.q_rad, msg.qd_rad_s)
                    rec.log_command(msg.t_s, msg.qd_rad_s)
                wait_for_rows(live, batch[-1].seq, lambda: True)  # the recorder is closed only below
            rec.close()
            assert rec.view_error is None
            time.sleep(0.5)
            live_rows = file_rows(live)
    finally:
        rec.close()
    verify(path)
    assert live_rows == file_rows(path) and live_rows["/plots/u/wrist_1_joint"] == 30


def test_a_viewer_that_never_comes_leaves_the_file_whole(tmp_path, robot):
    """A viewer URL nobody listens on: rerun gives up on it at the end (some seconds), says why, and the .rrd still
    holds every row and verifies (the recorder's metrics and figures are written all the same)."""
    from fasm.recorder.rerun_log import RerunRecorder

    path = tmp_path / "recording.rrd"
    with RerunRecorder(path, robot, view=LiveView(url=f"rerun+http://127.0.0.1:{free_port()}/proxy")) as rec:
        for msg in states(1, 10):
            rec.log_joint_state(msg.t_s, msg.q_rad, msg.qd_rad_s)
    assert rec.view_error is not None and "unable to connect" in rec.view_error
    verify(path)
    assert file_rows(path)[PLOT] == 10


def test_the_view_flag_is_a_port_to_serve_or_a_viewer_url():
    assert LiveView.parse("9877") == LiveView(port=9877)
    assert LiveView(port=9877).viewer_url == "rerun+http://127.0.0.1:9877/relay"
    assert LiveView.parse(" rerun+http://127.0.0.1:9876/proxy ").viewer_url == "rerun+http://127.0.0.1:9876/proxy"
    assert LiveView.parse("rerun://10.0.0.5:9876/relay").flag() == "rerun://10.0.0.5:9876/relay"
    watch = "live view served: watch with `rerun --connect rerun+http://127.0.0.1:9877/relay`"
    assert LiveView(port=9877).describe() == watch
    with pytest.raises(ConfigError, match=r"--view 0: a port to serve the live view on is 1\.\.65535"):
        LiveView.parse("0")
    with pytest.raises(ConfigError, match=r"--view 127\.0\.0\.1:9876: a viewer's URL starts with rerun://, "
                                          r"rerun\+http://, rerun\+https:// and ends with /relay or /proxy"):
        LiveView.parse("127.0.0.1:9876")
    with pytest.raises(ConfigError, match="a live view is a port to serve or a URL to connect to"):
        LiveView(port=1, url="rerun://a:1/relay")


def test_fasm_up_passes_its_view_to_the_recorder_only():
    from fasm.cli import build_parser
    from fasm.cli.services import live_view

    args = build_parser().parse_args(["up", "exp1-large-fast", "--view"])
    view = live_view(args.view)  # the flag alone: a free loopback port, chosen before the processes start
    assert view is not None and view.serves and 1 <= view.port <= 65535
    assert live_view(build_parser().parse_args(["up", "exp1-large-fast"]).view) is None
    cmds = service_commands(UpSettings("exp1-large-fast", view=view.flag()), "tcp/127.0.0.1:7447")
    argv = cmds["recorder"][0]
    assert argv[argv.index("--view") + 1] == str(view.port)
    assert all("--view" not in argv for name, (argv, _) in cmds.items() if name != "recorder")
    with pytest.raises(ConfigError, match="--view 9877: the live view is the recorder's, and this run has none"):
        service_commands(UpSettings("exp1-large-fast", view="9877", recorder=False), "tcp/127.0.0.1:7447")


def test_fasm_up_prints_the_command_to_watch_once_the_relay_listens(monkeypatch, capsys, tmp_path):
    """The relay is the recorder's: `fasm up --view PORT` prints its `rerun --connect` line only once something
    listens there (a viewer started on the printed line at once would find nothing and stop)."""
    import socket

    import fasm.evaluation.launcher
    from fasm.cli import main

    port = free_port()
    seen: list[str] = []

    def fake_up(settings, progress=None, on_router=None, resolved=None):
        assert settings.view == str(port)
        progress(0.1)
        seen.append(capsys.readouterr().out)
        with socket.socket() as relay:  # the recorder's relay comes up
            relay.bind(("127.0.0.1", port))
            relay.listen()
            progress(0.3)
            progress(0.5)
        seen.append(capsys.readouterr().out)
        return {}

    monkeypatch.setattr(fasm.evaluation.launcher, "up", fake_up)
    assert main(["up", "exp1-large-fast", "--view", str(port), "--out", str(tmp_path)]) == 0
    watch = f"fasm up: live view served: watch with `rerun --connect rerun+http://127.0.0.1:{port}/relay`\n"
    assert "rerun --connect" not in seen[0]
    assert seen[1] == watch  # printed once


def test_a_port_already_taken_is_refused_with_what_to_do(tmp_path, robot):
    import socket

    from fasm.errors import FasmError
    from fasm.recorder.rerun_log import RerunRecorder

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(FasmError, match=rf"cannot serve the live view on 127\.0\.0\.1:{port}: .*Address already in "
                                            r"use.*; give a free port or a viewer's URL to --view"):
            RerunRecorder(tmp_path / "recording.rrd", robot, view=LiveView(port=port))
