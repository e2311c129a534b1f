"""The held-out certification of a run: a claim reserved in the run's ledger, its targets' samples
drawn block by block through the same leases, acks and backups as a training batch, every sample
audited on its own coin, and the claim made and saved (certification.py). The in-run bound (eq. 5)
is not this: see progress.py.

The audit of a certification block (docs/algorithms.md, "Lies that escaped the audit"): once all of
a block's samples are in, each is re-simulated here with probability p (certify_audit_fraction) on a
coin drawn from the OS's entropy, so no worker, however many ids it takes and whatever public event
it reads, can know which of its results will be checked when it sends them. An audited result is
replaced by the coordinator's own; a worker caught is quarantined and every sample it delivered in
any block of the certification is recomputed here. The lies no coin caught are bounded from the
lies the coins caught (props.certificate.lies_upper), and the bounds hold for the true costs
whatever those lies were. Nothing here trusts a worker id.
"""
from __future__ import annotations

import secrets
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from props.sampling import context_seeds

from . import certification
from . import ledger as ledger_mod
from .audit import AUDIT_TOLERANCE
from .certification import Samples, Targets


@dataclass
class Block:
    """One audited block: its samples, who delivered each (source: index into names, -1: nobody),
    the lies its coins caught and who told them."""

    samples: Samples
    source: np.ndarray
    names: list[str]
    detected: int
    liars: set[str] = field(default_factory=set)
    right: dict[str, int] = field(default_factory=dict)  # audited samples found right, by worker


def audit_block(task, seed: int, it: int, book, p: float, rng: np.random.Generator) -> Block:
    """The complete LeaseBook of certification batch `it` audited on coins of probability p."""
    K = int(book.costs.shape[0])
    xi, costs, collided = book.xi.copy(), book.costs.copy(), book.collided.copy()
    source, names = book.source.copy(), list(book.sources)
    seeds = context_seeds(seed, it, np.arange(K), "certify")
    audited = rng.random(K) < p if p < 1.0 else np.ones(K, dtype=bool)  # p = 0: none
    idx = np.flatnonzero(audited)
    b = float(task.cost_bound)
    detected, liars, right = 0, set(), {}
    if idx.size:
        truth = task.simulate(xi[idx], seeds[idx])
        wrong = (np.abs(truth.costs - costs[idx]) > AUDIT_TOLERANCE * b) | (truth.collided != collided[idx])
        costs[idx], collided[idx] = truth.costs, truth.collided
        detected = int(np.count_nonzero(wrong))
        liars = {names[source[j]] for j in idx[wrong] if source[j] >= 0}
        caught_here = idx[wrong]
        for w, n in zip(*np.unique(source[idx[~wrong]], return_counts=True)):
            if w >= 0 and names[w] not in liars:
                right[names[w]] = int(n)
    recomputed = np.zeros(K, dtype=bool)
    if detected:
        recomputed[caught_here] = True  # corrected: the coordinator's own result
    samples = Samples(xi, seeds, costs, collided, np.full(K, it, dtype=np.int64), np.arange(K, dtype=np.int64),
                      recomputed, audited)
    block = Block(samples, source, names, detected, liars, right)
    recompute(task, block, liars)
    return block


def recompute(task, block: Block, liars: set[str]) -> tuple[int, int]:
    """The samples `liars` delivered in this block, not yet the coordinator's own, simulated here and
    replaced (marked recomputed); returns (how many, how many differed)."""
    s = block.samples
    ids = [block.names.index(w) for w in liars if w in block.names]
    idx = np.flatnonzero(np.isin(block.source, ids) & ~s.recomputed)
    changed = 0
    if idx.size:
        truth = task.simulate(s.gains[idx], s.seeds[idx])
        changed = int(np.count_nonzero((truth.costs != s.costs[idx]) | (truth.collided != s.collided[idx])))
        s.costs[idx], s.collided[idx] = truth.costs, truth.collided
        s.recomputed[idx] = True
    return int(idx.size), changed


def certify(batch: Callable, tgts: Targets, final_iteration: int, task, spec: dict, config, run_dir, run: str,
            quarantine: Callable[[str, int], None], emit: Callable, rng: np.random.Generator | None = None,
            verified: Callable[[dict[str, int]], None] | None = None) -> dict | None:
    """Claim the next number of the run's ledger for `tgts` and return the certificate record saved
    (certification.save), or None when the run was stopped meanwhile (the reservation stays: the
    same request later draws the same samples). A request already claimed gets its certificate
    back, as it was made: nothing is drawn.

    batch(it, plan, job, M) publishes a certification batch and returns its complete LeaseBook (None
    when stopped). quarantine(worker, mismatches) quarantines a liar; emit(kind, it=..., **detail)
    writes an event; verified({worker: n}) is told the audited samples each worker got right (ids
    on probation graduate; the certificate's claim never depends on it). rng: the audit's coins
    (default: seeded from the OS's entropy)."""
    K, until = int(config.certify_samples), tgts.until
    p = float(config.certify_audit_fraction)
    rng = rng if rng is not None else np.random.default_rng(secrets.randbits(128))
    per = certification.blocks_per_target(K, until)
    size = until.block_size(K) if until else K
    req = certification.request(tgts, K, p)
    # The key the command was given (--state-key FILE: a key moved since the run began), else the run's own.
    key = ledger_mod.key_of(run_dir, getattr(config, "state_key", ""))
    led, entry = ledger_mod.reserve(run_dir, run, float(config.delta), certification.first_iteration(final_iteration),
                                    req, len(tgts) * per, key=key)
    if entry.status == ledger_mod.CLAIMED:
        return certification.made(run_dir, entry)
    share = certification.shares(entry.delta, len(tgts), p)
    b = float(task.cost_bound)
    variances = certification.bet_variances(run_dir, b)  # fixed before any certification sample
    blocks: list[list[Block]] = []
    caught: set[str] = set()
    for t, target in enumerate(tgts):
        mine: list[Block] = []
        for k in range(per):
            it = led.iteration(entry.blocks[0] + t * per + k)
            book = batch(it, target.plan, certification.job_of(target.plan), min(size, K - k * size))
            if book is None:
                return None
            block = audit_block(task, int(config.seed), it, book, p, rng)
            for liar in sorted(block.liars - caught):
                quarantine(liar, block.detected)
            if verified is not None and block.right:
                verified(block.right)
            caught |= block.liars
            mine.append(block)
            if until is not None and k + 1 < per:
                s = Samples.concat([m.samples for m in mine])
                got = certification.bounds(s, b, share, p, sum(m.detected for m in mine), (K, size), variances)
                if all(until.proven(got["collision_bound"], got["cost_bound"]).values()):
                    break
        blocks.append(mine)
    # A worker caught in a later block lied in the earlier ones too, perhaps: those of its samples are
    # recomputed before any claim is made.
    for mine in blocks:
        for block in mine:
            n, changed = recompute(task, block, caught)
            if n:
                emit("window_recomputed", it=int(block.samples.iteration[0]), workers=sorted(caught & set(block.names)),
                     samples=n, changed=changed)
    claims = [certification.claim(target.name, target.plan, Samples.concat([m.samples for m in mine]), b, share,
                                  list(task.gain_names), p, sum(m.detected for m in mine),
                                  sorted(set().union(*(m.liars for m in mine))), until, K, variances)
              for target, mine in zip(tgts, blocks)]
    header = certification.describe(task, spec, config, final_iteration)
    return certification.save(run_dir, run, final_iteration, entry, header, claims, key=key)
