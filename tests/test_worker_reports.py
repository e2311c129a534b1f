"""What a worker says (issue 25), on a real Zenoh bus on loopback: a lease request its coordinator
held past the query's timeout is no answer (not an unreadable reply logged as an ERROR)."""
from __future__ import annotations

import logging
import threading
import uuid

import pytest

from protocol import RunKeys, bus
from rollout_worker.worker import Worker, WorkerConfig
from test_worker_hostile import wait_until

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def router(endpoint):
    """A zenoh router on loopback that every session joins as a client."""
    session = bus.open_session(bus.make_config("router", listen=[endpoint]))
    yield endpoint
    session.close()


def worker_lines(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "props.worker"]


def test_a_lease_request_held_past_its_timeout_is_no_answer_not_an_unreadable_reply(router, caplog):
    """A coordinator that holds lease requests (as one does at the end of a run) makes zenoh answer
    each with its own error reply, 'Timeout', which is no msgpack: before, every worker logged
    ERROR `unreadable lease reply (not a msgpack message: ExtraData ...)` and counted bad input."""
    k = RunKeys("held-" + uuid.uuid4().hex[:6])
    coordinator = bus.open_session(bus.make_config("client", connect=[router]))
    held: list = []  # the queries, never answered: zenoh answers each with 'Timeout' at the worker's timeout
    handles = [bus.token(coordinator, k.alive_coordinator),
               coordinator.declare_queryable(k.lease, held.append, complete=True)]
    worker = Worker(WorkerConfig(connect=(router,), run=k.run, worker_id="patient", request_timeout_s=0.3, link_lease_ms=1000))
    thread = threading.Thread(target=worker.run, daemon=True)
    try:
        with caplog.at_level(logging.DEBUG, logger="props.worker"):
            thread.start()
            # The third request comes after the first two were answered 'Timeout' and handled.
            assert wait_until(lambda: len(held) >= 3, 30), f"the worker asked {len(held)} times"
    finally:
        worker.stop.set()
        thread.join(10)
        held.clear()
        for h in reversed(handles):
            h.undeclare()
        coordinator.close()
    errors = [r.getMessage() for r in caplog.records if r.name == "props.worker" and r.levelno >= logging.WARNING]
    assert errors == [], errors
    assert worker.stats["bad_input"] == 0
    lines = worker_lines(caplog)
    assert f"coordinator of run {k.run} is not answering; asking again (every 2 s at most)" in lines
    assert any("taken as no answer" in line and "Timeout" in line for line in lines), lines
