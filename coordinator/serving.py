"""What the coordinator answers: lease requests, submissions, policy and status queries, and the
workers' tokens coming and going. Decisions are functions of the run's state (coordinator/state.py)
taken under its lock, and return protocol messages; the handlers at the bottom turn a bus.Request's
bytes into those decisions and back, so every rule here is testable without a bus.
"""
from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from typing import Callable

import numpy as np

from protocol import Ack, Lease, LeaseRequest, ProtocolError, Reject, StopRequest, Submit, Wait, decode

from .audit import Auditor
from .events import EventLog
from .leases import check_submit
from .state import IterationState, Phase, RunState

log = logging.getLogger("props.coordinator")
MAX_STRIKES = 3  # expired leases after which a worker gets no more in this batch (unless a result of it is accepted)
MAX_REASON = 512  # characters of a refusal's reason (UTF-8: at most 2 KiB, under the 4 KiB string cap)
MAX_PARKED = 1024  # lease requests held at once; beyond, "wait" (a flood must not pile up queries)
CONTRACT_CODES = ("cost_out_of_bound", "collision_below_b")  # refusals the task itself may be the cause of
MAX_SUSPECTS = 8  # such samples waiting for the main thread to re-simulate them


class Tarpit:
    """A "wait" that a flood of new ids meets (no token, the budget of ids on probation in use,
    quarantined, struck: Serving.decide), to an id that is not proven, answered when its retry_s has
    passed, not at once: the coordinator enforces the pause it asks for. A client that ignores retry_s with many requests in
    flight under made-up ids (a flood: 64 outstanding made 1000-2400 requests/s) is slowed to its
    in-flight count over retry_s, instead of taking the interpreter lock from the run (measured: the
    honest iteration rate fell to 0.16-0.49 of its rate before the flood); an honest worker waits
    the same either way. At most MAX_HELD at once (beyond: answered at once, as before)."""

    MAX_HELD = 4096
    MAX_S = 1.0  # held at most this long: within any asker's query timeout (a quarantined worker is told to retry in 60 s)

    def __init__(self) -> None:
        self.heap: list = []
        self.count = itertools.count()  # ties in time are answered in arrival order, never compared as requests
        self.cond = threading.Condition()
        self.closed = False
        threading.Thread(target=self._serve, name="tarpit", daemon=True).start()

    def hold(self, due: float, request, reply) -> bool:
        """Keep `request` to answer `reply` at `due` (monotonic); False when full or closed (answer now)."""
        with self.cond:
            if self.closed or len(self.heap) >= self.MAX_HELD:
                return False
            request.hold()
            heapq.heappush(self.heap, (due, next(self.count), request, reply))
            self.cond.notify()
        return True

    def _serve(self) -> None:
        while True:
            with self.cond:
                while not self.closed and (not self.heap or self.heap[0][0] > time.monotonic()):
                    self.cond.wait(None if not self.heap else max(0.0, self.heap[0][0] - time.monotonic()))
                if self.closed and not self.heap:
                    return
                due, now = [], time.monotonic()
                while self.heap and (self.closed or self.heap[0][0] <= now):
                    due.append(heapq.heappop(self.heap))
            for _, _, request, reply in due:
                _answer_held(request, reply)

    def close(self) -> None:
        """Answer everything held now (the run ends: the queryables go)."""
        with self.cond:
            self.closed = True
            held, self.heap = self.heap, []
            self.cond.notify()
        for _, _, request, reply in held:
            _answer_held(request, reply)


def _answer_held(request, reply) -> None:
    try:
        request.answer(reply.encode())
    except Exception as e:  # the asker gave up meanwhile
        log.info("a held lease request could not be answered: %s", e)
    finally:
        request.close()


class Serving:
    """The answers of run `run` (cost bound b) from `state`; refusals are counted there and queued
    on `events`. `status_body()` gives the rest of a status record (config, task spec)."""

    def __init__(self, state: RunState, run: str, b: float, events: EventLog, status_body: Callable[[], dict],
                 probation: bool = True, auditor: Auditor | None = None) -> None:
        self.state, self.run, self.b, self.events, self.status_body = state, run, b, events, status_body
        self.probation = probation  # new ids share a lease budget until proven (audits on; off: trusted workers)
        self.auditor = auditor  # given every accepted training result (None: no audits, as in the rooms' tests)
        self.slow = Tarpit()

    # ---- decisions (pure but for the state they read and count into) ------------------------------
    def refusal(self, it: int, code: str, reason: str, count: bool = True) -> Reject:
        """A Reject, counted and queued as an event. A reason may quote the offending input: it is kept
        short, or a huge field would make a Reject over the message cap (no reply at all) or over the
        string cap (no reader could decode it)."""
        if len(reason) > MAX_REASON:
            reason = reason[: MAX_REASON - 20] + f"... ({len(reason)} chars)"
        if count:
            with self.state.lock:
                self.state.rejected[code] += 1
            self.events.queue("input_rejected", {"code": code, "reason": reason})
        return Reject(run=self.run, it=it, code=code, reason=reason)

    def read(self, payload: bytes | None, *types, key_id: str | None = None):
        """The message, or the Reject that refuses it (malformed, of another run, or, sent on a
        worker's own key, naming another worker than `key_id`, that key's id)."""
        try:
            msg = decode(payload, *types)
        except ProtocolError as e:
            return self.refusal(0, e.code, str(e))
        if msg.run != self.run:
            return self.refusal(msg.it, "wrong_run", f"this coordinator runs {self.run!r}, not {msg.run!r}")
        if key_id is not None and msg.worker != key_id:
            # On the secure profile the key's id is the sender's certificate's (the router's access
            # control): a message naming another id is someone else's claim.
            return self.refusal(msg.it, "id_mismatch", f"worker {msg.worker!r} in a message sent on the key of worker {key_id!r}")
        return msg

    def lease_reply(self, req: LeaseRequest, now: float) -> Lease | Wait:
        """The answer to a lease request now (under the lock): a lease, or why to wait."""
        return self.decide(req, now)[0]

    def decide(self, req: LeaseRequest, now: float) -> tuple[Lease | Wait, bool]:
        """(lease_reply's answer, whether to hold it for its retry_s: the waits that a flood of new
        ids meets, so the Tarpit slows exactly those. Not "batch fully leased": an honest new worker
        told that is woken by the next policy's push, which a held query would make it miss, and
        then asks at the batch's start, when there is room for it.)"""
        s, cur = self.state, self.state.current
        s.workers.asked(req.worker)
        shown = cur.it if cur.policy is not None else 0  # no batch was published yet: none to name
        if s.phase == Phase.FINISHED:
            return Wait(run=self.run, it=shown, retry_s=1.0, reason="run finished", finished=True), False
        if s.phase != Phase.COLLECT:
            # Short: the push of the next policy normally wakes the worker sooner, but the run may
            # end instead, and a worker that asks again soon learns it and leaves at once.
            return Wait(run=self.run, it=shown, retry_s=0.05, reason=f"coordinator is in {s.phase}"), False
        if req.worker in s.workers.quarantined:
            return Wait(run=self.run, it=cur.it, retry_s=60.0, reason="quarantined: an audit found your results wrong"), True
        if req.worker not in s.workers.tokens:
            # Work goes only to ids on the bus: one whose token the coordinator has not seen (yet: it
            # may be on its way) gets none, so leases cannot be taken under made-up ids.
            # Half a second: a worker declares its token before it asks, so only a request that
            # overtook its own token waits it out (and the Tarpit holds a flood's that long).
            return Wait(run=self.run, it=cur.it, retry_s=0.5,
                        reason="no liveliness token of this worker id on the bus (declare props/<run>/alive/worker/<id>)"), True
        if s.workers.strikes[req.worker] >= MAX_STRIKES:
            # Its leases keep expiring: no more work for it until one of its results is accepted
            # (a backup lease it already holds may still bring one).
            return Wait(run=self.run, it=cur.it, retry_s=1.0, reason=f"{MAX_STRIKES} of your leases expired; no more leases"), True
        active = s.workers.active(req.worker)
        on_probation = self.probation and not s.workers.proven(req.worker)
        budget = s.workers.unproven_budget(cur.book, cur.book.policy.first_size) if self.probation else None
        cap, reserve = (budget, 0) if on_probation else (None, 0)
        if self.probation and not on_probation:
            # A proven worker shares the batch with the proven, leaving the ids on probation what their
            # budget still lets them take: counted as workers, a hoarder's free ids halved the honest
            # worker's lease, and its batch took three leases where one did (measured: the honest rate
            # halved under a hoarder that held only its quarter of the batch).
            unproven = {w for w in active if not s.workers.proven(w)}
            active, reserve = active - unproven, (budget if unproven else 0)
        rec = cur.book.grant(req.worker, req.rate, len(active), now, s.workers.pool_rate(req.worker, req.rate, active),
                             s.workers.ref_rate(req.worker), cap=cap, backups=not on_probation, reserve=reserve)
        if rec is None:
            if cap == 0:
                return Wait(run=self.run, it=cur.it, retry_s=0.1, reason="the lease budget of new (unproven) worker ids is in use"), True
            return Wait(run=self.run, it=cur.it, retry_s=0.1, reason="batch fully leased"), False
        return Lease(run=self.run, it=cur.it, lease=rec.lease, start=rec.start, stop=rec.stop,
                     deadline_s=rec.deadline - rec.issued, last=cur.book.fully_leased, key=rec.key, rev=cur.rev), False

    def submission(self, sub: Submit) -> tuple[Ack | Reject, IterationState | None]:
        """(the answer, the batch this submission completed or None)."""
        s = self.state
        with s.lock:
            cur, phase = s.current, s.phase
        if cur.policy is None:  # nothing published yet
            return self.refusal(sub.it, "not_ready", "no batch is being collected yet"), None
        if sub.it > cur.it:
            return self.refusal(sub.it, "wrong_iteration", f"iteration {sub.it} is ahead of the current {cur.it}"), None
        if sub.it < cur.it or phase != Phase.COLLECT:
            # Late: that batch is complete and the first valid results won. Acknowledge, so the
            # worker stops retrying, with every sample counted as a duplicate.
            with s.lock:
                s.rejected["stale"] += 1
            return Ack(run=self.run, it=sub.it, lease=sub.lease, accepted=0, duplicates=sub.stop - sub.start), None
        rec = cur.book.known(sub.lease)
        expected = None

        def gains():
            nonlocal expected
            expected = cur.draws.gains(cur.plan, sub.start, sub.stop)
            return expected

        refused = check_submit(sub, rec, quarantined=s.workers.quarantined, n=cur.plan.n, expected=gains, b=self.b)
        if refused is not None:
            if refused[0] in CONTRACT_CODES and len(s.suspects) < MAX_SUSPECTS:
                bad = (sub.costs < 0) | (sub.costs > self.b) | (sub.collided & (sub.costs != self.b))
                k = int(np.argmax(bad))
                with s.lock:
                    s.suspects.append((cur.it, sub.start + k, expected[k].copy(), cur.policy.purpose))
            return self.refusal(sub.it, *refused), None
        with s.lock:
            if s.current is not cur:  # the batch moved on while we checked
                accepted, dup, complete = 0, sub.stop - sub.start, False
            else:
                stop = min(sub.stop, cur.book.M)
                fresh = np.flatnonzero(~cur.book.filled[sub.start:stop])  # the samples this result fills
                audited = self.auditor is not None and cur.job == "train"  # certification audits its own way
                # An id on probation has every sample checked, and counted only once checked right.
                every = audited and self.probation and not s.workers.proven(sub.worker)
                accepted, dup = cur.book.accept(rec, sub.start, expected, sub.costs, sub.collided, pending=every)
                complete = cur.book.complete
                if accepted:
                    s.workers.delivered(sub.worker, sub.stop - sub.start, time.monotonic() - rec.issued)
                    if audited:
                        self.auditor.submitted(cur.it, cur.policy.purpose, sub.worker, sub.start + fresh, expected[fresh],
                                               sub.costs[fresh], sub.collided[fresh], every=every, rev=cur.rev)
        return Ack(run=self.run, it=sub.it, lease=sub.lease, accepted=accepted, duplicates=dup), cur if complete else None

    def checked(self, it: int, worker: str, idx: np.ndarray, right: bool, every: bool, rev: int = 0) -> IterationState | None:
        """The auditor checked `worker`'s samples idx of batch `it`: right ones credit the worker (an
        id on probation graduates on them). A probation id's results (every: all of them checked)
        were held pending: right, they count now; wrong, the id is quarantined at once and its
        results freed for others before they ever counted (the batch's verdict reports it after).
        The batch this completed, or None."""
        s = self.state
        with s.lock:
            if right:
                s.workers.verified[worker] += int(idx.size)
            cur = s.current
            if not every or (cur.it, cur.rev) != (it, rev) or cur.job != "train":
                return None
            if right:
                cur.book.confirm(worker, idx)
            else:
                s.workers.quarantined.add(worker)
                s.workers.freed[worker] += cur.book.discard(worker)
                cur.book.drop_worker(worker)
            return cur if cur.book.complete else None

    def worker_seen(self, worker: str, appeared: bool) -> None:
        """A worker's token appeared or went: a worker gone has its leases closed (their indices free)."""
        s = self.state
        if appeared:
            with s.lock:
                s.workers.joined(worker)
            self.events.queue("worker_joined", {"worker": worker})
            return
        with s.lock:
            s.workers.left(worker)
            dropped = s.current.book.drop_worker(worker)
        self.events.queue("worker_left", {"worker": worker})
        for rec in dropped:
            self.events.queue("lease_expired", {"lease": rec.lease, "worker": worker, "start": rec.start,
                                                "stop": rec.stop, "why": "worker left"})

    # ---- handlers: bytes in, bytes out ----------------------------------------------------------------
    def on_lease(self, request, key_id: str | None = None) -> None:
        req = self.read(request.payload, LeaseRequest, key_id=key_id)
        if isinstance(req, Reject):
            request.refuse(req.encode())
            return
        s = self.state
        with s.lock:
            if s.between_batches() and len(s.parked) < MAX_PARKED:
                # Held, not answered "wait": the next policy is being computed (or is about to be:
                # the batch is in) and answer_parked() answers with a lease of it at once, a push
                # and a lease round trip sooner than a worker woken by the push could ask (the
                # worker waits within its query timeout: an update takes milliseconds).
                s.parked.append((request, req))
                request.hold()
                return
            now = time.monotonic()
            reply, slow = self.decide(req, now)
            slow = slow and self.probation and not s.workers.proven(req.worker)
        if slow and self.slow.hold(now + min(reply.retry_s, Tarpit.MAX_S), request, reply):
            return
        request.answer(reply.encode())

    def answer_parked(self) -> None:
        """Answer the lease requests held during the update, as they would be answered now."""
        s = self.state
        with s.lock:
            held, s.parked = s.parked, []
            replies = [(request, self.lease_reply(req, time.monotonic())) for request, req in held]
        for request, reply in replies:
            try:
                request.answer(reply.encode())
            except Exception as e:  # the worker gave up meanwhile: its lease expires like any other
                log.info("a held lease request could not be answered: %s", e)
            finally:
                request.close()

    def on_submit(self, request, key_id: str | None = None) -> None:
        sub = self.read(request.payload, Submit, key_id=key_id)
        if isinstance(sub, Reject):
            request.refuse(sub.encode())
            return
        reply, completed = self.submission(sub)
        # The batch is announced complete after the reply: the main thread wakes into the update
        # and holds the GIL for milliseconds; an ack sent after that reached its worker up to
        # 7 ms late (measured), and that worker then prepared its next lease late.
        try:
            if isinstance(reply, Reject):
                request.refuse(reply.encode())
            else:
                request.answer(reply.encode())
        finally:
            if completed is not None:
                completed.done.set()

    def on_checked(self, it: int, worker: str, idx: np.ndarray, right: bool, every: bool, rev: int = 0) -> None:
        completed = self.checked(it, worker, idx, right, every, rev)
        if completed is not None:
            completed.done.set()

    def on_policy(self, request) -> None:
        cur = self.state.current
        if cur.policy is None:
            request.refuse(Reject(run=self.run, it=0, code="not_ready", reason="no policy yet").encode())
        else:
            request.answer(cur.policy.encode())

    def on_status(self, request) -> None:
        request.answer(self.status_record())

    def on_stop(self, request) -> None:
        """A StopRequest: the run ends cleanly at its next iteration boundary (the final policy is
        written and certified as at any stopping rule); the answer is the status record, which says
        so. A run that has finished refuses it."""
        req = self.read(request.payload, StopRequest)
        if isinstance(req, Reject):
            request.refuse(req.encode())
            return
        s = self.state
        with s.lock:
            finished = s.phase == Phase.FINISHED
            if not finished and s.stop_requested is None:
                s.stop_requested = {"by": req.by, "reason": req.reason}
                self.events.queue("stop_requested", dict(s.stop_requested))
        if finished:
            request.refuse(self.refusal(s.current.it, "finished", "the run has already finished", count=False).encode())
            return
        request.answer(self.status_record())

    def status_record(self) -> bytes:
        from protocol import records

        s = self.state
        cur = s.current
        with s.lock:
            body = {
                "state": str(s.phase),
                **self.status_body(),
                "workers": sorted(s.workers.tokens),
                "collected": cur.book.n_filled,
                "progress": s.latest,
                "rejected": dict(s.rejected),
                "stopped_by": s.finished_reason,
                "stop_requested": s.stop_requested,
            }
        return records.encode_record(records.STATUS, self.run, cur.it, body)
