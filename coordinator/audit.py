"""Audits: the coordinator re-simulates an unpredictable share of every worker's samples before a batch
is used (the Auditor, as submissions arrive), and recomputes what a worker caught later had
delivered (pure functions of the task, the seed and the batch's arrays). The run applies the
verdicts (quarantine, events) under its lock.

Simulation is deterministic (sample j depends on its gains and its context seed alone), so an honest
result equals its re-simulation to float64 rounding; the picks come from the OS's entropy, so no
worker can predict them, and they never enter a result.
"""
from __future__ import annotations

import itertools
import math
import queue
import secrets
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from props.replay import Batch, Replay
from props.sampling import context_seeds

AUDIT_TOLERANCE = 1e-6  # of b: an audited cost differing by more is a lie (the simulators are deterministic float64)


@dataclass(frozen=True)
class Verdict:
    """What one audit of a batch found: samples re-simulated, and per liar how many of its audited
    samples were checked and how many differed."""

    audited: int
    liars: tuple[str, ...]
    checked: dict[str, int]
    mismatches: dict[str, int]
    right: dict[str, int]  # per worker that is no liar: its audited samples, all found right


NOTHING = Verdict(0, (), {}, {}, {})


def wrong(task, seed: int, it: int, purpose: str, idx: np.ndarray, xi: np.ndarray, costs: np.ndarray,
          collided: np.ndarray) -> np.ndarray:
    """Which of samples idx (their gains xi, reported costs and collision flags) differ from their
    re-simulation here beyond AUDIT_TOLERANCE x b, or in the flag."""
    truth = task.simulate(xi, context_seeds(seed, it, idx, purpose))
    b = float(task.cost_bound)
    return (np.abs(truth.costs - costs) > AUDIT_TOLERANCE * b) | (truth.collided != collided)


@dataclass
class _Tally:
    """One batch's audits so far."""

    audited: int = 0
    pending: int = 0
    checked: Counter = field(default_factory=Counter)
    mismatches: Counter = field(default_factory=Counter)


class Auditor:
    """Audits each training submission as it arrives, on a thread of its own, while the other workers
    still simulate: when a batch's last result is in, only that lease's share is left to re-simulate
    (before, the whole batch's audit ran after it: 2.5 ms at M = 300 and 13.8 ms at M = 3000 on the
    critical path). The picks: every accepted sample of an id on probation, and max(1, ceil(fraction
    x n)) of the n of any other submission, drawn from the OS's entropy, so that no worker can predict
    them (per submission, not per batch: a small lease is checked no less than a large one).
    Batches are told apart by (it, rev): a run that rewound draws an iteration again (run.py, rewind).
    Each check is told at once: on_checked(it, worker, idx, right, every, rev) from the auditor's thread
    (the run credits right samples, so an id leaves probation within the batch in which it proved
    itself, and counts a probation id's held results, or frees them, as soon as they are checked)."""

    def __init__(self, task, seed: int, fraction: float,
                 on_checked: Callable[..., None] = lambda it, worker, idx, right, every, rev=0: None):
        self.task, self.seed, self.fraction, self.on_checked = task, seed, fraction, on_checked
        self.rng = np.random.default_rng(secrets.randbits(128))
        self.tallies: dict[tuple[int, int], _Tally] = {}  # by (rev, it): the order of batches
        self.cond = threading.Condition()
        self.jobs: queue.SimpleQueue = queue.SimpleQueue()
        self.error: BaseException | None = None
        threading.Thread(target=self._serve, name="auditor", daemon=True).start()

    def submitted(self, it: int, purpose: str, worker: str, idx: np.ndarray, xi: np.ndarray, costs: np.ndarray,
                  collided: np.ndarray, every: bool, rev: int = 0) -> int:
        """Queue the audit of the samples idx (batch indices) just accepted from `worker`, with the
        values stored for them; every: all of them (an id on probation). Called under the run's lock,
        so the coins are drawn by one thread at a time. Returns how many were picked."""
        if idx.size == 0 or (self.fraction <= 0 and not every):
            return 0
        if not every:
            k = min(idx.size, max(1, math.ceil(self.fraction * idx.size)))
            pick = np.sort(self.rng.choice(idx.size, size=k, replace=False))
            idx, xi, costs, collided = idx[pick], xi[pick], costs[pick], collided[pick]
        with self.cond:
            self.tallies.setdefault((rev, it), _Tally()).pending += 1
        self.jobs.put(((rev, it), purpose, worker, idx, np.array(xi), np.array(costs), np.array(collided), every))
        return int(idx.size)

    def close(self) -> None:
        """End the auditor's thread once what is queued is checked (the run is over)."""
        self.jobs.put(None)

    def _serve(self) -> None:
        while True:
            jobs = [self.jobs.get()]
            while not self.jobs.empty():  # what queued meanwhile goes in the same simulate call (a task's
                jobs.append(self.jobs.get())  # per-call cost is paid once, as by the audit of a whole batch)
            last = None in jobs
            jobs = [j for j in jobs if j is not None]
            for (batch, purpose), group in itertools.groupby(sorted(jobs, key=lambda j: (j[0], j[1])), key=lambda j: (j[0], j[1])):
                self._audit(batch, purpose, list(group))
            if last:
                return

    def _audit(self, batch: tuple[int, int], purpose: str, jobs: list) -> None:
        rev, it = batch
        try:
            cat = [np.concatenate([j[k] for j in jobs]) for k in range(3, 7)]  # idx, xi, costs, collided
            bad = np.split(wrong(self.task, self.seed, it, purpose, *cat), np.cumsum([j[3].size for j in jobs])[:-1])
        except BaseException as e:  # a task that cannot re-simulate: verdict() raises it on the main thread
            bad, self.error = [np.zeros(j[3].size, dtype=bool) for j in jobs], e
        for (_, _, worker, idx, *_, every), b in zip(jobs, bad):
            if self.error is None:
                self.on_checked(it, worker, idx, not b.any(), every, rev)
        with self.cond:
            t = self.tallies.setdefault(batch, _Tally())
            for (_, _, worker, idx, *_), b in zip(jobs, bad):
                t.audited += int(idx.size)
                t.checked[worker] += int(idx.size)
                t.mismatches[worker] += int(np.count_nonzero(b))
                t.pending -= 1
            self.cond.notify_all()

    def verdict(self, it: int, rev: int = 0) -> Verdict:
        """Every audit of batch `it` (of revision `rev`) queued so far, once all are done (a batch is
        complete: each of its results was queued before its completion was announced); the tally
        starts again."""
        batch = (rev, it)
        with self.cond:
            self.cond.wait_for(lambda: self.tallies.get(batch, _Tally()).pending == 0 or self.error is not None)
            if self.error is not None:
                raise self.error
            t = self.tallies.pop(batch, _Tally())
            for old in [b for b in self.tallies if b < batch and not self.tallies[b].pending]:
                del self.tallies[old]  # a batch abandoned (the stopping rule fired on the one before, or a rewind)
        liars = tuple(sorted(w for w, n in t.mismatches.items() if n))
        return Verdict(t.audited, liars, {w: t.checked[w] for w in liars}, {w: t.mismatches[w] for w in liars},
                       {w: n for w, n in t.checked.items() if n and w not in liars})


@dataclass(frozen=True)
class Recomputed:
    """Samples of quarantined workers simulated again in one batch: how many, and how many differed."""

    it: int
    workers: list[str]
    samples: int
    changed: int


def recompute(task, seed: int, it: int, purpose: str, xi: np.ndarray, costs: np.ndarray, collided: np.ndarray,
              source: np.ndarray, names: list[str], liars: set[str]) -> tuple[np.ndarray, np.ndarray, Recomputed] | None:
    """(costs, collided) of a batch with the samples that `liars` delivered re-simulated here (new
    arrays; `source` marks those samples nobody's, -1, in place), or None when they delivered none of
    it. Run in the coordinator (the trusted party); a liar's share of one window of car samples is
    ~0.1 ms a rollout."""
    idx = np.flatnonzero(np.isin(source, [names.index(w) for w in liars if w in names]))
    if idx.size == 0:
        return None
    truth = task.simulate(xi[idx], context_seeds(seed, it, idx, purpose))
    costs, collided = costs.copy(), collided.copy()
    differ = int(np.count_nonzero((costs[idx] != truth.costs) | (collided[idx] != truth.collided)))
    costs[idx], collided[idx] = truth.costs, truth.collided
    source[idx] = -1  # recomputed here: nobody's anymore
    return costs, collided, Recomputed(it, sorted(liars & set(names)), int(idx.size), differ)


def recompute_window(task, seed: int, replay: Replay, iteration: int, sources: dict[int, tuple[np.ndarray, list[str]]],
                     liars: set[str]) -> tuple[Replay, list[Recomputed]]:
    """The replay window of the iterations before `iteration` with the samples `liars` delivered
    simulated again (sources: who delivered each sample, by iteration, as LeaseBooks had them), and
    what changed; the same replay object when nothing did. The bound is then computed only on
    audited-honest data."""
    window = dict(zip(range(iteration - len(replay), iteration), replay.batches))
    done = []
    for it, batch in window.items():
        if it not in sources:
            continue
        source, names = sources[it]
        redone = recompute(task, seed, it, "train", batch.xi, batch.costs, batch.collided, source, names, liars)
        if redone is not None:
            costs, collided, r = redone
            window[it] = Batch(plan=batch.plan, xi=batch.xi, costs=costs, collided=collided, b=batch.b)
            done.append(r)
    return (Replay(replay.L, tuple(window.values())) if done else replay), done


class TaskContractError(ValueError):
    """The run's own task broke its contract (docs/tasks.md): the coordinator's re-simulation of a
    refused sample gave a cost outside [0, b], or a collision that does not cost b. No worker can
    fix that, so the run stops, naming the task, the sample and the contract."""


def contract_breach(task, seed: int, it: int, j: int, xi: np.ndarray, purpose: str) -> str | None:
    """Why the task itself breaks its contract on sample j of iteration it (gains xi (n,)), or None
    when the coordinator's own simulation keeps it (then the worker that sent it lied)."""
    got = task.simulate(xi[None, :], context_seeds(seed, it, np.array([j]), purpose))
    cost, collided, b = float(got.costs[0]), bool(got.collided[0]), float(task.cost_bound)
    if np.isfinite(cost) and 0.0 <= cost <= b and (not collided or cost == b):
        return None
    what = f"cost {cost!r} outside [0, b = {b}]" if not (np.isfinite(cost) and 0.0 <= cost <= b) else \
        f"a collision that costs {cost!r}, not b = {b}"
    version = task.spec.get("version")
    return (f"task {task.name!r} (version {version}) breaks its contract on sample {j} of iteration {it}: its own "
            f"simulation here gives {what}; the contract (docs/tasks.md) is costs in [0, b], saturated at b, and a "
            f"collision costs exactly b: fix the task's simulate or its cost_bound")
