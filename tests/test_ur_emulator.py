"""The UR emulator as a real process on 127.0.0.2, driven by the unmodified ur_rtde 1.6.5 and by raw sockets.

ur_rtde runs only in child processes (its constructors hold the GIL and can hang for ever), each under a
subprocess timeout; the tests themselves sit under `signal.alarm`. Every test gets a fresh emulator.
"""

from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import sys
import textwrap
import time

import pytest

from fasm.ur_emulator.process import EmulatorProcess, main as emulator_main, send_control
from stack_helpers import time_limit

pytestmark = pytest.mark.wall_clock  # real time and other processes: the serial phase of `make test`


TEST_TIMEOUT_S = 30
PREFERRED_IP = "127.0.0.2"


@pytest.fixture(autouse=True)
def hard_timeout():
    """Fail any test that runs longer than TEST_TIMEOUT_S (the Python parts; children have their own timeouts)."""
    with time_limit(TEST_TIMEOUT_S):
        yield


def _start_emulator(preferred: str) -> EmulatorProcess:
    """An emulator on `preferred`, or on another 127.0.0.x when that one's ports are taken (a parallel run)."""
    candidates = [preferred] + [f"127.0.0.{n}" for n in range(100 + os.getpid() % 50, 256, 17)]
    last = None
    for ip in candidates:
        try:
            return EmulatorProcess(ip).start(timeout_s=10.0)
        except RuntimeError as e:
            last = e
    raise RuntimeError(f"no loopback address to run the emulator on: {last}")


@pytest.fixture
def emu():
    e = _start_emulator(PREFERRED_IP)
    yield e
    e.stop()


def run_child(code: str, emu: EmulatorProcess, timeout_s: float = 20.0) -> dict:
    """Run `code` in a fresh interpreter (ur_rtde lives there); it must print one JSON object as its last line."""
    prelude = textwrap.dedent(f"""
        import json, math, sys, time
        from fasm.ur_emulator.process import send_control
        IP = {emu.ip!r}
        def ctl(cmd):
            return send_control(IP, cmd, {emu.control_port})
        def status():
            return json.loads(ctl("status"))
    """)
    try:
        proc = subprocess.run([sys.executable, "-c", prelude + textwrap.dedent(code)], capture_output=True, text=True,
                              timeout=timeout_s)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"ur_rtde child did not finish within {timeout_s} s; stdout: {e.stdout!r} stderr: {e.stderr!r}")
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        pytest.fail(f"ur_rtde child failed (rc {proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return json.loads(lines[-1])


# ------------------------------------------------------------------------------------------ the wire, raw
def _rtde(sock: socket.socket, ptype: str, payload: bytes = b"") -> tuple[int, bytes]:
    sock.sendall(struct.pack(">HB", len(payload) + 3, ord(ptype)) + payload)
    return _rtde_read(sock)


def _rtde_read(sock: socket.socket) -> tuple[int, bytes]:
    def exact(n):
        data = b""
        while len(data) < n:
            chunk = sock.recv(n - len(data))
            assert chunk, "emulator closed the RTDE connection"
            data += chunk
        return data

    size, ptype = struct.unpack(">HB", exact(3))
    return ptype, exact(size - 3)


def test_rtde_wire_protocol(emu):
    with socket.create_connection((emu.ip, 30004), timeout=2.0) as s:
        assert _rtde(s, "V", struct.pack(">H", 2)) == (ord("V"), b"\x01")
        ptype, body = _rtde(s, "v")
        assert ptype == ord("v") and struct.unpack(">IIII", body)[0] == 5  # an e-Series: ur_rtde picks 500 Hz
        # an unknown name makes the output recipe invalid (id 0) and is reported NOT_FOUND
        ptype, body = _rtde(s, "O", struct.pack(">d", 500.0) + b"timestamp,no_such_variable,")
        assert body[0] == 0 and body[1:].decode() == "DOUBLE,NOT_FOUND"
        ptype, body = _rtde(s, "O", struct.pack(">d", 500.0) + b"timestamp,actual_q,safety_mode,runtime_state,")
        assert body[0] == 1 and body[1:].decode() == "DOUBLE,VECTOR6D,INT32,UINT32"
        # input recipes are numbered 1, 2, ... in request order; an invalid one gets 0 and does not use a number
        assert _rtde(s, "I", b"input_int_register_0,input_double_register_0,")[1] == b"\x01INT32,DOUBLE"
        assert _rtde(s, "I", b"input_int_register_0,bogus,")[1] == b"\x00INT32,NOT_FOUND"
        assert _rtde(s, "I", b"input_int_register_0,")[1] == b"\x02INT32"
        assert _rtde(s, "S") == (ord("S"), b"\x01")
        stamps = []
        t_end = time.monotonic() + 0.3
        while time.monotonic() < t_end:
            ptype, body = _rtde_read(s)
            if ptype == ord("U"):
                assert body[0] == 1 and len(body) == 1 + 8 + 48 + 4 + 4
                stamps.append(struct.unpack_from(">d", body, 1)[0])
        # one package per 2 ms robot period; a CPU-starved emulator skips to the latest (as a loaded controller)
        steps = [(b - a) / 0.002 for a, b in zip(stamps, stamps[1:])]
        assert all(s_ >= 0.999 and abs(s_ - round(s_)) < 1e-3 for s_ in steps)
        assert len(stamps) > 30 and sorted(steps)[len(steps) // 4] == pytest.approx(1.0)
        assert 0.15 < stamps[-1] - stamps[0] < 0.45  # robot time runs at wall-clock pace
        # an input data package lands in the input registers
        s.sendall(struct.pack(">HBBid", 3 + 1 + 12, ord("U"), 1, 0, 0.25))
        s.sendall(struct.pack(">HB", 3, ord("P")))
        while True:
            ptype, body = _rtde_read(s)
            if ptype == ord("P"):
                assert body == b"\x01"
                break
    st = emu.status()
    assert st["counters"]["inputs_received"] == 1 and st["inputs_by_recipe"] == {"1": 1}


def _dashboard(sock_file, cmd: str) -> str:
    sock_file.write(cmd + "\n")
    sock_file.flush()
    return sock_file.readline().strip()


def test_dashboard_answers(emu):
    with socket.create_connection((emu.ip, 29999), timeout=2.0) as s:
        f = s.makefile("rw")
        assert f.readline().startswith("Connected: Universal Robots Dashboard Server")
        assert _dashboard(f, "PolyscopeVersion").startswith("URSoftware 5.")
        assert _dashboard(f, "get serial number").isdigit()
        assert _dashboard(f, "is in remote control") == "true"
        assert _dashboard(f, "robotmode") == "Robotmode: RUNNING"
        assert _dashboard(f, "safetystatus") == "Safetystatus: NORMAL"
        assert _dashboard(f, "power on") == "Powering on"
        assert _dashboard(f, "brake release") == "Brake releasing"
        assert _dashboard(f, "close safety popup") == "closing safety popup"
        assert _dashboard(f, "stop") == "Stopped"
        assert _dashboard(f, "play") == "Failed to execute: play"  # nothing loaded
        emu.control("protective_stop")
        assert _dashboard(f, "safetymode") == "Safetymode: PROTECTIVE_STOP"
        assert _dashboard(f, "unlock protective stop") == "Protective stop releasing"
        assert _dashboard(f, "safetymode") == "Safetymode: NORMAL"
        assert _dashboard(f, "power off") == "Powering off"
        assert _dashboard(f, "robotmode") == "Robotmode: POWER_OFF"
        assert _dashboard(f, "frobnicate").startswith("could not understand")


def test_dashboard_commands_change_the_emulated_robot_as_polyscope_does():
    """In process, no sockets: the answers and what each command does to the modes and the program."""
    from fasm.ur_emulator.emulator import Emulator

    e = Emulator("127.0.0.9")
    assert e._dashboard_answer("PLAY") == "Failed to execute: play"  # no program, whatever the case
    e._start_script("def rtde_control():\nend\n")
    assert e._dashboard_answer("programState") == "PLAYING rtde_control"
    assert e._dashboard_answer("pause") == "Pausing program" and e.runtime_state == 4
    assert e._dashboard_answer("pause") == "Failed to execute: pause"
    assert e._dashboard_answer("play") == "Starting program" and e.runtime_state == 2
    assert e._dashboard_answer("running") == "Program running: true"
    assert e._dashboard_answer("power off") == "Powering off" and e.program is None and e.robot_mode == 3
    assert e._dashboard_answer("play") == "Failed to execute: play"
    assert e._dashboard_answer("power on") == "Powering on" and e.robot_mode == 5
    assert e._dashboard_answer("brake release") == "Brake releasing" and e.robot_mode == 7
    assert e._dashboard_answer("load /programs/a b.urp") == "Loading program: /programs/a b.urp"
    assert e._dashboard_answer("get loaded program") == "Loaded program: /programs/a b.urp"
    assert e._dashboard_answer("popup anything") == "showing popup"
    assert e._dashboard_answer("addToLog x") == "Added log message"
    e.set_safety_mode(3)
    assert e._dashboard_answer("restart safety") == "Restarting safety" and (e.safety_mode, e.robot_mode) == (1, 3)
    assert e._dashboard_answer("version") == "5.11.1.108318"
    assert e._dashboard_answer("frobnicate") == "could not understand: 'frobnicate'"


def test_two_emulators_at_once(emu):
    other_ip = "127.0.0.3" if emu.ip != "127.0.0.3" else "127.0.0.4"
    other = _start_emulator(other_ip)
    try:
        assert emu.status()["ip"] != other.status()["ip"]
        emu.control("set_q 1 1 1 1 1 1")
        assert other.status()["q"][0] != 1.0 and emu.status()["q"] == [1.0] * 6
    finally:
        other.stop()


def test_emulator_refuses_non_loopback_addresses(capsys):
    assert emulator_main(["--robot-ip", "10.1.2.3"]) == 2
    assert "127.0.0.0/8" in capsys.readouterr().err


def test_unknown_control_command_is_an_error(emu):
    assert emu.control("frobnicate").startswith("error")
    assert emu.control("safety_mode x").startswith("error")
    assert send_control(emu.ip, "slow 50", emu.control_port) == "ok slow"


# ------------------------------------------------------------------------------------------ with ur_rtde
def test_receive_interface_reads_q_and_an_advancing_timestamp(emu):
    emu.control("set_q 0.1 -1.2 1.3 -1.4 -1.5 0.6")
    out = run_child("""
        import rtde_receive
        r = rtde_receive.RTDEReceiveInterface(IP)
        t0 = r.getTimestamp(); time.sleep(0.2); t1 = r.getTimestamp()
        print(json.dumps({"connected": r.isConnected(), "q": r.getActualQ(), "qd": r.getActualQd(), "t0": t0,
                          "t1": t1, "safety": r.getSafetyMode(), "robot_mode": r.getRobotMode(),
                          "runtime": r.getRuntimeState(), "scaling": r.getSpeedScalingCombined()}))
        r.disconnect()
    """, emu)
    assert out["connected"]
    assert out["q"] == pytest.approx([0.1, -1.2, 1.3, -1.4, -1.5, 0.6])
    assert out["qd"] == [0.0] * 6
    assert 0.15 < out["t1"] - out["t0"] < 0.3
    assert (out["safety"], out["robot_mode"], out["runtime"], out["scaling"]) == (1, 7, 1, 1.0)


def test_speedj_moves_the_arm_and_speedstop_stops_it(emu):
    out = run_child("""
        import rtde_control, rtde_receive
        c = rtde_control.RTDEControlInterface(IP)
        r = rtde_receive.RTDEReceiveInterface(IP)
        qd = [0.3, -0.2, 0.0, 0.0, 0.0, 0.1]
        q0, t0 = r.getActualQ(), r.getTimestamp()
        ok = []
        end = time.monotonic() + 0.6
        while time.monotonic() < end:
            ok.append(c.speedJ(qd, 5.0, 0.0))
            time.sleep(0.002)
        q1, t1, qd1 = r.getActualQ(), r.getTimestamp(), r.getActualQd()
        stopped = c.speedStop(10.0)
        time.sleep(0.05)
        q2, qd2 = r.getActualQ(), r.getActualQd()
        time.sleep(0.2)
        q3 = r.getActualQ()
        print(json.dumps({"all_ok": all(ok), "q0": q0, "q1": q1, "q2": q2, "q3": q3, "dt": t1 - t0, "qd1": qd1,
                          "qd2": qd2, "stopped": stopped, "running": c.isProgramRunning(),
                          "status": status()}))
        c.stopScript(); c.disconnect(); r.disconnect()
    """, emu)
    assert out["all_ok"] and out["stopped"] and out["running"]
    qd = [0.3, -0.2, 0.0, 0.0, 0.0, 0.1]
    assert out["qd1"] == pytest.approx(qd, abs=1e-9)  # at speed
    # displacement = v (T - v / (2 a)) with a = 5 rad/s^2 (the ramp costs v^2 / 2a), measured over robot time
    for j in range(6):
        expected = qd[j] * (out["dt"] - abs(qd[j]) / 10.0)
        assert out["q1"][j] - out["q0"][j] == pytest.approx(expected, abs=0.02)
    assert out["qd2"] == [0.0] * 6 and out["q3"] == out["q2"]  # stopped, stays put
    names = [c.get("name") for c in out["status"]["commands"]]
    assert "speedJ" in names and "speedStop" in names


def test_protective_stop_is_reported_and_the_filter_refuses_motion(emu):
    out = run_child("""
        import rtde_control
        from fasm.ur_gateway.robot import SafeCommandFilter
        from fasm.ur_gateway.link import LinkOptions
        from fasm.ur_gateway.rtde_link import RtdeLink
        link = RtdeLink(LinkOptions(IP, watchdog_min_frequency_hz=None))
        assert link.connect()
        f = SafeCommandFilter()
        before = f.filter([0.2, 0, 0, 0, 0, 0], link.read_state())
        for _ in range(100):
            link.speed_j(before, 5.0); time.sleep(0.002)
        moving = status()["qd"]
        ctl("protective_stop")
        time.sleep(0.1)
        s = link.read_state()
        after = f.filter([0.2, 0, 0, 0, 0, 0], s)
        sent = link.speed_j([0.2, 0, 0, 0, 0, 0], 5.0)
        print(json.dumps({"before": None if before is None else before.tolist(), "moving": moving,
                          "safety": s.safety_mode, "pstop": link.receive.isProtectiveStopped(),
                          "after": after, "reason": f.last_reason, "refused": f.rejected["safety_mode"],
                          "sent": sent, "qd_emulator": status()["qd"], "runtime": s.runtime_state}))
        link.close()
    """, emu)
    assert out["before"] == [0.2, 0, 0, 0, 0, 0] and out["moving"][0] == pytest.approx(0.2)
    assert out["safety"] == 3 and out["pstop"]
    assert out["after"] is None and out["reason"] == "safety_mode" and out["refused"] == 1
    assert out["sent"] is False  # ur_rtde's own check: the control script no longer runs
    assert out["qd_emulator"] == [0.0] * 6 and out["runtime"] == 1


def test_freeze_stops_the_timestamp_and_the_watchdog_declares_the_state_stale(emu):
    out = run_child("""
        import rtde_receive
        from fasm.command_policy import Watchdog
        r = rtde_receive.RTDEReceiveInterface(IP)
        wd = Watchdog(command_timeout_s=10.0, state_timeout_s=0.05)
        wd.feed_command()
        def watch(seconds):
            verdicts, stamps = [], []
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                stamps.append(r.getTimestamp()); wd.feed_state(stamps[-1])
                verdicts.append(wd.check().reasons); time.sleep(0.005)
            return verdicts, stamps
        v_before, s_before = watch(0.2)
        ctl("freeze")
        v_frozen, s_frozen = watch(0.3)
        connected_while_frozen = r.isConnected()
        ctl("resume")
        v_after, s_after = watch(0.2)
        print(json.dumps({"v_before": v_before, "s_before": s_before, "v_frozen": v_frozen, "s_frozen": s_frozen,
                          "v_after": v_after, "s_after": s_after, "connected": connected_while_frozen,
                          "trips": wd.trips}))
    """, emu)
    fresh_before = [v == [] for v in out["v_before"][2:]]
    assert out["v_before"][-1] == [] and sum(fresh_before) >= 0.9 * len(fresh_before)  # fresh while streaming
    assert out["s_before"][-1] > out["s_before"][0]
    assert len(set(out["s_frozen"][5:])) == 1  # the robot's clock stops arriving
    assert out["v_frozen"][-1] == ["state_stale"]
    assert out["connected"]  # ur_rtde still says connected: isConnected() is no freshness test
    assert out["v_after"][-1] == [] and out["s_after"][-1] > out["s_frozen"][-1]
    assert out["trips"] >= 1


def test_drop_disconnects_and_a_new_rtdelink_connects_after_resume(emu):
    out = run_child("""
        from fasm.ur_gateway.link import LinkOptions
        from fasm.ur_gateway.rtde_link import RtdeLink
        options = LinkOptions(IP, watchdog_min_frequency_hz=20.0)
        link = RtdeLink(options)
        assert link.connect()
        link.speed_j([0.1, 0, 0, 0, 0, 0], 5.0)
        ctl("drop")
        t = time.monotonic()
        both = "receive and control interface disconnected"
        while link.lost_interfaces() != both and time.monotonic() - t < 2.0:  # each notices the loss in its own time
            time.sleep(0.005)
        down_after = time.monotonic() - t  # both interfaces report the loss
        lost = link.lost_interfaces()
        sent_down = link.speed_j([0.1, 0, 0, 0, 0, 0], 5.0)
        time.sleep(0.3)
        st_down = status()
        ctl("resume")
        t = time.monotonic()
        new = RtdeLink(options)  # what the link process does: a lost link is replaced, never reconnected
        while not new.connect() and time.monotonic() - t < 5.0:
            time.sleep(0.1)
        reconnect_s = time.monotonic() - t
        for _ in range(60):
            new.read_state(); new.speed_j([0, 0.15, 0, 0, 0, 0], 5.0); time.sleep(0.004)
        s = new.read_state()
        print(json.dumps({"down_after": down_after, "lost": lost, "sent_down": sent_down,
                          "kinds": new.events.kinds(), "reconnect_s": reconnect_s,
                          "connected": new.is_connected(), "runtime": s.runtime_state, "qd": status()["qd"],
                          "watchdog_trips": st_down["counters"]["watchdog_trips"], "qd_down": st_down["qd"],
                          "events": [e.message for e in new.events]}))
        new.close()
    """, emu)
    assert out["down_after"] < 0.5 and out["lost"] == "receive and control interface disconnected"
    assert out["sent_down"] is False  # no speedJ into a dropped link
    # the robot-side watchdog (20 Hz) stopped the arm while the link was down
    assert out["watchdog_trips"] == 1 and out["qd_down"] == [0.0] * 6
    assert "connected" in out["kinds"] and out["reconnect_s"] < 3.0, out["events"]
    assert out["connected"] and out["runtime"] == 2
    assert out["qd"][1] == pytest.approx(0.15)


def test_connecting_to_a_frozen_robot_times_out_without_calling_ur_rtde(emu):
    emu.control("freeze")
    out = run_child("""
        from fasm.ur_gateway.link import LinkOptions
        from fasm.ur_gateway.rtde_link import RtdeLink
        calls = []
        def receive_factory(*a):
            calls.append("receive"); raise AssertionError("ur_rtde must not be called")
        link = RtdeLink(LinkOptions(IP, probe_timeout_s=0.3), receive_factory=receive_factory)
        t = time.monotonic()
        ok = link.connect()
        print(json.dumps({"ok": ok, "elapsed": time.monotonic() - t, "calls": calls,
                          "events": [(e.kind, e.message) for e in link.events]}))
    """, emu)
    assert out["ok"] is False and out["calls"] == [] and out["elapsed"] < 1.5
    assert out["events"][0][0] == "connect_failed" and "timed out" in out["events"][0][1]


def test_robot_side_watchdog_stops_the_arm_when_inputs_stop(emu):
    out = run_child("""
        import rtde_control
        c = rtde_control.RTDEControlInterface(IP)
        c.setWatchdog(10.0)
        for _ in range(50):
            c.speedJ([0.2, 0, 0, 0, 0, 0], 5.0, 0.0); time.sleep(0.004)
        moving = status()["qd"][0]
        time.sleep(0.35)  # > 1 / 10 Hz without input
        st = status()
        print(json.dumps({"moving": moving, "qd": st["qd"], "runtime": st["runtime_state"],
                          "trips": st["counters"]["watchdog_trips"], "running": c.isProgramRunning()}))
    """, emu)
    assert out["moving"] == pytest.approx(0.2)
    assert out["trips"] == 1 and out["qd"] == [0.0] * 6 and out["runtime"] == 1 and not out["running"]


def test_slow_and_skip_faults(emu):
    out = run_child("""
        import rtde_receive
        r = rtde_receive.RTDEReceiveInterface(IP)
        def distinct(seconds):
            seen = set(); end = time.monotonic() + seconds
            while time.monotonic() < end:
                seen.add(r.getTimestamp()); time.sleep(0.0005)
            return sorted(seen)
        normal = distinct(0.2)
        ctl("slow 20")
        slow = distinct(0.3)
        ctl("resume")
        time.sleep(0.05)
        ctl("skip 100")
        skipped = distinct(0.4)
        print(json.dumps({"normal": len(normal), "slow": slow, "skipped": skipped}))
    """, emu)
    assert out["normal"] > 20  # ~100 packages in 0.2 s at 500 Hz (fewer on a CPU-starved machine)
    gaps = [b - a for a, b in zip(out["slow"], out["slow"][1:])]
    # first a few 2 ms gaps (packages sent before `slow` took effect), then a partial one, then one package every
    # 0.05 s (a reader starved of CPU for more than 0.05 s misses one and sees 0.1 s: never faster than the rate)
    slowed = [g for g in gaps if g > 0.01][1:]
    assert 4 <= len(out["slow"]) <= 10 and len(slowed) >= 2, gaps
    assert all(abs(g - 0.05 * max(1, round(g / 0.05))) < 0.01 for g in slowed), gaps
    # 100 packages skipped: one gap of 0.2 s of robot time, 2 ms steps otherwise
    gaps = [b - a for a, b in zip(out["skipped"], out["skipped"][1:])]
    assert 0.199 < max(gaps) < 0.25  # (more when the emulator, starved of CPU, skips to the latest package)
    assert min(gaps) == pytest.approx(0.002, abs=1e-6)


def test_drop_link_closes_refuses_then_accepts_and_measures_the_drop(emu):
    with socket.create_connection((emu.ip, 30004), timeout=2.0) as s:
        assert _rtde(s, "V", struct.pack(">H", 2)) == (ord("V"), b"\x01")
        assert emu.control("drop-link 0.4") == "ok drop-link"
        s.settimeout(1.0)
        assert s.recv(100) == b""  # closed by the robot
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection((emu.ip, 30004), timeout=1.0).close()
    time.sleep(0.6)
    with socket.create_connection((emu.ip, 30004), timeout=2.0) as s:  # accepted again, by itself
        assert _rtde(s, "V", struct.pack(">H", 2)) == (ord("V"), b"\x01")
    st = emu.status()
    d = st["link_drops"][-1]
    assert st["counters"]["link_drops"] == 1 and not st["dropped"]
    assert d["n"] == 1 and not d["moving"] and d["rest_by"] == "at rest" and d["drop_to_rest_s"] == 0.0
    assert d["t_back"] - d["t_drop"] == pytest.approx(0.4, abs=0.05)  # robot time
    assert d["t_reconnect"] >= d["t_back"] and d["t_script"] is None and d["t_first_motion"] is None
    assert emu.control("drop-link -1").startswith("error") and emu.control("drop-link x").startswith("error")
