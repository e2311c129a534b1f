"""coordinator.control for `props-coord stop`: request_stop says why a stop did not land (no run
on the bus at all, or the run is there and the router dropped the request: tests/test_secure_bus.py),
and who asks by default is a valid id."""
from __future__ import annotations

import pytest

from coordinator.control import StopUnanswered, request_stop, requester
from protocol import bus, keys


def test_a_stop_for_a_run_nobody_serves_is_unanswered_not_denied(endpoint, client):
    router = bus.open_session(bus.make_config("router", listen=[endpoint]))
    try:
        with pytest.raises(StopUnanswered, match=r"did not answer a stop request within 0.5s"):
            request_stop(client(), "no-such-run", timeout=0.5)
    finally:
        router.close()


def test_who_asks_by_default_is_a_worker_style_id():
    assert keys.check_id(requester(), "by") == requester()
