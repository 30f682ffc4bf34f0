"""The UR emulator: a commissioning and test tool that speaks RTDE, the Dashboard and the script port as a UR
controller does (like URSim for UR's own drivers), so the gateway can be exercised without an arm.

Run it with ``python -m fasm.ur_emulator --robot-ip 127.0.0.2`` (or ``fasm ur-emulator``). Its modules:

- `emulator`: `Emulator`, one controller: its state, its sockets, its select loop at the robot rate.
- `rtde`: the RTDE server (30004): recipes, output and input data packages, the variable tables.
- `dashboard`: the dashboard server (29999).
- `script`: the script port (30003) and `ControlProgram`, ur_rtde's control script emulated through its registers
  (speedJ and the other commands, the robot-side watchdog).
- `robot`: `Arm`, the emulated joints.
- `faults`: the fault-injection control port (freeze, drop, drop-link, protective stop, slow, skip, ...).
- `process`: the command line, `EmulatorProcess` (the emulator as a child process) and `send_control`.
"""
