"""The run's state as values: its phase, the batch being collected, and what it knows of the workers.

The rooms of the coordinator (serving, audit, sizing, events) are functions of these values; the
shell (run.py) owns them, replaces the batch at each publication and calls the rooms under one lock.
Nothing here touches the bus or the disk.
"""
from __future__ import annotations

import itertools
import math
import threading
from collections import Counter
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from props.sampling import FixedGains, SamplingPlan, gains_from_draws, standard_draws
from protocol import Policy

from .leases import LeaseBook


class Phase(StrEnum):
    """Where the run is. A StrEnum: the status record and tests read it as its plain name."""

    STARTING = "starting"  # nothing published yet
    COLLECT = "collect"  # a batch is out: leases and submissions are served
    UPDATE = "update"  # the batch is in: the next policy is being computed (lease requests are held)
    FINISHED = "finished"  # the run is over: every lease request is answered "finished"


class ExpectedDraws:
    """The standard draws z of one iteration's samples (props.sampling.standard_draws), from which the
    coordinator checks and stores every submitted gain (xi = mu + F z). They depend on the seed, the
    iteration and the index alone, not on the policy: the run computes the next batch's whole while
    this one is collected (`complete`, its main thread idle meanwhile), and at publication the gains
    of every index are one vectorized product (`publish`), so that checking a submission is a
    comparison. Before that (the sizing batch) rows are computed as their first submission arrives
    (about 0.4 us a sample)."""

    def __init__(self, seed: int, it: int, M: int, n: int, antithetic: bool, purpose: str = "train") -> None:
        self.seed, self.it, self.n, self.antithetic, self.purpose = seed, it, n, antithetic, purpose
        self.z = np.empty((M, n))
        self.ready = np.zeros(M, dtype=bool)
        self.xi: np.ndarray | None = None  # the gains of every row, once published with its plan

    @property
    def key(self) -> tuple:
        return self.seed, self.it, self.z.shape[0], self.n, self.antithetic, self.purpose

    def fill(self, start: int, stop: int) -> np.ndarray:
        """z of samples [start, stop), computing the rows not ready yet (threads may race on a row:
        both write the same values)."""
        missing = start + np.flatnonzero(~self.ready[start:stop])
        if missing.size:
            self.z[missing] = standard_draws(self.seed, self.it, missing, self.n, self.antithetic, self.purpose)
            self.ready[missing] = True
        return self.z[start:stop]

    def complete(self) -> "ExpectedDraws":
        """Every row, in one vectorized call."""
        self.fill(0, self.z.shape[0])
        return self

    def advance(self, rows: int) -> bool:
        """The next `rows` rows not ready yet; True when every row is. In steps, because the draws
        hold the interpreter lock (12 ms for 30,000 samples) and lease and submit replies wait meanwhile."""
        missing = np.flatnonzero(~self.ready)
        if missing.size:
            self.fill(int(missing[0]), int(missing[min(rows, missing.size) - 1]) + 1)
        return missing.size <= rows

    def publish(self, plan) -> "ExpectedDraws":
        """The batch is published with `plan`: the expected gains of every index, at once (the rows
        are completed first, so that the gains never depend on which submission came first)."""
        self.xi = gains_from_draws(plan, self.complete().z)
        return self

    def gains(self, plan, start: int, stop: int) -> np.ndarray:
        """The gains samples [start, stop) must carry."""
        if self.xi is not None:
            return self.xi[start:stop]
        return gains_from_draws(plan, self.fill(start, stop))


@dataclass
class IterationState:
    """One published batch: replaced (never mutated but for its book) at each publication, under the
    lock. Before the first publication the run holds an empty one (`nothing`), so a batch is always
    there to read; the phase says whether it is being served."""

    it: int
    plan: SamplingPlan | FixedGains | None
    policy: Policy | None
    book: LeaseBook
    started: float
    draws: ExpectedDraws | None
    done: threading.Event = field(default_factory=threading.Event)  # set once every sample index is in
    wall: float = 0.0  # seconds from publication to the last sample in

    @classmethod
    def nothing(cls, it: int, n: int) -> "IterationState":
        """The placeholder of a run that has published nothing yet: no samples, no policy."""
        return cls(it, None, None, LeaseBook(0, n), 0.0, None)

    @property
    def job(self) -> str:
        return self.policy.job if self.policy is not None else "train"

    @property
    def rev(self) -> int:
        """The run's revision when it was published (Policy.rev): (it, rev) names a batch."""
        return self.policy.rev if self.policy is not None else 0


@dataclass
class Workers:
    """What the coordinator knows of the workers, by id (read and changed under the run's lock).

    Identities are free (DESIGN.md): nothing here trusts a count of ids. Tables are kept for ids
    with a live token only, so requests under made-up ids cannot grow them.
    """

    tokens: set[str] = field(default_factory=set)  # ids whose liveliness token is on the bus
    rates: dict[str, float] = field(default_factory=dict)  # each worker's last claimed samples/s (lease sizes)
    measured: dict[str, float] = field(default_factory=dict)  # samples/s as measured here (lease timing)
    strikes: Counter = field(default_factory=Counter)  # leases expired in this batch since its last accepted result
    quarantined: set[str] = field(default_factory=set)  # caught by an audit: refused for the rest of the run
    working: set[str] = field(default_factory=set)  # workers with results accepted in this batch
    working_before: set[str] = field(default_factory=set)  # ... and in the one before
    asking: dict[str, None] = field(default_factory=dict)  # live workers that asked for a lease in this batch, in order
    asking_before: dict[str, None] = field(default_factory=dict)  # ... and in the one before
    # Samples of each id that an audit re-simulated and found right: an id is on probation (every
    # sample it delivers is audited, and all ids on probation share one lease budget) until it has
    # PROBATION of them. Identities are free; verified work is not. In memory: a resumed run
    # puts every id on probation again.
    verified: Counter = field(default_factory=Counter)
    # Pending results of a probation id freed at once when its audit found a lie (Serving.checked),
    # until the batch's verdict reports them in its worker_quarantined event.
    freed: Counter = field(default_factory=Counter)

    PROBATION = 16  # audited-right samples that make an id proven
    UNPROVEN_SHARE = 0.25  # of a batch, the most that ids on probation may hold under lease at once

    def new_batch(self) -> None:
        """A batch is published: this batch's tables become the last one's."""
        self.working_before, self.working = self.working, set()
        self.asking_before, self.asking = self.asking, {}
        self.strikes = Counter()  # a worker locked out by expired leases gets a new chance each batch

    def joined(self, worker: str) -> None:
        self.tokens.add(worker)

    def left(self, worker: str) -> None:
        self.tokens.discard(worker)
        self.rates.pop(worker, None)
        self.measured.pop(worker, None)

    def asked(self, worker: str) -> None:
        """A lease request: only live workers waiting for work matter (active)."""
        if worker in self.tokens and worker not in self.quarantined and worker not in self.working:
            self.asking[worker] = None

    def delivered(self, worker: str, samples: int, seconds: float) -> None:
        """A result was accepted: its rate as measured here, on this coordinator's clock, is what it trusts."""
        self.working.add(worker)
        self.strikes.pop(worker, None)
        if worker in self.tokens:
            self.measured[worker] = samples / max(seconds, 1e-3)

    def active(self, worker: str) -> set[str]:
        """The workers that count: those with a live token that had results accepted in this batch or
        the last, the one asking, and live workers that asked for work in this batch or the last and
        have none accepted yet, at most as many of these as work (one when none does). Counted by
        work, not by tokens: 2000 tokens of one client shrank every lease to one sample (measured),
        and requests under made-up ids are capped the same way. But a worker waiting for work counts:
        without it the first asker of every batch (the worker whose request was held during the
        update) took the whole batch, and a second worker got no lease for 20 to 40 batches
        (measured: W = 2 no faster than W = 1 on the car)."""
        working = (self.working | self.working_before) & self.tokens
        need, waiting = max(1, len(working)), set()
        # The first to ask (ids cannot be chosen to win), looked through only until enough are found:
        # this runs for every lease request, and 2000 made-up ids may be asking.
        for w in itertools.chain(self.asking_before, self.asking):
            if len(waiting) == need:
                break
            if w in self.tokens and w not in working and w != worker:
                waiting.add(w)
        return working | waiting | {worker}

    def pool_rate(self, worker: str, rate: float, active: set[str]) -> float:
        """The active workers' summed speed, a worker not measured yet counted at the mean of those
        that are: lease shares follow speed. Only the rates of workers with results in this batch or
        the last count (and the asker's own): a waiting worker's rate is stale or claimed, and is
        counted at the mean too. A stale one was the rate of a worker's first, compiling lease (a few
        samples/s): the first asker of every batch took it whole, and that worker, given nothing,
        never measured another (measured: a second car worker idle for 20 to 40 batches)."""
        ok = rate > 0 and math.isfinite(rate)
        if ok and worker in self.tokens:
            self.rates[worker] = rate
        current = self.working | self.working_before
        known = {w: self.rates[w] for w in active if w in self.rates and w in current}
        if ok:
            known[worker] = rate
        if not known:
            return 0.0
        return sum(known.values()) * len(active) / len(known)

    def ref_rate(self, worker: str) -> float:
        """A typical peer's speed as this coordinator measured it (the median over the live workers with
        accepted results, `worker` itself excluded when others exist; 0: none yet)."""
        peers = [r for w, r in self.measured.items() if w in self.tokens and w != worker] or \
                [r for w, r in self.measured.items() if w in self.tokens]
        return float(np.median(peers)) if peers else 0.0

    def proven(self, worker: str) -> bool:
        return self.verified[worker] >= self.PROBATION

    def unproven_budget(self, book: LeaseBook, first_size: int) -> int:
        """Samples a new lease to an id on probation may take now: what is left of the shared budget
        (UNPROVEN_SHARE of the batch, at least one first lease) after the open leases of all such ids."""
        budget = max(first_size, math.ceil(self.UNPROVEN_SHARE * book.M))
        return max(0, budget - book.held_by(lambda w: not self.proven(w)))

    def counted(self) -> int:
        """Workers counted by their work (this batch or the last): what progress publishes."""
        return len(self.working | self.working_before)


@dataclass
class RunState:
    """Everything the callbacks read and the iteration changes, in one value guarded by `lock`."""

    current: IterationState
    phase: Phase = Phase.STARTING
    workers: Workers = field(default_factory=Workers)
    rejected: Counter = field(default_factory=Counter)  # refusals by reason code (progress, status)
    lease_counts: Counter = field(default_factory=Counter)  # the LeaseBooks' counts, summed over batches
    parked: list = field(default_factory=list)  # (request, LeaseRequest) held during an update
    # Samples refused as outside the cost contract (it, index, gains, purpose): the main thread
    # re-simulates them, for the fault may be the task's own (audit.contract_breach). Bounded.
    suspects: list = field(default_factory=list)
    stop_requested: dict | None = None  # {by, reason} of a StopRequest: the run ends at the next iteration boundary
    latest: dict | None = None  # the last progress record as published
    finished_reason: dict | None = None  # the stopping rule's reasons, once it fired
    lock: threading.Lock = field(default_factory=threading.Lock)

    def between_batches(self) -> bool:
        """The batch is in (or being updated from): a lease request is worth holding for the next one."""
        return self.phase == Phase.UPDATE or (self.phase == Phase.COLLECT and self.current.book.complete)

    def quarantine(self, worker: str, discard: bool) -> tuple[int, int]:
        """An audit caught `worker`: refused for the rest of the run, its leases of the current batch
        dropped and, with discard (training), every sample it delivered in it discarded to be leased
        again. Returns (samples discarded, leases dropped)."""
        with self.lock:
            self.workers.quarantined.add(worker)
            book = self.current.book
            discarded = book.discard(worker) + self.workers.freed.pop(worker, 0) if discard else 0
            return discarded, len(book.drop_worker(worker))

    def credit(self, right: dict[str, int]) -> None:
        """Audited samples each worker got right (an id on probation graduates with enough)."""
        with self.lock:
            for worker, n in right.items():
                self.workers.verified[worker] += n
