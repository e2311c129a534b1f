"""A worker on the secure profile with the wrong identity (issue 25): given the observer's
certificate, whose access control lets it read policies but not ask for work, the worker says that
access was denied, not that its coordinator "is not answering", and keeps asking (a pinned worker
waits for its coordinator whatever happens)."""
from __future__ import annotations

import logging
import threading

import pytest

from protocol import Wait, bus
from rollout_worker.worker import Worker, WorkerConfig
from test_secure_bus import held, open_as, pki, profile, replies, run_keys, secure_router, serve, tokens, wait_for  # noqa: F401

pytestmark = pytest.mark.timeout(60)


def test_a_worker_with_the_observers_certificate_says_its_access_is_denied(open_as, pki, secure_router, held, caplog):
    _, endpoint = secure_router
    k = run_keys()
    coord, observer = open_as("coordinator"), open_as("observer")
    held.append(bus.token(coord, k.alive_coordinator))
    held.append(serve(coord, k.lease, Wait(run=k.run, it=0, retry_s=0.1, reason="run finished", finished=True).encode()))
    held.append(serve(coord, k.policy, b"policy"))
    # What the observer may see is there: the coordinator's token and its policy queryable.
    assert wait_for(lambda: tokens(observer, k.alive_coordinator) == [k.alive_coordinator] and replies(observer, k.policy) == [b"policy"])
    config = WorkerConfig(connect=(endpoint,), run=k.run, worker_id="wrong-identity", exit_when_done=True, link_lease_ms=1000,
                          zenoh_config=str(profile("observer-secure.json5", pki["certs"], pki["tmp"])))
    worker = Worker(config)
    thread = threading.Thread(target=worker.run, daemon=True)
    with caplog.at_level(logging.INFO, logger="props.worker"):
        thread.start()
        try:
            said = wait_for(lambda: "denied" in caplog.text, 20)
            assert thread.is_alive()  # it keeps asking
        finally:
            worker.stop.set()
            thread.join(10)
    lines = [r for r in caplog.records if r.name == "props.worker"]
    assert said, [r.getMessage() for r in lines]
    denied = [r for r in lines if "denied" in r.getMessage()]
    assert denied[0].levelno == logging.ERROR
    assert denied[0].getMessage().startswith(f"worker wrong-identity: access to run {k.run} denied: ")
    assert "access control" in denied[0].getMessage() and "worker's certificate" in denied[0].getMessage()
    assert not any("is not answering" in r.getMessage() for r in lines)
    assert worker.stats["leases"] == 0


def test_a_worker_with_its_own_certificate_is_never_told_it_is_denied(open_as, pki, secure_router, held, caplog):
    """The same coordinator, a worker's identity: the run ends for it, and nothing says denied."""
    _, endpoint = secure_router
    k = run_keys()
    coord = open_as("coordinator")
    held.append(bus.token(coord, k.alive_coordinator))
    # On the secure profile a worker asks on its own key (props/<run>/lease/<its certificate's CN>).
    held.append(serve(coord, k.leases, Wait(run=k.run, it=0, retry_s=0.1, reason="run finished", finished=True).encode()))
    held.append(serve(coord, k.policy, b"policy"))
    config = WorkerConfig(connect=(endpoint,), run=k.run, exit_when_done=True, link_lease_ms=1000,
                          zenoh_config=str(profile("worker-secure.json5", pki["certs"], pki["tmp"])))
    with caplog.at_level(logging.INFO, logger="props.worker"):
        code = Worker(config).run()
    assert code == 0 and "denied" not in caplog.text
