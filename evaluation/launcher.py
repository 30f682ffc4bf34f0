"""`fasm up`: the router and every service as separate processes, progress while they run, a clean stop."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from fasm.errors import ConfigError, FasmError
from fasm.transport import router_config_path

if TYPE_CHECKING:
    from fasm.cell import Caps, Cell
    from fasm.scenario import Scenario

SERVICES = ("recorder", "observer", "controller")
REAL_PLANTS = ("ur", "ros2")  # the plants that are a real arm: the UR gateway, the ROS 2 bridge (ur_robot_driver)


def credentials() -> dict[str, str]:
    """User -> password from the router's dictionary file (the demo identities; change them for a real cell)."""
    path = router_config_path().parent / "credentials.txt"
    pairs = (line.split(":", 1) for line in path.read_text().split() if ":" in line)
    return {user: password for user, password in pairs}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening(port: int) -> bool:
    """Whether something listens on 127.0.0.1:port now."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.2):
            return True
    except OSError:
        return False


def wait_for_port(port: int, timeout_s: float, proc: subprocess.Popen) -> None:
    """Wait until something listens on the port; raise if `proc` (the router) exits or timeout_s passes first."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise FasmError(f"the router exited with code {proc.returncode} before listening on port {port}")
        if listening(port):
            return
        time.sleep(0.05)
    raise FasmError(f"the router did not listen on 127.0.0.1:{port} within {timeout_s} s")


class ProcessGroup:
    """Service processes with their own log files and zenoh identities; `close` stops them: SIGINT in reverse start
    order, then a kill for any still running after `timeout_s`."""

    def __init__(self, out: Path, timeout_s: float = 15.0) -> None:
        self.out = out
        self.timeout_s = timeout_s
        self.procs: dict[str, subprocess.Popen] = {}
        self._logs: list = []
        self._creds = credentials()

    def start(self, name: str, argv: list[str], user: str | None) -> subprocess.Popen:
        env = dict(os.environ)
        if user is not None:
            env["FASM_ZENOH_USER"], env["FASM_ZENOH_PASSWORD"] = user, self._creds[user]
            env["FASM_ZENOH_CONNECT_TIMEOUT_S"] = repr(ROUTER_START_TIMEOUT_S)  # started beside the router
        log = open(self.out / f"{name}.log", "w")
        self._logs.append(log)
        proc = subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.procs[name] = proc
        return proc

    def stop(self, names: list[str]) -> None:
        """SIGINT to the named processes still running, in reverse start order; wait for each (a kill after
        `timeout_s`)."""
        procs = [self.procs[n] for n in reversed(list(self.procs)) if n in names]
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in procs:
            try:
                proc.wait(timeout=self.timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def close(self) -> None:
        for proc in reversed(list(self.procs.values())):
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for proc in self.procs.values():
            try:
                proc.wait(timeout=self.timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for log in self._logs:
            log.close()


FASM = [sys.executable, "-m", "fasm.cli"]
ROUTER_START_TIMEOUT_S = 20.0  # a router listens within this; the services started beside it wait this long for it


def rt_flags(priority: int) -> list[str]:
    """The flag that puts a service on the control path (router, observer, controller, plant) under SCHED_FIFO."""
    return ["--rt-priority", str(priority)] if priority else []


def start_router(group: ProcessGroup, port: int | None = None, rt_priority: int = 0, wait: bool = True) -> str:
    """A `fasm router` in the group on a loopback port (a free one by default); its endpoint once it listens
    (without `wait` at once: the group's services wait for it themselves, `wait_for_router` checks it came up)."""
    port = port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    argv = FASM + ["router", "--listen", endpoint] + rt_flags(rt_priority)
    group.start("router", argv, None)
    if wait:
        wait_for_router(group, endpoint)
    return endpoint


def wait_for_router(group: ProcessGroup, endpoint: str) -> None:
    """Wait until the group's router listens on `endpoint`; raise if it exits or ROUTER_START_TIMEOUT_S passes."""
    wait_for_port(int(endpoint.rsplit(":", 1)[1]), ROUTER_START_TIMEOUT_S, group.procs["router"])


@dataclass(frozen=True)
class UpSettings:
    """What `fasm up` runs: the scenario or cell, the plant (sim, ur or ros2) and the options of its services."""

    scenario: str
    plant: str = "sim"
    settings: tuple[str, ...] = ()  # overrides of the file's keys, "section.key=value" as `--set` takes them
    lockstep: bool = True
    out: Path = Path("out/up")
    robot_ip: str | None = None
    port: int | None = None
    timeout_s: float = 600.0
    rt_priority: int = 0  # SCHED_FIFO for router, observer, controller and plant; 0: the normal scheduler
    obstacles: str | None = None  # with --plant ur: "phantom" (default) plays the scenario's obstacles, "none" nothing
    phantom_clock_offset_s: float = 0.0  # the phantom player's clock runs this far ahead of the host's
    duration_s: float | None = None  # run the plant this long instead of the task's duration
    rate_hz: float | None = None  # the controller's planning rate (and the sim's deadlines); None: 1 / ts_s
    recorder: bool = True  # False: no recorder (no recording, metrics or figures; `fasm bench stack --no-recorder`)
    figures: bool = True  # False: the recorder writes the recording and metrics.json only (`--no-figures`)
    view: str | None = None  # the recorder's --view: a loopback port it serves the live view on, or a viewer's URL
    # --plant ur only: the gateway's dry run and caps (None: the cell's [limits], else the gateway's defaults)
    dry_run: bool = False
    accel_limit_rad_s2: float | None = None
    max_speed_rad_s: float | None = None


@dataclass(frozen=True)
class Resolved:
    """The configuration `fasm up` runs, resolved once: the cell, the scenario (None: a cell alone) and, with a
    real arm (--plant ur or ros2), the caps the controller and the gateway (or bridge) share (None with --plant sim:
    the scenario's own)."""

    cell: Cell
    scenario: Scenario | None
    caps: Caps | None


def resolve(s: UpSettings) -> Resolved:
    """Read `s.scenario` once, with `s.settings` applied, and the caps of the run: the flags, else the cell's
    [limits], else the gateway's defaults (fasm.cell.gateway_caps)."""
    from fasm.cell import Cap, gateway_caps, load_cell_or_scenario

    if s.plant == "ros2" and s.dry_run:
        raise ConfigError("--dry-run: the UR gateway's; with --plant ros2 keep ur_robot_driver's "
                          "forward_velocity_controller inactive for a run that moves nothing (docs/ROS2.md)")
    cell, scenario = load_cell_or_scenario(s.scenario, s.settings)
    if s.plant not in REAL_PLANTS:
        given = [f for f, v in (("--dry-run", s.dry_run), ("--accel-limit-rad-s2", s.accel_limit_rad_s2),
                                ("--max-speed-rad-s", s.max_speed_rad_s)) if v not in (None, False)]
        if given:
            raise ConfigError(f"{', '.join(given)}: the UR gateway's; with --plant {s.plant} the scenario's plant "
                              "and [controller] set the motion (use --plant ur)")
        return Resolved(cell, scenario, None)
    accel = None if s.accel_limit_rad_s2 is None else Cap(s.accel_limit_rad_s2, "fasm up --accel-limit-rad-s2")
    speed = None if s.max_speed_rad_s is None else Cap(s.max_speed_rad_s, "fasm up --max-speed-rad-s")
    return Resolved(cell, scenario, gateway_caps(cell, accel, speed))


def run_path(s: UpSettings, r: Resolved) -> Path:
    """The run file every service of `fasm up` is given: `s.out`/scenario.toml, or `s.out`/cell.toml for a cell
    alone."""
    return s.out / ("cell.toml" if r.scenario is None else "scenario.toml")


def run_caps(r: Resolved) -> Caps:
    """The caps in force, as the run file holds them: with a real arm those resolved for the controller and the
    plant alike, else the scenario's own (their sources name the files they came from)."""
    if r.caps is not None:
        return r.caps
    if r.scenario is None:
        raise ConfigError(f"{r.cell.name} is a cell: the simulator needs a scenario")
    return r.scenario.controller_caps()


def run_file_text(r: Resolved) -> str:
    """The run file: the cell or scenario with every key resolved, then [caps], the caps in force and where each
    came from (`fasm.cell.load_run` reads both back)."""
    from fasm.scenario import caps_to_toml, cell_to_toml, scenario_to_toml

    config = cell_to_toml(r.cell) if r.scenario is None else scenario_to_toml(r.scenario)
    return config + "\n" + caps_to_toml(run_caps(r))


def write_run_file(s: UpSettings, r: Resolved) -> Path:
    """Write the run file into `s.out` (created if missing); its path."""
    path = run_path(s, r)
    s.out.mkdir(parents=True, exist_ok=True)
    path.write_text(run_file_text(r))
    return path


def caps_text(s: UpSettings, r: Resolved) -> list[str]:
    """What `fasm up` prints before starting: the caps in force and where each came from (none with --plant sim:
    the scenario's own), and where the controller's plan differs from what its cell alone would give."""
    caps, scenario = r.caps, r.scenario
    if caps is None:
        return []
    lines = [f"caps in force (the controller's QP and the gateway's speedJ): {caps.describe()}"]
    own = scenario.controller_caps() if scenario is not None else None
    if own is not None and own.accel.value != caps.accel.value:
        plan = "no acceleration cap" if own.accel.value is None else f"{own.accel.value} rad/s^2"
        lines.append(f"the UR's cap wins on the real arm: the scenario alone plans with {plan} ({own.accel.source}); "
                     f"with --plant ur the controller plans with the gateway's {caps.accel.value} rad/s^2")
    if own is not None and own.max_speed.value != caps.max_speed.value:
        lines.append(f"the UR's speed cap wins as well: {own.max_speed.value} rad/s ({own.max_speed.source}) becomes "
                     f"{caps.max_speed.value} rad/s")
    if s.dry_run:
        lines.append("dry run: the gateway streams the arm's state and logs the commands, speedJ is never called")
    return lines


def plays_phantoms(s: UpSettings, r: Resolved) -> bool:
    """Whether `fasm up --plant ur` starts the phantom player: by default when the scenario has obstacles to play;
    --obstacles phantom insists (an error without any), --obstacles none never."""
    if s.plant not in REAL_PLANTS or s.obstacles == "none":
        return False
    if r.scenario is None or not r.scenario.obstacles:
        if s.obstacles == "phantom":
            raise ConfigError(f"--obstacles phantom: {s.scenario} has no obstacles to play; give a scenario with "
                              "obstacles (they become phantoms) or run your tracker with --obstacles none")
        return False
    return True


def service_commands(s: UpSettings, endpoint: str, r: Resolved | None = None) -> dict[str, tuple[list[str], str]]:
    """Name -> (argv, zenoh user) of every service process, of `r` (default: `s` resolved now). Each is given the
    run file's path (`run_path`, which `up` writes) and nothing else of the configuration."""
    r = resolve(s) if r is None else r
    config = str(run_path(s, r))
    fasm = FASM
    connect = ["--connect", endpoint]
    rt = rt_flags(s.rt_priority)
    duration = ["--duration-s", repr(s.duration_s)] if s.duration_s is not None else []
    # A robot cannot wait for the controller: with --plant ur the controller always runs on the wall clock.
    mode = ["--lockstep"] if s.lockstep and s.plant not in REAL_PLANTS else ["--realtime"]
    cell_alone = r.scenario is None
    if cell_alone and s.plant not in REAL_PLANTS:
        raise ConfigError(f"{s.scenario} is a cell: the simulator needs a scenario (a task and obstacles; "
                          f'`cell = "{s.scenario}"` in one), or run the cell on a robot with --plant ur')
    if s.rate_hz is not None:  # checked here rather than as a controller that exits at once
        from fasm.cell import control_rate_hz

        control_rate_hz(s.rate_hz, r.cell.controller.ts_s)
    recorded = s.recorder and not cell_alone
    if s.view is not None and not recorded:
        raise ConfigError(f"--view {s.view}: the live view is the recorder's, and this run has none "
                          f"({'a cell alone records nothing' if cell_alone else 'the recorder is off'})")
    view = ["--view", s.view] if s.view is not None else []
    figures = [] if s.figures else ["--no-figures"]
    cmds = {"recorder": (fasm + ["recorder", config, "--out", str(s.out)] + view + figures + connect, "recorder")} \
        if recorded else {}
    rate = ["--rate-hz", repr(s.rate_hz)] if s.rate_hz is not None else []
    # A UR runs on the host clock: the observer checks every sensor's clock against its own.
    # The observer is on the control path too: its estimates go stale for the controller when it is starved.
    cmds["observer"] = (fasm + ["observer", config] + (["--clock", "host"] if s.plant in REAL_PLANTS else [])
                        + connect + rt,
                        "observer")
    # With a UR both plan and drive with the caps resolved once, the run file's [caps]: the controller's QP takes the
    # gateway's speedJ acceleration (a scenario's simulated [plant] cap does not describe the arm).
    cmds["controller"] = (fasm + ["controller", config] + mode + rate + connect + rt, "controller")
    if s.plant == "sim":
        wait_for = "controller,observer" + (",recorder" if recorded else "")
        cmds["sim"] = (fasm + ["sim", config] + mode + ["--wait-for", wait_for] + duration
                       + (["--control-rate-hz", repr(s.rate_hz)] if s.rate_hz is not None else []) + connect + rt, "sim")
    elif s.plant == "ur":
        if not s.robot_ip:
            raise ConfigError("--plant ur needs --robot-ip IP (the UR controller, or an emulator: fasm ur-emulator)")
        cmds["ur-gateway"] = (fasm + ["ur-gateway", config, "--robot-ip", s.robot_ip]
                              + (["--dry-run"] if s.dry_run else []) + duration + connect + rt, "gateway")
    elif s.plant == "ros2":
        cmds["ros2"] = (fasm + ["ros2", config] + duration + connect + rt, "ros2")
    else:
        raise ConfigError(f"--plant {s.plant!r}: choose sim, ur or ros2")
    if s.plant in REAL_PLANTS and plays_phantoms(s, r):
        cmds["obstacles"] = (fasm + ["obstacles", config, "--clock-offset-s", repr(s.phantom_clock_offset_s)]
                             + connect, "perception")
    if s.phantom_clock_offset_s and "obstacles" not in cmds:
        raise ConfigError("--phantom-clock-offset-s: no phantom player runs (it runs with --plant ur and a scenario, "
                          "unless --obstacles none)")
    if s.obstacles not in (None, "phantom", "none") or (s.obstacles is not None and s.plant not in REAL_PLANTS):
        raise ConfigError(f"--obstacles {s.obstacles}: with --plant ur or ros2 choose phantom (the scenario's obstacles played "
                          "as measurements, the default) or none (no obstacle source); the sim senses its own obstacles")
    return cmds


def _sigterm_as_ctrl_c():
    """SIGTERM (`kill`, systemd, a CI's time limit) stops the stack as Ctrl-C does: each service runs in its own
    session, so only `up`'s own stop reaches them; without this they would outlive it. The handler it replaces, or
    None off the main thread (where no handler can be set)."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def interrupt(_signum, _frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, interrupt)


def up(s: UpSettings, progress=None, on_router=None, resolved: Resolved | None = None) -> dict:
    """Run the stack to the end of the scenario; return the recorder's metrics. A cell alone (--plant ur) has no
    task to end or judge: it runs without a recorder until Ctrl-C (or the gateway exits) and returns {}.
    `on_router(endpoint)` is called once the router listens (the services are starting); `resolved`: `s` as
    `resolve` reads it (default: read now), written to the run file every service is given."""
    s.out.mkdir(parents=True, exist_ok=True)
    group = ProcessGroup(s.out)
    procs = group.procs
    interrupted = False
    recorded = True
    previous_sigterm = _sigterm_as_ctrl_c()
    try:
        # The services start beside the router (they import for seconds) and connect once it listens.
        endpoint = start_router(group, s.port, s.rt_priority, wait=False)
        resolved = resolve(s) if resolved is None else resolved
        commands = service_commands(s, endpoint, resolved)
        write_run_file(s, resolved)
        for name, (argv, user) in commands.items():
            group.start(name, argv, user)
        wait_for_router(group, endpoint)
        if on_router is not None:
            on_router(endpoint)
        plant = next(name for name in ("sim", "ur-gateway", "ros2") if name in commands)
        recorded = "recorder" in commands
        t0 = time.monotonic()
        while procs[plant].poll() is None:
            for name, p in procs.items():
                if name not in (plant, "recorder") and p.poll() is not None:
                    raise FasmError(f"the {name} service exited with code {p.returncode}{_last_words(s.out / (name + '.log'))}; "
                                    f"see {s.out / (name + '.log')}")
            if recorded and time.monotonic() - t0 > s.timeout_s:
                raise FasmError(f"the run did not finish within {s.timeout_s} s; see the logs in {s.out}")
            if progress is not None:
                progress(time.monotonic() - t0)
            time.sleep(0.2)
        if procs[plant].returncode != 0:
            raise FasmError(f"the {plant} exited with code {procs[plant].returncode}; see {s.out / (plant + '.log')}")
        # The plant is done: the control path stops now (its counts end with the run), the recorder finishes.
        group.stop([name for name in procs if name not in ("router", "recorder")])
        try:
            if recorded:
                procs["recorder"].wait(timeout=120)
        except subprocess.TimeoutExpired:
            pass
    except KeyboardInterrupt:
        interrupted = True
    finally:
        group.close()
        if previous_sigterm is not None:
            signal.signal(signal.SIGTERM, previous_sigterm)
    if not recorded:
        return {}
    if interrupted:
        raise KeyboardInterrupt
    metrics_file = s.out / "metrics.json"
    if not metrics_file.is_file():
        raise FasmError(f"the recorder wrote no metrics; see {s.out / 'recorder.log'}")
    return json.loads(metrics_file.read_text())


def _last_words(log: Path) -> str:
    """A service's last line of output (its error message, when it failed), as ': line', or nothing."""
    try:
        lines = [line for line in log.read_text().splitlines() if line.strip()]
    except OSError:
        return ""
    return f": {lines[-1]}" if lines else ""


def stack_reports(out: Path) -> dict:
    """What the plant and the controller reported at the end of a run (`fasm NAME: report {...}` in their logs):
    the sim's deadlines and state-to-command latency, the controller's counts; {} for a service that printed none."""
    reports = {}
    for name in ("sim", "ur-gateway", "ros2", "controller"):
        if (out / f"{name}.log").is_file():
            reports[name] = _service_report(out, name) or {}
    return reports


def _service_report(out: Path, name: str) -> dict | None:
    """The JSON a service prints as its last `fasm NAME: report {...}` line, None if it printed none."""
    prefix = f"fasm {name}: report "
    lines = [l for l in (out / f"{name}.log").read_text().splitlines() if l.startswith(prefix)]
    return json.loads(lines[-1][len(prefix):]) if lines else None
