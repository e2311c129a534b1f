"""Audits: the coordinator re-simulates an unpredictable share of every worker's samples before a batch
is used, and recomputes what a worker caught later had delivered. Pure functions of the task, the
seed and the batch's arrays; the run applies their verdicts (quarantine, events) under its lock.

Simulation is deterministic (sample j depends on its gains and its context seed alone), so an honest
result equals its re-simulation to float64 rounding; the picks come from the OS's entropy, so no
worker can predict them, and they never enter a result.
"""
from __future__ import annotations

import math
import secrets
from dataclasses import dataclass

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


NOTHING = Verdict(0, (), {}, {})


def picks(source: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Sorted indices to re-simulate: max(1, ceil(fraction x n_w)) random samples of each worker w."""
    chosen = []
    for w in np.unique(source[source >= 0]):
        mine = np.flatnonzero(source == w)
        chosen.append(rng.choice(mine, size=min(mine.size, max(1, math.ceil(fraction * mine.size))), replace=False))
    return np.sort(np.concatenate(chosen)) if chosen else np.empty(0, dtype=np.int64)


def audit_batch(task, seed: int, it: int, purpose: str, xi: np.ndarray, costs: np.ndarray, collided: np.ndarray,
                source: np.ndarray, names: list[str], fraction: float) -> Verdict:
    """Re-simulate picks() of a complete batch (xi (M, n), costs (M,), collided (M,), source (M,): the
    index into `names` of who delivered each sample). A worker whose result differs beyond
    AUDIT_TOLERANCE x b, or in its collision flag, is a liar."""
    if fraction <= 0:
        return NOTHING
    idx = picks(source, fraction, np.random.default_rng(secrets.randbits(128)))
    if idx.size == 0:
        return NOTHING
    truth = task.simulate(xi[idx], context_seeds(seed, it, idx, purpose))
    b = float(task.cost_bound)
    wrong = (np.abs(truth.costs - costs[idx]) > AUDIT_TOLERANCE * b) | (truth.collided != collided[idx])
    liars = tuple(sorted({names[source[j]] for j in idx[wrong]}))
    by = {liar: source[idx] == names.index(liar) for liar in liars}
    return Verdict(int(idx.size), liars, {w: int(np.count_nonzero(m)) for w, m in by.items()},
                   {w: int(np.count_nonzero(wrong & m)) for w, m in by.items()})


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
