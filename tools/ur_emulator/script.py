"""The emulator's script port (30003) and the control program it starts: a complete ur_rtde control script
(``def rtde_control(): ... end``) starts the emulated program, which runs the script's register protocol at the
robot rate (speedJ and the other commands, the robot-side RTDE input watchdog); any other complete program plays for
``OTHER_PROGRAM_RUN_S`` and stops."""

from __future__ import annotations

import math
import re
import time
from typing import TYPE_CHECKING

from fasm.ur_emulator.robot import STOP_DECELERATION
from fasm.ur_protocol import (
    ROBOT_MODE_RUNNING, RUNTIME_PLAYING, RUNTIME_STOPPED, SAFETY_MODE_PROTECTIVE_STOP,
)

if TYPE_CHECKING:
    from fasm.ur_emulator.emulator import Conn, Emulator

OTHER_PROGRAM_RUN_S = 0.2

# ---------------------------------------------------------------------------------------- the control program
# REGISTER LAYOUT of ur_rtde 1.6.5's control script (read from the script it uploads on 30003; offsets 0 or 24 for
# the upper register range, injected into the script as `reg_offset_int` / `reg_offset_float`):
#   input_int_register_0       the command (0 = none / clear); ur_rtde writes it in every input recipe
#   input_int_register_1..     integer arguments (async flag of moves and stops, steps, ...)
#   input_double_register_0..  float arguments: speedJ 0-5 qd [rad/s], 6 acceleration [rad/s^2], 7 time [s];
#                              speedStop / stopJ 0 deceleration; setWatchdog 0 min_frequency [Hz];
#                              servoJ 0-5 q, 6 velocity, 7 acceleration, 8 time, 9 lookahead, 10 gain;
#                              moveJ 0-5 q, 6 velocity, 7 acceleration (int 1 = async)
#   output_int_register_0      1 ready for a command, 2 done with the command
#   output_int_register_1      integer results (is_steady, within safety limits, ...)
#   output_int_register_2      async progress: bits 24-30 operation id, 16-23 change count, bit 15 running
#   output_double_register_0.. float results (step time, torques, poses, ...)
# Main loop, once per robot period: real-time commands (speedJ 9, speedL 10, servoJ 11, servoL 24, force mode 6,
# tool contact 25, get step time 26, joint history 27, torques 38, flange pose 58, 66-71) are processed at once and
# answered with 1 (ready); command 0 answers 1; any other command is processed once (it may block, e.g. stopj
# until the arm stands still) and answered with 2 (done) until the command register goes back to 0.
# speedStop = 15, servoStop = 16, triggerProtectiveStop = 31, stopL = 33, stopJ = 34, setWatchdog = 35 (the script
# calls rtde_set_watchdog("input_int_register_0", min_frequency, "stop"): the program stops when no input package
# carrying that register arrives within 1/min_frequency), stopScript = 255 (the loop ends, the program stops).
CMD_NONE = 0
CMD_MOVEJ = 1
CMD_SPEEDJ = 9
CMD_SPEEDL = 10
CMD_SERVOJ = 11
CMD_SPEED_STOP = 15
CMD_SERVO_STOP = 16
CMD_IS_JOINTS_WITHIN_LIMITS = 37
CMD_IS_POSE_WITHIN_LIMITS = 36
CMD_PROTECTIVE_STOP = 31
CMD_STOPL = 33
CMD_STOPJ = 34
CMD_SET_WATCHDOG = 35
CMD_IS_STEADY = 47
CMD_STOP_SCRIPT = 255
REALTIME_COMMANDS = frozenset({24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
COMMAND_NAMES = {0: "none", 1: "moveJ", 2: "moveJ_IK", 3: "moveL", 4: "moveL_FK", 6: "forceMode", 7: "forceModeStop",
                 8: "zeroFtSensor", 9: "speedJ", 10: "speedL", 11: "servoJ", 12: "servoC", 15: "speedStop",
                 16: "servoStop", 17: "setPayload", 18: "teachMode", 19: "endTeachMode", 24: "servoL",
                 25: "toolContact", 26: "getStepTime", 27: "getActualJointPositionsHistory", 28: "getTargetWaypoint",
                 29: "setTcp", 31: "triggerProtectiveStop", 33: "stopL", 34: "stopJ", 35: "setWatchdog",
                 36: "isPoseWithinSafetyLimits", 37: "isJointsWithinSafetyLimits", 38: "getJointTorques",
                 47: "isSteady", 58: "getActualToolFlangePose", 255: "stopScript"}


class ControlProgram:
    """ur_rtde's control script (rtde_control.script), emulated at the robot rate through its registers."""

    def __init__(self, emu: "Emulator", script: str) -> None:
        self.emu = emu
        self.script = script
        m = re.search(r"reg_offset_int\s*=\s*(?:#[^\n]*\n)?\s*(\d+)", script)
        self.int_offset = int(m.group(1)) if m else 0
        m = re.search(r"reg_offset_float\s*=\s*(?:#[^\n]*\n)?\s*(\d+)", script)
        self.double_offset = int(m.group(1)) if m else 0
        self.executing_cmd = False
        self.busy = None  # a callable: True while a blocking command (stopj, a synchronous movej) still runs
        self.mode = "idle"  # "idle", "speed", "servo", "move", "stop"
        self.move_goal: list[float] | None = None
        self.move_speed = 1.05
        self.move_acc = 1.4
        self.servo_target: list[float] | None = None
        self.servo_lookahead = 0.1
        self.watchdog_min_frequency: float | None = None
        self.watchdog_register = f"input_int_register_{self.int_offset}"
        self.last_watchdog_input = emu.timestamp
        self.last_cmd = 0
        self.keep_running = True
        self.async_op_id = 0
        self.async_wr_count = 0
        self.before_drop = False  # started before the last drop-link (its motion then is the old link's)
        self.set_out_int(0, 1)  # signal_ready()
        self._async_finished()

    # registers
    def in_int(self, i: int) -> int:
        return int(self.emu.inputs.get(f"input_int_register_{i + self.int_offset}", 0))

    def in_double(self, i: int) -> float:
        return float(self.emu.inputs.get(f"input_double_register_{i + self.double_offset}", 0.0))

    def in_q(self, i: int) -> list[float]:
        return [self.in_double(i + k) for k in range(6)]

    def set_out_int(self, i: int, v: int) -> None:
        self.emu.outputs_regs[f"output_int_register_{i + self.int_offset}"] = int(v)

    def set_out_double(self, i: int, v: float) -> None:
        self.emu.outputs_regs[f"output_double_register_{i + self.double_offset}"] = float(v)

    def _async_write(self, value: int) -> None:
        self.async_wr_count = (self.async_wr_count + 1) % 128
        if value == 0:
            self.async_op_id = (self.async_op_id + 1) % 128
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.set_out_int(2, reg)

    def _async_finished(self) -> None:
        self._async_write(-1)

    def on_input(self, recipe_id: int, names: list[str]) -> None:
        if self.watchdog_register in names:
            # the robot time of the arrival by the wall clock: after a stall of the emulator itself (a starved CPU)
            # the periods it steps to catch up must not count as periods without input
            self.last_watchdog_input = self.emu.wall_timestamp()

    def describe(self) -> dict:
        return {"mode": self.mode, "executing_cmd": self.executing_cmd, "busy": self.busy is not None,
                "last_cmd": self.last_cmd, "watchdog_min_frequency": self.watchdog_min_frequency,
                "int_offset": self.int_offset, "double_offset": self.double_offset}

    # the main loop, once per period (sync())
    def step(self, dt: float) -> None:
        emu = self.emu
        if self.watchdog_min_frequency:
            if emu.timestamp - self.last_watchdog_input > 1.0 / self.watchdog_min_frequency:
                emu.counters["watchdog_trips"] += 1
                emu.command_log.append({"t": emu.timestamp, "event": "watchdog: no input for "
                                        f"{emu.timestamp - self.last_watchdog_input:.3f} s, program stopped"})
                emu.stop_program("robot watchdog")
                return
        self._motion(dt)
        if self.busy is not None:
            if self.busy():
                return
            self.busy = None
            if self.last_cmd != CMD_STOP_SCRIPT:
                self.set_out_int(0, 2)  # signal_done_with_cmd()
        cmd = self.in_int(0)
        if cmd in REALTIME_COMMANDS:
            self._log_cmd(cmd)
            self.process(cmd)
            self.set_out_int(0, 1)
        elif cmd == CMD_NONE:
            self.executing_cmd = False
            self.set_out_int(0, 1)
        elif not self.executing_cmd:
            self._log_cmd(cmd)
            self.executing_cmd = True
            self.keep_running = self.process(cmd)
            if self.busy is None and cmd != CMD_STOP_SCRIPT:
                self.set_out_int(0, 2)
        if not self.keep_running:
            emu.command_log.append({"t": emu.timestamp, "event": "control script terminated"})
            emu.stop_program()

    def _log_cmd(self, cmd: int) -> None:
        emu = self.emu
        emu.counters["commands"] += 1
        entry = {"t": emu.timestamp, "cmd": cmd, "name": COMMAND_NAMES.get(cmd, f"cmd{cmd}")}
        if cmd == CMD_SPEEDJ:
            entry["qd"] = self.in_q(0)
            entry["acceleration"] = self.in_double(6)
        elif cmd in (CMD_SPEED_STOP, CMD_STOPJ, CMD_SET_WATCHDOG):
            entry["arg"] = self.in_double(0)
        # real-time commands repeat every period: log only changes of command or of its values
        last = emu.command_log[-1] if emu.command_log else None
        if cmd in REALTIME_COMMANDS and last is not None and {k: v for k, v in last.items() if k != "t"} == \
                {k: v for k, v in entry.items() if k != "t"}:
            return
        emu.command_log.append(entry)
        self.last_cmd = cmd

    def process(self, cmd: int) -> bool:
        """Execute one command; return False when the script must end (stopScript)."""
        emu, arm = self.emu, self.emu.arm
        self.last_cmd = cmd
        if cmd == CMD_SPEEDJ:
            self.mode = "speed"
            qd = self.in_q(0)
            arm.command_speed(qd, self.in_double(6))
            if any(v != 0.0 for v in qd):
                if not self.before_drop:  # a program left running by a drop repeats its last command
                    emu.note_motion("t_first_motion")
            else:
                emu.note_rest("speedJ(0)")
        elif cmd == CMD_SPEEDL:
            self.mode = "speed"  # no Cartesian kinematics in the emulator: speedL is accepted but holds still
            arm.command_speed([0.0] * 6, max(self.in_double(6), 1.0))
        elif cmd == CMD_SERVOJ:
            self.mode = "servo"
            self.servo_target = self.in_q(0)
            self.servo_lookahead = max(0.03, self.in_double(9))
        elif cmd in (CMD_SPEED_STOP, CMD_SERVO_STOP, CMD_STOPJ, CMD_STOPL):
            dec = self.in_double(0)
            self.mode = "stop"
            self.servo_target = None
            self.move_goal = None
            arm.stop(dec if dec > 0 else 10.0)
            emu.note_rest(COMMAND_NAMES.get(cmd, f"cmd{cmd}"))
            asynchronous = cmd in (CMD_STOPJ, CMD_STOPL) and self.in_int(1) == 1
            if not asynchronous:
                self.busy = lambda: max(abs(v) for v in arm.qd) > 1e-6
        elif cmd == CMD_MOVEJ:
            self.mode = "move"
            self.move_goal = self.in_q(0)
            self.move_speed = max(1e-3, self.in_double(6))
            self.move_acc = max(1e-3, self.in_double(7))
            if self.in_int(1) == 1:
                self._async_write(0)
            else:
                self.busy = lambda: self.move_goal is not None
        elif cmd == CMD_SET_WATCHDOG:
            f = self.in_double(0)
            self.watchdog_min_frequency = f if f > 0 else None
            self.last_watchdog_input = emu.timestamp
        elif cmd == CMD_PROTECTIVE_STOP:
            emu.set_safety_mode(SAFETY_MODE_PROTECTIVE_STOP)
        elif cmd == CMD_IS_STEADY:
            self.set_out_int(1, 1 if max(abs(v) for v in arm.qd) < 1e-3 else 0)
        elif cmd in (CMD_IS_JOINTS_WITHIN_LIMITS, CMD_IS_POSE_WITHIN_LIMITS):
            self.set_out_int(1, 1)
        elif cmd == 26:  # get_steptime
            self.set_out_double(0, emu.dt)
        elif cmd == 27:  # joint position history: the present position
            for k, v in enumerate(arm.q):
                self.set_out_double(k, v)
        elif cmd == CMD_STOP_SCRIPT:
            return False
        # anything else: accepted and answered, without effect on the emulated arm
        return True

    def _motion(self, dt: float) -> None:
        arm = self.emu.arm
        if self.mode == "servo" and self.servo_target is not None:
            qd = [(t - q) / self.servo_lookahead for t, q in zip(self.servo_target, arm.q)]
            arm.command_speed(qd, 40.0)
        elif self.mode == "move" and self.move_goal is not None:
            err = [g - q for g, q in zip(self.move_goal, arm.q)]
            e_max = max(abs(e) for e in err)
            if e_max < 1e-5 and max(abs(v) for v in arm.qd) < 1e-3:
                arm.q = list(self.move_goal)
                arm.halt()
                self.move_goal = None
                self.mode = "idle"
                self._async_finished()
                return
            v = min(self.move_speed, math.sqrt(2.0 * self.move_acc * e_max), e_max / dt)
            arm.command_speed([e / e_max * v if e_max > 0 else 0.0 for e in err], self.move_acc)


# ----------------------------------------------------------------------------------------------- the script port
class ScriptServer:
    """The script port of :class:`~fasm.ur_emulator.emulator.Emulator` (a mixin: it works on the emulator's state)."""

    def _script_process(self, c: Conn) -> None:
        text = c.rbuf.decode("utf-8", "replace")
        # A program is complete when a top-level `def name():` (or `sec`) is closed by a top-level `end`.
        lines = text.split("\n")
        complete_upto = None
        depth_start = None
        for i, line in enumerate(lines[:-1]):  # the last element has no newline yet
            if depth_start is None:
                if re.match(r"^(def|sec)\s+\w+\s*\(\s*\)\s*:", line):
                    depth_start = i
                elif line.strip():
                    # a single-line script command (e.g. stopj(2)): consume it
                    self._log(f"script: one-line command {line.strip()!r}")
                    complete_upto = i
            elif re.match(r"^end\s*$", line):
                program = "\n".join(lines[depth_start:i + 1]) + "\n"
                self._start_script(program)
                depth_start = None
                complete_upto = i
        if complete_upto is not None:
            consumed = "\n".join(lines[:complete_upto + 1]) + "\n"
            del c.rbuf[:len(consumed.encode("utf-8", "replace"))]

    def _start_script(self, program: str) -> None:
        self.counters["scripts_received"] += 1
        m = re.match(r"^(def|sec)\s+(\w+)", program)
        name = m.group(2) if m else "<unnamed>"
        if self.dump_dir:
            (self.dump_dir / f"script_{self.counters['scripts_received']}_{name}.script").write_text(program)
        self._log(f"script {name!r} received ({len(program)} chars)")
        self.stop_program()
        if self.robot_mode != ROBOT_MODE_RUNNING or self.safety_mode not in (1, 2):
            self._log("script refused: the robot is not running or not in normal safety mode")
            return
        self.loaded_program = name
        if name == "rtde_control":
            self.program = ControlProgram(self, program)
            self.note_motion("t_script")
        else:
            self.program = None
            self.other_program_until = time.monotonic() + OTHER_PROGRAM_RUN_S
        self.runtime_state = RUNTIME_PLAYING

    def stop_program(self, why: str = "program stopped") -> None:
        if self.program is not None or self.runtime_state == RUNTIME_PLAYING:
            self.note_rest(why)
        self.program = None
        self.other_program_until = None
        self.runtime_state = RUNTIME_STOPPED
        self.arm.stop(STOP_DECELERATION)
        self.outputs_regs["output_int_register_0"] = 0
