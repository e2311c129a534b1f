"""The bookkeeping of one batch: which sample indices are in, which are leased, to whom, until when.

Pure state, no bus: the coordinator calls it under its lock. Invariants: a sample index is filled
at most once (the first valid result wins); an index is re-leased only when no live lease covers
it; at the tail, idle workers get one backup copy of the oldest outstanding lease. A result of an
id on probation is held `pending` (not filled, not leased again) until its audit confirms it, or
frees its indices: a new id's lie never counts, even for a moment.

Affinity: a book may be given each worker's first range of the previous iteration; a worker is then
offered that same range again when it is free and still about its size, and others take it only
once nothing else is free. The range is a worker's guess for the next iteration: it prepares the
seed-only work of it (contexts, draws) while the coordinator updates the policy.
"""
from __future__ import annotations

import math
import secrets
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from protocol.messages import LEASE_KEY_HEX, Submit


# A lease leaves no remainder of a run of free indices smaller than this share of its size: such
# crumbs cost a whole lease and submit round trip (and a tail) for a few samples.
CRUMB = 0.25


def _first_run(mask: np.ndarray, k: int, cap: int) -> tuple[int, int]:
    """[start, stop) of about k indices where mask holds: the lowest run at least k long, else the
    longest run (so that scattered reservations do not cut every lease short); a remainder of the
    run under CRUMB * k is taken too, up to cap indices in all."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(np.int8), 0]))
    starts, stops = edges[0::2], edges[1::2]
    long_enough = np.flatnonzero(stops - starts >= k)
    i = int(long_enough[0]) if long_enough.size else int(np.argmax(stops - starts))
    start, end = int(starts[i]), int(stops[i])
    stop = min(end, start + k)
    if end - stop <= CRUMB * k:
        stop = min(end, start + cap)
    return start, stop


def _heal(ranges: dict[str, tuple[int, int]], M: int) -> dict[str, tuple[int, int]]:
    """Affine ranges with the small gaps between them (and to 0 and M) closed: the previous
    iteration's crumbs become part of a neighbour's range instead of a lease of their own."""
    order = sorted(ranges.items(), key=lambda kv: kv[1])
    out = {}
    for k, (w, (a, b)) in enumerate(order):
        if k == 0 and 0 < a <= CRUMB * (b - a):
            a = 0
        nxt = order[k + 1][1][0] if k + 1 < len(order) else M
        if b < nxt and nxt - b <= CRUMB * (b - a):
            b = nxt
        out[w] = (a, b)
    return out


@dataclass
class LeaseRecord:
    lease: int
    worker: str
    start: int
    stop: int
    issued: float
    deadline: float
    due: float = 0.0  # when it should be in at the worker's measured rate; a backup only after that
    backup_of: int | None = None  # the lease this one duplicates (tail of a batch)
    has_backup: bool = False  # a backup by a proven worker is out: no other
    weak_backup: bool = False  # a backup by an id on probation is out: one by a proven worker may still come
    weak: bool = False  # this lease is a backup given to an id on probation
    open: bool = True
    key: str = ""  # 128 random bits (hex), known only to the holder: its results must carry them


@dataclass(frozen=True)
class LeasePolicy:
    """How leases are sized and timed."""

    target_s: float = 0.25  # a lease is about this many seconds of the worker's measured work
    first_size: int = 4  # samples in a lease for a worker whose speed is not known yet
    # Results travel as one message: 4096 samples of 64 gains are 2 MiB, half protocol.codec's limit. 1024
    # split a car batch of M = 3000 into three leases for two workers, and M = 30000 into 30 (each a lease
    # and a submit round trip, an audit call and its seeds: 1.5 ms of the coordinator's CPU).
    max_size: int = 4096
    min_deadline_s: float = 10.0  # never expire a lease sooner (first calls JIT-compile, machines stall)
    deadline_factor: float = 4.0  # deadline = max(min_deadline_s, factor * expected duration)
    max_deadline_s: float = 3600.0  # ... and never later than this, whatever rate a request claims
    backup_factor: float = 1.5  # a lease is a straggler, worth a backup, this many expected durations after issue

    def __post_init__(self) -> None:
        """Ranges, each refused by name: a policy outside them does not fail here but later, in a
        running coordinator (a lease of 0 samples is never filled, a deadline before the work can
        be done expires every lease, so the run sits at its first iteration). Types are the
        caller's (props.typed.from_dict checks them against the hints above)."""

        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise ValueError(f"{name} must be {what}, got {getattr(self, name)!r}")

        need(math.isfinite(self.target_s) and self.target_s > 0, "target_s", "finite and > 0")
        need(self.first_size >= 1, "first_size", ">= 1")
        need(self.max_size >= self.first_size, "max_size", f">= first_size = {self.first_size}")
        need(math.isfinite(self.min_deadline_s) and self.min_deadline_s > 0, "min_deadline_s", "finite and > 0")
        need(math.isfinite(self.deadline_factor) and self.deadline_factor >= 1, "deadline_factor",
             "finite and >= 1 (a deadline shorter than the expected work expires every lease)")
        need(math.isfinite(self.max_deadline_s) and self.max_deadline_s >= self.min_deadline_s, "max_deadline_s",
             f"finite and >= min_deadline_s = {self.min_deadline_s}")
        need(math.isfinite(self.backup_factor) and self.backup_factor > 0, "backup_factor", "finite and > 0")


@dataclass
class LeaseBook:
    M: int
    n: int
    policy: LeasePolicy = field(default_factory=LeasePolicy)
    affinity: dict[str, tuple[int, int]] = field(default_factory=dict)  # worker -> [start, stop) it expects

    # An affine range is offered while its size is within this factor of the lease the worker would get.
    AFFINITY_SLACK = 1.25
    EVEN_BAND = 0.25
    # A lease's deadline and its backup time follow the worker's rate, but never a rate below a typical
    # peer's divided by this: a claimed rate of 0.001 samples/s made one-sample leases that nobody
    # could back up for 1500 s (measured: 120 s per iteration at 0.0125, none in 180 s at 0.001).
    PEER_SLACK = 4.0
    MAX_OPEN = 2  # open leases a worker may hold at once (backups aside): a hoarder cannot pin the batch

    def __post_init__(self) -> None:
        self.xi = np.zeros((self.M, self.n))
        self.costs = np.zeros(self.M)
        self.collided = np.zeros(self.M, dtype=bool)
        self.filled = np.zeros(self.M, dtype=bool)
        self.pending = np.zeros(self.M, dtype=bool)  # results of ids on probation, in their audit
        self.cover = np.zeros(self.M, dtype=np.int64)  # live leases covering each index
        self.leases: dict[int, LeaseRecord] = {}
        # Who delivered each sample (an index into `sources`, -1: nobody yet): audits check by worker.
        self.source = np.full(self.M, -1, dtype=np.int64)
        self.sources: list[str] = []
        self.next_id = 1
        self.counts = {"issued": 0, "backup": 0, "expired": 0, "accepted": 0, "duplicates": 0, "affine": 0, "discarded": 0}
        self.affinity = _heal({w: (int(a), int(b)) for w, (a, b) in self.affinity.items() if 0 <= a < b <= self.M}, self.M)
        # owner[j]: which worker's affine range holds index j (-1: none), so others leave it for last.
        self._ids = {w: i for i, w in enumerate(self.affinity)}
        self._owner = np.full(self.M, -1, dtype=np.int64)
        for w, (a, b) in self.affinity.items():
            self._owner[a:b] = self._ids[w]

    @property
    def complete(self) -> bool:
        return bool(self.filled.all())

    @property
    def fully_leased(self) -> bool:
        """Every index filled or under a live lease: what is left is waiting for results."""
        return not bool((~self.filled & (self.cover == 0) & ~self.pending).any())

    @property
    def n_filled(self) -> int:
        return int(self.filled.sum())

    def _size(self, rate: float, workers: int, pool_rate: float, reserve: int = 0) -> int:
        k = self.policy.first_size if rate <= 0 else max(1, round(rate * self.policy.target_s))
        # Leave work for the others: at most this worker's share of the batch by measured speed (one
        # lease per batch for equal workers: a lease and a submit round trip were a sixth of a car
        # batch's time), so that a fast worker's single lease does not serialize the batch behind a
        # slow one. Never less than half an even share, whatever rate another worker claims. The
        # `reserve` samples are left for others outside `workers` (ids on probation: their budget).
        shared = max(1, self.M - reserve)
        even = shared / max(1, workers)
        share = math.ceil(even / 2)
        if rate > 0 and pool_rate > 0:
            by_speed = shared * min(1.0, rate / pool_rate)
            # Speeds within EVEN_BAND of each other count as equal: measured rates jitter, and a
            # share that moves with them moves the ranges workers prepared ahead.
            share = max(share, math.ceil(even if abs(by_speed - even) <= self.EVEN_BAND * even else by_speed))
        return int(min(k, share, self.policy.max_size))

    def _deadline(self, k: int, rate: float) -> float:
        expected = k / rate if rate > 0 else 0.0
        # A tiny claimed rate (1e-310 samples/s) gave an infinite deadline: a lease that never expires
        # (a hostile client pinning indices, and backups of them, for good) and a reply no worker decodes.
        return min(self.policy.max_deadline_s, max(self.policy.min_deadline_s, self.policy.deadline_factor * expected))

    def grant(self, worker: str, rate: float, workers: int, now: float, pool_rate: float = 0.0,
              ref_rate: float = 0.0, cap: int | None = None, backups: bool = True, reserve: int = 0) -> LeaseRecord | None:
        """A new lease for `worker`, a backup of the oldest outstanding one, or None (nothing to do).

        rate: the worker's samples/s (0: unknown, a small first lease); workers: how many do work;
        pool_rate: their summed rate, this one's included (0: unknown, even shares); ref_rate: a
        typical peer's rate as the coordinator measured it (0: none yet), which bounds how long a
        lease may take whatever rate is claimed (PEER_SLACK); cap: at most this many samples in a
        new lease (0: a backup or nothing; None: no cap), the budget of unproven workers; backups:
        False for an id on probation, whose backup copy is "weak": it does not keep a proven worker
        from backing up the same lease (a lease has one backup, and new ids backing up each other's
        hoarded leases kept honest workers from finishing them); reserve: samples left out of the
        shares of `workers` for the ids on probation, who are not counted among them."""
        if sum(1 for r in self.leases.values() if r.open and r.worker == worker and r.backup_of is None) >= self.MAX_OPEN:
            return None
        if ref_rate > 0:
            rate_for_time = max(rate, ref_rate / self.PEER_SLACK)
        else:
            rate_for_time = rate
        free = ~self.filled & (self.cover == 0) & ~self.pending
        if free.any() and (cap is None or cap > 0):
            k = self._size(rate, workers, pool_rate, reserve)
            k = k if cap is None else min(cap, k)
            pref = self.affinity.get(worker)
            size = pref[1] - pref[0] if pref is not None else 0
            if (pref is not None and free[pref[0] : pref[1]].all() and size <= self.policy.max_size
                    and k / self.AFFINITY_SLACK <= size <= k * self.AFFINITY_SLACK and (cap is None or size <= cap)):
                self.counts["affine"] += 1
                return self._issue(worker, pref[0], pref[1], rate_for_time, now)
            if pref is not None:  # not taken now: this worker's range is nobody's any more
                self._owner[self._owner == self._ids[worker]] = -1
            # Other workers' affine ranges are left for when nothing else is free.
            open_ = free & (self._owner < 0)
            start, stop = _first_run(open_ if open_.any() else free, k, self.policy.max_size if cap is None else k)
            return self._issue(worker, start, stop, rate_for_time, now)
        # Backups only of stragglers: a copy of a lease that is on time just burns a core that the next
        # batch could use (measured: most early backups lost the race and were thrown away).
        for rec in sorted(self.leases.values(), key=lambda r: r.issued):
            # A straggler by its own rate, or by a typical peer's (a lease granted on a tiny claimed
            # rate, before any rate was measured, is not waited for beyond PEER_SLACK peers' time).
            due = rec.due if ref_rate <= 0 else min(rec.due, rec.issued + self.policy.backup_factor * (rec.stop - rec.start)
                                                       * self.PEER_SLACK / ref_rate)
            taken = rec.has_backup or (not backups and rec.weak_backup)
            if rec.open and rec.backup_of is None and not taken and rec.worker != worker and now >= due:
                todo = np.flatnonzero(~self.filled[rec.start : rec.stop])
                if todo.size:
                    if backups:
                        rec.has_backup = True
                    else:
                        rec.weak_backup = True
                    copy = self._issue(worker, rec.start + int(todo[0]), rec.start + int(todo[-1]) + 1, rate_for_time, now,
                                       backup_of=rec.lease)
                    copy.weak = not backups
                    return copy
        return None

    def _issue(self, worker, start, stop, rate, now, backup_of=None) -> LeaseRecord:
        k = stop - start
        expected = k / rate if rate > 0 else 0.0
        due = now + min(self.policy.backup_factor * expected, self.policy.max_deadline_s)
        rec = LeaseRecord(self.next_id, worker, start, stop, now, now + self._deadline(k, rate), due=due, backup_of=backup_of,
                          key=secrets.token_hex(LEASE_KEY_HEX // 2))
        self.next_id += 1
        self.leases[rec.lease] = rec
        self.cover[start:stop] += 1
        self.counts["issued"] += 1
        self.counts["backup"] += int(backup_of is not None)
        return rec

    def _close(self, rec: LeaseRecord) -> None:
        if rec.open:
            rec.open = False
            self.cover[rec.start : rec.stop] -= 1
            if rec.backup_of is not None:  # a lost backup may be replaced by another
                if rec.weak:
                    self.leases[rec.backup_of].weak_backup = False
                else:
                    self.leases[rec.backup_of].has_backup = False

    def known(self, lease: int) -> LeaseRecord | None:
        return self.leases.get(lease)

    def accept(self, rec: LeaseRecord, start: int, xi: np.ndarray, costs: np.ndarray, collided: np.ndarray,
               pending: bool = False) -> tuple[int, int]:
        """Store results for indices start.. not yet filled; return (accepted, duplicates). Indices at
        or beyond M (a lease granted before the book was shrunk) count as duplicates: not needed.
        pending: held for their audit (confirm / discard), not filled yet; a pending index is still
        open to another's result, which then takes it."""
        idx = np.arange(start, start + costs.shape[0])
        new = idx < self.M
        new[new] = ~self.filled[idx[new]]
        take = idx[new]
        self.xi[take] = xi[new]
        self.costs[take] = costs[new]
        self.collided[take] = collided[new]
        self.filled[take] = not pending
        self.pending[take] = pending
        if rec.worker not in self.sources:
            self.sources.append(rec.worker)
        self.source[take] = self.sources.index(rec.worker)
        self._close(rec)
        accepted, dup = int(new.sum()), int((~new).sum())
        self.counts["accepted"] += 0 if pending else accepted  # a pending one counts when confirmed: once
        self.counts["duplicates"] += dup
        return accepted, dup

    def expire(self, now: float) -> list[LeaseRecord]:
        """Close leases past their deadline; their unfilled indices become free again."""
        out = [r for r in self.leases.values() if r.open and now > r.deadline]
        for rec in out:
            self._close(rec)
            self.counts["expired"] += 1
        return out

    def discard(self, worker: str) -> int:
        """Forget every sample `worker` delivered (caught lying): its indices are free again, to be
        leased to others; returns how many."""
        if worker not in self.sources:
            return 0
        mine = self.source == self.sources.index(worker)
        self.filled[mine] = False
        self.pending[mine] = False
        self.source[mine] = -1
        self.costs[mine], self.collided[mine], self.xi[mine] = 0.0, False, 0.0
        self.counts["discarded"] += int(mine.sum())
        return int(mine.sum())

    def drop_worker(self, worker: str) -> list[LeaseRecord]:
        """The worker's liveliness token went away: its open leases are void now."""
        out = [r for r in self.leases.values() if r.open and r.worker == worker]
        for rec in out:
            self._close(rec)
            self.counts["expired"] += 1
        return out

    def shrink(self, M: int) -> None:
        """The batch is the first M indices (M <= self.M): what is filled there stays, leases wholly
        beyond are void, a lease across M keeps its record (its holder submits the range it was given;
        accept keeps the part below M). A batch sized while it was drawn (--batch-seconds) ends so."""
        if not 1 <= M <= self.M:
            raise ValueError(f"shrink to M = {M}: must be in [1, {self.M}]")
        for rec in self.leases.values():
            if rec.open and rec.start >= M:
                self._close(rec)
        self.M = M
        for name in ("xi", "costs", "collided", "filled", "pending", "cover", "source", "_owner"):
            setattr(self, name, getattr(self, name)[:M].copy())
        self.affinity = {w: r for w, r in self.affinity.items() if r[1] <= M}

    def confirm(self, worker: str, idx: np.ndarray) -> int:
        """The audit found `worker`'s pending results at idx right: they count now (those another's
        result took meanwhile stay that one's); returns how many."""
        if worker not in self.sources:
            return 0
        idx = idx[idx < self.M]
        ok = idx[self.pending[idx] & (self.source[idx] == self.sources.index(worker))]
        self.pending[ok] = False
        self.filled[ok] = True
        self.counts["accepted"] += int(ok.size)
        return int(ok.size)

    def first_ranges(self) -> dict[str, tuple[int, int]]:
        """Each worker's first (non-backup) lease of this book: the next book's affinity."""
        out: dict[str, tuple[int, int]] = {}
        for rec in sorted(self.leases.values(), key=lambda r: r.lease):
            if rec.backup_of is None and rec.worker not in out:
                out[rec.worker] = (rec.start, rec.stop)
        return out

    def outstanding(self) -> int:
        return sum(1 for r in self.leases.values() if r.open)

    def held_by(self, workers: Callable[[str], bool]) -> int:
        """Samples under open (non-backup) leases of the workers for which workers(id) holds."""
        return sum(r.stop - r.start for r in self.leases.values() if r.open and r.backup_of is None and workers(r.worker))


def batch_size(seconds: float, rate: float, *, floor: int, cap: int, even: bool = False) -> int:
    """M for a batch of about `seconds` of work at `rate` samples/s (the workers' throughput as
    measured by the coordinator), within [floor, cap]; even for antithetic plans (pairs)."""
    if not (math.isfinite(rate) and rate >= 0):
        raise ValueError(f"rate must be finite and >= 0, got {rate!r}")
    M = min(cap, max(floor, round(seconds * rate)))
    if even and M % 2:
        M = M + 1 if M < cap else M - 1
    return int(M)


def check_submit(sub: Submit, rec: LeaseRecord | None, *, quarantined, n: int, expected, b: float) -> tuple[str, str] | None:
    """Why the results `sub` of the current batch are refused, as (reject code, reason), or None.

    rec: the record of the lease it names (None: not issued in this batch). expected(): the gains of
    samples [sub.start, sub.stop), computed only once the cheap checks passed. Pure: the coordinator
    calls it under no lock, and tests call it like LeaseBook."""
    if rec is None or not (rec.start <= sub.start and sub.stop <= rec.stop):
        return "unknown_lease", f"lease {sub.lease} [{sub.start}, {sub.stop}) was not issued in iteration {sub.it}"
    if sub.worker in quarantined:
        return "quarantined", f"worker {sub.worker!r} is quarantined: an audit found its results wrong"
    # A lease is its holder's: bound to the worker id and to the key only the reply to its request
    # carried, so a client that knows the id (it is on the bus) cannot take over an honest worker's lease.
    if rec.worker != sub.worker or not secrets.compare_digest(rec.key, sub.key):
        return "not_holder", f"lease {sub.lease} is held by another worker, or the key sent is not the lease's"
    if sub.xi.shape[1] != n:
        return "bad_shape", f"xi has {sub.xi.shape[1]} gains, the task has {n}"
    if not np.allclose(sub.xi, expected(), rtol=1e-9, atol=1e-12):
        return "forged_gains", "gains do not match the draws of (seed, iteration, index)"
    if np.any(sub.costs < 0) or np.any(sub.costs > b):
        return "cost_out_of_bound", f"costs must lie in [0, b = {b}]; saturate them at b"
    if np.any(sub.costs[sub.collided] != b):
        # The task contract: a collided rollout costs exactly b. A cost below b with a collision is a
        # lie (or a broken simulator) that would lower the bound.
        return "collision_below_b", f"a collided sample must cost b = {b}"
    return None
