"""The UR gateway: the sim's Zenoh keys bridged to a real UR5 over RTDE (ur_rtde), in the shape of ros2_control's
hardware interface and the UR driver.

The core, without Zenoh:

- `robot`: `RobotState` (one snapshot), the UR5's joint count and hard limits, `speedj_arguments` (the last check
  before any speedJ); `protocol`: the UR's ports and mode numbers (shared with the emulator).
- `command_filter`: `SafeCommandFilter` (shape, finiteness, robot modes; fast commands scaled to the cap).
- `watchdog`: `Watchdog` (commands stopped, or the robot's clock stopped advancing) and `KickSpacing`.
- `resume`: `resume_check` (may motion resume on a new link?) and the drift the robot-side watchdog allows.
- `clock`: `HostClockMap` (the robot's clock on the host's).
- `frames`: the `base` <-> `base_link` frame conversion and UR's rotation vectors.
- `startup`: `GatewaySettings` and the start-up checks (the services awaited, the start pose, the controller's caps).
- `path_state`: the command path's state (`Hold` flags), its one `transition` function and what follows from it.
- `command_path`: `CommandPath`, the gateway's policy: commands through the state and the filter to speedJ, the state
  loop that publishes the robot's samples and decides every stop, the robot-side watchdog's kicks, the report.

The link to the robot:

- `link`: the `RobotLink` protocol (read the state, speedJ, stop, kick the watchdog, re-arm), `DryRunLink`, and
  `LinkOptions`; `rtde_link`: `RtdeLink`, the ur_rtde adapter; `probe`: does the robot answer (plain sockets under
  a timeout, before ur_rtde is called)?
- `wire`: the link process's messages and their codec; `link_child`: the link process serving a `RobotLink`;
  `link_process`: `SupervisedLink`, the gateway's side and the one supervisor (a child that crashes, hangs or loses
  its link is replaced; a control script the robot ended is re-armed); `supervision`: event log, supervisor thread,
  blocking calls under a timeout.

The service:

- `node`: `fasm ur-gateway`, the Zenoh shell around `CommandPath` (joint state out at the robot's rate, commands in,
  status with counters and the command-to-speedJ latency); `fasm.evaluation.gateway_bench.bench_gateway` measures
  that latency against the UR emulator (`fasm.ur_emulator`, a commissioning tool of its own).
"""
