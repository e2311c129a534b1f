"""One run served by a worker: ask for a lease, get its policy, simulate it as one batch, submit
until acknowledged (RunServer), over the run's RunLink (protocol.endpoints.worker).

Every reply is read against the run and this worker's caps (checks.py) and the policy it works on
is the Trust's belief (trust.py); bad input is logged, rate-limited, and answered by backing off.
"""
from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING, Callable

import numpy as np

from props.sampling import FixedGains, SamplingPlan, context_seeds, gains_from_draws, standard_draws
from protocol import Ack, Lease, LeaseRequest, Policy, ProtocolError, Reject, Submit, Wait
from protocol.endpoints.worker import Replies, RunLink

from .batch import PrepareFailed
from .checks import Take, check_ack, check_lease, is_reject, read, wait_seconds
from .policy import PolicyKeeper
from .trust import Heard

if TYPE_CHECKING:
    from .worker import Worker

log = logging.getLogger("props.worker")

# Replies read per query, past those a worker refuses: a forger may answer first, and many times
# (each reply is size-capped before decoding, MAX_REPLY_BYTES / MAX_POLICY_BYTES).
MAX_REPLIES = 64
SILENT_SAY_EVERY = 15  # unanswered lease requests between two lines about it (about 30 s at 2 s each)


class RunServer:
    """One run, from joining it to 'finished', 'gone' (its coordinator) or 'stopped'."""

    def __init__(self, worker: Worker, run: str) -> None:
        self.w, self.run = worker, run
        self.config, self.trust, self.tasks = worker.config, worker.trust, worker.tasks
        self.link: RunLink | None = None
        self.held = False  # the last query reached a queryable that held it past its timeout (zenoh's error reply)
        self.keeper = PolicyKeeper(self)

    def serve(self) -> str:
        """Hold a token and serve the run until it finishes, its coordinator goes, or the worker stops."""
        w = self.w
        # A new run: nothing of the last one may be taken for this one's (iteration numbers repeat).
        self.trust.reset(self.run)
        w.ahead.reset()
        w.pulse.start(self.run)
        with w.endpoint.join(self.run, w.worker_id, self.on_push) as self.link:
            return self._loop()

    def on_push(self, raw: bytes) -> None:
        """Zenoh thread: note the pushed policy and wake the loop (no bus calls here, nothing raised)."""
        try:
            heard = self.trust.hear_push(raw)
            if heard.heard is Heard.UNREADABLE:
                self.w.complaints.say("push", f"ignoring an unreadable pushed policy: {heard.why}")
            elif heard.heard is Heard.CONTRADICTS:
                self.w.complaints.say("push_disagrees", f"pushed policies of iteration {heard.it} disagree; asking the queryable", logging.INFO)
            if heard.heard.wakes:
                self.w.wake.set()
        except Exception as e:  # never into zenoh's thread; hear_push raises nothing it knows of
            self.w.complaints.say("push", f"ignoring a pushed policy: {type(e).__name__}: {e}")

    # ---- the lease loop ---------------------------------------------------------------------------
    def _loop(self) -> str:
        w, config = self.w, self.config
        backoff, served, silent = 0.05, False, 0
        # A pinned worker stays, whatever it hears: its coordinator may come back with --resume.
        # An unpinned one leaves a run that finished or lost its coordinator (another may be on the
        # bus), and so does a throw-away worker (exit_when_done) once it has served its run.
        may_leave = not config.run or config.exit_when_done
        while not w.stop.is_set():
            w.pulse.tick()
            req = LeaseRequest(run=self.run, it=self.trust.iteration(), worker=w.worker_id, rate=self.tasks.rate)
            got = self.ask(self.link.ask_lease(req.encode()), None, self._lease_take)
            if got is None and may_leave and (served or not config.run) and not self._alive():
                log.info("the coordinator of run %s is gone; leaving it", self.run)
                return "gone"
            if got is None:
                if silent % SILENT_SAY_EVERY == 0:  # said once, then about every 30 s: a pinned worker may wait for hours
                    self._say_unanswered()
                silent += 1
                w.stop.wait(backoff)
                backoff = min(2.0, backoff * 2)
                continue
            backoff, served, silent = 0.05, True, 0
            if self._on_lease_reply(got[1], may_leave):
                return "finished"
        return "stopped"

    def _read_lease(self, raw) -> Lease | Wait | Reject:
        return read(raw, self.run, Lease, Wait, Reject)

    def _lease_take(self, raw) -> Take:
        """A lease or a wait is acted on; "finished" or a refusal only if nobody says otherwise."""
        msg = self._read_lease(raw)
        return Take.ACT if isinstance(msg, Lease) or (isinstance(msg, Wait) and not msg.finished) else Take.FALLBACK

    def _on_lease_reply(self, raw: bytes, may_leave: bool) -> bool:
        """Act on the lease request's answer; True when the run finished and this worker leaves it."""
        try:
            msg = self._read_lease(raw)
        except ProtocolError as e:
            self.bad("lease_reply", f"unreadable lease reply ({e}); is the coordinator a compatible version?", logging.ERROR)
            return False
        if isinstance(msg, Reject):
            self.bad("lease_refused", f"lease request refused: {msg.reason} ({msg.code})", logging.ERROR)
            return False
        if isinstance(msg, Wait):
            if msg.finished and may_leave:
                return True
            if not msg.finished:
                self.trust.waited(msg.it)
            if not msg.finished and self.config.prepare_ahead:
                self._prepare_next(msg.it)
            self.w.wake.wait(wait_seconds(msg))
            self.w.wake.clear()
            return False
        self._work(msg)
        return False

    def _alive(self) -> bool:
        """Whether the run's coordinator's token is on the bus."""
        return bool(self.w.alive_runs(run=self.run))

    def _say_unanswered(self) -> None:
        """No lease request answered: say so, naming an access-control denial where it is one."""
        if not self.held and self._denied():
            log.error("worker %s: access to run %s denied: its coordinator is on the bus and answers policy queries, but "
                      "no lease request of this worker gets through the router's access control; give this worker a "
                      "worker's certificate (deploy/README.md: identities), and no --id but its certificate's CN (the "
                      "router binds ids to it); asking again", self.w.worker_id, self.run)
        else:
            log.info("coordinator of run %s is not answering; asking again (every 2 s at most)", self.run)

    def _denied(self) -> bool:
        """The coordinator's token is on the bus and its policy queryable answers, but its lease
        queryable does not: zenoh's access control drops a denied query silently, and this is how
        that looks from here (the observer's certificate may read policies, not ask for work; the
        coordinator declares its lease queryable before its policy one and undeclares it after; a
        lease request it held past the timeout is no denial, see `held`)."""
        return self._alive() and any(ok for ok, _ in self.link.ask_policy())

    def ask(self, replies: Replies, meanwhile: Callable[[], None] | None, take: Callable[[bytes], Take]) -> tuple[bool, bytes] | None:
        """A query's answer: (ok, payload) of the reply to act on, or None when nobody answered
        (coordinator away). `meanwhile` runs between sending the query and reading its answer.

        Every responder of the key answers, so a forged one cannot hide the coordinator. `take(payload)`
        (a reader that raises on what it refuses) says which reply to act on (Take): up to
        MAX_REPLIES are read until one is to act on at once; else the first one only to fall back on
        wins (a reply that would make this worker leave or give up: `finished`, a refusal, a spec it
        cannot run). A forged `finished` or unrunnable spec alone can therefore make a worker leave
        only where no genuine coordinator answers at all. When it takes none, the first reply is
        returned (the caller reads it again and says why). An error reply that is no protocol Reject
        is zenoh's own ('Timeout': a queryable held the query past its timeout): no answer."""
        if meanwhile is not None:
            meanwhile()
        first = fallback = None
        self.held = False
        for n, got in enumerate(replies):
            if n >= MAX_REPLIES:
                break
            ok, raw = got
            if not ok and not is_reject(raw):
                self.held = True
                self.w.complaints.say("bus_error", f"run {self.run}: an error reply from the bus, not the coordinator's "
                                                   f"({bytes(raw[:80])!r}): taken as no answer", logging.DEBUG)
                continue
            if first is None:
                first = got
            try:
                act = take(raw)
            except Exception:  # refused: read the next reply, if any
                act = Take.REFUSE
            if act is Take.ACT:
                return got
            if act is Take.FALLBACK and fallback is None:
                fallback = got
        return fallback or first

    # ---- a lease ------------------------------------------------------------------------------------
    def _work(self, lease: Lease) -> None:
        if not self.keeper.policy_for(lease.it, lease.rev):
            return
        belief, tasks = self.trust.belief, self.tasks
        why = check_lease(lease, belief.policy)
        if why is not None:
            # The lease or the policy is not the coordinator's: ask for both again.
            self.distrust("lease", f"refusing a lease: {why}", lease.it)
            return
        # At most cap samples: a larger lease is done in part, the rest leased again by the coordinator.
        stop = min(lease.stop, lease.start + tasks.cap)
        if stop < lease.stop:
            self.w.complaints.say("lease_cut", f"lease [{lease.start}, {lease.stop}) exceeds this worker's caps (lease_cap {tasks.cap}); "
                                               f"simulating [{lease.start}, {stop})", logging.INFO)
        self.w.ahead.leased(lease, stop)
        try:
            sub, sim_s = self._simulate(lease, stop, belief.policy, belief.plan)
            payload = sub.encode()
        except Exception as e:  # a spec its validation let through and its simulation refuses, or a broken task
            self.w.ahead.ready = None
            self.distrust("simulate", f"simulating [{lease.start}, {stop}) of run {self.run} iteration {lease.it} failed: "
                                      f"{type(e).__name__}: {e}", lease.it)
            return
        tasks.record_rate((stop - lease.start) / max(sim_s, 1e-6))
        self.w.stats["leases"] += 1
        self.w.pulse.leased(lease.it, lease.start, stop)
        # The batch's last lease: the coordinator updates the policy as soon as these results are in,
        # so prepare the next iteration's seed-only work while the acknowledgement and the update
        # run, instead of after a lease request answered "wait" (measured: 5-7 ms a batch idle).
        meanwhile = (lambda: self._prepare_after_last(lease.it)) if lease.last and stop == lease.stop and self.config.prepare_ahead else None
        self._submit(payload, meanwhile, sub)

    def _simulate(self, lease: Lease, stop: int, policy: Policy, plan: SamplingPlan | FixedGains) -> tuple[Submit, float]:
        """Samples [lease.start, stop) simulated as one batch (with the work prepared for exactly
        them, if any): the submission, and the seconds it took, preparation included."""
        task = self.tasks.task
        t = time.perf_counter()
        idx = np.arange(lease.start, stop)
        ready = self.w.ahead.take(lease, stop, policy, plan, self.tasks.spec_json)
        if ready is not None:
            xi = gains_from_draws(plan, ready.z)
            result = task.simulate(xi, ready.seeds, prepared=ready.prepared)
            self.w.stats["prepared_used"] += 1
        else:
            xi = gains_from_draws(plan, standard_draws(policy.seed, lease.it, idx, plan.n, plan.antithetic, policy.purpose))
            result = task.simulate(xi, context_seeds(policy.seed, lease.it, idx, policy.purpose))
        # The rate counts the preparation too: leases are sized and timed by the whole work they take.
        sim_s = time.perf_counter() - t + (ready.seconds if ready is not None else 0.0)
        costs, collided = np.asarray(result.costs, dtype=np.float64), np.asarray(result.collided, dtype=bool)
        if costs.shape != (idx.size,) or collided.shape != (idx.size,):
            raise ValueError(f"the task returned costs {costs.shape} and collided {collided.shape} for {idx.size} samples")
        sub = Submit(run=self.run, it=lease.it, lease=lease.lease, worker=self.w.worker_id, start=lease.start, stop=stop,
                     xi=xi, costs=costs, collided=collided, sim_s=sim_s, key=lease.key)
        return sub, sim_s

    def _submit(self, payload: bytes, meanwhile: Callable[[], None] | None, sub: Submit) -> None:
        """Retry until acknowledged (or refused): a result is never silently lost. `meanwhile` runs
        once, while the first try is on its way. A reply that is no answer to `sub` (another run,
        iteration or lease, counts beyond the samples sent) drops the submission (its lease is
        reissued); a refusal drops the policy too (forged_gains: it is not the coordinator's)."""
        w, delay = self.w, 0.05

        def reader(raw):
            msg = read(raw, self.run, Ack, Reject)
            why = check_ack(msg, sub) if isinstance(msg, Ack) else None
            if why is not None:
                raise ProtocolError("bad_field", why)
            return msg

        def take(raw) -> Take:
            reader(raw)
            return Take.ACT

        while True:
            got, meanwhile = self.ask(self.link.ask_submit(payload), meanwhile, take), None
            if got is not None:
                try:
                    msg = reader(got[1])
                except ProtocolError as e:
                    self.bad("submit_reply", f"unusable submit reply ({e}); dropping this submission", logging.ERROR)
                    return
                w.stats["submits"] += 1
                if isinstance(msg, Ack):
                    w.stats["samples"] += msg.accepted
                    w.backoff.reset()  # served: whatever went wrong before is over
                else:
                    # Refused (forged_gains above all: our gains are not the coordinator's): the policy
                    # we drew them from may not be its own, so it is asked of the queryable again.
                    w.stats["rejected"] += 1
                    self.distrust("submit_refused", f"submission refused: {msg.reason} ({msg.code}); asking for the policy again",
                                  sub.it, logging.ERROR)
                return
            if w.stop.is_set():
                log.warning("stopping with an unacknowledged submission; its lease will be reissued")
                return
            w.stats["retries"] += 1
            w.stop.wait(delay)
            delay = min(2.0, delay * 2)

    def _prepare_next(self, it: int) -> bool:
        """Told to wait in iteration `it` (its batch is leased out, or the policy is being updated), or
        having sent the results of the batch's last lease: do now the seed-only work of the lease
        expected in iteration it + 1 (Lookahead). True when it prepared something new."""
        belief = self.trust.belief
        try:
            return self.w.ahead.prepare(it, belief.policy if belief else None, belief.plan if belief else None,
                                        self.tasks.task, self.tasks.spec_json)
        except PrepareFailed as e:
            self.w.complaints.say("prepare", str(e))
            return False

    def _prepare_after_last(self, it: int) -> None:
        if self._prepare_next(it):
            self.w.stats["prepared_after_submit"] += 1

    # ---- bad input ----------------------------------------------------------------------------------
    def bad(self, kind: str, message: str, level: int = logging.WARNING) -> None:
        """Bad input: say so (rate-limited) and back off."""
        self.w.stats["bad_input"] += 1
        self.w.complaints.say(kind, message, level)
        self.w.backoff.pause(self.w.stop)

    def distrust(self, kind: str, message: str, it: int | None = None, level: int = logging.WARNING) -> None:
        """A policy (or a lease of it) this worker will not work on: forget it, say so, back off."""
        self.w.stats["distrusted"] += 1
        self.trust.forget(it)
        self.bad(kind, message, level)
