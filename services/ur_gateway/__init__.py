"""The UR gateway: the sim's Zenoh keys bridged to a real UR5 over RTDE (ur_rtde).

- `fasm.ur_gateway.gateway`: the pure core (no Zenoh): `SafeCommandFilter`, `Watchdog`, `resume_check` (may motion
  resume on a new link?), `HostClockMap` (the robot's clock on the host's), `RtdeLink` (builds the ur_rtde
  interfaces off the real-time path, `speedJ` / `speedStop` / robot-side watchdog, dry run) and the `base` <->
  `base_link` frame conversion.
- `fasm.ur_gateway.link_process`: `RtdeLink` in a supervised child process (`SupervisedLink`), replaced when it
  crashes, hangs or loses its link.
- `fasm.ur_gateway.node`: `fasm ur-gateway`, the Zenoh shell (joint state out at the robot's rate, commands in
  through the filter to speedJ, stops on stale commands or state, faults, a vanished controller and shutdown,
  status with counters and the command-to-speedJ latency); `fasm.evaluation.gateway_bench.bench_gateway` measures that
  latency against the emulator.
- `fasm.ur_emulator.emulator`: a wire-level UR e-Series emulator (RTDE 30004, dashboard 29999, script 30003, and a
  fault-injection port) for the unmodified ur_rtde, run as its own process: `python -m fasm.ur_emulator.emulator
  --ip 127.0.0.2` (`fasm ur-emulator`).
"""
