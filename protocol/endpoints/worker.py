"""The worker's side of the bus: its session, its liveliness token and policy subscriber for each
run it serves, and the queries it sends (lease, submit, policy; the coordinators' tokens), with
plain bytes in and out (es_distributed's WorkerClient). rollout_worker touches nothing else of the bus.

A query's answers come as `Replies`: an iterator of (ok, payload bytes), one per reply, every
responder of the key answering (target ALL, consolidation NONE: a forged responder cannot hide the
coordinator); ok is False for an error reply (a coordinator's Reject, or zenoh's own text, such as
'Timeout' when a queryable held the query past its timeout). The query is sent when the method is
called, so the caller may work before reading its answers.
"""
from __future__ import annotations

import threading
from typing import Callable, Iterator

from .. import bus, identity
from ..keys import RunKeys

Replies = Iterator[tuple[bool, bytes]]


def _replies(pending) -> Replies:
    while (got := bus.first_reply(pending)) is not None:
        yield got


class WorkerEndpoint:
    """A worker's session: a client of the routers in `connect` (else the config file's, else the
    local default), opened by `open` and closed by `close` (or a `with` block)."""

    def __init__(self, *, connect: tuple[str, ...] | list[str] = (), config_file: str = "", link_lease_ms: int | None = None,
                 timeout_s: float = 5.0) -> None:
        """Raises FileNotFoundError or ValueError for a zenoh config file that is missing or refused."""
        self._conf = bus.make_config("client", connect=list(connect), config_file=config_file or None, link_lease_ms=link_lease_ms)
        self.routers: list[str] = bus.endpoints(self._conf, "connect")  # where it connects
        self.timeout_s = timeout_s  # of every query
        # A worker that presents a certificate asks and submits on its own keys, which the secure
        # profile's router admits for that certificate only; without one, on the run's keys (any id).
        self.own_keys = identity.presents_certificate(self._conf)
        self._session = None

    def open(self, stop: threading.Event | None = None, on_wait: Callable[[str], None] | None = None) -> bool:
        """Wait for a router (bus.open_session: on_wait says what it waits for); False when stopped first."""
        self._session = bus.open_session(self._conf, stop=stop, on_wait=on_wait)
        return self._session is not None

    def close(self) -> None:
        if self._session is not None:
            session, self._session = self._session, None
            session.close()

    def __enter__(self) -> WorkerEndpoint:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def alive_runs(self, timeout: float, *, prefix: str = "", run: str = "") -> list[str]:
        """Runs whose coordinator's token is on the bus, sorted (those of `prefix`; only `run` if given)."""
        return bus.alive_runs(self._session, timeout, prefix=prefix, run=run)

    def join(self, run: str, worker_id: str, on_policy: Callable[[bytes], None]) -> RunLink:
        """Serve `run`: this worker's token on the bus, and each policy pushed on the run's key handed
        to on_policy(bytes) on a zenoh thread (never block there, nor call the bus)."""
        return RunLink(self, run, worker_id, on_policy)

    def _ask(self, key: str, payload: bytes) -> Replies:
        return _replies(bus.send_query(self._session, key, payload, self.timeout_s))


class RunLink:
    """A worker on one run, from `join` to `leave` (or the end of a `with` block)."""

    def __init__(self, endpoint: WorkerEndpoint, run: str, worker_id: str, on_policy: Callable[[bytes], None]) -> None:
        self.run = run
        self._endpoint, self._keys, self._worker = endpoint, RunKeys(run), worker_id
        session = endpoint._session
        self._token = bus.token(session, self._keys.alive_worker(worker_id))
        try:
            # Policies are pushed too: a worker told to wait wakes as soon as the next one is out.
            self._pushes = bus.subscribe(session, self._keys.policy, lambda _key, payload: on_policy(payload))
        except BaseException:
            self._token.undeclare()
            raise

    def ask_lease(self, payload: bytes) -> Replies:
        """A LeaseRequest's answers: Lease, Wait or Reject. With a certificate, asked on this worker's
        own key (the secure profile's router lets only the certificate of that id use it)."""
        key = self._keys.lease_of(self._worker) if self._endpoint.own_keys else self._keys.lease
        return self._endpoint._ask(key, payload)

    def ask_submit(self, payload: bytes) -> Replies:
        """A Submit's answers: Ack or Reject (with a certificate, on this worker's own key, as ask_lease)."""
        key = self._keys.submit_of(self._worker) if self._endpoint.own_keys else self._keys.submit
        return self._endpoint._ask(key, payload)

    def ask_policy(self) -> Replies:
        """The current policy, from the coordinator's queryable."""
        return self._endpoint._ask(self._keys.policy, b"")

    def leave(self) -> None:
        self._pushes.undeclare()
        self._token.undeclare()

    def __enter__(self) -> RunLink:
        return self

    def __exit__(self, *exc) -> None:
        self.leave()
