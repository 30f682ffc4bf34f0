"""A sweep on a Dask cluster (a LocalCluster on loopback): the local table row for row, Ctrl-C cancels and keeps
what finished, and an unreachable scheduler or a worker of another build is refused with what to do."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import distributed
import pytest

from fasm.cli import main
from fasm.errors import ConfigError
from fasm.evaluation.sweep import read_csv, run_sweep
from fasm.evaluation.sweep_file import load_sweep
from fasm.evaluation.sweep_cluster import _worker_builds, build_mismatch, cluster_client, sweep_build
from fasm.evaluation.launcher import free_port
from test_sweep import SMALL


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cluster") / "small.toml"
    path.write_text(SMALL)
    return path


@pytest.fixture(scope="module")
def local_table(small, tmp_path_factory) -> bytes:
    out = tmp_path_factory.mktemp("local")
    assert run_sweep(load_sweep(str(small)), out, workers=1).complete
    return (out / "runs.csv").read_bytes()


@pytest.fixture(scope="module")
def scheduler() -> str:
    """The address of a two-worker cluster (one process and one thread each) on loopback, without a dashboard."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        yield cluster.scheduler_address


# Before the Ctrl-C test: the build check needs workers that hold no task.
def test_a_cluster_of_another_build_is_refused(scheduler, monkeypatch):
    import platform

    there = platform.python_version()
    monkeypatch.setattr(platform, "python_version", lambda: "3.0.0")  # this process's build; the workers' stays
    with pytest.raises(ConfigError) as refused:
        with cluster_client(scheduler):
            pass
    assert f"runs another build (python 3.0.0 here, {there} there)" in str(refused.value)


def test_workers_that_do_not_answer_the_build_check_are_a_clear_error():
    class StuckClient:  # a worker whose event loop is blocked answers nothing
        def run(self, *args, **kwargs):
            time.sleep(2.0)

    with pytest.raises(ConfigError, match=r"--scheduler tcp://h:1: the workers did not say which build they run within "
                                          r"0.2 s; a worker may be stuck"):
        _worker_builds(StuckClient(), "tcp://h:1", 0.2)


def test_a_sweep_stopped_on_the_cluster_keeps_what_finished_and_resumes_to_the_local_table(small, local_table, scheduler,
                                                                                           tmp_path):
    out = tmp_path / "out"
    # The handler is set explicitly: a shell's background job starts with SIGINT ignored.
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); from fasm.cli import main; "
            "sys.exit(main(sys.argv[1:]))")
    proc = subprocess.Popen([sys.executable, "-c", code, "sweep", str(small), "--scheduler", scheduler, "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    records = out / "records.jsonl"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not records.exists() or not records.read_text().strip()):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    printed, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert f"on the Dask cluster at {scheduler}" in printed
    assert "runs finished or in progress" in err and "run the same command to resume" in err
    kept = [json.loads(line) for line in records.read_text().splitlines()]
    assert 1 <= len(kept) < 6  # what finished is kept, the rest was cancelled
    with distributed.Client(scheduler, set_as_default=False) as client:  # the cancelled runs left the cluster
        deadline = time.monotonic() + 10
        while client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.tasks)) == 0
    resumed = run_sweep(load_sweep(str(small)), out, scheduler=scheduler)
    assert resumed.complete and resumed.ran == 6 - len(kept)
    assert (out / "runs.csv").read_bytes() == local_table  # runs.csv has no timing column: byte for byte
    timing = read_csv(out / "timing.csv")
    assert len(timing) == 6 and all(float(t["wall_s"]) > 0 for t in timing)


def test_an_unreachable_scheduler_says_where_and_how_to_start_one(small, tmp_path, capsys):
    address = f"tcp://127.0.0.1:{free_port()}"
    assert main(["sweep", str(small), "--scheduler", address, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"fasm: error: --scheduler {address}: no Dask scheduler answered within 5 s (")
    assert "Start one on that machine with `dask scheduler`" in err and "`dask worker tcp://HOST:8786`" in err
    assert "Traceback" not in err
    assert not (tmp_path / "records.jsonl").exists()  # refused before any run was drawn
    with pytest.raises(ConfigError, match=r"--scheduler nonsense::: not a scheduler's address .* tcp://HOST:PORT"):
        with cluster_client("nonsense::"):
            pass


def test_workers_of_another_build_are_named_with_what_differs():
    here = sweep_build()
    assert set(here) >= {"fasm", "fasm source", "python", "numpy", "proxsuite"} and len(here["fasm source"]) == 16
    assert build_mismatch("tcp://h:8786", here, {"tcp://a:1": dict(here), "tcp://b:2": dict(here)}) is None
    other = {**here, "fasm source": "0" * 16}
    message = build_mismatch("tcp://h:8786", here, {"tcp://a:1": dict(here), "tcp://b:2": other,
                                                    "tcp://c:3": ModuleNotFoundError("No module named 'fasm'")})
    assert message == (f"--scheduler tcp://h:8786: worker tcp://b:2 runs another build (fasm source {here['fasm source']} "
                       f"here, {'0' * 16} there); worker tcp://c:3 cannot run FASM (ModuleNotFoundError: No module "
                       "named 'fasm'). Every worker must run the FASM this machine runs, with the same Python and "
                       "libraries (`pip install -e '.[cluster]'` in a checkout of the same commit), so that a row is "
                       "the same whichever machine computes it")


def test_the_build_changes_with_the_source(tmp_path, monkeypatch):
    import fasm.evaluation

    before = sweep_build()
    extra = tmp_path / "evaluation"
    extra.mkdir()
    (extra / "changed.py").write_text("X = 1\n")
    monkeypatch.setattr(fasm.evaluation, "__path__", [*fasm.evaluation.__path__, str(extra)])
    after = sweep_build()
    assert after["fasm source"] != before["fasm source"] and {k: v for k, v in after.items() if k != "fasm source"} == \
        {k: v for k, v in before.items() if k != "fasm source"}
