"""A stand-in for the gateway's link process (no ur_rtde): its behaviour is chosen by LinkOptions.host.

"ok": connects and streams; "crash": streams 20 samples, then dies of SIGSEGV (what ur_rtde does now and then);
"hang": streams 20 samples, then goes silent for ever; "fail": its connect fails; "lost": streams 20 samples,
then reports its link lost. The robot's clock reads 1000 s and more (the monotonic clock modulo 100 s on top).
"""

from __future__ import annotations

import os
import pickle
import signal
import socket
import threading
import time

import numpy as np
import pytest

from fasm.ur_gateway.robot import RobotState


def fake_child(sock: socket.socket, options) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sock.setblocking(True)
    mode = options.host
    lock = threading.Lock()

    def send(msg) -> None:
        with lock:
            sock.send(pickle.dumps(msg))

    if mode == "fail":
        send(("fail", "connect_failed", "robot does not answer (fake)"))
        os._exit(2)
    send(("up", {"pid": os.getpid(), "dry_run": options.dry_run}))

    def stream() -> None:
        t_robot = 1000.0 + (time.monotonic() % 100.0)
        n = 0
        while True:
            n += 1
            t_robot += 0.002
            send(("s", t_robot, (0.1,) * 6, (0.0,) * 6, 1, 7, 2, 1.0, True, time.time()))
            if n == 20 and mode == "crash":
                os.kill(os.getpid(), signal.SIGSEGV)
            if n == 20 and mode == "hang":
                time.sleep(3600)
            if n == 20 and mode == "lost":
                send(("lost", "fake link lost"))
                os._exit(3)
            time.sleep(0.002)

    threading.Thread(target=stream, daemon=True).start()
    while True:
        data = sock.recv(65536)
        if not data:
            os._exit(4)
        msg = pickle.loads(data)
        if msg[0] == "j" and msg[2] is not None:
            send(("lat", [time.perf_counter() - msg[2]]))
        elif msg[0] == "speed_stop":
            send(("speed_stop_done", True))
        elif msg[0] == "close":
            send(("closed", {"fake_closed": 1}))
            os._exit(0)


@pytest.fixture(autouse=True)
def hard_timeout():
    """Every test of a module that imports this fixture fails after 10 s instead of hanging the suite."""
    def on_alarm(signum, frame):
        raise TimeoutError("test exceeded its hard timeout of 10 s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(10)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, previous)


def state(**kw) -> RobotState:
    """A robot state at rest, in remote control with the program playing; `kw` overrides any field."""
    base = dict(timestamp_s=10.0, q_rad=np.zeros(6), qd_rad_s=np.zeros(6), safety_mode=1, robot_mode=7,
                runtime_state=2)
    base.update(kw)
    return RobotState(**base)
