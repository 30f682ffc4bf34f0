"""docker-compose.yml against the Compose Specification's published JSON schema (tests/compose_spec/), and what
each profile starts: the sim or the UR gateway, never both, each with the commands and identities `fasm up` uses.
No Docker here: the profile rule is the specification's (a service without `profiles` always starts, one with
profiles only when one of them is active) and Compose's variable interpolation is done on the defaults."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")
jsonschema = pytest.importorskip("jsonschema")

from fasm.evaluation.launcher import (FASM, UpSettings, credentials, resolve, run_caps, run_path,  # noqa: E402
                                      service_commands)

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
SCHEMA = Path(__file__).parent / "compose_spec" / "compose-spec.json"
ROUTERS = {"sim": "router", "ur": "cell-router"}
PLANT = {"sim": "sim", "ur": "ur"}  # profile -> `fasm up --plant`
PREFIX = {"sim": "", "ur": "cell-"}  # compose service name = prefix + `fasm up`'s process name (ur-gateway as is)
ENDPOINT = "tcp/127.0.0.1:7447"  # any: `fasm up` adds --connect, compose sets FASM_ZENOH_CONNECT instead


def interpolate(value):
    """Compose's `${VAR:-default}` with every variable unset; any other form of interpolation fails the test."""
    if isinstance(value, str):
        value = re.sub(r"\$\{[A-Z0-9_]+:-([^}]*)\}", lambda m: m.group(1), value)
        assert "$" not in value, f"{value!r}: only ${{VAR:-default}} is interpolated here"
        return value
    if isinstance(value, list):
        return [interpolate(v) for v in value]
    if isinstance(value, dict):
        return {k: interpolate(v) for k, v in value.items()}
    return value


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def started(services: dict, active: set[str]) -> set[str]:
    return {name for name, s in services.items() if "profiles" not in s or set(s["profiles"]) & active}


def test_the_compose_file_is_valid_against_the_compose_specification(compose):
    schema = json.loads(SCHEMA.read_text())
    validator = jsonschema.validators.validator_for(schema)
    validator.check_schema(schema)
    errors = sorted(validator(schema).iter_errors(compose), key=lambda e: list(e.absolute_path))
    assert not errors, "\n".join(f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in errors)


def test_the_schema_refuses_what_compose_refuses(compose):
    """The validator is live: a misspelt key and a profile name of the wrong shape are errors."""
    validator = jsonschema.validators.validator_for(json.loads(SCHEMA.read_text()))(json.loads(SCHEMA.read_text()))
    bad = json.loads(json.dumps(compose))
    bad["services"]["sim"]["comand"] = bad["services"]["sim"].pop("command")
    assert any("comand" in e.message for e in validator.iter_errors(bad))
    bad = json.loads(json.dumps(compose))
    bad["services"]["sim"]["profiles"] = "sim"
    assert list(validator.iter_errors(bad))


def test_each_profile_starts_the_sim_or_the_gateway_never_both(compose):
    services = compose["services"]
    assert started(services, set()) == set(), "plain `docker compose up` must choose no plant"
    assert started(services, {"sim"}) == {"router", "recorder", "observer", "controller", "sim"}
    assert started(services, {"ur"}) == {"cell-router", "cell-recorder", "cell-observer", "cell-controller", "ur-gateway",
                                         "cell-obstacles"}
    for name, s in services.items():
        assert len(s.get("profiles", [])) == 1, f"{name}: in exactly one profile, so no profile starts another's plant"
    header = COMPOSE.read_text().split("\nx-fasm")[0]
    assert "docker compose --profile sim up" in header and "docker compose --profile ur up" in header


def test_a_profiles_services_reach_only_its_own_router(compose):
    """Even with both profiles active, the sim's and the gateway's keys would be on different routers."""
    services = compose["services"]
    for profile, router in ROUTERS.items():
        for name in started(services, {profile}) - {router}:
            s = interpolate(services[name])
            assert s["depends_on"] == [router], name
            host = s["environment"]["FASM_ZENOH_CONNECT"].split("/")[1].split(":")[0]
            assert host == router, f"{name} connects to {host}, not to its profile's router {router}"


@pytest.mark.parametrize("profile", ["sim", "ur"])
def test_the_services_run_the_commands_of_fasm_up(compose, profile):
    """The same argv, but for the configuration: compose names the scenario where `fasm up` gives its run file, and
    with a UR passes the caps that file's [caps] holds as the controller's and the gateway's flags."""
    settings = UpSettings("exp1-large-fast", plant=PLANT[profile], out=Path("out/compose"), robot_ip="192.168.1.10")
    resolved = resolve(settings)
    expected = service_commands(settings, ENDPOINT, resolved)
    run_file = str(run_path(settings, resolved))
    services = {name: interpolate(s) for name, s in compose["services"].items() if s.get("profiles") == [profile]}
    services.pop(ROUTERS[profile])
    names = {(name if name == "ur-gateway" else PREFIX[profile] + name): name for name in expected}
    assert set(services) == set(names), f"profile {profile}: compose has {sorted(services)}, `fasm up` runs {sorted(expected)}"
    caps = run_caps(resolved)
    cap_flags = ["--accel-limit-rad-s2", repr(caps.accel.value), "--max-speed-rad-s", repr(caps.max_speed.value)]
    for compose_name, name in names.items():
        argv, _ = expected[name]
        assert argv[: len(FASM)] == FASM and argv[-2:] == ["--connect", ENDPOINT], argv
        argv = argv[len(FASM):-2]
        assert argv[1] == run_file, argv
        argv[1] = "exp1-large-fast"
        if profile == "ur" and name in ("controller", "ur-gateway"):
            at = argv.index("--robot-ip") + 2 if name == "ur-gateway" else 3
            argv = argv[:at] + cap_flags + argv[at:]
        if name == "ur-gateway" and "--dry-run" not in argv:
            argv = argv + ["--dry-run"]  # compose starts a real arm dry, as docs/REAL_CELL.md's bring-up does
        assert services[compose_name]["command"] == argv, compose_name


@pytest.mark.parametrize("profile", ["sim", "ur"])
def test_each_service_logs_in_as_its_fasm_up_identity(compose, profile):
    settings = UpSettings("exp1-large-fast", plant=PLANT[profile], robot_ip="192.168.1.10")
    creds = credentials()
    for name, (_, user) in service_commands(settings, ENDPOINT).items():
        env = interpolate(compose["services"][name if name == "ur-gateway" else PREFIX[profile] + name]["environment"])
        if profile == "sim":
            assert (env["FASM_ZENOH_USER"], env["FASM_ZENOH_PASSWORD"]) == (user, creds[user]), name
            assert not any(k.startswith("FASM_ZENOH_TLS") for k in env), name
        else:  # the certificate's common name is the identity: no user or password on the cell's network
            assert env["FASM_ZENOH_TLS_CERT"] == f"/certs/{user}.pem", name
            assert env["FASM_ZENOH_TLS_KEY"] == f"/certs/{user}-key.pem", name
            assert env["FASM_ZENOH_TLS_CA"] == "/certs/ca.pem" and env["FASM_ZENOH_CONNECT"].startswith("tls/"), name
            assert "FASM_ZENOH_USER" not in env and "FASM_ZENOH_PASSWORD" not in env, name


def test_the_routers_read_the_shipped_configurations(compose):
    services = compose["services"]
    for profile, config in (("sim", "router.json5"), ("ur", "router-tls.json5")):
        router = services[ROUTERS[profile]]
        assert router["command"][:2] == ["-c", f"/etc/zenoh/{config}"]
        assert "./services/router:/etc/zenoh:ro" in router["volumes"]
        assert (ROOT / "services" / "router" / config).is_file()
    # the simulated stack's passwords stay on this host; the cell's router is for the cell's hosts, over TLS only
    assert services["router"]["ports"] == ["127.0.0.1:7447:7447"]
    assert services["cell-router"]["ports"] == ["7447:7447"]
