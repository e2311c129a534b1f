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
    right: dict[str, int]  # per worker that is no liar: its audited samples, all found right


NOTHING = Verdict(0, (), {}, {}, {})


def picks(source: np.ndarray, fraction: float, rng: np.random.Generator, every: set[int] = frozenset()) -> np.ndarray:
    """Sorted indices to re-simulate: max(1, ceil(fraction x n_w)) random samples of each worker w,
    and every sample of the workers in `every` (indices into the batch's names: ids on probation)."""
    chosen = []
    for w in np.unique(source[source >= 0]):
        mine = np.flatnonzero(source == w)
        if int(w) in every:
            chosen.append(mine)
            continue
        chosen.append(rng.choice(mine, size=min(mine.size, max(1, math.ceil(fraction * mine.size))), replace=False))
    return np.sort(np.concatenate(chosen)) if chosen else np.empty(0, dtype=np.int64)


def audit_batch(task, seed: int, it: int, purpose: str, xi: np.ndarray, costs: np.ndarray, collided: np.ndarray,
                source: np.ndarray, names: list[str], fraction: float, probation: set[str] = frozenset()) -> Verdict:
    """Re-simulate picks() of a complete batch (xi (M, n), costs (M,), collided (M,), source (M,): the
    index into `names` of who delivered each sample): every sample of the ids on `probation`, a
    `fraction` of the others'. A worker whose result differs beyond AUDIT_TOLERANCE x b, or in its
    collision flag, is a liar."""
    every = {i for i, w in enumerate(names) if w in probation}
    if fraction <= 0 and not every:
        return NOTHING
    idx = picks(source, fraction, np.random.default_rng(secrets.randbits(128)), every)
    if fraction <= 0:
        idx = idx[np.isin(source[idx], list(every))]
    if idx.size == 0:
        return NOTHING
    truth = task.simulate(xi[idx], context_seeds(seed, it, idx, purpose))
    b = float(task.cost_bound)
    wrong = (np.abs(truth.costs - costs[idx]) > AUDIT_TOLERANCE * b) | (truth.collided != collided[idx])
    liars = tuple(sorted({names[source[j]] for j in idx[wrong]}))
    by = {liar: source[idx] == names.index(liar) for liar in liars}
    checked = np.bincount(source[idx], minlength=len(names))
    return Verdict(int(idx.size), liars, {w: int(np.count_nonzero(m)) for w, m in by.items()},
                   {w: int(np.count_nonzero(wrong & m)) for w, m in by.items()},
                   {w: int(k) for w, k in zip(names, checked) if k and w not in liars})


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
