"""The emulator's dashboard server (port 29999): one text line per command, one answer line, as PolyScope's: the
version and serial number, remote control, stop, play, pause, power on/off, brake release, unlock protective stop,
close safety popup, safetystatus, safetymode, robotmode, programState, running, get robot model, quit, ..."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fasm.ur_emulator.robot import STOP_DECELERATION
from fasm.ur_emulator.rtde import CONTROLLER_VERSION
from fasm.ur_protocol import (
    ROBOT_MODE_IDLE, ROBOT_MODE_NAMES, ROBOT_MODE_POWER_OFF, ROBOT_MODE_RUNNING, RUNTIME_PAUSED, RUNTIME_PLAYING,
    RUNTIME_STATE_NAMES, SAFETY_MODE_NAMES, SAFETY_MODE_NORMAL, SAFETY_MODE_PROTECTIVE_STOP,
)

if TYPE_CHECKING:
    from fasm.ur_emulator.emulator import Conn

POLYSCOPE_VERSION = "URSoftware 5.11.1.108318 (Dec 01 2021)"
SERIAL_NUMBER = "20185500000"
ROBOT_MODEL = "UR5"

# the commands whose answer never changes (lower case)
FIXED_ANSWERS = {
    "polyscopeversion": POLYSCOPE_VERSION,
    "version": ".".join(str(x) for x in CONTROLLER_VERSION),
    "get serial number": SERIAL_NUMBER,
    "get robot model": ROBOT_MODEL,
    "is in remote control": "true",
    "close safety popup": "closing safety popup",
    "close popup": "closing popup",
    "quit": "Disconnected",
    "shutdown": "Shutting down",
    "get operational mode": "NONE",
}
PREFIX_ANSWERS = {"popup ": "showing popup", "addtolog ": "Added log message"}  # commands with an argument


class DashboardServer:
    """The dashboard port of :class:`~fasm.ur_emulator.emulator.Emulator` (a mixin: it works on the emulator's
    state)."""

    def _dashboard_process(self, c: Conn) -> None:
        while b"\n" in c.rbuf and not c.closed:
            line, _, rest = bytes(c.rbuf).partition(b"\n")
            c.rbuf = bytearray(rest)
            cmd = line.decode("utf-8", "replace").strip()
            if not cmd:
                continue
            reply = self._dashboard_answer(cmd)
            self.dashboard_log.append(cmd)
            self._log(f"dashboard {cmd!r} -> {reply!r}")
            self._send(c, (reply + "\n").encode())
            if cmd.lower() == "quit":
                self._flush(c)
                self._close(c)

    def _dashboard_answer(self, cmd: str) -> str:
        """The dashboard's answer to one command line (case-insensitive, as PolyScope's)."""
        low = cmd.lower()
        if low in FIXED_ANSWERS:
            return FIXED_ANSWERS[low]
        for prefix, answer in PREFIX_ANSWERS.items():
            if low.startswith(prefix):
                return answer
        if low.startswith("load "):
            self.loaded_program = cmd[5:].strip()
            return f"Loading program: {self.loaded_program}"
        reply = self._dashboard_action(low)
        if reply is None:
            reply = self._dashboard_query(low)
        return reply if reply is not None else f"could not understand: '{cmd}'"

    def _dashboard_action(self, low: str) -> str | None:
        """The commands that change the robot's state: their answer, or None for any other command."""
        if low == "stop":  # ur_rtde's reconnect() sends it after stopScript(): answer "Stopped" when idle too
            self.stop_program()
            return "Stopped"
        if low == "play":
            if self.robot_mode != ROBOT_MODE_RUNNING or self.safety_mode not in (1, 2) or self.program is None:
                return "Failed to execute: play"
            self.runtime_state = RUNTIME_PLAYING
            return "Starting program"
        if low == "pause":
            if self.runtime_state != RUNTIME_PLAYING:
                return "Failed to execute: pause"
            self.runtime_state = RUNTIME_PAUSED
            self.arm.stop(STOP_DECELERATION)
            return "Pausing program"
        if low == "power on":
            if self.robot_mode == ROBOT_MODE_POWER_OFF:
                self.robot_mode = ROBOT_MODE_IDLE
            return "Powering on"
        if low == "power off":
            self.robot_mode = ROBOT_MODE_POWER_OFF
            self.stop_program()
            self.arm.halt()
            return "Powering off"
        if low == "brake release":
            if self.robot_mode in (ROBOT_MODE_IDLE, ROBOT_MODE_POWER_OFF):
                self.robot_mode = ROBOT_MODE_RUNNING
            return "Brake releasing"
        if low == "unlock protective stop":
            if self.safety_mode == SAFETY_MODE_PROTECTIVE_STOP:
                self.safety_mode = SAFETY_MODE_NORMAL
            return "Protective stop releasing"
        if low == "restart safety":
            self.safety_mode = SAFETY_MODE_NORMAL
            self.robot_mode = ROBOT_MODE_POWER_OFF
            self.stop_program()
            return "Restarting safety"
        return None

    def _dashboard_query(self, low: str) -> str | None:
        """The commands that ask for the robot's state: their answer, or None for any other command."""
        if low == "safetystatus":
            return f"Safetystatus: {SAFETY_MODE_NAMES.get(self.safety_mode, 'UNDEFINED_SAFETY_MODE')}"
        if low == "safetymode":
            return f"Safetymode: {SAFETY_MODE_NAMES.get(self.safety_mode, 'UNDEFINED_SAFETY_MODE')}"
        if low == "robotmode":
            return f"Robotmode: {ROBOT_MODE_NAMES.get(self.robot_mode, 'NO_CONTROLLER')}"
        if low == "programstate":
            state = RUNTIME_STATE_NAMES.get(self.runtime_state, "STOPPED")
            return f"{state} {self.loaded_program if self.program is not None else '<unnamed>'}"
        if low == "running":
            return f"Program running: {'true' if self.runtime_state == RUNTIME_PLAYING else 'false'}"
        if low == "get loaded program":
            return f"Loaded program: {self.loaded_program}"
        if low == "isprogramsaved":
            return f"true {self.loaded_program}"
        return None
