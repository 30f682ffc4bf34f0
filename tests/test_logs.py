"""The one log format: time, level, service and message on stderr; a quiet logger's errors only; a bare report."""

from __future__ import annotations

import json
import logging
import re

import pytest

from fasm import logs

LINE = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z) (INFO|WARNING|ERROR) fasm ([a-z-]+): (.*)$")


@pytest.fixture
def fasm_logger():
    """The fasm logger as the test found it, restored after."""
    root = logging.getLogger(logs.LOGGER)
    saved = (list(root.handlers), root.level, root.propagate)
    root.handlers[:] = []  # from a clean logger: earlier tests in this worker may have left theirs on it
    core = logging.getLogger("fasm.test_core")
    yield root
    root.handlers[:], root.level, root.propagate = saved
    core.setLevel(logging.NOTSET)


def log_handler_of(logger: logging.Logger) -> logging.Handler:
    """The handler `logs.configure` put on `logger`: the last one, which writes in the one format."""
    return logger.handlers[-1]


def test_every_fasm_logger_writes_one_line_in_the_format_naming_the_service(fasm_logger, capsys):
    log = logs.configure("sim")
    log.info("done, %.2f s simulated", 1.5)
    logging.getLogger("fasm.ur_gateway").warning("a module's logger")
    logging.getLogger("fasm.sim").debug("below the level")
    out = capsys.readouterr()
    assert out.out == ""
    lines = [LINE.match(line) for line in out.err.splitlines()]
    assert all(lines) and len(lines) == 2, out.err
    assert [m.group(2, 3, 4) for m in lines] == [("INFO", "sim", "done, 1.50 s simulated"),
                                                 ("WARNING", "sim", "a module's logger")]


def test_configured_again_it_replaces_its_handler_and_quiets_only_the_loggers_named(fasm_logger, capsys):
    logs.configure("sim")
    log = logs.configure("ur-gateway", quiet=("fasm.test_core",))
    ours = [h for h in fasm_logger.handlers if isinstance(h, type(log_handler_of(fasm_logger)))]
    assert len(ours) == 1, fasm_logger.handlers  # a foreign handler (another library's, a test's) is left alone
    core = logging.getLogger("fasm.test_core")
    core.warning("told by the service itself")
    core.error("an error gets through")
    log.info("running")
    err = capsys.readouterr().err
    assert [LINE.match(line).group(2, 3, 4) for line in err.splitlines()] == [
        ("ERROR", "ur-gateway", "an error gets through"), ("INFO", "ur-gateway", "running")]


def test_the_report_is_a_bare_line_on_stdout_that_the_launcher_reads(capsys):
    logs.report("controller", {"steps": 3, "braking": 0})
    out = capsys.readouterr()
    prefix = "fasm controller: report "
    assert out.out.startswith(prefix) and out.out.endswith("\n") and out.err == ""
    assert json.loads(out.out[len(prefix):]) == {"steps": 3, "braking": 0}
