"""`fasm.node.wait_for_services` over a real router: a liveliness token that is put counts, one that went does not."""

from __future__ import annotations

import time

from fasm.node import wait_for_services
from zenoh_fixtures import client, hard_timeout, keys, router  # noqa: F401


def test_wait_for_services_sees_the_tokens_put_and_not_the_ones_gone(client, keys):  # noqa: F811
    operator, controller, observer = client("operator"), client("controller"), client("observer")
    token = controller.liveliness().declare_token(keys.alive("controller"))
    gone = observer.liveliness().declare_token(keys.alive("observer"))
    gone.undeclare()
    deadline = time.monotonic() + 5.0  # the router forgets the token a moment later: wait until the operator does
    while list(operator.liveliness().get(keys.alive("observer"), timeout=0.2)) and time.monotonic() < deadline:
        time.sleep(0.02)
    t0 = time.monotonic()
    assert wait_for_services(operator, keys, ["controller"], 5.0) == []
    assert time.monotonic() - t0 < 2.0
    assert wait_for_services(operator, keys, ["controller", "observer"], 0.5) == ["observer"]
    token.undeclare()
