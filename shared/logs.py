"""One log format for every service: `TIME LEVEL fasm SERVICE: message` on stderr, through `logging`."""

from __future__ import annotations

import json
import logging
import sys
import time

LOGGER = "fasm"  # every module's logger is below it (fasm.ur_gateway, fasm.sim, ...)
FORMAT = "%(asctime)s.%(msecs)03dZ %(levelname)s fasm {service}: %(message)s"
DATE_FORMAT = "%Y-%m-%dT%H:%M:%S"  # UTC


class _Stderr(logging.StreamHandler):
    """A handler that writes to whatever sys.stderr is at each record (a test's capture, a redirected stream)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


def formatter(service: str) -> logging.Formatter:
    """The one format, naming `service`, with UTC timestamps to the millisecond."""
    f = logging.Formatter(FORMAT.format(service=service), DATE_FORMAT)
    f.converter = time.gmtime
    return f


def configure(service: str, level: int = logging.INFO, quiet: tuple[str, ...] = ()) -> logging.Logger:
    """Route every `fasm` logger to stderr in the one format, naming `service`, at `level`; the loggers named in
    `quiet` pass only their errors (a service that tells their events itself, in its own words). Returns the
    service's logger. Called again (a service run twice in one process), it replaces its handler."""
    root = logging.getLogger(LOGGER)
    for handler in [h for h in root.handlers if isinstance(h, _Stderr)]:
        root.removeHandler(handler)
    handler = _Stderr()
    handler.setFormatter(formatter(service))
    root.addHandler(handler)
    root.setLevel(level)
    root.propagate = False
    for name in quiet:
        logging.getLogger(name).setLevel(logging.ERROR)
    return logging.getLogger(f"{LOGGER}.{service}")


def report(service: str, payload: dict) -> None:
    """The service's end-of-run report, `fasm SERVICE: report {json}` on stdout: a result the launcher reads
    (the launcher's service reports, fasm.evaluation.launcher), not a log record, so it carries no time or level."""
    print(f"fasm {service}: report " + json.dumps(payload), flush=True)
