"""Running the emulator: its command line (:func:`main` behind ``python -m fasm.ur_emulator``, :func:`run` behind
``fasm ur-emulator``), :class:`EmulatorProcess` to start it as a child process from tests and demos, and
:func:`send_control` to drive its fault-injection port."""

from __future__ import annotations

import argparse
import json
import os
import select
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from fasm.errors import RunError
from fasm.ur_emulator.emulator import DEFAULT_CONTROL_PORT, Emulator
from fasm.ur_emulator.emulator import __doc__ as emulator_doc
from fasm.ur_emulator.robot import DEFAULT_Q


def send_control(ip: str, command: str, port: int = DEFAULT_CONTROL_PORT, timeout_s: float = 2.0) -> str:
    """Send one fault-injection command to the emulator at `ip`; return its reply line."""
    with socket.create_connection((ip, port), timeout=timeout_s) as s:
        s.sendall((command.strip() + "\n").encode())
        reply = b""
        while not reply.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            reply += chunk
    return reply.decode().strip()


class EmulatorProcess:
    """The emulator as a child process (``with EmulatorProcess("127.0.0.3") as emu: ...``), for tests and demos."""

    def __init__(self, ip: str = "127.0.0.2", frequency: float = 500.0, control_port: int = DEFAULT_CONTROL_PORT,
                 extra_args: tuple[str, ...] = (), python: str = sys.executable, keep_log: bool = False) -> None:
        self.ip, self.frequency, self.control_port = ip, frequency, control_port
        self.keep_log = keep_log  # keep the emulator's stderr file (`stderr_path`) after stop()
        self.args = [python, "-m", "fasm.ur_emulator", "--robot-ip", ip, "--rate-hz", str(frequency),
                     "--control-port", str(control_port), *extra_args]
        self.proc = None
        self.stderr_path: Path | None = None

    def start(self, timeout_s: float = 10.0) -> "EmulatorProcess":
        fd, name = tempfile.mkstemp(prefix=f"ur-emulator-{self.ip}-", suffix=".log")
        self.stderr_path = Path(name)
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=fd, stdin=subprocess.DEVNULL)
        os.close(fd)
        deadline = time.monotonic() + timeout_s
        line = b""
        while time.monotonic() < deadline:
            ready, _, _ = select.select([self.proc.stdout], [], [], 0.05)
            if ready:
                line = self.proc.stdout.readline()
                if line.startswith(b"READY"):
                    return self
            if self.proc.poll() is not None:
                break
        err = self.stderr_path.read_text(errors="replace")[-2000:]
        self.stop()
        raise RunError(f"the UR emulator on {self.ip} did not start within {timeout_s} s: {err or line!r}")

    def control(self, command: str, timeout_s: float = 2.0) -> str:
        return send_control(self.ip, command, self.control_port, timeout_s)

    def status(self) -> dict:
        return json.loads(self.control("status"))

    def stop(self, timeout_s: float = 3.0) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            try:
                self.control("quit", timeout_s=1.0)
            except OSError:
                pass
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout_s)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self.proc = None
        if self.stderr_path is not None and not self.keep_log:
            self.stderr_path.unlink(missing_ok=True)

    def __enter__(self) -> "EmulatorProcess":
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()


def add_emulator_args(p: argparse.ArgumentParser) -> None:
    """The emulator's options (and their spellings before the command-line convention, deprecated)."""
    from fasm.command_line import deprecated

    p.add_argument("--robot-ip", default="127.0.0.2", metavar="IP", help="the emulated robot's address, which "
                   "`fasm ur-gateway --robot-ip` connects to (loopback only, 127.0.0.0/8)")
    p.add_argument("--rate-hz", type=float, default=500.0, metavar="HZ",
                   help="the robot's rate [Hz]: an e-Series runs at 500, a CB3 at 125")
    p.add_argument("--control-port", type=int, default=DEFAULT_CONTROL_PORT, metavar="PORT",
                   help="TCP port of the fault-injection channel on --robot-ip")
    p.add_argument("--q0-rad", type=float, nargs=6, default=list(DEFAULT_Q), metavar="Q",
                   help="start joint angles [rad]")
    p.add_argument("--stdin", action="store_true", help="also read fault-injection commands from stdin")
    p.add_argument("--dump-dir", type=Path, metavar="DIR",
                   help="write received scripts and RTDE recipes to this folder")
    p.add_argument("--verbose", "-v", action="store_true", help="log connections and commands to stderr")
    deprecated(p, "--ip", "--robot-ip", "robot_ip")
    deprecated(p, "--frequency", "--rate-hz", "rate_hz", type=float)
    deprecated(p, "--q0", "--q0-rad", "q0_rad", type=float, nargs=6)


def build_parser() -> argparse.ArgumentParser:
    """The emulator's command line (`python -m fasm.ur_emulator`; `fasm ur-emulator` adds the same options)."""
    from fasm.command_line import Parser

    p = Parser(prog="python -m fasm.ur_emulator", description=emulator_doc.split("\n\n")[0])
    add_emulator_args(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """`python -m fasm.ur_emulator`: parse the options and run()."""
    return run(build_parser().parse_args(argv))


def run(args: argparse.Namespace) -> int:
    """Serve one emulator until it is told to quit: 0, 1 when it cannot serve its address, 2 on bad arguments."""
    try:
        emu = Emulator(args.robot_ip, args.rate_hz, args.control_port, q0=args.q0_rad, dump_dir=args.dump_dir,
                       use_stdin=args.stdin, verbose=args.verbose)
        if args.dump_dir:
            args.dump_dir.mkdir(parents=True, exist_ok=True)
        emu.serve_forever()
    except ValueError as e:
        print(f"fasm ur-emulator: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"fasm ur-emulator: error: cannot serve {args.robot_ip}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return 0
