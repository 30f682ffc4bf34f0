"""Zenoh sessions for every FASM program: the same connection flags everywhere, loopback-safe defaults.

Services run in client mode behind the router (peers get no data through a router with gossip off, and only a
router can enforce access control). Credentials come from flags or the environment (FASM_ZENOH_USER,
FASM_ZENOH_PASSWORD), endpoints from --connect / FASM_ZENOH_CONNECT.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class Connection:
    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = ()
    user: str | None = None
    password: str | None = None
    config_file: str | None = None
    extra: dict = field(default_factory=dict)  # dotted config keys -> JSON values


def add_connection_args(parser: argparse.ArgumentParser, user: str | None = None) -> None:
    """--mode, --connect, --listen, --config, --user, --password, as in zenoh-python's examples."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=["client", "peer", "router"], default=os.environ.get("FASM_ZENOH_MODE", "client"),
                   help="session mode (default client: every service talks through the router)")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default $FASM_ZENOH_CONNECT or {DEFAULT_ROUTER})")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on, repeatable")
    g.add_argument("--config", metavar="FILE", help="a zenoh JSON5 configuration file to start from")
    g.add_argument("--user", default=os.environ.get("FASM_ZENOH_USER", user), help="zenoh user name (default $FASM_ZENOH_USER)")
    g.add_argument("--password", default=os.environ.get("FASM_ZENOH_PASSWORD"), help="zenoh password (default $FASM_ZENOH_PASSWORD)")


def connection_from_args(args: argparse.Namespace) -> Connection:
    connect = args.connect or [e for e in os.environ.get("FASM_ZENOH_CONNECT", DEFAULT_ROUTER).split(",") if e]
    return Connection(args.mode, tuple(connect), tuple(args.listen or ()), args.user, args.password, args.config)


def zenoh_config(conn: Connection):
    import zenoh

    conf = zenoh.Config.from_file(conn.config_file) if conn.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(conn.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if conn.connect and conn.mode != "router":
        conf.insert_json5("connect/endpoints", json.dumps(list(conn.connect)))
    if conn.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(conn.listen)))
    elif conn.mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    if conn.user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(conn.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(conn.password or ""))
    for key, value in conn.extra.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def open_session(conn: Connection):
    """A zenoh session; a client whose router is down fails here at once with the endpoint in the message."""
    import zenoh

    from fasm.errors import ConfigError

    try:
        return zenoh.open(zenoh_config(conn))
    except zenoh.ZError as e:
        raise ConfigError(
            f"cannot open a zenoh {conn.mode} session to {', '.join(conn.connect)} as user {conn.user!r}: {e}; "
            "is the router running (`fasm router`) and are the credentials right?"
        ) from e


def router_config_path() -> Path:
    """The router's JSON5 configuration shipped with FASM (the one docker-compose.yml mounts)."""
    import importlib.resources

    return Path(str(importlib.resources.files("fasm.router") / "router.json5"))
