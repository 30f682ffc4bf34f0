"""The emulator's fault injection: its control port (default 29990 on the emulator's address, or stdin with
``--stdin``) takes one text command per line and answers one line, ``ok ...`` or ``error ...``.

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
``speed_scaling X``         the pendant's speed slider (target_speed_fraction), 0..1, applied to the motion
``set_q q0 .. q5``          teleport the arm (stopped) to these joint angles [rad]
``stop_program``            stop the running program (as the dashboard's stop)
``resume``                  undo freeze, drop, drop-link, slow and skip
``clear``                   resume, and safety mode normal, robot mode running (a program ended by a fault
                            stays ended: ur_rtde re-uploads it with reuploadScript())
``quit``                    shut the emulator down
==========================  ==================================================================================
"""

from __future__ import annotations

import json
import math

from typing import TYPE_CHECKING

from fasm.errors import InputError
from fasm.ur_protocol import (
    ROBOT_MODE_RUNNING, SAFETY_MODE_NORMAL, SAFETY_MODE_PROTECTIVE_STOP, SAFETY_MODE_REDUCED,
)

if TYPE_CHECKING:
    from fasm.ur_emulator.emulator import Conn


class FaultInjection:
    """The control port of :class:`~fasm.ur_emulator.emulator.Emulator` and the faults it injects (a mixin: it
    works on the emulator's state)."""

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
                    raise InputError("expected a duration in [0, 60] s")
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
                    raise InputError("expected a number of periods >= 0")
                self.skip_until_tick = self.tick + n
            elif op == "speed_scaling":
                self.arm.speed_scaling = min(1.0, max(0.0, float(args[0])))
            elif op == "set_q":
                q = [float(x) for x in args]
                if len(q) != 6:
                    raise InputError("expected 6 joint angles")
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
            raise InputError(f"safety mode {mode}: expected 1..11")
        self.safety_mode = mode
        if mode not in (SAFETY_MODE_NORMAL, SAFETY_MODE_REDUCED):
            # the arm brakes and a program sent over 30003 ends (ur_rtde then needs reuploadScript())
            self.command_log.append({"t": self.timestamp, "event": f"safety mode {mode}, program stopped"})
            self.stop_program()
