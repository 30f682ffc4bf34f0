"""The UR gateway: the sim's Zenoh keys bridged to a real UR5 over RTDE (ur_rtde).

- `fasm.ur_gateway.gateway`: the pure core (no Zenoh): `SafeCommandFilter`, `Watchdog`, `RtdeLink` (builds and
  rebuilds the ur_rtde interfaces off the real-time path, `speedJ` / `speedStop` / robot-side watchdog, dry run) and
  the `base` <-> `base_link` frame conversion.
- `fasm.ur_gateway.emulator`: a wire-level UR e-Series emulator (RTDE 30004, dashboard 29999, script 30003, and a
  fault-injection port) for the unmodified ur_rtde, run as its own process: `python -m fasm.ur_gateway.emulator
  --ip 127.0.0.2` (`fasm ur-emulator`).
"""
