"""`fasm ur-gateway` as a process between a Zenoh router and the UR emulator (both processes too).

The gateway runs ur_rtde (whose constructors hold the GIL and can hang), so it lives in its own process, as does the
emulator; this process only talks Zenoh (as "controller" to command, as "operator" to listen) and the emulator's
fault-injection port. One router serves the module; each test gets a fresh emulator and gateway and a hard timeout.
"""

from __future__ import annotations

import json
import os
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from fasm.keys import Keys
from fasm.messages import JointState, JointVelocityCommand, ServiceStatus
from fasm.ur_emulator.process import EmulatorProcess
import stack_helpers
from stack_helpers import FASM, client, router, spawn, stop, time_limit, wait_until

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`

KEYS = Keys("ur5")
TEST_TIMEOUT_S = 40
PREFERRED_IPS = ("127.0.0.3", "127.0.0.2")
QD = [0.2, -0.1, 0.0, 0.0, 0.0, 0.15]
LONG_TESTS = {"test_end_to_end_the_arm_follows_the_fasm_commands_like_the_simulator": 100}


@pytest.fixture(autouse=True)
def hard_timeout(request):
    with time_limit(LONG_TESTS.get(request.node.name, TEST_TIMEOUT_S)):
        yield


def start_emulator(extra_args: tuple[str, ...] = ()) -> EmulatorProcess:
    """An emulator on 127.0.0.3 (or .2, or another 127.0.0.x when those are taken by a parallel run)."""
    return stack_helpers.start_emulator(extra_args, PREFERRED_IPS, first_octet=150)


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory):
    with router(tmp_path_factory.mktemp("router")) as ep:
        yield ep


@pytest.fixture
def emu():
    e = start_emulator()
    yield e
    e.stop()


class Listener:
    """An "operator" session recording the gateway's joint states (with arrival times) and statuses."""

    def __init__(self, ep: str) -> None:
        self.session = client(ep, "operator")
        self.lock = threading.Lock()
        self.states: list[tuple[float, JointState]] = []
        self.statuses: list[ServiceStatus] = []
        self.session.declare_subscriber(KEYS.joint_state, self._on_state)
        self.session.declare_subscriber(KEYS.status("ur-gateway"), self._on_status)

    def _on_state(self, sample) -> None:
        msg = JointState.decode(sample.payload.to_bytes())
        with self.lock:
            self.states.append((time.monotonic(), msg))

    def _on_status(self, sample) -> None:
        msg = ServiceStatus.decode(sample.payload.to_bytes())
        with self.lock:
            self.statuses.append(msg)

    def n_states(self) -> int:
        with self.lock:
            return len(self.states)

    def last_state(self) -> JointState | None:
        with self.lock:
            return self.states[-1][1] if self.states else None

    def states_since(self, t: float) -> list[JointState]:
        with self.lock:
            return [m for at, m in self.states if at >= t]

    def status(self) -> tuple[str, dict] | None:
        with self.lock:
            if not self.statuses:
                return None
            st = self.statuses[-1]
        return st.state, json.loads(st.dropped_json)

    def close(self) -> None:
        self.session.close()


class Commander:
    """A "controller" session putting JointVelocityCommand at 500 Hz in a thread; `velocity = None` is silence."""

    def __init__(self, ep: str, token: bool = False) -> None:
        self.session = client(ep, "controller")
        self.pub = self.session.declare_publisher(KEYS.command)
        self.token = self.session.liveliness().declare_token(KEYS.alive("controller")) if token else None
        self.velocity: list[float] | None = None
        self.sent = 0
        self.last_put = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        next_t = time.perf_counter()
        while not self._stop.is_set():
            v = self.velocity
            if v is not None:
                seq += 1
                self.pub.put(JointVelocityCommand(seq, 0.0, 0, np.array(v, dtype=float)).encode())
                self.sent += 1
                self.last_put = time.monotonic()
            next_t += 0.002
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.perf_counter()

    def put_raw(self, payload: bytes, n: int = 1) -> None:
        for _ in range(n):
            self.pub.put(payload)
            time.sleep(0.002)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        if self.token is not None:
            self.token.undeclare()
        self.session.close()


@contextmanager
def gateway(ep: str, emu: EmulatorProcess, tmp_path: Path, *extra: str):
    """`fasm ur-gateway --robot-ip EMU --connect EP` as user "gateway"; yields (process, log path)."""
    log = tmp_path / "ur-gateway.log"
    proc = spawn(FASM + ["ur-gateway", "--robot-ip", emu.ip, "--connect", ep, *extra], "gateway", log)
    try:
        yield proc, log
    finally:
        codes = stop([proc])
        text = log.read_text()
        assert codes == [0], text
        assert "fasm ur-gateway: report " in text, text


@pytest.fixture
def listener(endpoint):
    li = Listener(endpoint)
    yield li
    li.close()


@pytest.fixture
def commander(endpoint):
    c = Commander(endpoint)
    yield c
    c.close()


def wait_running(li: Listener, timeout_s: float = 20.0) -> None:
    wait_until(lambda: li.n_states() > 10, timeout_s, "joint state from the gateway")


def wait_status(li: Listener, predicate, timeout_s: float, what: str) -> tuple[str, dict]:
    wait_until(lambda: (st := li.status()) is not None and predicate(*st), timeout_s, what)
    return li.status()


def report_of(log: Path) -> dict:
    lines = [ln for ln in log.read_text().splitlines() if ln.startswith("fasm ur-gateway: report ")]
    assert lines, log.read_text()
    return json.loads(lines[-1][len("fasm ur-gateway: report "):])


def speedj_counts(emu: EmulatorProcess) -> tuple[int, int]:
    c = emu.status()["counters"]
    return c["speedj_received"], c["speedj_motion_received"]


def wait_emulator_qd(emu: EmulatorProcess, qd, timeout_s: float, what: str, abs_tol: float = 1e-6) -> None:
    wait_until(lambda: np.allclose(emu.status()["qd"], qd, atol=abs_tol), timeout_s, what)


# ----------------------------------------------------------------------------------------------- a
def test_state_flows_at_the_robot_rate_with_the_robots_q(endpoint, emu, listener, tmp_path):
    q_set = [0.1, -1.2, 1.3, -1.4, -1.5, 0.6]
    emu.control("set_q " + " ".join(map(str, q_set)))
    with gateway(endpoint, emu, tmp_path) as (proc, log):
        wait_running(listener)
        time.sleep(0.3)
        t0 = time.monotonic()
        time.sleep(2.0)
        window = listener.states_since(t0)
        rate = len(window) / (time.monotonic() - t0)
        assert 500 * 0.85 <= rate <= 500 * 1.15, rate
        seqs = [m.seq for m in window]
        ts = np.array([m.t_s for m in window])
        assert all(b > a for a, b in zip(seqs, seqs[1:]))
        steps = np.diff(ts)
        assert np.all(steps > 0) and np.median(steps) == pytest.approx(0.002, abs=1e-6)  # the robot's clock ...
        assert abs(ts[-1] - time.time()) < 0.5 and ts[0] > 1.5e9  # ... mapped onto the host's (Unix time)
        st = emu.status()
        last = listener.last_state()
        assert np.array_equal(last.q_rad, st["q"]) and last.q_rad == pytest.approx(q_set)
        assert np.array_equal(last.qd_rad_s, np.zeros(6))
        state, status = wait_status(listener, lambda s, p: p["states_published"] > 0, 2.0, "a status")
        assert state == "holding" and status["state_fresh"] and status["safety_mode"] == 1
    rep = report_of(log)
    assert rep["commands_sent"] == 0 and rep["states_published"] > 900


# ----------------------------------------------------------------------------------------------- b
def test_commands_move_the_arm_and_stop_when_they_stop_or_the_controller_goes(endpoint, emu, listener, tmp_path):
    with gateway(endpoint, emu, tmp_path, "--command-timeout-s", "0.1") as (proc, log):
        wait_running(listener)
        cmd = Commander(endpoint, token=True)
        try:
            cmd.velocity = QD
            wait_emulator_qd(emu, QD, 5.0, "the arm at the commanded velocity")
            st0 = emu.status()
            time.sleep(0.5)
            st1 = emu.status()
            moved = (np.array(st1["q"]) - np.array(st0["q"])) / (st1["timestamp"] - st0["timestamp"])
            assert moved == pytest.approx(QD, abs=0.01)  # displacement / robot time = the commanded velocity
            assert listener.last_state().qd_rad_s == pytest.approx(QD, abs=1e-9)
            assert [c["acceleration"] for c in st1["commands"] if c.get("name") == "speedJ"][-1] == 1.4
            # commands stop: the gateway stops the arm within command_timeout + braking (0.2 rad/s at 10 rad/s^2)
            # + a margin for the poll loop, the router and this test's own polling
            cmd.velocity = None
            time.sleep(0.01)
            t_last = cmd.last_put
            wait_emulator_qd(emu, [0.0] * 6, 2.0, "the arm stopped")
            assert time.monotonic() - t_last < 0.1 + 0.02 + 0.15
            zero = [c for c in emu.status()["commands"] if c.get("name") == "speedJ" and not any(c["qd"])]
            assert zero and zero[-1]["acceleration"] == pytest.approx(10.0)  # the gateway's stop: speedJ(0, 10)
            state, status = wait_status(listener, lambda s, p: p["stops"].get("command_stale", 0) >= 1, 5.0,
                                        "the stale-command stop in the status")
            assert state == "holding"
            # the controller's liveliness token goes: the arm stops at once although commands keep coming
            cmd.velocity = QD
            wait_emulator_qd(emu, QD, 5.0, "the arm moving again")
            cmd.token.undeclare()
            cmd.token = None
            t = time.monotonic()
            wait_emulator_qd(emu, [0.0] * 6, 2.0, "the arm stopped after the controller's token went")
            assert time.monotonic() - t < 0.1  # well before the command timeout could have fired
            state, status = wait_status(listener, lambda s, p: p["refused"].get("controller_gone", 0) > 10, 5.0,
                                        "commands refused while the controller is gone")
            assert state == "controller gone" and status["stops"]["controller_gone"] >= 1
        finally:
            cmd.close()
    rep = report_of(log)
    # the commands reached speedJ by the hundred (at 500 Hz a load can halve how many this test puts), as the
    # robot saw them: the emulator counts the speedJ with motion it took
    assert rep["commands_sent"] > 100 and emu.status()["counters"]["speedj_motion_received"] > 100, rep
    assert rep["stops"]["command_stale"] >= 1


# ----------------------------------------------------------------------------------------------- c
def test_freeze_and_drop_stop_fresh_state_and_the_gateway_recovers(endpoint, emu, listener, commander, tmp_path):
    with gateway(endpoint, emu, tmp_path) as (proc, log):
        wait_running(listener)
        commander.velocity = QD
        wait_emulator_qd(emu, QD, 5.0, "the arm moving")
        # freeze: sockets open, nothing sent or read
        emu.control("freeze")
        time.sleep(0.1)
        n_frozen = listener.n_states()
        time.sleep(1.0)
        assert listener.n_states() == n_frozen  # no state published as fresh while the robot's clock is frozen
        state, status = wait_status(listener, lambda s, p: not p["state_fresh"], 2.0, "stale state reported")
        assert state == "robot state stale" and status["stops"]["state_stale"] >= 1
        assert status["refused"].get("state_stale", 0) > 100  # the commands kept coming and were refused
        assert emu.status()["qd"] == [0.0] * 6  # the robot-side watchdog stopped the arm meanwhile
        emu.control("resume")
        wait_until(lambda: listener.n_states() > n_frozen + 100, 5.0, "state flowing again after resume")
        wait_emulator_qd(emu, QD, 10.0, "commands moving the arm again (the control script re-armed)")
        # drop: every connection closed, connects refused (here with the arm at rest; drops while commanding, which
        # crash ur_rtde's process now and then, are tests/test_ur_gateway_link.py's)
        commander.velocity = None
        wait_emulator_qd(emu, [0.0] * 6, 2.0, "the arm stopped before the drop")
        emu.control("drop")
        time.sleep(0.2)
        n_dropped = listener.n_states()
        time.sleep(0.8)
        assert listener.n_states() == n_dropped
        state, status = wait_status(listener, lambda s, p: p["link"].get("lost", 0) >= 1, 3.0, "lost link reported")
        assert state in ("link down", "robot state stale")
        emu.control("resume")
        wait_status(listener, lambda s, p: p["link"].get("reconnected", 0) >= 1, 10.0, "reconnection reported")
        wait_until(lambda: listener.n_states() > n_dropped + 100, 5.0, "state flowing after the reconnection")
        commander.velocity = QD
        wait_emulator_qd(emu, QD, 10.0, "commands moving the arm after the reconnection")
        seqs = [m.seq for m in listener.states_since(0.0)]
        ts = [m.t_s for m in listener.states_since(0.0)]
        assert all(b > a for a, b in zip(seqs, seqs[1:])) and all(b > a for a, b in zip(ts, ts[1:]))
        # t_s is the host clock on the new link too: its offset was estimated again when it came
        assert abs(listener.last_state().t_s - time.time()) < 0.5
    text = log.read_text()
    assert "robot state stale" in text and "RTDE link lost" in text and "RTDE link reconnected" in text
    rep = report_of(log)
    assert rep["link"]["lost"] >= 1 and rep["link"]["reconnected"] >= 1
    assert rep["clock_estimates"] >= 2 and rep["link_epoch"] >= 2 and len(rep["resumes"]) >= 2


# ----------------------------------------------------------------------------------------------- d
def fault_while_moving(emu, listener, commander, control: str, fault: str):
    """The arm moving at QD under the gateway's commands, then the emulator's `control` fault: the gateway's state
    and status once its status reports `fault`."""
    wait_running(listener)
    commander.velocity = QD
    wait_emulator_qd(emu, QD, 5.0, "the arm moving")
    emu.control(control)
    return wait_status(listener, lambda s, p: p["fault"] == fault, 2.0, "the fault reported")


def test_protective_stop_halts_commanding_and_is_reported(endpoint, emu, listener, commander, tmp_path):
    with gateway(endpoint, emu, tmp_path) as (proc, log):
        state, status = fault_while_moving(emu, listener, commander, "protective_stop", "safety_mode")
        assert status["safety_mode"] == 3 and state == "robot not ready (safety_mode)"
        before = speedj_counts(emu)
        time.sleep(0.5)  # commands keep coming at 500 Hz
        assert speedj_counts(emu) == before  # not one speedJ reached the robot
        st = emu.status()
        assert st["qd"] == [0.0] * 6 and st["safety_mode"] == 3
        state, status = wait_status(listener, lambda s, p: p["refused"].get("safety_mode", 0) > 100, 2.0,
                                    "the refused commands counted")
        assert status["stops"]["fault"] >= 1
        # the operator clears the stop: the gateway re-uploads the control script and commanding resumes
        emu.control("clear")
        wait_emulator_qd(emu, QD, 10.0, "commands moving the arm after the protective stop was cleared")
    assert "protective stop" in log.read_text()


def test_a_speed_slider_below_full_speed_stops_commanding_until_it_is_back(endpoint, emu, listener, commander,
                                                                           tmp_path):
    """The arm would follow speedJ at half the velocity the controller plans with: no command moves it."""
    with gateway(endpoint, emu, tmp_path) as (proc, log):
        state, status = fault_while_moving(emu, listener, commander, "speed_scaling 0.5", "speed_scaling")
        assert state == "robot not ready (speed_scaling)" and status["hold"] == "speed_scaled"
        wait_emulator_qd(emu, [0.0] * 6, 2.0, "the arm stopped")
        before = speedj_counts(emu)
        time.sleep(0.3)  # commands keep coming at 500 Hz
        # not one of them reached the robot: no speedJ that moves (the gateway's stop, a speedJ of zeros, may come
        # again while the fault holds)
        assert speedj_counts(emu)[1] == before[1], (before, speedj_counts(emu))
        emu.control("speed_scaling 1.0")
        wait_emulator_qd(emu, QD, 5.0, "commands moving the arm once the slider is back at 100 %")
    assert "speed scaling 50 %" in log.read_text()


# ----------------------------------------------------------------------------------------------- e
def test_fast_commands_are_scaled_and_nan_commands_never_reach_speedj(endpoint, emu, listener, commander, tmp_path):
    with gateway(endpoint, emu, tmp_path, "--max-speed-rad-s", "0.5") as (proc, log):
        wait_running(listener)
        t0 = time.monotonic()
        commander.velocity = [2.0, -1.0, 0.0, 0.0, 0.0, 0.5]  # 4 x the limit: scaled to [0.5, -0.25, 0, 0, 0, 0.125]
        wait_emulator_qd(emu, [0.5, -0.25, 0.0, 0.0, 0.0, 0.125], 5.0, "the arm at the scaled velocity")
        peaks = [np.max(np.abs(emu.status()["qd"])) for _ in range(20)]
        time.sleep(0.3)
        commander.velocity = None
        wait_emulator_qd(emu, [0.0] * 6, 2.0, "the arm stopped")
        qd_seen = np.array([m.qd_rad_s for m in listener.states_since(t0)])
        assert max(peaks) <= 0.5 + 1e-9 and np.abs(qd_seen).max() <= 0.5 + 1e-9
        sent = [c["qd"] for c in emu.status()["commands"] if c.get("name") == "speedJ"]
        assert sent and max(max(abs(v) for v in qd) for qd in sent) <= 0.5 + 1e-12
        _, status = wait_status(listener, lambda s, p: p["limited"] > 100, 2.0, "limited commands counted")
        # NaN, infinite and wrong-length commands: dropped, counted, never a speedJ
        time.sleep(0.2)
        before = speedj_counts(emu)
        nan = JointVelocityCommand(1, 0.0, 0, np.array([np.nan, 0, 0, 0, 0, 0])).encode()
        inf = JointVelocityCommand(2, 0.0, 0, np.array([0, 0, np.inf, 0, 0, 0])).encode()
        short = JointVelocityCommand(3, 0.0, 0, np.array([0.1, 0, 0, 0, 0])).encode()
        for payload in (nan, inf, short):
            commander.put_raw(payload, 50)
        _, status = wait_status(listener, lambda s, p: p["dropped"].get("bad JointVelocityCommand", 0) >= 150, 3.0,
                                "the malformed commands counted")
        assert speedj_counts(emu) == before and emu.status()["qd"] == [0.0] * 6
    assert report_of(log)["limited"] > 100


# ----------------------------------------------------------------------------------------------- f
def test_dry_run_streams_state_and_never_commands_the_robot(endpoint, emu, listener, commander, tmp_path):
    q_before = emu.status()["q"]
    with gateway(endpoint, emu, tmp_path, "--dry-run") as (proc, log):
        wait_running(listener)
        commander.velocity = QD
        _, status = wait_status(listener, lambda s, p: p["dry_run_commands"] > 200, 5.0, "commands logged")
        commander.velocity = None
        st = emu.status()
        c = st["counters"]
        assert c["scripts_received"] == 0 and c["script_connections"] == 0 and st["program"] is None  # no script
        assert c["speedj_received"] == 0 and st["q"] == q_before and st["qd"] == [0.0] * 6
        assert c["input_recipes"] == 0 and c["inputs_received"] == 0  # not one RTDE input: no kick, no stop either
        assert c["rtde_connections"] >= 1 and c["packages_sent"] > 200  # while the state streamed
        assert listener.last_state().q_rad == pytest.approx(q_before)
    rep = report_of(log)
    assert rep["dry_run"] and rep["dry_run_commands"] > 200 and rep["commands_sent"] == rep["dry_run_commands"]
    assert "DRY RUN" in log.read_text()


# ----------------------------------------------------------------------------------------------- g
def obstacle_free_scenario(path: Path, leg_s: float) -> Path:
    """exp1-large-fast without its obstacle (nobody publishes measurements without the sim), one short leg, and a
    plant like the emulator's arm (no delay or lag, speedJ's 1.4 rad/s^2) for the kinematic simulator's run."""
    import importlib.resources

    text = (importlib.resources.files("fasm.scenarios") / "exp1-large-fast.toml").read_text()
    blocks, current = [], []
    for line in text.splitlines():
        if line.startswith("["):
            blocks.append(current)
            current = []
        current.append(line)
    blocks.append(current)
    kept = [b for b in blocks if not (b and b[0].strip() == "[[obstacles]]")]
    out = "\n".join("\n".join(b) for b in kept) + "\n"
    out = out.replace('name = "exp1-large-fast"', 'name = "exp1-free-short"')
    out = out.replace("duration_s = 45.0", f"duration_s = {leg_s}")
    out = out.replace("delay_s = 0.08", "delay_s = 0.0").replace("lag_s = 0.03", "lag_s = 0.0")
    out = out.replace("accel_limit_rad_s2 = 4.0", "accel_limit_rad_s2 = 1.4")
    assert "[[obstacles]]" not in out and f"duration_s = {leg_s}" in out and "delay_s = 0.0" in out
    path.write_text(out)
    return path


@pytest.mark.flaky(reruns=2)  # wall-clock rates and latencies on a shared 2-core machine: rerun, never loosened
def test_end_to_end_the_arm_follows_the_fasm_commands_like_the_simulator(tmp_path):
    """`fasm up SCENARIO --plant ur --robot-ip EMU` (shared.stack.up): router, recorder, observer, controller and
    the gateway against the emulator; the end-effector path matches the kinematic simulator's run of the same
    obstacle-free scenario within a few cm."""
    from fasm.robot import ur5
    from fasm.scenario import load_scenario
    from fasm.evaluation.experiment import simulate
    from fasm.scenario import initial_configuration
    from fasm.evaluation.launcher import UpSettings, free_port, up

    leg_s = 7.0
    toml = obstacle_free_scenario(tmp_path / "exp1-free-short.toml", leg_s)
    scenario = load_scenario(str(toml))
    robot = ur5()
    q0 = initial_configuration(scenario, robot)
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    got: dict = {}

    def listen() -> None:  # connect as soon as `up` has its router, before the gateway publishes anything
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and "listener" not in got:
            try:
                got["listener"] = Listener(ep)
            except Exception:  # noqa: BLE001 - the router is not up yet
                time.sleep(0.05)

    emu = start_emulator(("--q0-rad", *map(repr, q0.tolist())))
    try:  # the emulator stands in for a real-time controller: let it win the CPU against the six stack processes
        os.setpriority(os.PRIO_PROCESS, emu.proc.pid, -10)
    except OSError:
        pass
    thread = threading.Thread(target=listen, daemon=True)
    thread.start()
    try:
        assert emu.status()["q"] == pytest.approx(q0.tolist())
        t0, wall_start = time.monotonic(), time.time()
        metrics = up(UpSettings(str(toml), plant="ur", lockstep=True, figures=False, out=tmp_path / "up", robot_ip=emu.ip,
                                port=port, timeout_s=75.0))
        wall = time.monotonic() - t0
        thread.join(1.0)
        li = got["listener"]
        states = li.states_since(0.0)
        final_emu = emu.status()
    finally:
        if "listener" in got:
            got["listener"].close()
        emu.stop()
    logs = {p.stem: p.read_text() for p in (tmp_path / "up").glob("*.log")}
    assert "sim" not in logs and {"router", "recorder", "observer", "controller", "ur-gateway"} <= set(logs)
    gw_log = logs["ur-gateway"]
    assert "the arm stands at the scenario's start pose" in gw_log and "done after" in gw_log
    rep = json.loads(next(ln for ln in gw_log.splitlines() if ln.startswith("fasm ur-gateway: report "))
                     [len("fasm ur-gateway: report "):])
    # the recorder judged the run like `fasm experiment`
    assert metrics["states"] > 0.5 * 500 * leg_s, (metrics["states"], gw_log)
    assert metrics["infeasible_steps"] == 0 and metrics["max_abs_joint_velocity"] <= 0.6 + 1e-9
    # The controller plans at its rate, 1 / ts_s = 25 Hz; on a loaded 2-core machine some periods are lost (and a
    # stall past the robot-side watchdog costs a script re-upload), so the count says more about the machine than the
    # gateway. At least three quarters of the periods' commands: the path below is what the test is about.
    assert rep["commands_sent"] > 0.75 * 25 * leg_s, rep
    assert final_emu["qd"] == [0.0] * 6  # stopped at the end of the run
    # the arm followed the controller: its end-effector path against the kinematic simulator's run
    t = np.array([m.t_s for m in states])
    q = np.array([m.q_rad for m in states])
    qd = np.array([m.qd_rad_s for m in states])
    assert wall_start <= t[0] <= wall_start + wall  # the host clock (Unix time), not the robot's uptime
    t = t - t[0]
    assert q[0] == pytest.approx(q0, abs=1e-9)  # the first sample, at the start pose
    moving = np.flatnonzero(np.any(qd != 0.0, axis=1))
    t_start = t[moving[0]] - 0.002  # the first period with a velocity: the first speedJ arrived just before
    # The controller answered the first states at once, not after a wait (the kernels' compile alone takes
    # seconds). Under the suite's load the first speedJ has come as late as 0.116 s in; 0.25 s leaves room for that.
    assert t_start < 0.25, t_start
    sim = simulate(scenario, robot)
    horizon = leg_s - 0.5
    sel = sim.t_s <= horizon
    ee_sim = sim.ee_pos_W[sel]
    every = max(1, len(t) // 700)
    ee_ur = np.array([robot.kinematics(qq).ee_pos_W for qq in q[::every]])
    t_ur = t[::every] - t_start
    # (1) the shape: every end-effector position of the UR run lies near the simulator's path. Timing-free: on a
    # loaded machine the realtime stack stalls now and then (the gateway stops the arm on stale commands or
    # state, then resumes), which delays the run but keeps it on the path.
    fine = np.concatenate([np.linspace(a, b, 20, endpoint=False) for a, b in zip(ee_sim[:-1], ee_sim[1:])] + [ee_sim[-1:]])
    off_path = np.array([np.min(np.linalg.norm(fine - p, axis=1)) for p in ee_ur[t_ur <= horizon]])
    # (2) the timing: the end-effector position at matched times after the start of motion
    at = [np.argmin(np.abs(t_ur - ts)) for ts in sim.t_s[sel]]
    err_t = np.linalg.norm(ee_ur[at] - ee_sim, axis=1)
    # (3) the progress: how far along the simulator's path the UR run got by the horizon
    path_len = float(np.sum(np.linalg.norm(np.diff(ee_sim, axis=0), axis=1)))
    ur_len = float(np.sum(np.linalg.norm(np.diff(ee_ur[t_ur <= horizon], axis=0), axis=1)))
    print(f"end to end: {wall:.1f} s wall, {len(states)} states heard, gateway report {rep}; path {path_len:.3f} m "
          f"(UR run {ur_len:.3f} m); off the path: median {np.median(off_path) * 100:.2f} cm, max "
          f"{off_path.max() * 100:.2f} cm; at matched times: median {np.median(err_t) * 100:.2f} cm, max "
          f"{err_t.max() * 100:.2f} cm, at {horizon} s {err_t[-1] * 100:.2f} cm")
    assert path_len > 0.5  # it moved most of the way to B
    assert off_path.max() < 0.02, off_path.max()  # on the simulator's path within 2 cm (typically < 0.5 cm)
    # it got as far: matched in time the positions differ by the stalls' delay (a few cm at 0.1 m/s), and at the
    # horizon, where the arm slows down towards B, by less
    assert ur_len > 0.85 * path_len and err_t[-1] < 0.05, (ur_len, path_len, err_t[-1])
    assert np.median(err_t) < 0.06, np.median(err_t)


def test_up_with_a_ur_runs_the_controller_on_the_wall_clock_and_no_sim():
    from fasm.evaluation.launcher import UpSettings, service_commands

    cmds = service_commands(UpSettings("exp1-large-fast", plant="ur", robot_ip="127.0.0.3"), "tcp/127.0.0.1:1")
    assert "sim" not in cmds and cmds["ur-gateway"][1] == "gateway"
    assert "--realtime" in cmds["controller"][0] and "--lockstep" not in cmds["controller"][0]
    argv = cmds["ur-gateway"][0]
    assert argv[argv.index("--robot-ip") + 1] == "127.0.0.3" and argv[argv.index("ur-gateway") + 1] == "out/up/scenario.toml"


def test_bench_gateway_reports_the_command_to_speedj_latency(tmp_path):
    from fasm.evaluation.gateway_bench import bench_gateway

    ip = next(f"127.0.0.{n}" for n in range(60 + os.getpid() % 40, 250, 7))  # not the other tests' emulators
    rep = bench_gateway(2.0, ip, tmp_path / "bench")
    lat = rep["command_to_speedj_ms"]
    assert lat["n"] > 500 and 0 < lat["median"] <= lat["p99"] <= lat["max"]
    assert rep["commands_sent"] == lat["n"] and rep["client_sent"] >= rep["commands_received"] > 500
    assert (tmp_path / "bench" / "ur-gateway.log").is_file()


def test_gateway_refuses_a_start_pose_other_than_the_scenarios(endpoint, emu, tmp_path):
    """With a scenario the arm must stand at its start pose: the gateway never moves it there itself."""
    log = tmp_path / "ur-gateway.log"
    proc = spawn(FASM + ["ur-gateway", "exp1-large-fast", "--robot-ip", emu.ip, "--connect", endpoint],
                 "gateway", log)
    try:
        assert proc.wait(timeout=30) == 1
    finally:
        stop([proc])
    text = log.read_text()
    assert "error: the arm is at q=" in text and "move the arm to the start pose first" in text
    assert emu.status()["counters"]["speedj_motion_received"] == 0  # only its stops (speedJ(0)) reached the robot
