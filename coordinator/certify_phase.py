"""The run's held-out certification phase: each target's K samples drawn after the policy was fixed,
through the same leases, acks, backups and audits as a training batch, then claimed
(certification.py). The in-run bound (eq. 5) is not this: see progress.py."""
from __future__ import annotations

from typing import Callable

from . import audit
from . import certification


def claims(batch: Callable, targets: list, final_iteration: int, task, config, quarantined: set[str],
           emit: Callable) -> list | None:
    """The claims of `targets` ([(name, plan or FixedGains)]): batch(it, plan, job, M) publishes a
    certification batch and returns its complete LeaseBook (None when the run was stopped meanwhile:
    then None). emit(kind, it=..., **detail) writes an event."""
    books = []
    for t, (name, plan) in enumerate(targets):
        it = certification.iteration_of(final_iteration, t)
        book = batch(it, plan, certification.job_of(plan), config.certify_samples)
        if book is None:
            return None
        books.append((name, plan, it, book))
    # A worker caught in a later target's batch lied in the earlier ones too, perhaps: those of its
    # samples are recomputed before any claim is made.
    out = []
    for name, plan, it, book in books:
        redone = audit.recompute(task, config.seed, it, "certify", book.xi, book.costs, book.collided, book.source,
                                 list(book.sources), quarantined)
        if redone is not None:
            book.costs, book.collided, r = redone
            emit("window_recomputed", it=it, workers=r.workers, samples=r.samples, changed=r.changed)
        out.append(certification.claim(name, plan, it, config.seed, book.xi, book.costs, book.collided,
                                       float(task.cost_bound), config.delta, list(task.gain_names)))
    return out
