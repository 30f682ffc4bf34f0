"""The services, one process each: `fasm router`, `observer`, `controller`, `sim`, `obstacles`, `recorder`,
`ur-gateway`. Each command reads its cell or scenario, builds the service's settings and runs its node."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fasm.cli.common import add_rt_priority, cap_flags, controller_kinds, deprecated, keys, scenario_argument

if TYPE_CHECKING:
    from fasm.recorder.live_view import LiveView


def cmd_router(args: argparse.Namespace) -> int:
    """The Zenoh router from its JSON5 configuration."""
    from fasm.router.node import RouterTls, main
    from fasm.transport import router_config_path

    if args.config:
        config = Path(args.config)
    else:
        config = router_config_path().with_name("router-tls.json5") if args.tls else router_config_path()
    return main(config, args.listen, tls=RouterTls(args.tls_ca, args.tls_cert, args.tls_key))


def cmd_observer(args: argparse.Namespace) -> int:
    """The GPIO observer with the cell's gains and sensors."""
    from fasm.cell import load_cell, observer_gains
    from fasm.observer.node import main
    from fasm.observer.tracks import Tracks
    from fasm.transport import connection_from_args

    cell = load_cell(args.scenario)
    tracks = Tracks(observer_gains(cell), cell.perception, clock=args.clock or cell.clock,
                    clock_tolerance_s=cell.clock_tolerance_s, track_timeout_s=cell.track_timeout_s,
                    use_margin=cell.observer.use_margin, start_at_rest=cell.observer.start_at_rest)
    return main(connection_from_args(args), keys(args, cell), tracks)


def cmd_controller(args: argparse.Namespace) -> int:
    """The controller on the cell or scenario, its caps the flags' where given, else the run file's [caps], else
    the cell's or scenario's own."""
    from fasm.cell import caps_in_force, control_rate_hz, controller_caps, load_run
    from fasm.controller.node import ControllerNodeSettings, main
    from fasm.scenario import flag_settings
    from fasm.transport import connection_from_args

    settings = flag_settings(controller=args.controller, horizon=args.horizon, p_gamma=args.p_gamma)
    if args.estimate_max_age_s is not None:  # a [controller] key: the cell checks it against its track_timeout_s
        settings += (f"controller.estimate_max_age_s={float(args.estimate_max_age_s)!r}",)
    cell, sc, resolved = load_run(args.scenario, settings)
    own = resolved if resolved is not None else sc.controller_caps() if sc is not None else controller_caps(cell)
    caps = caps_in_force(own, *cap_flags(args, "--accel-limit-rad-s2"))
    rate_hz = control_rate_hz(args.rate_hz, cell.controller.ts_s)
    node = ControllerNodeSettings(rate_hz, args.state_max_age_s, realtime=not args.lockstep)
    return main(connection_from_args(args), keys(args, cell), cell, node, sc.task if sc is not None else None, caps,
                len(sc.obstacles) if sc is not None else 0)


def cmd_sim(args: argparse.Namespace) -> int:
    """The MuJoCo plant of the scenario."""
    from fasm.cell import control_rate_hz
    from fasm.scenario import flag_settings, load_scenario
    from fasm.sim.node import SimSettings, main
    from fasm.transport import connection_from_args

    sc = load_scenario(args.scenario, flag_settings(delay_s=args.delay_s))
    wait_for = tuple(n for n in args.wait_for.split(",") if n)
    if args.control_rate_hz is not None:
        control_rate_hz(args.control_rate_hz, sc.cell.controller.ts_s)  # the controller's own check
    settings = SimSettings(args.lockstep, args.command_timeout_s, wait_for, duration_s=args.duration_s,
                           control_rate_hz=args.control_rate_hz)
    return main(connection_from_args(args), keys(args), sc, settings)


def cmd_obstacles(args: argparse.Namespace) -> int:
    """The scenario's obstacles played as phantom measurements."""
    from fasm.perception.node import PhantomSettings, main
    from fasm.scenario import load_scenario
    from fasm.transport import connection_from_args

    settings = PhantomSettings(args.clock_offset_s, args.sensor_id, args.duration_s)
    return main(connection_from_args(args), keys(args), load_scenario(args.scenario), settings)


def live_view(value: str | None) -> LiveView | None:
    """`--view`'s value as a fasm.recorder.live_view.LiveView (None without the flag); the flag alone serves the
    live view on a free loopback port."""
    from fasm.recorder.live_view import LiveView
    from fasm.evaluation.launcher import free_port

    if value is None:
        return None
    return LiveView(port=free_port()) if value == "" else LiveView.parse(value)


def add_view_flag(parser: argparse.ArgumentParser) -> None:
    """`--view [PORT|URL]`, the same on `fasm recorder` and `fasm up`."""
    parser.add_argument("--view", nargs="?", const="", metavar="PORT|URL", help="also stream the recording to a rerun "
                        "viewer while it runs: alone or with a PORT, serve it on 127.0.0.1 (a free port, or PORT) for "
                        "`rerun --connect rerun+http://127.0.0.1:PORT/relay`; with a URL, connect to the viewer there "
                        "(`rerun` listens on rerun+http://127.0.0.1:9876/proxy); the .rrd is written all the same")


def add_figures_flag(parser: argparse.ArgumentParser) -> None:
    """`--figures/--no-figures`, the same on `fasm recorder` and `fasm up`."""
    parser.add_argument("--figures", action=argparse.BooleanOptionalAction, default=True,
                        help="write the figures (PNG) beside metrics.json at the end (the default); --no-figures "
                        "writes the recording and metrics.json only, a few seconds sooner")


def cmd_recorder(args: argparse.Namespace) -> int:
    """The rerun recorder of the scenario's run."""
    from fasm.recorder.node import main
    from fasm.scenario import load_scenario
    from fasm.transport import connection_from_args

    return main(connection_from_args(args), keys(args), load_scenario(args.scenario), Path(args.out),
                live_view(args.view), figures=args.figures)


def cmd_ur_gateway(args: argparse.Namespace) -> int:
    """The UR gateway with the caps the flags give, else the run file's [caps], else the cell's (or its defaults)."""
    from fasm.cell import caps_in_force, gateway_caps, load_run
    from fasm.transport import connection_from_args
    from fasm.ur_gateway.node import main
    from fasm.ur_gateway.startup import GatewaySettings

    name = args.scenario
    run = load_run(name) if name else None
    cell = run.cell if run is not None else None
    own = run.caps if run is not None and run.caps is not None else gateway_caps(cell)
    caps = caps_in_force(own, *cap_flags(args, "--accel-limit-rad-s2"))
    settings = GatewaySettings(robot_ip=args.robot_ip, dry_run=args.dry_run, caps=caps,
                               command_timeout_s=args.command_timeout_s, state_timeout_s=args.state_timeout_s,
                               frequency_hz=args.rate_hz, duration_s=args.duration_s)
    return main(connection_from_args(args), keys(args, cell), settings, run)


def cmd_ros2(args: argparse.Namespace) -> int:
    """The ROS 2 bridge of the cell, its speed cap the flag's where given, else the run file's [caps], else the
    cell's."""
    from fasm.cell import Cap, caps_in_force, gateway_caps, load_run
    from fasm.ros2.node import BridgeSettings, main
    from fasm.transport import connection_from_args

    cell, scenario, resolved = load_run(args.scenario)
    speed = None if args.max_speed_rad_s is None else Cap(args.max_speed_rad_s, "fasm ros2 --max-speed-rad-s")
    caps = caps_in_force(resolved if resolved is not None else gateway_caps(cell), max_speed=speed)
    settings = BridgeSettings(caps.max_speed.value, caps.max_speed.source, args.duration_s,
                              wait_for_stack=not args.no_wait)
    return main(connection_from_args(args), keys(args, cell), cell, scenario, settings)


def _service(sub: Any, name: str, help_text: str, description: str, user: str | None, scenario: bool = True,
             cell: bool = False) -> argparse.ArgumentParser:
    """A service's sub-parser: its cell or scenario argument, --robot, the connection flags and --rt-priority."""
    from fasm.transport import add_connection_args

    sp = sub.add_parser(name, help=help_text, description=description)
    if cell:
        sp.add_argument("scenario", metavar="CELL_OR_SCENARIO", help="a built-in cell or scenario (`fasm scenarios "
                        "list`) or a cell or scenario .toml file")
    elif scenario:
        sp.add_argument("scenario", metavar="SCENARIO", help="a built-in scenario name or a .toml file")
    sp.add_argument("--robot", help="robot name in the key expressions (default: the cell's robot, ur5)")
    add_connection_args(sp, user)
    add_rt_priority(sp)
    return sp


def _add_router_and_observer(sub: Any) -> None:
    p = sub.add_parser("router", help="the Zenoh router with authentication and access control",
                       description="Open a Zenoh session in router mode from a JSON5 file that zenohd reads unchanged "
                       "(default: the one shipped in fasm.router, the same as docker-compose.yml mounts).")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--config", metavar="FILE", help="router JSON5 configuration")
    g.add_argument("--tls", action="store_true", help="the shipped router-tls.json5: mutual TLS on tls/0.0.0.0:7447, "
                   "identities from client certificates, the same access control (give --tls-ca, --tls-cert, --tls-key)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="override the listen endpoints (the shipped "
                   "router.json5 listens on tcp/127.0.0.1:7447 only)")
    p.add_argument("--tls-ca", metavar="PEM", help="with a TLS configuration (router-tls.json5): the CA that signs the "
                   "clients' certificates (overrides the file's root_ca_certificate)")
    p.add_argument("--tls-cert", metavar="PEM", help="with a TLS configuration: the router's certificate")
    p.add_argument("--tls-key", metavar="PEM", help="with a TLS configuration: the router's private key")
    add_rt_priority(p)
    p.set_defaults(func=cmd_router)

    p = _service(sub, "observer", "the GPIO obstacle observer service", "Obstacle measurements in, one GPIO estimate per "
                 "obstacle out (gains from the cell's or scenario's [observer]); the sensors and their clocks from "
                 "its [[perception]] (docs/PERCEPTION.md).", "observer", cell=True)
    p.add_argument("--clock", choices=["host", "sim"],
                   help="the stack clock: host (Unix time, checked against each sensor's; a real cell) or sim (the "
                   "simulation's time, not checked) (default: the cell's; a cell file: host, a scenario: sim)")
    p.set_defaults(func=cmd_observer)


def _add_controller(sub: Any) -> None:
    p = _service(sub, "controller", "the FASM controller service", "Joint state, obstacle estimates and the reference in; "
                 "joint-velocity commands and per-step diagnostics out. The QP has the cell's obstacle slots and plans "
                 "with its caps (a scenario's own cell: one slot per obstacle, the [controller] caps); it follows "
                 "the reference pose, else the scenario's task, else (a cell alone) holds the pose of the first "
                 "joint state.", "controller", cell=True)
    p.add_argument("--accel-limit-rad-s2", type=float, metavar="A",
                   help="plan with this acceleration cap [rad/s^2] instead of a run file's [caps] or the cell's (a "
                   "UR: the gateway's speedJ acceleration, which `fasm up --plant ur` puts in its run file's [caps])")
    p.add_argument("--max-speed-rad-s", type=float, metavar="V", help="plan with this joint speed cap [rad/s] instead "
                   "of a run file's [caps] or the cell's")
    p.add_argument("--controller", choices=controller_kinds(), help="override the cell's or scenario's controller kind")
    p.add_argument("--horizon", type=int, metavar="N", help="override the prediction horizon, in steps of ts")
    p.add_argument("--p-gamma", type=float, metavar="P", help="override the penalty P_gamma on the end-effector "
                   "decay rate")
    p.add_argument("--rate-hz", type=float, default=None, metavar="HZ", help="control steps a second (realtime: of the "
                   "wall clock, each on the newest joint state), from 1 / ts_s to the plant's 500 Hz [Hz] (default: "
                   "1 / ts_s)")
    p.add_argument("--state-max-age-s", type=float, default=0.05, metavar="S", help="brake when the newest joint state "
                   "is older than this at planning (its age from its own timestamp, not the wait since the last step) [s]")
    p.add_argument("--estimate-max-age-s", type=float, default=None, metavar="S",
                   help="override the cell's or scenario's [controller] estimate_max_age_s: brake when an obstacle "
                   "estimate is older [s] (below the cell's track_timeout_s)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", action="store_true", help="plant time only: no wall-clock staleness check of the state")
    g.add_argument("--realtime", action="store_true", help="the plant's state is also checked against the wall clock "
                   "(the default)")
    p.set_defaults(func=cmd_controller)


def _add_sim_obstacles_recorder(sub: Any) -> None:
    from fasm.messages import PHANTOM_SENSOR

    p = _service(sub, "sim", "the MuJoCo UR5 plant service", "The MuJoCo UR5, the scenario's moving obstacles and the "
                 "obstacle sensor; joint state at 500 Hz.", "sim")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", action="store_true", help="advance only when the command for the latest state came")
    g.add_argument("--realtime", action="store_true", help="(default) run on the wall clock")
    p.add_argument("--delay-s", type=float, metavar="S", help="override the scenario's actuation delay [s]")
    p.add_argument("--command-timeout-s", type=float, default=0.1, metavar="S",
                   help="brake to rest without commands this long [s]")
    p.add_argument("--wait-for", default="controller,observer", metavar="LIST",
                   help="services to wait for before starting, comma-separated")
    p.add_argument("--duration-s", type=float, metavar="S", help="run this long instead of the scenario's task "
                   "duration [s]")
    p.add_argument("--control-rate-hz", type=float, metavar="HZ", help="realtime: the controller's rate (its --rate-hz), "
                   "whose periods are the deadlines the sim counts [Hz] (default: 1 / ts_s, the controller's default)")
    p.set_defaults(func=cmd_sim)

    p = _service(sub, "obstacles", "play a scenario's obstacles as phantom measurements to a real arm (perception)",
                 "Wait for the plant's first joint state, then put the scenario's moving obstacles as obstacle "
                 "measurements at its sensor's rate, stamped on this host's clock (the stack clock of a real cell), "
                 "so the real arm avoids obstacles that are not there before any real one comes near. The recorder "
                 "shows them as phantom obstacles. Measurements of a real tracker use the same key and message "
                 "(docs/PERCEPTION.md).", "perception")
    p.add_argument("--sensor-id", default=PHANTOM_SENSOR, metavar="ID", help="the sensor id the measurements carry (the "
                   "cell's [[perception]] must list it)")
    p.add_argument("--clock-offset-s", type=float, default=0.0, metavar="S",
                   help="stamp every measurement this far ahead of the host clock: a sensor with an offset clock, to "
                   "check the cell's clock_offset_s [s]")
    p.add_argument("--duration-s", type=float, metavar="S", help="stop after this long from the first joint state "
                   "(default: until stopped) [s]")
    p.set_defaults(func=cmd_obstacles)

    p = _service(sub, "recorder", "the rerun recorder service", "Subscribe to everything; write DIR/recording.rrd and, "
                 "when the sim is done, DIR/metrics.json and the figures.", "recorder")
    p.add_argument("--out", default="out/recording", metavar="DIR", help="output folder")
    add_view_flag(p)
    add_figures_flag(p)
    p.set_defaults(func=cmd_recorder)


def _add_ur_gateway(sub: Any) -> None:
    from fasm.cell import GATEWAY_DEFAULT_ACCEL_RAD_S2, GATEWAY_DEFAULT_MAX_SPEED_RAD_S

    p = _service(sub, "ur-gateway", "the UR5 gateway over RTDE (same keys as the sim)",
                 "Joint state from the robot (RTDEReceive) on the sim's keys at the robot's rate; commands applied with "
                 "speedJ after clamping and checks; speedStop on shutdown, stale commands and faults. Start with "
                 "--dry-run on a real robot: state streams, commands are logged, nothing moves.", "gateway", scenario=False)
    scenario_argument(p, "the cell or scenario the stack runs: its [limits] are the caps, a scenario's start pose is "
                      "checked and its task sets the run's length; the gateway waits for the controller and refuses "
                      "one that plans with another acceleration cap", metavar="CELL_OR_SCENARIO")
    p.add_argument("--robot-ip", required=True, metavar="IP",
                   help="the robot's address: the UR controller (or `fasm ur-emulator`)")
    p.add_argument("--dry-run", action="store_true", help="stream state and log commands, never call speedJ")
    p.add_argument("--accel-limit-rad-s2", type=float, metavar="A", help="speedJ acceleration [rad/s^2] (default: "
                   "a run file's [caps] (`fasm up` writes one), else the cell's [limits] accel_limit_rad_s2, else "
                   f"{GATEWAY_DEFAULT_ACCEL_RAD_S2:g})")
    deprecated(p, "--acceleration-rad-s2", "--accel-limit-rad-s2", "accel_limit_rad_s2", type=float)
    p.add_argument("--max-speed-rad-s", type=float, metavar="V", help="clamp every joint command to this [rad/s] "
                   "(default: a run file's [caps], else the cell's [limits] max_speed_rad_s, else "
                   f"{GATEWAY_DEFAULT_MAX_SPEED_RAD_S:g})")
    p.add_argument("--command-timeout-s", type=float, default=0.1, metavar="S",
                   help="stop the arm when no fresh command came this long [s]")
    p.add_argument("--state-timeout-s", type=float, default=0.05, metavar="S",
                   help="stop the arm when the robot's timestamp stands this long [s]")
    p.add_argument("--rate-hz", type=float, default=-1.0, metavar="HZ",
                   help="the RTDE rate [Hz]; -1: the robot's own, 500 Hz on an e-Series, 125 Hz on a CB3")
    deprecated(p, "--frequency-hz", "--rate-hz", "rate_hz", type=float)
    p.add_argument("--duration-s", type=float, metavar="S", help="stop the arm and finish after this long (`fasm up` "
                   "gives it) [s]")
    p.set_defaults(func=cmd_ur_gateway)


def _add_ros2(sub: Any) -> None:
    from fasm.cell import GATEWAY_DEFAULT_MAX_SPEED_RAD_S

    p = _service(sub, "ros2", "the ROS 2 bridge: the stack on a cell's ROS 2 topics (rmw_zenoh, ur_robot_driver)",
                 "Speak rmw_zenoh's wire contract over Zenoh, no ROS installation needed (docs/ROS2.md): "
                 "/joint_states in as the plant's joint state, /fasm/obstacles (MarkerArray) as obstacle measurements, "
                 "/fasm/goal_pose (PoseStamped) as the reference pose once checked; the controller's commands out on "
                 "/forward_velocity_controller/commands (ur_robot_driver's forward_velocity_controller), zero when "
                 "the joint states go stale, the controller goes, a command exceeds the speed cap, at the end and on "
                 "Ctrl-C; the estimates on /fasm/markers and each step on /fasm/diagnostics for rviz2. Topic names "
                 "and the domain id from the cell's [ros2].", "ros2", cell=True)
    p.add_argument("--max-speed-rad-s", type=float, metavar="V", help="refuse (and send zero for) a command faster "
                   "than this [rad/s] (default: a run file's [caps] (`fasm up` writes one), else the cell's [limits] "
                   f"max_speed_rad_s, else {GATEWAY_DEFAULT_MAX_SPEED_RAD_S:g})")
    p.add_argument("--duration-s", type=float, metavar="S", help="send zero and finish after this long (default: a "
                   "scenario's task duration; a cell: until stopped) [s]")
    p.add_argument("--no-wait", action="store_true", help="let commands pass without waiting for the controller "
                   "and the observer to come up (they must still be alive for a command to pass)")
    p.set_defaults(func=cmd_ros2)


def add_services(sub: Any) -> None:
    """Every service's sub-parser, in the order `fasm --help` lists them."""
    _add_router_and_observer(sub)
    _add_controller(sub)
    _add_sim_obstacles_recorder(sub)
    _add_ur_gateway(sub)
    _add_ros2(sub)
