"""Zenoh sessions for every FASM program: the same connection flags everywhere, loopback-safe defaults.

Services run in client mode behind the router (peers get no data through a router with gossip off, and only a
router can enforce access control). The identity is a user and password (--user/--password, FASM_ZENOH_USER,
FASM_ZENOH_PASSWORD) on the loopback or container network, or on a cell's network a client certificate over TLS
(--tls-ca/--tls-cert/--tls-key, FASM_ZENOH_TLS_CA/_CERT/_KEY, with a `tls/HOST:PORT` endpoint): the certificate's
common name is then the identity and no password is sent. Endpoints come from --connect / FASM_ZENOH_CONNECT.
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
    """How a service reaches the Zenoh network: its mode, the router endpoints, its identity (user or certificate)."""

    mode: str = "client"
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = ()
    user: str | None = None
    password: str | None = None
    config_file: str | None = None
    tls_ca: str | None = None  # the CA that signed the router's certificate (and the clients')
    tls_cert: str | None = None  # this client's certificate, its common name the identity
    tls_key: str | None = None  # that certificate's private key
    connect_timeout_s: float = 0.0  # how long a client waits for its router to listen (0: it fails at once)
    extra: dict = field(default_factory=dict)  # dotted config keys -> JSON values


def add_connection_args(parser: argparse.ArgumentParser, user: str | None = None) -> None:
    """--mode, --connect, --listen, --config, --user, --password as in zenoh-python's examples, and the TLS flags."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--mode", choices=["client", "peer", "router"], default=os.environ.get("FASM_ZENOH_MODE", "client"),
                   help="session mode; a client talks through the router ($FASM_ZENOH_MODE sets the default)")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default: $FASM_ZENOH_CONNECT or {DEFAULT_ROUTER})")
    g.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on, repeatable")
    g.add_argument("--connect-timeout-s", type=float, metavar="S",
                   default=float(os.environ.get("FASM_ZENOH_CONNECT_TIMEOUT_S", "0")),
                   help="wait up to S seconds for the router to listen, for a service started beside it (fasm up, "
                   "docker compose) (default: $FASM_ZENOH_CONNECT_TIMEOUT_S or 0: fail at once)")
    g.add_argument("--config", metavar="FILE", help="a zenoh JSON5 configuration file to start from")
    g.add_argument("--user", default=os.environ.get("FASM_ZENOH_USER", user),
                   help="zenoh user name ($FASM_ZENOH_USER sets the default)")
    # The password's default is read when the connection is made, so that --help never prints it.
    g.add_argument("--password", help="zenoh password (default: $FASM_ZENOH_PASSWORD)")
    g.add_argument("--tls-ca", metavar="PEM", default=os.environ.get("FASM_ZENOH_TLS_CA"),
                   help="TLS: the CA certificate that signed the router's (default: $FASM_ZENOH_TLS_CA)")
    g.add_argument("--tls-cert", metavar="PEM", default=os.environ.get("FASM_ZENOH_TLS_CERT"),
                   help="TLS: this service's client certificate, whose common name is its identity; no password is "
                   "sent with it (default: $FASM_ZENOH_TLS_CERT)")
    g.add_argument("--tls-key", metavar="PEM", default=os.environ.get("FASM_ZENOH_TLS_KEY"),
                   help="TLS: the client certificate's private key (default: $FASM_ZENOH_TLS_KEY)")


def connection_from_args(args: argparse.Namespace) -> Connection:
    """The Connection that a service's --connect, --mode, --user/--password and TLS options describe."""
    from fasm.errors import ConfigError

    connect = args.connect or [e for e in os.environ.get("FASM_ZENOH_CONNECT", DEFAULT_ROUTER).split(",") if e]
    tls = {"--tls-ca": args.tls_ca, "--tls-cert": args.tls_cert, "--tls-key": args.tls_key}
    if (args.tls_cert is None) != (args.tls_key is None):
        raise ConfigError("--tls-cert and --tls-key go together (a client certificate and its private key); "
                          f"got only {'--tls-cert' if args.tls_cert else '--tls-key'}")
    for flag, path in tls.items():
        if path is not None and not Path(path).is_file():
            raise ConfigError(f"{flag} {path}: no such file (set the flag or its FASM_ZENOH_TLS_* variable to a PEM file)")
    if args.tls_cert is not None and not args.tls_ca:
        raise ConfigError("--tls-cert needs --tls-ca, the CA certificate that the router's certificate is checked against")
    # With a client certificate the certificate is the identity: the service's default user name is not sent.
    password = args.password if args.password is not None else os.environ.get("FASM_ZENOH_PASSWORD")
    user = args.user if args.tls_cert is None or password is not None else None
    if not args.connect_timeout_s >= 0.0:
        raise ConfigError(f"--connect-timeout-s {args.connect_timeout_s}: give the seconds to wait for the router, >= 0 "
                          "(0: fail at once)")
    return Connection(args.mode, tuple(connect), tuple(args.listen or ()), user, password, args.config,
                      args.tls_ca, args.tls_cert, args.tls_key, args.connect_timeout_s)


def zenoh_config(conn: Connection):
    """The zenoh.Config of a Connection (client or peer, endpoints, credentials, TLS, no multicast scouting)."""
    import zenoh

    conf = zenoh.Config.from_file(conn.config_file) if conn.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(conn.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if conn.connect and conn.mode != "router":
        conf.insert_json5("connect/endpoints", json.dumps(list(conn.connect)))
        if conn.connect_timeout_s > 0.0:  # retried every 50-100 ms: the session opens as soon as the router listens
            conf.insert_json5("connect/timeout_ms", str(round(conn.connect_timeout_s * 1000)))
            conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 50, "period_max_ms": 100,
                                                           "period_increase_factor": 1.5}))
    if conn.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(conn.listen)))
    elif conn.mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    if conn.user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(conn.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(conn.password or ""))
    if conn.tls_ca is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(conn.tls_ca))
    if conn.tls_cert is not None:
        # zenoh sends a client certificate only with mTLS enabled on the connecting side too.
        conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(conn.tls_cert))
        conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(conn.tls_key))
        conf.insert_json5("transport/link/tls/enable_mtls", "true")
    for key, value in conn.extra.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def open_session(conn: Connection):
    """A zenoh session; a client whose router is down fails here (at once, or after its connect timeout) with the
    endpoint in the message."""
    import zenoh

    from fasm.errors import ConfigError

    try:
        return zenoh.open(zenoh_config(conn))
    except zenoh.ZError as e:
        who = f"with the certificate {conn.tls_cert}" if conn.tls_cert else f"as user {conn.user!r}"
        waited = f" within {conn.connect_timeout_s:g} s" if conn.connect_timeout_s > 0.0 else ""
        raise ConfigError(
            f"cannot open a zenoh {conn.mode} session to {', '.join(conn.connect)}{waited} {who}: {e}; "
            "is the router running (`fasm router`) and are the credentials right?"
        ) from e


def router_config_path() -> Path:
    """The router's JSON5 configuration shipped with FASM (the one docker-compose.yml mounts)."""
    import importlib.resources

    return Path(str(importlib.resources.files("fasm.router") / "router.json5"))
