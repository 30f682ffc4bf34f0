"""`fasm router`: a Zenoh session in router mode from a JSON5 file that zenohd reads unchanged."""

from __future__ import annotations

import json
import signal
import threading
from dataclasses import dataclass
from pathlib import Path

from fasm import logs
from fasm.errors import ConfigError

# Files a router configuration names: a relative path is found beside the configuration file.
FILE_KEYS = ("transport/auth/usrpwd/dictionary_file", "transport/link/tls/root_ca_certificate",
             "transport/link/tls/listen_certificate", "transport/link/tls/listen_private_key")


@dataclass(frozen=True)
class RouterTls:
    """Overrides of router-tls.json5's certificate files (PEM paths); None keeps the file's."""

    ca: str | None = None  # the CA that signs every client's certificate
    cert: str | None = None  # the router's certificate (its names: the hosts clients connect to)
    key: str | None = None  # its private key

    def items(self) -> dict[str, str]:
        keys = ("root_ca_certificate", "listen_certificate", "listen_private_key")
        return {f"transport/link/tls/{k}": v for k, v in zip(keys, (self.ca, self.cert, self.key)) if v is not None}


def router_config(config_file: Path, listen: list[str] | None = None, tls: RouterTls | None = None):
    """The file's configuration with its relative files resolved, the listen endpoints and TLS files overridden."""
    import zenoh

    if not config_file.is_file():
        raise ConfigError(f"router configuration {config_file} does not exist")
    try:
        conf = zenoh.Config.from_file(str(config_file))
    except zenoh.ZError as e:
        raise ConfigError(f"router configuration {config_file} is not valid: {e}") from e
    for key, value in (tls or RouterTls()).items().items():
        conf.insert_json5(key, json.dumps(str(Path(value).absolute())))
    for key in FILE_KEYS:
        path = json.loads(conf.get_json(key) or "null")
        if path is None:
            continue
        if not Path(path).is_absolute():
            path = str(config_file.parent / path)
            conf.insert_json5(key, json.dumps(path))
        if not Path(path).is_file():
            raise ConfigError(f"router configuration {config_file}: {key} = {path}: no such file"
                              + (" (give it with `fasm router --tls-ca/--tls-cert/--tls-key`; making the cell's certificates: "
                                 "docs/SECURITY.md, \"TLS on the cell network\")" if "/tls/" in key else ""))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    return conf


def main(config_file: Path, listen: list[str] | None = None, ready: threading.Event | None = None,
         stop: threading.Event | None = None, tls: RouterTls | None = None) -> int:
    """Route until `stop` (or SIGINT, SIGTERM); `ready` is set once it listens."""
    import zenoh

    log = logs.configure("router")
    conf = router_config(config_file, listen, tls)
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        raise ConfigError(f"the router could not start from {config_file}: {e}") from e
    with session:
        endpoints = json.loads(conf.get_json("listen/endpoints"))
        log.info("%s listening on %s", session.zid(), ", ".join(endpoints))
        if ready is not None:
            ready.set()
        stop.wait()
    log.info("stopped")
    return 0
