"""`fasm router`: a Zenoh session in router mode from a JSON5 file that zenohd reads unchanged."""

from __future__ import annotations

import json
import signal
import threading
from pathlib import Path

from fasm.errors import ConfigError


def router_config(config_file: Path, listen: list[str] | None = None):
    """The file's configuration; a relative credentials file is found beside the configuration file."""
    import zenoh

    if not config_file.is_file():
        raise ConfigError(f"router configuration {config_file} does not exist")
    try:
        conf = zenoh.Config.from_file(str(config_file))
    except zenoh.ZError as e:
        raise ConfigError(f"router configuration {config_file} is not valid: {e}") from e
    dictionary = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file") or "null")
    if dictionary and not Path(dictionary).is_absolute():
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(config_file.parent / dictionary)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    return conf


def main(config_file: Path, listen: list[str] | None = None, ready: threading.Event | None = None,
         stop: threading.Event | None = None) -> int:
    import zenoh

    conf = router_config(config_file, listen)
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(conf) as session:
        endpoints = json.loads(conf.get_json("listen/endpoints"))
        print(f"fasm router {session.zid()} listening on {', '.join(endpoints)}", flush=True)
        if ready is not None:
            ready.set()
        stop.wait()
    print("fasm router stopped", flush=True)
    return 0
