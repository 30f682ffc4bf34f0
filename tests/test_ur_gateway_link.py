"""The gateway survives its link: 50 link drops injected by the UR emulator while a controller commands.

Processes: a Zenoh router, the emulator, `fasm ur-gateway` (which runs ur_rtde in its own supervised child); this
process commands as "controller" at 500 Hz and reads the gateway's status as "operator". Per drop the emulator
measures (robot time) the drop, the arm's command to rest, the reconnection and the first non-zero speedJ after it;
the gateway's status says when the checks on each new link passed (robot time too).
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from fasm.keys import Keys
from fasm.messages import JointVelocityCommand, ServiceStatus
from stack_helpers import FASM, client, router, spawn, start_emulator, stop, time_limit, wait_until

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`


KEYS = Keys("ur5")
N_DROPS = 50
DROP_S = 0.15
REST_WITHIN_S = 0.1
SPEED = 0.1  # rad/s on joints 0 and 5, its sign alternating per drop (the arm goes back and forth)
POSE_FAULT_AT = (17, 37)  # drops during which the arm is moved: motion must wait until it is back
SAFETY_FAULT_AT = (9, 29)  # drops during which a protective stop comes: motion must wait until it is cleared


class Operator:
    """The gateway's latest status."""

    def __init__(self, ep: str) -> None:
        self.session = client(ep, "operator")
        self.lock = threading.Lock()
        self.latest: tuple[str, dict] | None = None
        self.session.declare_subscriber(KEYS.status("ur-gateway"), self._on_status)

    def _on_status(self, sample) -> None:
        st = ServiceStatus.decode(sample.payload.to_bytes())
        with self.lock:
            self.latest = (st.state, json.loads(st.dropped_json))

    def status(self) -> tuple[str, dict] | None:
        with self.lock:
            return self.latest


class Controller:
    """JointVelocityCommand at 500 Hz, with the controller's liveliness token."""

    def __init__(self, ep: str) -> None:
        self.session = client(ep, "controller")
        self.pub = self.session.declare_publisher(KEYS.command)
        self.token = self.session.liveliness().declare_token(KEYS.alive("controller"))
        self.velocity = np.zeros(6)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq, next_t = 0, time.perf_counter()
        while not self._stop.is_set():
            seq += 1
            self.pub.put(JointVelocityCommand(seq, 0.0, 0, self.velocity.copy()).encode())
            next_t += 0.002
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                next_t = time.perf_counter()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.token.undeclare()
        self.session.close()


def test_fifty_link_drops_while_commanding(tmp_path: Path):
    (tmp_path / "router").mkdir()
    with time_limit(150), router(tmp_path / "router") as ep:
        emu = start_emulator(first_octet=40)
        try:
            os.setpriority(os.PRIO_PROCESS, emu.proc.pid, -10)  # it stands in for a real-time controller
        except OSError:
            pass
        log = tmp_path / "ur-gateway.log"
        gw = spawn(FASM + ["ur-gateway", "--robot-ip", emu.ip, "--connect", ep], "gateway", log)
        op = Operator(ep)
        ctl = None
        t_start = time.monotonic()
        try:
            wait_until(lambda: (st := op.status()) is not None and st[1].get("state_fresh"), 20.0,
                       "the gateway streaming")
            ctl = Controller(ep)
            gw_pid = gw.pid
            link_pids = set()
            for i in range(N_DROPS):
                v = np.zeros(6)
                v[0] = v[5] = SPEED if i % 2 == 0 else -SPEED
                ctl.velocity = v
                wait_until(lambda: np.allclose(emu.status()["qd"], v, atol=1e-9), 10.0,
                           f"the arm moving before drop {i + 1} ({op.status()})")
                link_pids.add(op.status()[1].get("link_process_pid"))
                emu.control(f"drop-link {DROP_S}")
                if i in SAFETY_FAULT_AT or i in POSE_FAULT_AT:  # once the arm rests (the measurement stands)
                    wait_until(lambda: emu.status()["link_drops"][-1]["t_rest"] is not None, 1.0, "the arm at rest")
                if i in SAFETY_FAULT_AT:
                    emu.control("protective_stop")
                if i in POSE_FAULT_AT:
                    q_drop = emu.status()["q"]
                    emu.control("set_q " + " ".join(str(x + 0.3) for x in q_drop))
                if i in SAFETY_FAULT_AT or i in POSE_FAULT_AT:
                    # the robot does not pass its checks after the drop: no motion while it does not. In a
                    # protective stop the control script cannot start (the link stays down); a moved arm is seen
                    # on the new link
                    wait_until(lambda: emu.status()["link_drops"][-1]["t_back"] is not None, 2.0, "the drop's end")
                    if i in POSE_FAULT_AT:
                        wait_until(lambda: (st := op.status()) is not None and st[1].get("resume_pending") ==
                                   "pose_moved", 10.0, f"the gateway holding the moved arm after drop {i + 1}")
                    time.sleep(0.5)
                    d = emu.status()["link_drops"][-1]
                    assert d["t_first_motion"] is None and d["t_first_motion_input"] is None, d
                    emu.control("clear" if i in SAFETY_FAULT_AT else "set_q " + " ".join(map(str, q_drop)))
                assert gw.poll() is None, log.read_text()[-3000:]
            wait_until(lambda: emu.status()["link_drops"][-1]["t_first_motion"] is not None, 10.0,
                       "motion after the last drop")
            ctl.velocity = np.zeros(6)
            elapsed = time.monotonic() - t_start
            st = emu.status()
            heard: list = []  # the gateway's status goes out at its own pace: wait until it holds the last resume

            def last_resume_heard() -> bool:
                heard[:] = [op.status()[1]]
                return any(r["checks_passed_robot_s"] >= st["link_drops"][-1]["t_back"] for r in heard[0]["resumes"])

            wait_until(last_resume_heard, 5.0, "the gateway's status to report its last resume")
            status = heard[0]
            assert gw.poll() is None and gw.pid == gw_pid  # the gateway process never exited
        finally:
            if ctl is not None:
                ctl.close()
            op.session.close()
            codes = stop([gw])
            emu.stop()
        text = log.read_text()
        assert codes == [0], text[-3000:]
    drops = st["link_drops"][-N_DROPS:]
    assert len(drops) == N_DROPS and all(d["moving"] for d in drops)
    rest = np.array([d["drop_to_rest_s"] for d in drops])
    print(f"{N_DROPS} link drops in {elapsed:.1f} s: drop to rest median {1e3 * np.median(rest):.1f} ms, max "
          f"{1e3 * rest.max():.1f} ms, by {sorted({d['rest_by'] for d in drops})}; link processes {len(link_pids)}")
    assert np.all(rest <= REST_WITHIN_S), [(d["n"], d["drop_to_rest_s"], d["rest_by"]) for d in drops]
    # motion resumed on every new link, and only after the gateway's checks on it passed (both in robot time)
    resumes = sorted(r["checks_passed_robot_s"] for r in status["resumes"])
    early = []
    for d in drops:
        assert d["t_reconnect"] is not None and d["t_first_motion"] is not None, d
        passed = [t for t in resumes if t >= d["t_back"]]
        assert passed, (d, resumes)
        if not (d["t_first_motion_input"] >= passed[0] and d["t_first_motion"] >= passed[0]):
            early.append((d, passed[0]))
    assert not early, (early, status["resumes"])
    assert status["link"]["lost"] >= N_DROPS and status["link"]["reconnected"] >= N_DROPS
    assert len(link_pids) == N_DROPS  # a fresh link process after every drop
    assert "was it moved while the link was down" in text


def test_a_crashed_or_hung_link_process_is_replaced_and_motion_waits_for_the_checks(tmp_path: Path):
    """The real link process (ur_rtde inside) killed by SIGSEGV, then stopped (SIGSTOP: silent, as if hung holding
    the GIL): the gateway replaces it each time and commands move the arm again only after the new link's checks."""
    import signal

    (tmp_path / "router").mkdir()
    with time_limit(60), router(tmp_path / "router") as ep:
        emu = start_emulator(first_octet=40)
        log = tmp_path / "ur-gateway.log"
        gw = spawn(FASM + ["ur-gateway", "--robot-ip", emu.ip, "--connect", ep], "gateway", log)
        op = Operator(ep)
        ctl = None
        try:
            wait_until(lambda: (st := op.status()) is not None and st[1].get("state_fresh"), 20.0,
                       "the gateway streaming")
            ctl = Controller(ep)
            v = np.array([SPEED, 0, 0, 0, 0, 0.0])
            for sig, kind in ((signal.SIGSEGV, "child_crashed"), (signal.SIGSTOP, "child_hung")):
                ctl.velocity = v
                wait_until(lambda: np.allclose(emu.status()["qd"], v, atol=1e-9), 10.0, "the arm moving")
                _, status = op.status()
                pid, epoch = status["link_process_pid"], status["link_epoch"]
                t_kill = emu.status()["timestamp"]
                os.kill(pid, sig)
                wait_until(lambda: (st := op.status()) is not None and st[1]["link_epoch"] > epoch
                           and not st[1]["resume_pending"] and st[1]["state_fresh"], 15.0,
                           f"a new link after {sig.name} ({op.status()})")
                _, status = op.status()
                assert status["link"][kind] >= 1 and status["link_process_pid"] != pid
                wait_until(lambda: np.allclose(emu.status()["qd"], v, atol=1e-9), 10.0, "the arm moving again")
                # in between, the arm was commanded to rest (the robot-side watchdog, or the new link's speedJ(0)
                # when that came sooner) before any motion
                after = [c for c in emu.status()["commands"] if c["t"] >= t_kill]
                first_motion = next(i for i, c in enumerate(after) if c.get("name") == "speedJ" and any(c["qd"]))
                assert any("watchdog" in c.get("event", "") or "terminated" in c.get("event", "")
                           or (c.get("name") == "speedJ" and not any(c["qd"])) for c in after[:first_motion]), after
                assert gw.poll() is None
                v = -v
        finally:
            if ctl is not None:
                ctl.close()
            op.session.close()
            codes = stop([gw])
            emu.stop()
        text = log.read_text()
        assert codes == [0], text[-3000:]
    assert "the link process died (signal 11 (SIGSEGV))" in text and "the link process sent nothing for" in text
    assert text.count("commands move the arm again") >= 2
