"""The cell's router over mutual TLS (router-tls.json5, zenoh's own `tls/` transport) on loopback, with a CA and
certificates the test makes: the certificate's common name is the identity the access control checks, and a
client without a certificate from the cell's CA is refused when it opens its session."""

from __future__ import annotations

import argparse
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from zenoh_fixtures import hard_timeout, zenoh  # noqa: F401

trustme = pytest.importorskip("trustme")

from fasm.errors import ConfigError  # noqa: E402
from fasm.keys import Keys  # noqa: E402
from fasm.router.node import RouterTls, main  # noqa: E402
from fasm.evaluation.launcher import free_port  # noqa: E402
from fasm.transport import add_connection_args, connection_from_args, open_session, router_config_path  # noqa: E402

TEST_TIMEOUT_S = 30.0
KEYS = Keys("tls")


@dataclass(frozen=True)
class Cell:
    endpoint: str
    certs: Path

    def args(self, *argv: str, user: str | None = None) -> argparse.Namespace:
        """A service's zenoh flags as its command line parses them (`user`: the service's default user)."""
        parser = argparse.ArgumentParser()
        add_connection_args(parser, user)
        return parser.parse_args(["--connect", self.endpoint, *argv])

    def identity(self, name: str, ca: str = "ca") -> list[str]:
        return ["--tls-ca", str(self.certs / "ca.pem"), "--tls-cert", str(self.certs / f"{ca}-{name}.pem"),
                "--tls-key", str(self.certs / f"{ca}-{name}-key.pem")]

    def open(self, *argv: str, user: str | None = None):
        return open_session(connection_from_args(self.args(*argv, user=user)))


def write_certificates(folder: Path) -> None:
    """The cell's CA, the router's certificate (for 127.0.0.1) and client certificates named by identity; and a
    second CA that signs a certificate with the controller's name."""
    folder.mkdir()
    cell, other = trustme.CA(), trustme.CA()
    cell.cert_pem.write_to_path(str(folder / "ca.pem"))
    other.cert_pem.write_to_path(str(folder / "other-ca.pem"))
    for ca, prefix, names in ((cell, "ca", ("router", "controller", "recorder", "operator")), (other, "other", ("controller",))):
        for name in names:
            hosts = ("127.0.0.1", "localhost") if name == "router" else (f"{name}.fasm.invalid",)
            cert = ca.issue_cert(*hosts, common_name=name)
            cert.private_key_pem.write_to_path(str(folder / f"{prefix}-{name}-key.pem"))
            cert.cert_chain_pems[0].write_to_path(str(folder / f"{prefix}-{name}.pem"))


@pytest.fixture(scope="module")
def cell(tmp_path_factory) -> Iterator[Cell]:
    """`fasm router --tls` (the shipped router-tls.json5) on tls/127.0.0.1:PORT, in a thread."""
    certs = tmp_path_factory.mktemp("cell") / "certs"
    write_certificates(certs)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    tls = RouterTls(str(certs / "ca.pem"), str(certs / "ca-router.pem"), str(certs / "ca-router-key.pem"))
    ready, stop = threading.Event(), threading.Event()
    result: dict = {}

    def run() -> None:
        try:
            result["rc"] = main(router_config_path().with_name("router-tls.json5"), [endpoint], ready, stop, tls)
        except BaseException as e:  # reported below
            result["error"] = e
            ready.set()

    thread = threading.Thread(target=run, name="fasm-router-tls", daemon=True)
    thread.start()
    if not ready.wait(15.0) or "error" in result:
        stop.set()
        raise RuntimeError(f"the TLS router did not start on {endpoint}: {result.get('error')!r}")
    yield Cell(endpoint, certs)
    stop.set()
    thread.join(10.0)
    assert result.get("rc") == 0, result


def test_a_certificate_is_its_identity_for_the_access_control(cell):
    recorder = cell.open(*cell.identity("recorder"), user="recorder")
    controller = cell.open(*cell.identity("controller"), user="controller")  # the default user is not sent
    heard: list[str] = []
    done = threading.Event()

    def on_sample(sample) -> None:
        heard.append(str(sample.key_expr))
        if str(sample.key_expr) == KEYS.status("controller"):
            done.set()

    recorder.declare_subscriber(KEYS.everything, on_sample)
    deadline = time.monotonic() + 5.0
    while KEYS.command not in heard:  # until the router has the subscription
        assert time.monotonic() < deadline, "the controller's commands did not reach the recorder over TLS"
        controller.put(KEYS.command, b"u")
        time.sleep(0.05)
    block = zenoh.CongestionControl.BLOCK
    for key in (KEYS.reference, KEYS.joint_state, KEYS.estimate(0), KEYS.measurement(0), KEYS.status("recorder")):
        controller.put(key, b"not the controller's", congestion_control=block)
    controller.put(KEYS.status("controller"), b"last", congestion_control=block)
    assert done.wait(5.0), "the controller's own status did not reach the recorder"
    assert set(heard) == {KEYS.command, KEYS.status("controller")}, heard
    controller.close()
    recorder.close()


@pytest.mark.parametrize("case", ["no certificate", "another CA's certificate", "a password over plain TCP",
                                  "a CA that does not know the router"])
def test_a_client_without_a_certificate_of_the_cells_ca_is_refused_at_open(cell, case):
    if case == "no certificate":
        argv = ["--tls-ca", str(cell.certs / "ca.pem")]
    elif case == "another CA's certificate":
        argv = cell.identity("controller", ca="other")
        argv[1] = str(cell.certs / "ca.pem")  # it trusts the router; the router does not trust it
    elif case == "a password over plain TCP":
        argv = ["--password", "fasm-controller-secret"]
    else:
        argv = cell.identity("controller")
        argv[1] = str(cell.certs / "other-ca.pem")
    args = cell.args(*argv, user="controller" if case == "a password over plain TCP" else None)
    if case == "a password over plain TCP":
        args.connect = [cell.endpoint.replace("tls/", "tcp/")]
    with pytest.raises(ConfigError, match="cannot open a zenoh client session"):
        open_session(connection_from_args(args)).close()


def test_the_tls_flags_fall_back_to_the_environment_and_are_checked(cell, monkeypatch):
    ca, cert, key = cell.identity("operator")[1::2]
    monkeypatch.setenv("FASM_ZENOH_TLS_CA", ca)
    monkeypatch.setenv("FASM_ZENOH_TLS_CERT", cert)
    monkeypatch.setenv("FASM_ZENOH_TLS_KEY", key)
    conn = connection_from_args(cell.args(user="operator"))
    assert (conn.tls_ca, conn.tls_cert, conn.tls_key, conn.user) == (ca, cert, key, None)
    open_session(conn).close()
    monkeypatch.delenv("FASM_ZENOH_TLS_KEY")
    with pytest.raises(ConfigError, match="--tls-cert and --tls-key go together"):
        connection_from_args(cell.args())
    with pytest.raises(ConfigError, match=r"--tls-key /nonexistent.pem: no such file"):
        connection_from_args(cell.args("--tls-key", "/nonexistent.pem"))
    monkeypatch.delenv("FASM_ZENOH_TLS_CA")
    with pytest.raises(ConfigError, match="--tls-cert needs --tls-ca"):
        connection_from_args(cell.args("--tls-key", key))


def test_fasm_router_tls_without_certificates_says_which_file_is_missing_and_how_to_give_it():
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "fasm.cli", "router", "--tls", "--listen", "tls/127.0.0.1:1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc
    assert "router-tls.json5: transport/link/tls/root_ca_certificate = " in proc.stderr, proc.stderr
    assert "no such file (give it with `fasm router --tls-ca/--tls-cert/--tls-key`" in proc.stderr, proc.stderr
