"""A caught liar leaves no trace: the run goes back to the first batch that holds one of its lies
and draws every iteration after it again (issue 22, docs/protocol.md "Rewinds").

Sampling is deterministic, (seed, iteration, index) -> gains and context, and so is every update
(a function of the state and the window). So the run, returned to the state that drew batch i0 (the
first batch in which one of the liar's samples differs from its simulation here: its samples before
are right and need no redo), with the liar's samples of that batch simulated here, computes exactly
what a run without the liar would have from there: the same policies, bounds, final policy and
certificate. Batch i0's other samples are kept (their gains and contexts do not depend on who
delivered them); batches after it were drawn from policies the lies moved, so they are drawn
again, under a new revision (Policy.rev) that tells workers the iteration's policy changed.

What is kept for this: for each of the last `horizon` closed training batches, the state that drew
it, the hints its report started from, the replay before it, the batch, and who delivered each of
its samples, bounded in samples (REWIND_SAMPLES). In memory, and in the checkpoint (format 4: each
batch's file holds its ClosedPart, and the manifest lists the kept batches and the windows before
them), so a --resume keeps them: a liar who delivered samples before a resume and is caught after
it is rewound past as if the run had never stopped. A liar whose first accepted sample is older
than the horizon, or a run resumed from a format-3 checkpoint (no rewind parts) or of an algorithm
that rebuilds its state from every batch (CMA-ES: its states are not kept), cannot be rewound past:
its samples in the window are recomputed instead (audit.recompute_window), and the event says so; so
is a rewind that would overdraw the redo budget (within_budget: the iterations drawn again never
exceed the run's progress, whatever number of liars is caught).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from props.replay import Batch, Replay

from . import audit

REWIND_SAMPLES = 500_000  # samples of closed batches kept to rewind over, beyond the replay window
MAX_REWIND = 100  # and at most this many batches


def within_budget(redone: int, now: int, at: int) -> bool:
    """Whether a rewind from iteration `now` back to `at` keeps the iterations the run has drawn again
    (redone, over all its rewinds) at most its progress (now). Each caught liar costs the run the
    iterations since its first lie, and ids are free: liars that pass probation and lie once in a
    while would otherwise be caught, rewound and replaced forever. Within the budget at least half of
    all batches drawn are new iterations (an honest worker keeps half the honest iteration rate);
    beyond it the window is patched instead (recompute_window) and the event says so. The first
    rewind of a run is always within it (now - at <= now)."""
    return redone + (now - at) <= now


def horizon(M: int, L: int) -> int:
    """How many closed batches a run keeps to rewind over: the window's L at least, then as many as
    REWIND_SAMPLES allows, at most MAX_REWIND (M = 300: 100 batches; M = 30000: max(L, 16))."""
    return max(L, min(MAX_REWIND, REWIND_SAMPLES // max(M, 1)))


@dataclass(frozen=True)
class Closed:
    """A training batch as it closed, and what the run was when it drew it: what a rewind returns to."""

    it: int
    alg_state: object  # the state whose plan drew the batch (algorithms' tell never changes its input)
    predicted: float | None  # the bound the update that made that state predicted
    alpha_hints: tuple  # where the batch's report started its alpha searches
    before: Replay  # the replay window before the batch joined it
    batch: Batch
    source: np.ndarray  # who delivered each sample: an index into names, -1 the coordinator itself
    names: tuple[str, ...]
    wall: float  # seconds from its publication to its last sample

    def delivered_by(self, workers: set[str]) -> bool:
        """Whether any of `workers` delivered a sample of this batch that still counts."""
        ids = [k for k, name in enumerate(self.names) if name in workers]
        return bool(ids) and bool(np.isin(self.source, ids).any())


class History:
    """The closed batches a rewind may return to, by iteration, the newest `horizon` of them."""

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon
        self.closed: dict[int, Closed] = {}
        self.floor = 0  # no rewind returns before this iteration (the window was patched in place there)

    def add(self, closed: Closed) -> None:
        self.closed[closed.it] = closed
        for it in [i for i in self.closed if i <= closed.it - self.horizon]:
            del self.closed[it]

    def kept(self) -> dict[int, Closed]:
        """The batches a rewind may return to, by iteration: a snapshot, for a checkpoint the writer
        thread saves later, each with a copy of who delivered each sample. An audit marks recomputed
        samples in place (audit.recompute), and the save may write any kept batch not on disk yet:
        the window's, or one that left it since the last save (checkpoint_seconds apart) and that a
        rewind has brought back into it meanwhile."""
        return {it: replace(c, source=c.source.copy()) for it, c in self.closed.items() if it >= self.floor}

    def sources(self) -> dict[int, tuple[np.ndarray, list[str]]]:
        """Who delivered each sample, by iteration (what audit.recompute_window takes)."""
        return {it: (c.source, list(c.names)) for it, c in self.closed.items()}

    def forget(self, now: int) -> None:
        """No rewind returns before iteration `now` (the window was patched in place instead)."""
        self.floor = max(self.floor, now)

    def start(self) -> int | None:
        """The oldest iteration a rewind may return to, None when none is kept."""
        kept = [i for i in self.closed if i >= self.floor]
        return min(kept) if kept else None

    def beyond(self, liars: set[str], first_seen: dict[str, int]) -> bool:
        """Whether one of `liars` delivered samples before the oldest batch a rewind may return to."""
        start = self.start()
        return any(w in first_seen and (start is None or first_seen[w] < start) for w in liars)

    def point(self, liars: set[str], first_seen: dict[str, int], task, seed: int) -> int | None:
        """The iteration to return to: the first kept batch in which a sample of one of `liars`
        differs from its simulation here (each of their samples in the kept batches is simulated
        again to find it: a liar that was honest at first costs no redo of those batches). None when
        none differs, or when one of them delivered a sample before the oldest batch a rewind may
        return to (first_seen: each worker's first iteration with an accepted sample), which no
        rewind can undo."""
        if self.beyond(liars, first_seen):
            return None
        for it, c in sorted(self.closed.items()):
            if it < self.floor or not c.delivered_by(liars):
                continue
            b = c.batch
            redone = audit.recompute(task, seed, it, "train", b.xi, b.costs, b.collided, c.source.copy(), list(c.names), liars)
            if redone is not None and redone[2].changed:
                return it
        return None

    def return_to(self, it: int, task, seed: int, liars: set[str]) -> tuple[Closed, audit.Recomputed | None]:
        """Batch `it` with the samples `liars` delivered simulated here, as the newest kept batch
        (those after it are dropped: they will be drawn again), and what was recomputed."""
        c = self.closed[it]
        source = c.source.copy()
        b = c.batch
        redone = audit.recompute(task, seed, it, "train", b.xi, b.costs, b.collided, source, list(c.names), liars)
        r = None
        if redone is not None:
            costs, collided, r = redone
            c = replace(c, batch=Batch(plan=b.plan, xi=b.xi, costs=costs, collided=collided, b=b.b), source=source)
        self.closed = {i: v for i, v in self.closed.items() if i < it}
        self.closed[it] = c
        return c, r


class Rewinds:
    """What the run knows for its rewinds and decides with it: who delivered each kept batch's
    samples (History), each worker's first iteration with an accepted sample, the run's revision
    (Policy.rev: how many times it rewound), the iterations drawn again (the redo budget), and the
    rewind an audit has asked for. The run's shell does the rewind itself (its state, files, events);
    this room decides whether and where to."""

    def __init__(self, M: int, L: int, rev: int = 0, first_seen: dict[str, int] | None = None, redone: int = 0,
                 kept: tuple[Closed, ...] = (), floor: int = 0) -> None:
        self.history = History(horizon(M, L))
        self.history.floor = floor  # checkpointed, with the kept batches (a resumed run rewinds as the first would)
        for closed in kept:
            self.history.add(closed)
        self.first_seen: dict[str, int] = dict(first_seen or {})  # checkpointed
        self.rev = rev  # checkpointed
        self.redone = redone  # checkpointed: within_budget
        self.to: int | None = None  # the iteration an audit that caught a liar in a closed batch returns to

    def resize(self, M: int, L: int) -> None:
        """The batch was sized (--batch-seconds): the horizon follows M."""
        self.history.horizon = horizon(M, L)

    def saved(self) -> dict:
        """What a checkpoint's run_state keeps of this (rev, first_seen, redone, the history's floor);
        the kept batches themselves go with their batch files (RunDir.save)."""
        return {"rev": self.rev, "first_seen": dict(self.first_seen), "redone": self.redone, "rewind_floor": self.history.floor}

    def closed(self, closed: Closed) -> None:
        """A training batch closed: kept to return to, and its workers seen."""
        self.history.add(closed)
        for k in np.unique(closed.source[closed.source >= 0]):
            self.first_seen.setdefault(closed.names[k], closed.it)

    def ask(self, liars: set[str], now: int, task, seed: int) -> int:
        """Liars caught in training batch `now`: the run rewinds when a kept batch holds one of their
        lies and the redo budget allows it (self.to is set, 0 returned); otherwise the window is
        patched, and this returns the iterations the rewind would have drawn again beyond the
        budget (0 when none was possible)."""
        at = self.history.point(liars, self.first_seen, task, seed)
        if at is None:
            return 0
        if not within_budget(self.redone, now, at):
            return now - at
        self.to = at
        return 0

    def impossible(self, liars: set[str], now: int, over_budget: int, patched_lag: bool) -> str | None:
        """Why the lies of `liars`, patched in the window at iteration `now`, could not be rewound
        past (None when nothing they moved is left moved); past this point no rewind returns.
        over_budget: from ask; patched_lag: pipeline_depth 1 changed samples a tell already used."""
        beyond = self.history.beyond(liars, self.first_seen)
        if over_budget:
            why = (f"the redo budget: {over_budget} more iterations drawn again would exceed the run's progress "
                   f"(iteration {now}, {self.redone} already redone)")
        elif beyond:
            why = ("the liar delivered samples before the oldest batch kept (the rewind horizon, or a --resume from a "
                   "checkpoint without them: format 3, or CMA-ES)")
        elif patched_lag:
            why = "pipeline_depth 1"
        else:
            return None
        self.history.forget(now)
        return why

    def go_back(self, now: int, task, seed: int, liars: set[str]) -> tuple[int, Closed, audit.Recomputed | None]:
        """The asked-for rewind from iteration `now`: (where to, the batch there with the liars'
        samples simulated here, what was recomputed), under the next revision."""
        at, self.to = self.to, None
        closed, redone = self.history.return_to(at, task, seed, liars)
        self.rev += 1
        self.redone += now - at
        return at, closed, redone
