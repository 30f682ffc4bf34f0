"""Does the robot answer? A probe with plain sockets under a timeout, before ur_rtde is called: a ur_rtde constructor
talking to a peer that accepts and never answers hangs for ever holding the GIL."""

from __future__ import annotations

import socket
import struct
import time

from fasm.ur_gateway.protocol import DASHBOARD_PORT, RTDE_PORT, SCRIPT_PORT


def _recv_exact(sock: socket.socket, n: int, deadline: float) -> bytes:
    data = b""
    while len(data) < n:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError("timed out")
        sock.settimeout(remaining)
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise ConnectionError("closed by the robot")
        data += chunk
    return data


def probe_robot(host: str, timeout_s: float = 0.5, control: bool = True) -> str | None:
    """Check with plain sockets (interruptible, under `timeout_s` each) that the robot answers on its ports.

    Returns None when it does, else what failed. RTDE 30004: a protocol-version request must be answered; with
    `control`, also the dashboard 29999 must greet and the script port 30003 accept. Harmless for a real robot.
    """
    deadline = time.monotonic() + timeout_s
    try:
        with socket.create_connection((host, RTDE_PORT), timeout=timeout_s) as s:
            s.sendall(struct.pack(">HBH", 5, ord("V"), 2))
            size, ptype = struct.unpack(">HB", _recv_exact(s, 3, deadline))
            if ptype != ord("V") or size < 4:
                return f"RTDE {host}:{RTDE_PORT} answered package type {ptype} size {size}: expected 'V'"
            _recv_exact(s, size - 3, deadline)
    except (OSError, TimeoutError, ConnectionError) as e:
        return f"RTDE {host}:{RTDE_PORT}: {type(e).__name__}: {e}"
    if not control:
        return None
    deadline = time.monotonic() + timeout_s
    try:
        with socket.create_connection((host, DASHBOARD_PORT), timeout=timeout_s) as s:
            greeting = b""
            while b"\n" not in greeting:
                greeting += _recv_exact(s, 1, deadline)
    except (OSError, TimeoutError, ConnectionError) as e:
        return f"dashboard {host}:{DASHBOARD_PORT}: {type(e).__name__}: {e}"
    try:
        with socket.create_connection((host, SCRIPT_PORT), timeout=timeout_s):
            pass
    except OSError as e:
        return f"script port {host}:{SCRIPT_PORT}: {type(e).__name__}: {e}"
    return None
