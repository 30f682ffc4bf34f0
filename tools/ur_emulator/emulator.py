"""A wire-level emulator of a UR e-Series controller, enough for the unmodified ur_rtde 1.6.5 interfaces.

Run it as its own process (the ur_rtde constructors hold the GIL, so never in the process that uses ur_rtde)::

    python -m fasm.ur_emulator.emulator --ip 127.0.0.2 [--frequency 500] [--control-port 29990]

It listens on the fixed UR ports of ``--ip`` (only loopback addresses, 127.0.0.0/8, are accepted), so several
emulators run at once on 127.0.0.2, 127.0.0.3, ...:

- **30004 RTDE** (protocol versions 1 and 2): controller version, output recipes of any known variable names
  (``NOT_FOUND`` for unknown ones), input recipes numbered 1, 2, 3, ... per connection in request order, start and
  pause, output data packages at the robot rate (or the recipe's lower frequency), input data packages parsed into
  the controller's input registers (global, last value kept, as on the robot).
- **29999 dashboard**: one text line per command (PolyscopeVersion, get serial number, is in remote control, stop,
  play, pause, power on/off, brake release, unlock protective stop, close safety popup, safetystatus, safetymode,
  robotmode, programState, running, get robot model, quit, ...).
- **30003 script**: accepts URScript text. A complete ur_rtde control script (``def rtde_control(): ... end``) starts
  the emulated control program: runtime_state PLAYING, and the script's register protocol is run at the robot rate
  (see :class:`ControlProgram`). Any other complete program plays for ``OTHER_PROGRAM_RUN_S`` and stops.
- **control port** (default 29990 on the same address): the fault-injection channel, one text command per line,
  one reply line per command, ``ok ...`` or ``error ...``. The same commands are read from stdin when ``--stdin``
  is given. Commands:

  ==========================  ==================================================================================
  ``status``                  one line of JSON: q, qd, timestamp, modes, faults, counters, command history
                              (``counters.commands`` counts command cycles of the control program, a held
                              speedJ every period; ``speedj_received`` / ``speedj_motion_received`` count the
                              speedJ input packages that arrived, all of them / those with a non-zero velocity;
                              ``scripts_received`` the programs received on 30003, ``script_connections`` the
                              connections to it; ``input_recipes`` / ``inputs_received`` the RTDE input recipes
                              set up and the input packages received: all zero for a client that only reads)
  ``freeze``                  stop sending and stop reading on every client socket (sockets stay open; new TCP
                              connections complete in the kernel backlog but get no answer); the arm model keeps
                              running, so the control program's own watchdog still fires
  ``drop``                    close every client connection and stop listening (connects are refused) until resume
  ``disconnect``              close every client connection once, keep listening
  ``drop-link [DURATION_S]``  a link drop (default 0.3 s): every client connection closed and connects refused
                              for DURATION_S, then accepted again by themselves. The control program keeps
                              running on its last inputs (as the robot's does), so the arm keeps its motion
                              until its own watchdog fires. Each drop is measured (``link_drops`` in the status,
                              robot time): ``drop_to_rest_s`` from the drop to the arm's command to rest (the
                              first speedJ(0), speedStop/stopJ, or the program's end: its watchdog, a fault);
                              ``t_reconnect`` (first RTDE connection after), ``t_script`` (first control script
                              after), ``t_first_motion`` (first non-zero speedJ a program started after the drop
                              executed) and
                              ``t_first_motion_input`` (first non-zero speedJ input package after)
  ``protective_stop``         safety mode 3 (protective stop): the arm brakes, the running program ends
  ``safety_mode N``           set safety mode N (1..11); anything but 1 (normal) and 2 (reduced) acts as above
  ``robot_mode N``            set robot mode N (7 running); anything but 7 brakes the arm and ends the program
  ``slow HZ``                 send output data packages at most HZ times per second (0 = back to the robot rate)
  ``skip N``                  send nothing for the next N robot periods (the timestamp then jumps by N periods)
  ``speed_scaling X``         the speed slider / scaling, 0..1, applied to the arm's motion
  ``set_q q0 .. q5``          teleport the arm (stopped) to these joint angles [rad]
  ``stop_program``            stop the running program (as the dashboard's stop)
  ``resume``                  undo freeze, drop, drop-link, slow and skip
  ``clear``                   resume, and safety mode normal, robot mode running (a program ended by a fault
                              stays ended: ur_rtde re-uploads it with reuploadScript())
  ``quit``                    shut the emulator down
  ==========================  ==================================================================================

When every port listens, the emulator prints one line ``READY <ip> <control-port>`` on stdout (then flushes).
Everything runs in one thread: a select loop that also steps the arm at the robot rate; when it falls behind (a
starved CPU) it steps the missed periods and sends only the latest package, as a loaded controller does.
:class:`EmulatorProcess` and :func:`send_control` start and drive it from tests.

Emulated: the joints (qd follows the speedJ target under the commanded acceleration, joint limits +-2 pi, speed
scaling), speedJ, speedStop, stopJ/stopL, servoJ (approximately), moveJ (synchronous and asynchronous),
setWatchdog (the robot-side RTDE input watchdog) and kickWatchdog, stopScript, triggerProtectiveStop, isSteady;
other script commands are acknowledged and do nothing. Not emulated: Cartesian kinematics (TCP pose and speed read
zero, speedL holds the arm still), forces, I/O, IN_USE conflicts between clients' input recipes, the primary and
secondary interfaces' state streams, PolyScope programs (``load`` only records a name).
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import math
import os
import re
import select
import socket
import struct
import subprocess
import sys
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from fasm.ur_gateway.protocol import (
    ROBOT_MODE_IDLE, ROBOT_MODE_NAMES, ROBOT_MODE_POWER_OFF, ROBOT_MODE_RUNNING, RUNTIME_PAUSED, RUNTIME_PLAYING,
    RUNTIME_STATE_NAMES, RUNTIME_STOPPED, SAFETY_MODE_NAMES, SAFETY_MODE_NORMAL, SAFETY_MODE_PROTECTIVE_STOP,
    SAFETY_MODE_REDUCED,
)

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003
DEFAULT_CONTROL_PORT = 29990

CONTROLLER_VERSION = (5, 11, 1, 108318)
POLYSCOPE_VERSION = "URSoftware 5.11.1.108318 (Dec 01 2021)"
SERIAL_NUMBER = "20185500000"
ROBOT_MODEL = "UR5"
CONTROLLER_START_S = 1234.5  # getTimestamp() is seconds since controller start; do not start at zero
OTHER_PROGRAM_RUN_S = 0.2
MAX_WRITE_BACKLOG = 256 * 1024  # a client that lets this much pile up gets no new data packages (skipped)

# RTDE package types
RTDE_REQUEST_PROTOCOL_VERSION = ord("V")
RTDE_GET_URCONTROL_VERSION = ord("v")
RTDE_TEXT_MESSAGE = ord("M")
RTDE_DATA_PACKAGE = ord("U")
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
RTDE_CONTROL_PACKAGE_START = ord("S")
RTDE_CONTROL_PACKAGE_PAUSE = ord("P")


# safety_status_bits
SAFETY_BIT_FOR_MODE = {1: 0, 2: 1, 3: 2, 4: 3, 5: 4, 6: 5, 7: 6, 8: 8, 9: 9}

UR5_JOINT_LIMIT_RAD = 2.0 * math.pi
UR5_MAX_JOINT_SPEED = (math.pi, math.pi, math.pi, math.pi, math.pi, math.pi)  # rad/s
STOP_DECELERATION = 20.0  # rad/s^2, a protective (category 2) stop
DEFAULT_Q = (0.0, -1.5707963267948966, 1.5707963267948966, -1.5707963267948966, -1.5707963267948966, 0.0)

# ----------------------------------------------------------------------------------------------- the variables
_TYPE_FORMAT = {"BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
                "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I"}
_TYPE_COUNT = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}


def _output_variables() -> dict[str, str]:
    v = {
        "timestamp": "DOUBLE", "target_q": "VECTOR6D", "target_qd": "VECTOR6D", "target_qdd": "VECTOR6D",
        "target_current": "VECTOR6D", "target_moment": "VECTOR6D", "actual_q": "VECTOR6D", "actual_qd": "VECTOR6D",
        "actual_current": "VECTOR6D", "actual_current_window": "VECTOR6D", "joint_control_output": "VECTOR6D",
        "actual_TCP_pose": "VECTOR6D", "actual_TCP_speed": "VECTOR6D", "actual_TCP_force": "VECTOR6D",
        "target_TCP_pose": "VECTOR6D", "target_TCP_speed": "VECTOR6D", "actual_digital_input_bits": "UINT64",
        "joint_temperatures": "VECTOR6D", "actual_execution_time": "DOUBLE", "robot_mode": "INT32",
        "joint_mode": "VECTOR6INT32", "safety_mode": "INT32", "safety_status": "INT32",
        "actual_tool_accelerometer": "VECTOR3D", "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE",
        "actual_momentum": "DOUBLE", "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE",
        "actual_robot_current": "DOUBLE", "actual_joint_voltage": "VECTOR6D", "actual_digital_output_bits": "UINT64",
        "runtime_state": "UINT32", "elbow_position": "VECTOR3D", "elbow_velocity": "VECTOR3D",
        "robot_status_bits": "UINT32", "safety_status_bits": "UINT32", "analog_io_types": "UINT32",
        "standard_analog_input0": "DOUBLE", "standard_analog_input1": "DOUBLE", "standard_analog_output0": "DOUBLE",
        "standard_analog_output1": "DOUBLE", "io_current": "DOUBLE", "euromap67_input_bits": "UINT32",
        "euromap67_output_bits": "UINT32", "euromap67_24V_voltage": "DOUBLE", "euromap67_24V_current": "DOUBLE",
        "tool_mode": "UINT32", "tool_analog_input_types": "UINT32", "tool_analog_input0": "DOUBLE",
        "tool_analog_input1": "DOUBLE", "tool_output_voltage": "INT32", "tool_output_current": "DOUBLE",
        "tool_temperature": "DOUBLE", "tcp_force_scalar": "DOUBLE", "output_bit_registers0_to_31": "UINT32",
        "output_bit_registers32_to_63": "UINT32", "input_bit_registers0_to_31": "UINT32",
        "input_bit_registers32_to_63": "UINT32", "tool_output_mode": "UINT8", "tool_digital_output0_mode": "UINT8",
        "tool_digital_output1_mode": "UINT8", "payload": "DOUBLE", "payload_cog": "VECTOR3D",
        "payload_inertia": "VECTOR6D", "script_control_line": "UINT32", "ft_raw_wrench": "VECTOR6D",
        "joint_position_deviation_ratio": "DOUBLE", "collision_detection_ratio": "DOUBLE",
        "time_scale_source": "UINT64", "actual_current_as_torque": "VECTOR6D",
        "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
        "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
        "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8", "speed_slider_mask": "UINT32",
        "speed_slider_fraction": "DOUBLE",
    }
    for i in range(48):
        v[f"output_int_register_{i}"] = "INT32"
        v[f"output_double_register_{i}"] = "DOUBLE"
        v[f"input_int_register_{i}"] = "INT32"
        v[f"input_double_register_{i}"] = "DOUBLE"
    for i in range(64, 128):
        v[f"output_bit_register_{i}"] = "BOOL"
        v[f"input_bit_register_{i}"] = "BOOL"
    return v


def _input_variables() -> dict[str, str]:
    v = {
        "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE", "standard_digital_output_mask": "UINT8",
        "standard_digital_output": "UINT8", "configurable_digital_output_mask": "UINT8",
        "configurable_digital_output": "UINT8", "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
        "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
        "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
        "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
        "external_force_torque": "VECTOR6D", "payload_mass": "DOUBLE", "payload_cog": "VECTOR3D",
        "script_command_register": "INT32",
    }
    for i in range(48):
        v[f"input_int_register_{i}"] = "INT32"
        v[f"input_double_register_{i}"] = "DOUBLE"
    for i in range(64, 128):
        v[f"input_bit_register_{i}"] = "BOOL"
    return v


OUTPUT_VARIABLES = _output_variables()
INPUT_VARIABLES = _input_variables()


def _zero(type_name: str):
    n = _TYPE_COUNT.get(type_name)
    if n is not None:
        return [0.0 if type_name.endswith("D") else 0] * n
    if type_name == "DOUBLE":
        return 0.0
    if type_name == "BOOL":
        return False
    return 0


@dataclass
class Recipe:
    recipe_id: int
    names: list[str]
    types: list[str]
    struct: struct.Struct | None  # None when the recipe is invalid (a NOT_FOUND or IN_USE name)
    divisor: int = 1  # send every `divisor` ticks (output recipes)
    last_slot: int = -1  # tick // divisor of the last package sent


def _recipe_struct(types: list[str]) -> struct.Struct:
    return struct.Struct(">" + "".join(_TYPE_FORMAT[t] for t in types))


def _flatten(values: list, types: list[str]) -> list:
    flat: list = []
    for value, t in zip(values, types):
        if t in _TYPE_COUNT:
            flat.extend(value)
        else:
            flat.append(value)
    return flat


def _unflatten(flat: tuple, types: list[str]) -> list:
    out, i = [], 0
    for t in types:
        n = _TYPE_COUNT.get(t)
        if n is None:
            out.append(flat[i])
            i += 1
        else:
            out.append(list(flat[i:i + n]))
            i += n
    return out


# -------------------------------------------------------------------------------------------- the arm model
class Arm:
    """Six joints under joint-velocity control: qd follows a target with a bounded acceleration."""

    def __init__(self, q0=DEFAULT_Q) -> None:
        self.q = [float(x) for x in q0]
        self.qd = [0.0] * 6
        self.qdd = [0.0] * 6
        self.qd_target = [0.0] * 6
        self.acceleration = 1.4  # rad/s^2
        self.speed_scaling = 1.0

    def command_speed(self, qd_target, acceleration: float) -> None:
        lim = UR5_MAX_JOINT_SPEED
        self.qd_target = [max(-lim[i], min(lim[i], float(v))) if math.isfinite(v) else 0.0
                          for i, v in enumerate(qd_target)]
        self.acceleration = max(1e-3, float(acceleration)) if math.isfinite(acceleration) else 1.4

    def stop(self, deceleration: float) -> None:
        self.qd_target = [0.0] * 6
        self.acceleration = max(1e-3, float(deceleration))

    def halt(self) -> None:
        self.qd_target = [0.0] * 6
        self.qd = [0.0] * 6
        self.qdd = [0.0] * 6

    def step(self, dt: float, may_move: bool) -> None:
        if not may_move:
            self.qd_target = [0.0] * 6
            self.acceleration = max(self.acceleration, STOP_DECELERATION)
        s = self.speed_scaling
        dv_max = self.acceleration * dt * max(s, 1e-3) ** 2
        for i in range(6):
            target = self.qd_target[i] * s
            dv = max(-dv_max, min(dv_max, target - self.qd[i]))
            qd_new = self.qd[i] + dv
            q_new = self.q[i] + 0.5 * (self.qd[i] + qd_new) * dt
            if abs(q_new) > UR5_JOINT_LIMIT_RAD:  # a joint limit: stop that joint there
                q_new = math.copysign(UR5_JOINT_LIMIT_RAD, q_new)
                qd_new = 0.0
            self.qdd[i] = (qd_new - self.qd[i]) / dt
            self.qd[i] = qd_new
            self.q[i] = q_new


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


# ----------------------------------------------------------------------------------------------- connections
@dataclass
class Conn:
    sock: socket.socket
    kind: str  # "rtde", "dashboard", "script", "control"
    peer: str
    rbuf: bytearray = field(default_factory=bytearray)
    wbuf: bytearray = field(default_factory=bytearray)
    closed: bool = False
    # RTDE
    protocol_version: int = 1
    outputs: list[Recipe] = field(default_factory=list)
    inputs: dict[int, Recipe] = field(default_factory=dict)
    next_input_id: int = 1
    started: bool = False
    # script server
    script_text: str = ""


class Emulator:
    def __init__(self, ip: str, frequency: float = 500.0, control_port: int = DEFAULT_CONTROL_PORT,
                 q0=DEFAULT_Q, dump_dir: Path | None = None, use_stdin: bool = False, verbose: bool = False) -> None:
        addr = ipaddress.ip_address(ip)
        if not (addr.version == 4 and addr in ipaddress.ip_network("127.0.0.0/8")):
            raise ValueError(f"--ip {ip!r}: expected a loopback address in 127.0.0.0/8 (the emulator never serves "
                             "other networks)")
        if not (1.0 <= frequency <= 2000.0):
            raise ValueError(f"--frequency {frequency}: expected 1..2000 Hz (an e-Series runs at 500 Hz)")
        self.ip = ip
        self.frequency = float(frequency)
        self.dt = 1.0 / self.frequency
        self.control_port = control_port
        self.dump_dir = dump_dir
        self.use_stdin = use_stdin
        self.verbose = verbose
        self.arm = Arm(q0)
        self.tick = 0
        self.robot_mode = ROBOT_MODE_RUNNING
        self.safety_mode = SAFETY_MODE_NORMAL
        self.runtime_state = RUNTIME_STOPPED
        self.program: ControlProgram | None = None
        self.other_program_until: float | None = None
        self.loaded_program = "<unnamed>"
        self.inputs: dict[str, object] = {name: _zero(t) for name, t in INPUT_VARIABLES.items()}
        self.outputs_regs: dict[str, object] = {}
        for i in range(48):
            self.outputs_regs[f"output_int_register_{i}"] = 0
            self.outputs_regs[f"output_double_register_{i}"] = 0.0
        for i in range(64, 128):
            self.outputs_regs[f"output_bit_register_{i}"] = False
        # faults
        self.frozen = False
        self.dropped = False
        self.drop_until: float | None = None  # drop-link: the robot time its listeners open again
        self.link_drops: deque = deque(maxlen=200)  # drop-link measurements, the last one open
        self.slow_divisor = 1
        self._slow_slot = -1
        self.skip_until_tick = -1
        # bookkeeping
        self.counters = {"rtde_connections": 0, "dashboard_connections": 0, "script_connections": 0,
                         "scripts_received": 0, "input_recipes": 0, "packages_sent": 0, "packages_skipped": 0, "inputs_received": 0,
                         "commands": 0, "watchdog_trips": 0, "speedj_received": 0, "speedj_motion_received": 0,
                         "link_drops": 0}
        self.inputs_by_recipe: dict[int, int] = {}
        self.last_input_time: float | None = None
        self.command_log: deque = deque(maxlen=200)
        self.dashboard_log: deque = deque(maxlen=200)
        self.conns: list[Conn] = []
        self.listeners: dict[str, socket.socket] = {}
        self.control_listener: socket.socket | None = None
        self.running = True
        self.next_tick: float | None = None  # wall (monotonic) time of the next period, while serving

    # ------------------------------------------------------------------------------------------ sockets
    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.ip, port))
        s.listen(16)
        s.setblocking(False)
        return s

    def open_listeners(self) -> None:
        for kind, port in (("rtde", RTDE_PORT), ("dashboard", DASHBOARD_PORT), ("script", SCRIPT_PORT)):
            if kind not in self.listeners:
                self.listeners[kind] = self._listen(port)

    def close_listeners(self) -> None:
        for s in self.listeners.values():
            s.close()
        self.listeners.clear()

    def close_clients(self) -> None:
        for c in list(self.conns):
            if c.kind != "control":
                self._close(c)

    def _close(self, c: Conn) -> None:
        if not c.closed:
            c.closed = True
            try:
                c.sock.close()
            except OSError:
                pass
        if c in self.conns:
            self.conns.remove(c)

    def _accept(self, kind: str, listener: socket.socket) -> None:
        try:
            sock, peer = listener.accept()
        except (BlockingIOError, OSError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        c = Conn(sock=sock, kind=kind, peer=f"{peer[0]}:{peer[1]}")
        self.conns.append(c)
        if kind != "control":
            self.counters[f"{kind}_connections"] += 1
            if kind == "rtde":
                self.note_motion("t_reconnect")
        self._log(f"{kind} connection from {c.peer}")
        if kind == "dashboard":
            self._send(c, b"Connected: Universal Robots Dashboard Server\n")

    def _send(self, c: Conn, data: bytes) -> None:
        if c.closed:
            return
        c.wbuf += data
        self._flush(c)

    def _flush(self, c: Conn) -> None:
        if not c.wbuf or c.closed:
            return
        try:
            n = c.sock.send(c.wbuf)
            del c.wbuf[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._close(c)

    def _read(self, c: Conn) -> None:
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._log(f"{c.kind} connection {c.peer} closed by peer")
            self._close(c)
            return
        c.rbuf += data
        if c.kind == "rtde":
            self._rtde_process(c)
        elif c.kind == "dashboard":
            self._dashboard_process(c)
        elif c.kind == "script":
            self._script_process(c)
        elif c.kind == "control":
            self._control_process(c)

    def _log(self, msg: str) -> None:
        if self.verbose:
            print(f"[emulator {self.ip} t={self.timestamp:.3f}] {msg}", file=sys.stderr, flush=True)

    # ------------------------------------------------------------------------------------------- RTDE
    def _rtde_reply(self, c: Conn, ptype: int, payload: bytes) -> None:
        self._send(c, struct.pack(">HB", len(payload) + 3, ptype) + payload)

    def _rtde_process(self, c: Conn) -> None:
        while len(c.rbuf) >= 3 and not c.closed:
            size, ptype = struct.unpack_from(">HB", c.rbuf)
            if size < 3:
                self._log(f"rtde: bad package size {size}; closing")
                self._close(c)
                return
            if len(c.rbuf) < size:
                return
            payload = bytes(c.rbuf[3:size])
            del c.rbuf[:size]
            self._rtde_handle(c, ptype, payload)

    def _rtde_handle(self, c: Conn, ptype: int, payload: bytes) -> None:
        if ptype == RTDE_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            ok = version in (1, 2)
            if ok:
                c.protocol_version = version
            self._rtde_reply(c, ptype, struct.pack(">B", 1 if ok else 0))
        elif ptype == RTDE_GET_URCONTROL_VERSION:
            self._rtde_reply(c, ptype, struct.pack(">IIII", *CONTROLLER_VERSION))
        elif ptype == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            if c.protocol_version >= 2:
                (freq,) = struct.unpack(">d", payload[:8])
                text = payload[8:].decode("ascii", "replace")
            else:
                freq, text = self.frequency, payload.decode("ascii", "replace")
            names = [n.strip() for n in text.split(",") if n.strip()]
            types = [OUTPUT_VARIABLES.get(n, "NOT_FOUND") for n in names]
            valid = bool(names) and "NOT_FOUND" not in types
            rid = len(c.outputs) + 1 if valid else 0
            if valid:
                divisor = 1 if freq <= 0 or freq >= self.frequency else max(1, round(self.frequency / freq))
                c.outputs.append(Recipe(rid, names, types, _recipe_struct(types), divisor))
            self._log(f"rtde setup outputs at {freq} Hz: {names} -> id {rid}")
            if self.dump_dir:
                with open(self.dump_dir / "rtde_setup.txt", "a") as f:
                    f.write(f"O freq={freq} id={rid} {','.join(names)}\n")
            body = ",".join(types).encode()
            self._rtde_reply(c, ptype, (struct.pack(">B", rid) if c.protocol_version >= 2 else b"") + body)
        elif ptype == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
            text = payload.decode("ascii", "replace")
            names = [n.strip() for n in text.split(",") if n.strip()]
            types = [INPUT_VARIABLES.get(n, "NOT_FOUND") for n in names]
            valid = bool(names) and "NOT_FOUND" not in types
            rid = c.next_input_id if valid else 0
            if valid:
                c.next_input_id += 1
                c.inputs[rid] = Recipe(rid, names, types, _recipe_struct(types))
                self.counters["input_recipes"] += 1
            self._log(f"rtde setup inputs: {names} -> id {rid}")
            if self.dump_dir:
                with open(self.dump_dir / "rtde_setup.txt", "a") as f:
                    f.write(f"I id={rid} {','.join(names)}\n")
            self._rtde_reply(c, ptype, struct.pack(">B", rid) + ",".join(types).encode())
        elif ptype == RTDE_CONTROL_PACKAGE_START:
            ok = bool(c.outputs)
            c.started = ok
            self._rtde_reply(c, ptype, struct.pack(">B", 1 if ok else 0))
            if ok:  # the first package at once, as the controller does
                self._rtde_send_outputs(c, force=True)
        elif ptype == RTDE_CONTROL_PACKAGE_PAUSE:
            c.started = False
            self._rtde_reply(c, ptype, struct.pack(">B", 1))
        elif ptype == RTDE_DATA_PACKAGE:
            if not payload:
                return
            rid = payload[0]
            recipe = c.inputs.get(rid)
            if recipe is None or recipe.struct is None or len(payload) - 1 != recipe.struct.size:
                self._log(f"rtde: data package for unknown recipe {rid} or of wrong size {len(payload) - 1}")
                return
            values = _unflatten(recipe.struct.unpack(payload[1:]), recipe.types)
            for name, value in zip(recipe.names, values):
                self.inputs[name] = value
            self.counters["inputs_received"] += 1
            self.inputs_by_recipe[rid] = self.inputs_by_recipe.get(rid, 0) + 1
            self._count_speedj(recipe.names)
            self.last_input_time = time.monotonic()
            if self.program is not None:
                self.program.on_input(rid, recipe.names)
        elif ptype == RTDE_TEXT_MESSAGE:
            pass
        else:
            self._log(f"rtde: unknown package type {ptype!r}")

    def _count_speedj(self, names: list[str]) -> None:
        """Count the speedJ commands that reached the robot (an input package carrying command 9), and those of
        them asking for motion (a non-zero velocity), whether or not a control program runs to execute them."""
        off_i = self.program.int_offset if self.program is not None else 0
        off_d = self.program.double_offset if self.program is not None else 0
        cmd_reg = f"input_int_register_{off_i}"
        if cmd_reg not in names or self.inputs.get(cmd_reg) != CMD_SPEEDJ:
            return
        self.counters["speedj_received"] += 1
        if any(float(self.inputs.get(f"input_double_register_{off_d + k}", 0.0)) != 0.0 for k in range(6)):
            self.counters["speedj_motion_received"] += 1
            self.note_motion("t_first_motion_input")

    def value(self, name: str):
        a = self.arm
        if name == "timestamp":
            return self.timestamp
        if name in ("actual_q", "target_q"):
            return list(a.q)
        if name in ("actual_qd", "target_qd"):
            return list(a.qd)
        if name == "target_qdd":
            return list(a.qdd)
        if name == "robot_mode":
            return self.robot_mode
        if name == "safety_mode":
            return self.safety_mode
        if name == "safety_status":
            return self.safety_mode
        if name == "runtime_state":
            return self.runtime_state
        if name == "speed_scaling" or name == "target_speed_fraction":
            return a.speed_scaling
        if name == "robot_status_bits":
            bits = 0
            if self.robot_mode >= 4:
                bits |= 1
            if self.runtime_state == RUNTIME_PLAYING:
                bits |= 2
            return bits
        if name == "safety_status_bits":
            bit = SAFETY_BIT_FOR_MODE.get(self.safety_mode)
            bits = (1 << bit) if bit is not None else 0
            if self.safety_mode in (6, 7):
                bits |= 1 << 7
            if self.safety_mode not in (1, 2):
                bits |= 1 << 10
            return bits
        if name == "joint_mode":
            return [253 if self.robot_mode == ROBOT_MODE_RUNNING else 236] * 6
        if name == "joint_temperatures":
            return [30.0] * 6
        if name == "actual_main_voltage":
            return 48.0
        if name == "actual_robot_voltage":
            return 48.0 if self.robot_mode >= 4 else 0.0
        if name == "actual_joint_voltage":
            return [48.0] * 6 if self.robot_mode >= 4 else [0.0] * 6
        if name == "actual_execution_time":
            return 0.3
        if name == "actual_tool_accelerometer":
            return [0.0, 0.0, -9.81]
        if name in self.outputs_regs:
            return self.outputs_regs[name]
        if name in self.inputs:
            if name == "input_bit_registers0_to_31":
                return int(self.inputs[name])
            return self.inputs[name]
        return _zero(OUTPUT_VARIABLES[name])

    @property
    def timestamp(self) -> float:
        return CONTROLLER_START_S + self.tick * self.dt

    def wall_timestamp(self) -> float:
        """The controller time now by the wall clock: `timestamp` plus the periods due but not stepped yet (at most
        the 50 the loop catches up), for inputs read before a catch-up."""
        due = int((time.monotonic() - self.next_tick) / self.dt) + 1 if self.next_tick is not None else 0
        return self.timestamp + min(max(due, 0), 50) * self.dt

    def _rtde_send_outputs(self, c: Conn, force: bool = False) -> None:
        for r in c.outputs:
            slot = self.tick // r.divisor  # a slot, not `tick % divisor == 0`: a catch-up may jump over that tick
            if not force and slot == r.last_slot:
                continue
            r.last_slot = slot
            if len(c.wbuf) > MAX_WRITE_BACKLOG:  # the client does not drain: skip, send only the latest later
                self.counters["packages_skipped"] += 1
                continue
            try:
                data = r.struct.pack(*_flatten([self.value(n) for n in r.names], r.types))
            except struct.error as e:
                self._log(f"rtde: cannot pack {r.names}: {e}")
                continue
            self._rtde_reply(c, RTDE_DATA_PACKAGE, struct.pack(">B", r.recipe_id) + data)
            self.counters["packages_sent"] += 1

    # -------------------------------------------------------------------------------------- dashboard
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
        low = cmd.lower()
        if low == "polyscopeversion":
            return POLYSCOPE_VERSION
        if low == "version":
            return ".".join(str(x) for x in CONTROLLER_VERSION)
        if low == "get serial number":
            return SERIAL_NUMBER
        if low == "get robot model":
            return ROBOT_MODEL
        if low == "is in remote control":
            return "true"
        if low == "stop":  # ur_rtde's reconnect() sends it after stopScript(): answer "Stopped" when idle too
            self.stop_program()
            return "Stopped"
        if low == "play":
            if self.robot_mode != ROBOT_MODE_RUNNING or self.safety_mode not in (1, 2):
                return "Failed to execute: play"
            if self.program is None:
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
            if self.robot_mode in (ROBOT_MODE_POWER_OFF,):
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
        if low == "close safety popup":
            return "closing safety popup"
        if low == "close popup":
            return "closing popup"
        if low == "restart safety":
            self.safety_mode = SAFETY_MODE_NORMAL
            self.robot_mode = ROBOT_MODE_POWER_OFF
            self.stop_program()
            return "Restarting safety"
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
        if low.startswith("load "):
            self.loaded_program = cmd[5:].strip()
            return f"Loading program: {self.loaded_program}"
        if low.startswith("popup "):
            return "showing popup"
        if low.startswith("addtolog "):
            return "Added log message"
        if low == "quit":
            return "Disconnected"
        if low == "shutdown":
            return "Shutting down"
        if low == "get operational mode":
            return "NONE"
        return f"could not understand: '{cmd}'"

    # ------------------------------------------------------------------------------------------ script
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

    # ------------------------------------------------------------------------------------------ faults
    def _control_process(self, c: Conn) -> None:
        while b"\n" in c.rbuf and not c.closed:
            line, _, rest = bytes(c.rbuf).partition(b"\n")
            c.rbuf = bytearray(rest)
            cmd = line.decode("utf-8", "replace").strip()
            if cmd:
                self._send(c, (self.control(cmd) + "\n").encode())

    def control(self, cmd: str) -> str:
        """Execute one fault-injection command; return the reply line."""
        parts = cmd.split()
        op, args = parts[0].lower(), parts[1:]
        try:
            if op == "status":
                return json.dumps(self.status())
            if op == "freeze":
                self.frozen = True
            elif op == "drop":
                self.dropped = True
                self.close_clients()
                self.close_listeners()
            elif op == "disconnect":
                self.close_clients()
            elif op == "drop-link":
                duration_s = float(args[0]) if args else 0.3
                if not (math.isfinite(duration_s) and 0 <= duration_s <= 60):
                    raise ValueError("expected a duration in [0, 60] s")
                self.drop_link(duration_s)
            elif op == "protective_stop":
                self.set_safety_mode(SAFETY_MODE_PROTECTIVE_STOP)
            elif op == "safety_mode":
                self.set_safety_mode(int(args[0]))
            elif op == "robot_mode":
                self.robot_mode = int(args[0])
                if self.robot_mode != ROBOT_MODE_RUNNING:
                    self.stop_program()
            elif op == "slow":
                hz = float(args[0])
                self.slow_divisor = 1 if hz <= 0 else max(1, round(self.frequency / hz))
            elif op == "skip":
                n = int(args[0])
                if n < 0:
                    raise ValueError("expected a number of periods >= 0")
                self.skip_until_tick = self.tick + n
            elif op == "speed_scaling":
                self.arm.speed_scaling = min(1.0, max(0.0, float(args[0])))
            elif op == "set_q":
                q = [float(x) for x in args]
                if len(q) != 6:
                    raise ValueError("expected 6 joint angles")
                self.arm.q = q
                self.arm.halt()
            elif op == "stop_program":
                self.stop_program()
            elif op == "resume":
                self.resume()
            elif op == "clear":
                self.resume()
                self.safety_mode = SAFETY_MODE_NORMAL
                self.robot_mode = ROBOT_MODE_RUNNING
            elif op == "quit":
                self.running = False
            else:
                return f"error unknown command {op!r}"
        except (IndexError, ValueError) as e:
            return f"error {cmd!r}: {e}"
        return f"ok {op}"

    # ------------------------------------------------------------------------------------- link drops
    def drop_link(self, duration_s: float) -> None:
        """Close every client connection, refuse connects for `duration_s`, and measure what follows."""
        moving = any(v != 0.0 for v in self.arm.qd) or any(v != 0.0 for v in self.arm.qd_target)
        self.counters["link_drops"] += 1
        # the drop's time by the wall clock, as the watchdog's inputs are stamped: a starved emulator that has
        # not stepped its due periods yet must not make the drop look earlier than the last input before it
        self.link_drops.append({"n": self.counters["link_drops"], "t_drop": self.wall_timestamp(), "duration_s": duration_s,
                                "moving": moving, "program": self.program is not None, "t_rest": None,
                                "rest_by": None, "drop_to_rest_s": None, "t_back": None, "t_reconnect": None,
                                "t_script": None, "t_first_motion": None, "t_first_motion_input": None})
        if not moving:
            self.note_rest("at rest")
        if self.program is not None:
            self.program.before_drop = True
        self.dropped = True
        self.close_clients()
        self.close_listeners()
        self.drop_until = self.timestamp + duration_s

    def note_rest(self, by: str) -> None:
        """The arm was commanded to rest: the first time after the last drop is its measurement."""
        d = self.link_drops[-1] if self.link_drops else None
        if d is not None and d["t_rest"] is None:
            d["t_rest"], d["rest_by"] = self.timestamp, by
            d["drop_to_rest_s"] = round(max(0.0, self.timestamp - d["t_drop"]), 6)

    def note_motion(self, what: str) -> None:
        """The first reconnection, script, motion (executed or received) after the last drop, once it is over."""
        d = self.link_drops[-1] if self.link_drops else None
        if d is not None and d["t_back"] is not None and d[what] is None:
            d[what] = self.timestamp

    def _end_drop(self) -> None:
        if self.drop_until is not None and self.timestamp >= self.drop_until:
            self.drop_until = None
            if self.link_drops and self.link_drops[-1]["t_back"] is None:
                self.link_drops[-1]["t_back"] = self.timestamp
            self.resume()

    def resume(self) -> None:
        self.drop_until = None
        if self.link_drops and self.link_drops[-1]["t_back"] is None:
            self.link_drops[-1]["t_back"] = self.timestamp
        self.frozen = False
        self.slow_divisor = 1
        self.skip_until_tick = -1
        if self.dropped:
            self.dropped = False
            self.open_listeners()

    def set_safety_mode(self, mode: int) -> None:
        if not 1 <= mode <= 11:
            raise ValueError(f"safety mode {mode}: expected 1..11")
        self.safety_mode = mode
        if mode not in (SAFETY_MODE_NORMAL, SAFETY_MODE_REDUCED):
            # the arm brakes and a program sent over 30003 ends (ur_rtde then needs reuploadScript())
            self.command_log.append({"t": self.timestamp, "event": f"safety mode {mode}, program stopped"})
            self.stop_program()

    def status(self) -> dict:
        return {
            "ip": self.ip, "timestamp": self.timestamp, "tick": self.tick, "q": self.arm.q, "qd": self.arm.qd,
            "qd_target": self.arm.qd_target, "acceleration": self.arm.acceleration,
            "speed_scaling": self.arm.speed_scaling, "robot_mode": self.robot_mode, "safety_mode": self.safety_mode,
            "runtime_state": self.runtime_state, "program": self.loaded_program if self.program else None,
            "program_state": self.program.describe() if self.program else None,
            "frozen": self.frozen, "dropped": self.dropped, "slow_divisor": self.slow_divisor,
            "link_drops": list(self.link_drops),
            "skip_remaining": max(0, self.skip_until_tick - self.tick),
            "clients": [{"kind": c.kind, "peer": c.peer, "started": c.started} for c in self.conns],
            "counters": dict(self.counters), "inputs_by_recipe": dict(self.inputs_by_recipe),
            "input_int_register_0": self.inputs["input_int_register_0"], "commands": list(self.command_log)[-20:],
            "dashboard": list(self.dashboard_log)[-20:],
        }

    # -------------------------------------------------------------------------------------------- loop
    def step(self) -> None:
        """One robot period: the program, the arm, then the output packages."""
        self.tick += 1
        if self.program is not None and self.runtime_state == RUNTIME_PLAYING:
            self.program.step(self.dt)
        if self.other_program_until is not None and time.monotonic() > self.other_program_until:
            self.other_program_until = None
            if self.program is None:
                self.runtime_state = RUNTIME_STOPPED
        may_move = (self.robot_mode == ROBOT_MODE_RUNNING and self.safety_mode in (1, 2)
                    and self.runtime_state == RUNTIME_PLAYING)
        self.arm.step(self.dt, may_move)
        self._end_drop()

    def publish(self) -> None:
        if self.frozen:
            return
        if self.tick <= self.skip_until_tick:
            self.counters["packages_skipped"] += 1
            return
        slot = self.tick // self.slow_divisor
        if slot == self._slow_slot:
            return
        self._slow_slot = slot
        for c in list(self.conns):
            if c.kind == "rtde" and c.started:
                self._rtde_send_outputs(c)

    def serve_forever(self) -> None:
        self.open_listeners()
        self.control_listener = self._listen(self.control_port)
        print(f"READY {self.ip} {self.control_port}", flush=True)
        stdin_buf = b""
        next_tick = self.next_tick = time.monotonic() + self.dt
        while self.running:
            rlist: list = [self.control_listener]
            wlist: list = []
            if self.use_stdin:
                rlist.append(sys.stdin)
            if not self.frozen:
                rlist.extend(self.listeners.values())
            for c in self.conns:
                if c.kind == "control" or not self.frozen:
                    rlist.append(c.sock)
                    if c.wbuf:
                        wlist.append(c.sock)
            timeout = max(0.0, next_tick - time.monotonic())
            try:
                readable, writable, _ = select.select(rlist, wlist, [], timeout)
            except (OSError, ValueError):  # a socket closed under us: rebuild the lists
                self.conns = [c for c in self.conns if not c.closed and c.sock.fileno() >= 0]
                continue
            by_sock = {c.sock: c for c in self.conns}
            for s in writable:
                c = by_sock.get(s)
                if c is not None:
                    self._flush(c)
            for s in readable:
                if s is self.control_listener:
                    self._accept("control", s)
                elif s is sys.stdin:
                    chunk = sys.stdin.buffer.read1(4096) if hasattr(sys.stdin, "buffer") else b""
                    if not chunk:
                        self.use_stdin = False
                        continue
                    stdin_buf += chunk
                    while b"\n" in stdin_buf:
                        line, _, stdin_buf = stdin_buf.partition(b"\n")
                        if line.strip():
                            print(self.control(line.decode().strip()), flush=True)
                else:
                    kind = next((k for k, ls in self.listeners.items() if ls is s), None)
                    if kind is not None:
                        self._accept(kind, s)
                    else:
                        c = by_sock.get(s)
                        if c is not None and not c.closed:
                            self._read(c)
            now = time.monotonic()
            if now >= next_tick:
                due = int((now - next_tick) / self.dt) + 1
                if due > 50:  # far behind (suspended?): do not try to catch up a long gap
                    next_tick = now
                    due = 1
                for _ in range(due):
                    self.step()
                next_tick += due * self.dt
                self.next_tick = next_tick
                self.publish()
        for c in list(self.conns):
            self._close(c)
        self.close_listeners()
        if self.control_listener is not None:
            self.control_listener.close()


# ------------------------------------------------------------------------------------- driving it from a test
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
        self.args = [python, "-m", "fasm.ur_emulator.emulator", "--ip", ip, "--frequency", str(frequency),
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
        raise RuntimeError(f"the UR emulator on {self.ip} did not start within {timeout_s} s: {err or line!r}")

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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fasm ur-emulator", description=__doc__.split("\n\n")[0])
    p.add_argument("--ip", default="127.0.0.2", help="loopback address to serve (127.0.0.0/8; default 127.0.0.2)")
    p.add_argument("--frequency", type=float, default=500.0, help="robot rate [Hz] (default 500, an e-Series)")
    p.add_argument("--control-port", type=int, default=DEFAULT_CONTROL_PORT,
                   help=f"TCP port of the fault-injection channel on --ip (default {DEFAULT_CONTROL_PORT})")
    p.add_argument("--q0", type=float, nargs=6, default=list(DEFAULT_Q), metavar="Q", help="start joint angles [rad]")
    p.add_argument("--stdin", action="store_true", help="also read fault-injection commands from stdin")
    p.add_argument("--dump-dir", type=Path, help="write received scripts and RTDE recipes to this folder")
    p.add_argument("--verbose", "-v", action="store_true", help="log connections and commands to stderr")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        emu = Emulator(args.ip, args.frequency, args.control_port, q0=args.q0, dump_dir=args.dump_dir,
                       use_stdin=args.stdin, verbose=args.verbose)
        if args.dump_dir:
            args.dump_dir.mkdir(parents=True, exist_ok=True)
        emu.serve_forever()
    except ValueError as e:
        print(f"fasm ur-emulator: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"fasm ur-emulator: error: cannot serve {args.ip}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
