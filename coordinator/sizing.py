"""--batch-seconds S: the batch size M measured from the workers' throughput while iteration 0 is drawn.

Iteration 0 is published with room for MAX_SAMPLES; leases go lowest index first. Once the workers'
throughput is measured (accepted samples per second on this coordinator's clock over a window after
the first result: claimed rates never count, and a worker that hoards only lowers it),
M = S x throughput within [-M, MAX_SAMPLES], and the batch shrinks to its first M indices. Sample j
depends on (seed, 0, j) alone, so the run is the one -M <that M> gives, bit for bit.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from protocol.messages import MAX_SAMPLES

from .leases import LeaseBook, batch_size

# The throughput is measured over this long (clamped to [MIN, MAX]) after the first accepted result,
# which excludes the workers' start; leases of about 0.25 s make it a dozen each.
SIZING_WINDOW_S = (1.0, 5.0)


def delivered(book: LeaseBook) -> dict[str, int]:
    """Samples of the batch in, by the worker that delivered them (call under the run's lock)."""
    source, names = book.source, list(book.sources)
    counts = np.bincount(source[source >= 0], minlength=len(names))
    return {w: int(k) for w, k in zip(names, counts)}


@dataclass(frozen=True)
class Sized:
    """The measurement's outcome: M, and what it was measured from (the batch_sized event)."""

    M: int
    rollouts_per_s: float
    measured_s: float
    samples_measured: int
    workers: list[str]


class Sizer:
    """Fed the batch's state on each tick (`observe`) until the window has passed, then `size`s M."""

    def __init__(self, seconds: float) -> None:
        self.seconds = seconds
        self.window = min(max(seconds, SIZING_WINDOW_S[0]), SIZING_WINDOW_S[1])
        self.first: tuple[float, dict[str, int]] | None = None  # (time, samples in by worker) at the first result

    def observe(self, now: float, accepted: int, complete: bool, by_worker: Callable[[], dict[str, int]]) -> bool:
        """True once measured: the window has passed since the first accepted result, or the batch is in."""
        if self.first is None:
            if accepted:
                self.first = (now, by_worker())
            return False
        return complete or now - self.first[0] >= self.window

    def size(self, now: float, by_worker: dict[str, int], quarantined: set[str], floor: int, even: bool) -> Sized:
        """M from what the workers not quarantined delivered since the first result (audited first:
        a worker returning made-up costs fast would otherwise set M, up to 100000, for the whole run)."""
        t0, before = self.first
        samples = sum(max(0, k - before.get(w, 0)) for w, k in by_worker.items() if w not in quarantined)
        rate = samples / max(now - t0, 1e-9)
        M = batch_size(self.seconds, rate, floor=floor, cap=MAX_SAMPLES, even=even)
        workers = sorted(w for w, k in by_worker.items() if k and w not in quarantined)
        return Sized(M, rate, now - t0, samples, workers)


def measure(sizer: Sizer, cur, lock, stop, tick: Callable[[], None]) -> float | None:
    """Wait on batch `cur` (an IterationState) until `sizer` has measured, calling tick() (flush the
    events, expire leases) every 20 ms; the time it ended, or None when `stop` was set meanwhile."""
    def by_worker():
        with lock:
            return delivered(cur.book)

    while not stop.is_set():
        cur.done.wait(0.02)
        tick()
        now = time.monotonic()
        with lock:
            got, complete = cur.book.counts["accepted"], cur.book.complete
        if sizer.observe(now, got, complete, by_worker):
            return now
    return None


def same_first_policy(alg, task, plan) -> object:
    """The first state of `alg` (made for the sized M), refused where its policy is not the `plan`
    iteration 0 was drawn from: the sized run must be the -M run of its M."""
    mu0, sigma0 = task.default_policy()
    state = alg.init(np.asarray(mu0, float), np.asarray(sigma0, float))
    if not alg.plan(state).draws_as(plan):
        raise RuntimeError(f"{alg.name}: the first policy depends on M; --batch-seconds cannot size it")
    return state
