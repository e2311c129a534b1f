"""The coordinator's side of the bus: its token, its queryables, the workers' tokens it watches
and its four publications, behind plain handlers and plain `publish_*` verbs.

    endpoint = CoordinatorEndpoint(session, RunKeys(run), handlers)   # declares everything
    endpoint.publish_policy(raw)                                       # msgpack bytes
    endpoint.close()                                                   # undeclares, newest first

Handlers get a bus.Request (payload bytes, answer/refuse/hold) or, for liveliness, (worker id,
appeared); they run on zenoh threads and must not block. Leases and submissions are served on two
keys each: the per-worker one (props/<run>/lease/<worker id>; the handler also gets that id, which
the message's must equal: on the secure profile the router lets only the certificate of that name
ask there) and the unkeyed one (props/<run>/lease: any id, the plain profile's).

Progress, events and the certificate are kept (the last PROGRESS_KEPT, EVENTS_KEPT and
CERTIFICATES_KEPT): a subscriber with history (bus.subscribe(history=True): `props-coord watch`)
joining mid-run gets the run so far, then the live records, none twice. Kept in this process's
memory: a resumed run's history starts at the iteration it resumed from (the run directory has all).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from .. import bus
from ..keys import RunKeys

# Records a late joiner receives first: every iteration of all but the longest runs (200 by
# default; a record is a few kB), and the events of the run's end under a flood of others.
PROGRESS_KEPT = 10_000
EVENTS_KEPT = 10_000
CERTIFICATES_KEPT = 100


@dataclass(frozen=True)
class CoordinatorHandlers:
    lease: Callable[..., None]  # (request) on the unkeyed key, (request, worker id of the key) on a worker's own
    submit: Callable[..., None]
    policy: Callable[[bus.Request], None]
    status: Callable[[bus.Request], None]
    stop: Callable[[bus.Request], None]
    worker: Callable[[str, bool], None]  # (worker id, its token appeared)


class CoordinatorEndpoint:
    def __init__(self, session, keys: RunKeys, handlers: CoordinatorHandlers) -> None:
        self.keys = keys
        self._policy = bus.publisher(session, keys.policy, bus.MSGPACK)
        self._progress = bus.publisher(session, keys.progress, bus.JSON, kept=PROGRESS_KEPT)
        self._events = bus.publisher(session, keys.events, bus.JSON, kept=EVENTS_KEPT)
        self._certificate = bus.publisher(session, keys.certificate, bus.JSON, kept=CERTIFICATES_KEPT)

        def on_token(key: str, appeared: bool) -> None:
            worker = keys.worker_of(key)
            if worker is not None:
                handlers.worker(worker, appeared)

        self._handles = [
            bus.token(session, keys.alive_coordinator),
            bus.serve(session, keys.lease, handlers.lease, bus.MSGPACK),
            bus.serve(session, keys.leases, lambda r: handlers.lease(r, keys.keyed_worker(r.key)), bus.MSGPACK),
            bus.serve(session, keys.submit, handlers.submit, bus.MSGPACK),
            bus.serve(session, keys.submits, lambda r: handlers.submit(r, keys.keyed_worker(r.key)), bus.MSGPACK),
            bus.serve(session, keys.policy, handlers.policy, bus.MSGPACK),
            bus.serve(session, keys.status, handlers.status, bus.JSON),
            bus.serve(session, keys.stop, handlers.stop, bus.JSON),
            bus.watch_tokens(session, keys.alive_workers, on_token, history=True),
        ]

    def publish_policy(self, raw: bytes) -> None:
        self._policy.put(raw)

    def publish_progress(self, raw: bytes) -> None:
        self._progress.put(raw)

    def publish_event(self, raw: bytes) -> None:
        self._events.put(raw)

    def publish_certificate(self, raw: bytes) -> None:
        self._certificate.put(raw)

    def close(self) -> None:
        """Undeclare the token, the queryables and the subscriber, newest first (the session may
        already be closing: what cannot be undeclared is gone anyway)."""
        for h in reversed(self._handles):
            try:
                h.undeclare()
            except Exception:
                pass
