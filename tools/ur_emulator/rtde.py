"""The emulator's RTDE server (port 30004, protocol versions 1 and 2): the controller version, output recipes of any
known variable names (``NOT_FOUND`` for unknown ones), input recipes numbered 1, 2, 3, ... per connection in request
order, start and pause, output data packages at the robot rate (or the recipe's lower frequency), input data
packages parsed into the controller's input registers (global, last value kept, as on the robot)."""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from fasm.ur_emulator.script import CMD_SPEEDJ
from fasm.ur_protocol import ROBOT_MODE_RUNNING, RUNTIME_PLAYING

if TYPE_CHECKING:
    from fasm.ur_emulator.emulator import Conn

CONTROLLER_VERSION = (5, 11, 1, 108318)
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


def zero_value(type_name: str):
    """The value of a variable of this RTDE type before anything was written to it."""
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
    """One RTDE recipe of a connection: its variables, their types and the struct that packs them."""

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


# ----------------------------------------------------------------------------------------------- the server
class RtdeServer:
    """The RTDE port of :class:`~fasm.ur_emulator.emulator.Emulator` (a mixin: it works on the emulator's state)."""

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
        if name == "target_speed_fraction":  # the pendant's speed slider
            return a.speed_scaling
        if name == "speed_scaling":  # the trajectory limiter's own scaling: never below 1 here
            return 1.0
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
        return zero_value(OUTPUT_VARIABLES[name])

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
