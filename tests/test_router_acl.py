"""The router's default-deny access control, identity by identity and key by key of shared/keys.py, through one
`fasm router` (fasm.router.node in a thread, the shipped router.json5) on a free loopback port.

The table below is the design's: who may put on each key. The keys come from the Keys class by introspection and
the identities from the router's files, so a key or an identity added without a rule here fails the test.
"""

from __future__ import annotations

import inspect
import json
import threading
import time
from collections.abc import Callable

import pytest

from zenoh_fixtures import client, hard_timeout, keys, router, zenoh  # noqa: F401

from fasm.errors import ConfigError
from fasm.keys import Keys
from fasm.evaluation.launcher import credentials
from fasm.transport import Connection, open_session, router_config_path

TEST_TIMEOUT_S = 30.0
DELIVERY_S = 5.0

# identity -> the service name it runs as (its status and liveliness keys); ros, the cell's ROS 2 nodes, runs none
SERVICE_OF = {"controller": "controller", "sim": "sim", "gateway": "ur-gateway", "observer": "observer",
              "perception": "obstacles", "operator": "operator", "recorder": "recorder", "ros2": "ros2", "ros": None}
OWN = "own"  # a key of the service itself: only the identity that runs it may put (or declare) it
# key of Keys -> the identities that may put on it
PUTS: dict[str, set[str] | str] = {
    "joint_state": {"sim", "gateway", "ros2"},
    "command": {"controller"},
    "reference": {"operator", "ros2"},
    "measurement": {"sim", "perception", "ros2"},
    "estimate": {"observer"},
    "estimate_held": {"controller"},
    "diagnostics": {"controller"},
    "truth": {"sim"},
    "status": OWN,
    "alive": OWN,  # liveliness tokens, not puts: checked on their own below
}
NOBODY = {"root": set(), "everything": None}  # the namespace itself, and the wildcard every recorder subscribes to
# A method's argument values: obstacle ids, and every service name plus one that no identity runs.
ARGUMENTS = {"obstacle_id": (0, 7), "service": (*filter(None, SERVICE_OF.values()), "ros", "intruder")}


def key_members() -> dict[str, Callable[[Keys], list[tuple[str, object]]]]:
    """Every key of Keys: name -> a function giving [(concrete key, argument or None)] for a robot's Keys."""
    members = {}
    for name, attr in vars(Keys).items():
        if name.startswith("_"):
            continue
        if isinstance(attr, property):
            members[name] = lambda k, name=name: [(getattr(k, name), None)]
        elif inspect.isfunction(attr):
            params = [p for p in inspect.signature(attr).parameters if p != "self"]
            unknown = [p for p in params if p not in ARGUMENTS]
            assert len(params) == 1 and not unknown, f"Keys.{name}{params}: give its argument values in ARGUMENTS"
            members[name] = lambda k, name=name, p=params[0]: [(getattr(k, name)(a), a) for a in ARGUMENTS[p]]
    return members


def may_put(member: str, argument) -> set[str]:
    rule = PUTS[member] if member in PUTS else NOBODY[member]
    if rule == OWN:
        return {ident for ident, service in SERVICE_OF.items() if service is not None and service == argument}
    return set(rule)


def access_control(path) -> dict:
    """The file's access_control as zenoh parsed it, the fields it leaves unset (None) left out of the subjects."""
    acl = json.loads(zenoh.Config.from_file(str(path)).get_json("access_control"))
    acl["subjects"] = [{k: v for k, v in s.items() if v is not None} for s in acl["subjects"]]
    return acl


def test_every_key_of_keys_has_a_rule():
    members = set(key_members())
    assert members == set(PUTS) | set(NOBODY), (
        f"keys without a rule in this test (and in router.json5): {sorted(members - set(PUTS) - set(NOBODY))}; "
        f"rules for keys that are gone: {sorted((set(PUTS) | set(NOBODY)) - members)}")


def test_the_identities_are_the_same_in_the_credentials_the_router_and_the_table():
    acl = access_control(router_config_path())
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert set(credentials()) == set(SERVICE_OF), "credentials.txt and this test's table name different identities"
    assert set(subjects) == set(SERVICE_OF), "router.json5's subjects and this test's table name different identities"
    for ident, s in subjects.items():
        assert s == {"id": ident, "usernames": [ident]}, s
    assert acl["enabled"] is True and acl["default_permission"] == "deny"


def test_the_tls_router_has_the_same_access_control_on_certificate_names():
    plain = access_control(router_config_path())
    tls = access_control(router_config_path().with_name("router-tls.json5"))
    assert tls["rules"] == plain["rules"] and tls["policies"] == plain["policies"]
    assert tls["subjects"] == [{"id": s["id"], "cert_common_names": s["usernames"]} for s in plain["subjects"]]
    assert tls["default_permission"] == "deny" and tls["enabled"] is True


def test_unauthenticated_wrong_password_and_unknown_users_are_refused(router):
    for user, password in ((None, None), ("controller", "wrong"), ("controller", credentials()["sim"]),
                           ("intruder", "fasm-intruder-secret")):
        with pytest.raises(ConfigError, match="cannot open a zenoh client session"):
            open_session(Connection(connect=(router.endpoint,), user=user, password=password)).close()


def test_a_client_started_before_its_router_connects_once_it_listens_or_says_how_long_it_waited():
    """`--connect-timeout-s` (what `fasm up` and docker compose give the services started beside their router): the
    session opens as soon as the router listens; with no router it fails after the timeout, saying so."""
    from fasm.router.node import main
    from fasm.evaluation.launcher import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conn = Connection(connect=(endpoint,), user="sim", password=credentials()["sim"], connect_timeout_s=10.0)
    ready, stop = threading.Event(), threading.Event()
    started = threading.Timer(1.0, lambda: main(router_config_path(), listen=[endpoint], ready=ready, stop=stop))
    t0 = time.monotonic()
    started.start()
    try:
        session = open_session(conn)
        opened = time.monotonic() - t0
        assert 1.0 <= opened < 5.0, opened  # it waited for the router (started after 1 s), not for its timeout
        session.close()
    finally:
        stop.set()
        started.join(10.0)
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match=r"cannot open a zenoh client session to tcp/127\.0\.0\.1:\d+ within 1\.5 s "):
        open_session(Connection(connect=(f"tcp/127.0.0.1:{free_port()}",), user="sim", connect_timeout_s=1.5))
    assert 1.4 <= time.monotonic() - t0 < 5.0


class Received:
    """(producer, key) of every sample a session hears on the robot's keys, from the payload `producer key`."""

    def __init__(self, session, keys: Keys) -> None:
        self.items: set[tuple[str, str]] = set()
        self.misdelivered: list[str] = []  # a payload on another key than it names (an error in a callback is lost)
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(keys.everything, self._on_sample)

    def _on_sample(self, sample) -> None:
        producer, key = sample.payload.to_bytes().decode().split(" ", 1)
        with self.cond:
            if key != str(sample.key_expr):
                self.misdelivered.append(f"{producer} {key} on {sample.key_expr}")
            self.items.add((producer, key))
            self.cond.notify_all()

    def wait_for(self, wanted: set[tuple[str, str]], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while not wanted <= self.items:
                if not self.cond.wait(max(0.0, deadline - time.monotonic())) and time.monotonic() >= deadline:
                    return False
            return True


def test_only_each_keys_producers_puts_arrive(client, keys):
    """Every identity puts on every key; every other identity's subscriber hears exactly the allowed puts (a put
    delivered inside its own session is never checked by the router, so a session's own puts are not counted).
    ros, which may put no FASM key, puts first and has no closing put of its own: the others' come after it."""
    sessions = {ident: client(ident) for ident in SERVICE_OF}
    inboxes = {ident: Received(s, keys) for ident, s in sessions.items()}
    own_status = {ident: keys.status(service) for ident, service in SERVICE_OF.items() if service}

    # Warm-up: each session's subscription is known to the router once another session's put has reached it.
    hellos = {(ident, key) for ident, key in own_status.items()}
    deadline = time.monotonic() + DELIVERY_S
    while not all(inboxes[b].wait_for(hellos - {(b, own_status.get(b))}, 0.05) for b in SERVICE_OF):
        assert time.monotonic() < deadline, "the sessions did not hear each other's statuses"
        for ident, key in own_status.items():
            sessions[ident].put(key, f"{ident} {key}".encode())
    for box in inboxes.values():
        with box.cond:
            box.items.clear()

    targets = [(member, key, arg) for member, concrete in key_members().items() if member != "alive"
               for key, arg in concrete(keys) if "*" not in key]
    assert {m for m, _, _ in targets} == set(PUTS) - {"alive"} | {"root"}
    for ident in sorted(SERVICE_OF, key=lambda i: i in own_status):  # ros first
        s = sessions[ident]
        for _, key, _ in targets:
            s.put(key, f"{ident} {key}".encode(), congestion_control=zenoh.CongestionControl.BLOCK)
        if ident not in own_status:
            time.sleep(0.3)
            continue
        # Last, on a key it may put: what was allowed arrived before it (one link, one priority, in order).
        s.put(own_status[ident], f"{ident}/done {own_status[ident]}".encode(),
              congestion_control=zenoh.CongestionControl.BLOCK)

    allowed = {(ident, key) for member, key, arg in targets for ident in may_put(member, arg)}
    problems = []
    for b, box in inboxes.items():
        expected = {(a, key) for a, key in allowed if a != b}
        done = {(f"{a}/done", own_status[a]) for a in own_status if a != b}
        box.wait_for(expected | done, DELIVERY_S)
        with box.cond:
            got = {(a, key) for a, key in box.items if a != b and not a.endswith("/done")}
        problems += [f"{a}'s put on {key} did not reach {b}" for a, key in sorted(expected - got)]
        problems += [f"{a}'s put on {key} reached {b}: the router should refuse it" for a, key in sorted(got - expected)]
        problems += box.misdelivered
    assert not problems, "\n".join(problems)


def test_each_identity_declares_a_liveliness_token_only_on_its_own_alive_key(client, keys):
    """Identity X declares a token on every service's alive key in a robot namespace of its own; every session's
    liveliness subscriber sees exactly one token per identity: its own service's."""
    sessions = {ident: client(ident) for ident in SERVICE_OF}
    spaces = {ident: Keys(f"{keys.robot}-{ident}") for ident in SERVICE_OF}
    tokens = [sessions[ident].liveliness().declare_token(spaces[ident].alive(service))
              for ident in SERVICE_OF for service in ARGUMENTS["service"]]
    expected = {spaces[ident].alive(SERVICE_OF[ident]) for ident in SERVICE_OF if SERVICE_OF[ident]}
    seen: dict[str, set[str]] = {ident: set() for ident in SERVICE_OF}
    lock = threading.Lock()

    def on_token(ident: str):
        def record(sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                with lock:
                    seen[ident].add(str(sample.key_expr))
        return record

    subs = [s.liveliness().declare_subscriber("fasm/*/alive/*", on_token(ident), history=True)
            for ident, s in sessions.items()]
    deadline = time.monotonic() + DELIVERY_S

    def others(b: str) -> set[str]:
        return expected - {spaces[b].alive(SERVICE_OF[b] or "ros")}

    while time.monotonic() < deadline:
        with lock:
            if all(others(b) <= seen[b] for b in SERVICE_OF):
                break
        time.sleep(0.02)
    time.sleep(0.2)  # a token the router let through late would show here
    with lock:
        # A session's own tokens reach its own liveliness subscriber unchecked: only the others' count.
        views = {b: {k for k in seen[b] if not k.startswith(f"fasm/{keys.robot}-{b}/")} for b in SERVICE_OF}
    for b in SERVICE_OF:
        assert views[b] == others(b), (b, sorted(views[b] ^ others(b)))
    for s in subs:
        s.undeclare()
    for t in tokens:
        t.undeclare()


def test_only_each_keys_producers_deletes_arrive(client, keys):
    """A delete is a write too: the observer's delete of an estimate key ends that obstacle's track in the
    controller, so nobody else may. Every identity deletes every key (its name in the attachment); every other
    identity hears exactly the deletes of the key's producers."""
    sessions = {ident: client(ident) for ident in SERVICE_OF}
    heard: dict[str, set[tuple[str, str]]] = {ident: set() for ident in SERVICE_OF}
    cond = threading.Condition()

    def listener(ident: str):
        def on_sample(sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE and sample.attachment is not None:
                with cond:
                    heard[ident].add((sample.attachment.to_bytes().decode(), str(sample.key_expr)))
                    cond.notify_all()
        return on_sample

    subs = [s.declare_subscriber(keys.everything, listener(ident)) for ident, s in sessions.items()]
    own_status = {ident: keys.status(service) for ident, service in SERVICE_OF.items() if service}
    targets = [(member, key, arg) for member, concrete in key_members().items() if member != "alive"
               for key, arg in concrete(keys) if "*" not in key]
    time.sleep(0.5)  # the subscriptions reach the router
    for ident in sorted(SERVICE_OF, key=lambda i: i in own_status):  # ros, with no key of its own, first
        s = sessions[ident]
        for _, key, _ in targets:
            s.delete(key, attachment=ident.encode(), congestion_control=zenoh.CongestionControl.BLOCK)
        if ident not in own_status:
            time.sleep(0.3)
            continue
        s.delete(own_status[ident], attachment=f"{ident}/done".encode(), congestion_control=zenoh.CongestionControl.BLOCK)
    allowed = {(ident, key) for member, key, arg in targets for ident in may_put(member, arg)}
    problems = []
    for b in SERVICE_OF:
        expected = {(a, key) for a, key in allowed if a != b}
        done = {(f"{a}/done", own_status[a]) for a in own_status if a != b}
        deadline = time.monotonic() + DELIVERY_S
        with cond:
            while not (expected | done) <= heard[b] and time.monotonic() < deadline:
                cond.wait(0.05)
            got = {(a, key) for a, key in heard[b] if a != b and not a.endswith("/done")}
        problems += [f"{a}'s delete of {key} did not reach {b}" for a, key in sorted(expected - got)]
        problems += [f"{a}'s delete of {key} reached {b}: the router should refuse it" for a, key in sorted(got - expected)]
    for sub in subs:
        sub.undeclare()
    assert not problems, "\n".join(problems)


def ros_keys(domain_id: int) -> dict[str, set[str]]:
    """rmw_zenoh data keys of the cell's default [ros2] topics and one of the rest of a ROS graph (/rosout) -> the
    identities that may put them: the bridge its outputs, the cell's ROS nodes everything but FASM's keys."""
    from fasm.cell import Ros2Settings
    from fasm.ros2.contract import RosType, topic_key
    from fasm.ros2.graph import ROLES

    ros = Ros2Settings(domain_id=domain_id)
    table = {topic_key(domain_id, getattr(ros, f"{role}_topic"), ros_type): {"ros"} if kind.value == "MS" else
             {"ros", "ros2"} for role, ros_type, kind in ROLES}
    log = RosType("rcl_interfaces/msg/Log", "RIHS01_" + "0" * 64)
    table[topic_key(domain_id, "/rosout", log)] = {"ros"}
    return table


def test_only_the_bridge_and_the_ros_nodes_put_rmw_zenoh_keys_and_tokens(client):
    """Every identity puts on the rmw_zenoh key of each default [ros2] topic and of /rosout, and declares an
    `@ros2_lv` token; a second ros session (which may read the whole ROS graph) hears exactly the allowed ones, and
    the bridge hears the ROS nodes' /joint_states."""
    import random

    domain = random.randrange(100, 233)  # the tests share the router: a domain of its own
    table = ros_keys(domain)
    sessions = {ident: client(ident) for ident in SERVICE_OF}
    listener = client("ros")
    heard: set[tuple[str, str]] = set()
    tokens_seen: set[str] = set()
    bridge_heard: set[str] = set()
    cond = threading.Condition()

    def on_sample(sample) -> None:
        with cond:
            heard.add((sample.payload.to_bytes().decode(), str(sample.key_expr)))
            cond.notify_all()

    def on_token(sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with cond:
                tokens_seen.add(str(sample.key_expr))
                cond.notify_all()

    joint_states = next(k for k in table if "/joint_states/" in k)

    def on_bridge(sample) -> None:
        with cond:
            bridge_heard.add(sample.payload.to_bytes().decode())
            cond.notify_all()

    # each key on its own, as rmw_zenoh's subscriptions are declared (a bridge's publisher is told of a subscription
    # its rules include, not of a wildcard over the whole domain)
    subs = [listener.declare_subscriber(key, on_sample) for key in table] + [
        listener.liveliness().declare_subscriber(f"@ros2_lv/{domain}/**", on_token, history=True),
        sessions["ros2"].declare_subscriber(joint_states, on_bridge)]
    time.sleep(0.5)  # the subscriptions reach the router
    tokens = [s.liveliness().declare_token(f"@ros2_lv/{domain}/{ident}/0/0/NN/%/%/n") for ident, s in sessions.items()]
    # Declared publishers, as rmw_zenoh's and the bridge's are: they put only once the router has told them of a
    # subscriber (writer-side filtering), so the identity must also be told of the subscriptions it serves.
    publishers = {(ident, key): s.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                  for ident, s in sessions.items() for key in table}
    time.sleep(0.3)
    for (ident, key), publisher in publishers.items():
        publisher.put(ident.encode())
    expected = {(ident, key) for key, who in table.items() for ident in who}
    expected_tokens = {f"@ros2_lv/{domain}/{ident}/0/0/NN/%/%/n" for ident in ("ros", "ros2")}
    deadline = time.monotonic() + DELIVERY_S
    with cond:
        while not (expected <= heard and expected_tokens <= tokens_seen and "ros" in bridge_heard) \
                and time.monotonic() < deadline:
            cond.wait(0.05)
    time.sleep(0.3)  # a put or token the router let through late would show here
    with cond:
        problems = [f"{a}'s put on {k} did not arrive" for a, k in sorted(expected - heard)]
        problems += [f"{a}'s put on {k} arrived: the router should refuse it" for a, k in sorted(heard - expected)]
        problems += [f"token {t} {'missing' if t in expected_tokens else 'let through'}"
                     for t in sorted(tokens_seen ^ expected_tokens)]
        # the bridge's own put reaches its own subscriber unchecked
        problems += [f"the bridge heard /joint_states from {sorted(bridge_heard - {'ros2'})}, not only from ros"] \
            if bridge_heard - {"ros2"} != {"ros"} else []
    for item in subs + tokens + list(publishers.values()):
        item.undeclare()
    assert not problems, "\n".join(problems)
