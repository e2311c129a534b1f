"""Offline verification of held-out certificates: `props-coord verify CERTIFICATE_OR_DIR [--resimulate N]`.

An auditor with this project and the task plugin installed, and nothing else (no bus, no
coordinator), checks that a certificate says what its samples say:

  - the samples file is the one the certificate names (SHA-256), of this run and this claim;
  - every sample's context seed and gains are those of the stated certification block
    (props.sampling's "certify" streams of the stated seed root), each index once, and no seed is
    one of the run's training seeds (iterations 0 .. final + 1, M each);
  - the claim's deltas follow from the run's budget, the ledger's rule and the claim's number, and
    the joint level it prints from the claims it lists;
  - every bound, recomputed from the samples with this module's own calls (Clopper-Pearson through
    scipy's binomtest; the betting bounds and the lie bound from props), equals the stated one;
  - N random samples, re-simulated here with the task the certificate names (its version: a worker of
    another version refuses it), give the stated costs and collisions;
  - in a run directory, the ledger is intact, every claim it lists is verified, its file's hash is
    the ledger's, and no two claims share a block.

main() prints one line per failure (and one "ok" line per certificate that holds) and returns 0 only
when everything holds. The number of lies the audit detected is the coordinator's statement: the
samples file holds the corrected costs, not what the liars sent.

It checks the schema the writer writes (records.CERTIFICATE, props.certificate/2) and refuses an
older one (OLDER) by name, with how to get a current certificate: props.certificate/1 covered
several shapes (docs/run-directory.md, "Certificates"), most of which lack what a check needs, so
no partial check of one could say "ok" honestly.
"""
from __future__ import annotations

import json
import math
import secrets
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.stats import binomtest

from props.certificate import betting_upper, lies_upper
from props.confseq import cost_cs_upper, rate_cs_upper
from props.sampling import context_seeds, gains_from_draws, standard_draws

from protocol import records

from . import checkpoint as ckpt
from . import certification, ledger
from .audit import AUDIT_TOLERANCE

EXIT_OK, EXIT_FAILED = 0, 1
REL = 1e-9  # a recomputed bound equals the stated one to this relative tolerance (floating point only)
# The fields of a props.certificate/2 file that say what it certifies, and how (docs/run-directory.md).
SELF_DESCRIBING = ("schema", "run", "iteration", "project", "task", "task_description", "cost_definition", "b",
                   "context_distribution", "seeds", "delta", "rule", "methods", "claim", "delta_claim", "ledger", "samples",
                   "targets")
TARGET_FIELDS = ("target", "certified", "gain_names", "blocks", "K", "delta", "deltas", "cost_method", "collision_method",
                 "cost_bound", "collision_bound", "bets", "audit", "text")
# Older certificate schemas, refused with why: before the ledger a /1 file had no task spec, no seed
# stream or blocks and no samples hash; later /1 files gained them a field at a time (the claim, the
# audit, the bets' source), so a /1 label says nothing of which checks its fields allow.
OLDER = {
    "props.certificate/1": "an older schema (it may lack the task spec, the seed stream and blocks, the samples "
                           "file's SHA-256, the audit or the source of the bets, and nothing in it says which), so "
                           "none of its bounds can be re-checked as stated",
}


@dataclass
class Report:
    """What verifying found: failures (one line each) and what was checked."""

    failures: list[str] = field(default_factory=list)
    checked: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures


def _close(a, b) -> bool:
    return a is not None and b is not None and math.isclose(float(a), float(b), rel_tol=REL, abs_tol=1e-12)


def _run_dir_of(path: Path) -> Path:
    return path.parent.parent if path.parent.name == ledger.DIRECTORY else path.parent


def _cp_upper(k: int, n: int, delta: float) -> float:
    """Clopper-Pearson one-sided upper bound by scipy's binomtest (not props.certificate's)."""
    if k >= n:
        return 1.0
    return float(binomtest(k, n, 0.5, alternative="less").proportion_ci(confidence_level=1 - delta, method="exact").high)


def verify_certificate(path: Path | str, resimulate: int = 0, rng: np.random.Generator | None = None,
                       entry: ledger.Entry | None = None) -> Report:
    """Every check of one certificate file (certificates/NNNN.json or certificate.json)."""
    path = Path(path)
    rep = Report()
    fail = lambda why: rep.failures.append(f"{path}: {why}")  # noqa: E731
    try:
        cert = json.loads(path.read_bytes())
    except (OSError, ValueError) as e:
        fail(f"not readable as JSON ({e})")
        return rep
    try:
        _verify(cert, path, resimulate, rng or np.random.default_rng(secrets.randbits(128)), entry, fail, rep)
    except (KeyError, TypeError, ValueError, IndexError) as e:
        fail(f"malformed certificate ({type(e).__name__}: {e})")
    return rep


def _schema_refusal(schema, path: Path) -> str | None:
    """Why a certificate of this schema is not checked, or None for the schema written now."""
    if schema == records.CERTIFICATE:
        return None
    run_dir = _run_dir_of(path)
    how = (f"get a {records.CERTIFICATE} certificate by certifying the run again: props-coord certify {run_dir} "
           f"(a new claim on fresh seed blocks, at its own share of the run's budget; the old claim stays counted)")
    if schema in OLDER:
        return f"schema {schema}: {OLDER[schema]}; {how}"
    return f"schema {schema!r} is not a certificate schema this verify checks ({records.CERTIFICATE}); {how}"


@dataclass
class _Claim:
    """What the checks of one certificate share: what they read of it, and where they report."""

    cert: dict
    number: int  # the claim's number in the run's ledger
    delta_j: float  # its share of the run's budget (ledger.delta_of)
    root: int  # the seed root
    first: int  # the run's first certification block
    training: np.ndarray  # the run's training context seeds
    task: object  # the task the certificate names (None: not loadable here)
    b: float
    fail: Callable[[str], None]
    rep: Report


def _verify(cert: dict, path: Path, resimulate: int, rng, entry, fail, rep: Report) -> None:
    if not _describes(cert, path, fail):
        return
    number = int(cert["claim"])  # (a claim that is no number: malformed, before anything else is read)
    run_dir = _run_dir_of(path)
    spath = run_dir / cert["samples"]["file"]
    arrays = _samples_file(cert, number, spath, fail)
    if arrays is None:
        return
    delta_j, stated_blocks = _levels(cert, number, entry, fail)
    task, b = _task(cert, fail)
    first, training = _training_seeds(cert, fail)
    audit = _audit_marks(cert, run_dir, fail)
    _bets(cert, run_dir, b, fail)
    claim = _Claim(cert, number, delta_j, int(cert["seeds"]["root"]), first, training, task, b, fail, rep)
    blocks_seen: set[int] = set()
    total_resim = 0
    for t in cert["targets"]:
        s = _target_samples(t, arrays, audit, fail)
        if s is None:
            continue
        _blocks(t, s, claim, blocks_seen)
        lies = _bounds(t, s, claim)
        if lies is not None:
            total_resim += _resimulate(t, s, claim, lies, resimulate, rng)
    if sorted(blocks_seen) != stated_blocks:
        fail(f"the samples' blocks {sorted(blocks_seen)} are not the blocks the claim states {stated_blocks}")
    if not rep.failures:
        rep.checked.append(f"ok: {path} (claim {number}, run {cert['run']}): {len(cert['targets'])} target(s), every bound "
                           f"recomputed, {total_resim} samples re-simulated with {cert['task']['name']} version "
                           f"{cert['task']['version']}, seeds of certification blocks {sorted(blocks_seen)}, none a training seed")


def _describes(cert: dict, path: Path, fail) -> bool:
    """The schema written now, and what makes the certificate self-describing (docs/run-directory.md,
    "Certificates"): a file that lacks any of it names nothing a reader could check, whatever its
    bounds say. False when nothing more can be checked."""
    refused = _schema_refusal(cert.get("schema"), path)
    if refused:
        fail(refused)
        return False
    missing = [k for k in SELF_DESCRIBING if k not in cert]
    missing += [f"task.{k}" for k in ("name", "version", "params", "distribution") if k not in cert.get("task", {})]
    missing += [f"targets[{i}].{k}" for i, t in enumerate(cert.get("targets", [])) for k in TARGET_FIELDS if k not in t]
    if missing:
        fail(f"lacks {', '.join(missing)}: not a self-describing {records.CERTIFICATE} certificate")
        return False
    named = {m for t in cert["targets"] for m in (t["cost_method"], t["collision_method"], t["audit"].get("lies_method"))} - {None}
    if not named <= set(cert["methods"]):
        fail(f"names method(s) {sorted(named - set(cert['methods']))} its `methods` does not describe")
    return True


def _samples_file(cert: dict, number: int, spath: Path, fail) -> dict | None:
    """The samples file's arrays: the one named (its SHA-256), of this run and this claim; None when unreadable."""
    try:
        data = spath.read_bytes()
    except OSError as e:
        fail(f"samples file {spath} unreadable ({e})")
        return None
    if ckpt.sha256(data) != cert["samples"]["sha256"]:
        fail(f"samples file {spath.name}: SHA-256 {ckpt.sha256(data)[:16]}... is not the certificate's "
             f"{cert['samples']['sha256'][:16]}... (edited, or another file)")
    try:
        arrays = ckpt.read_npz(spath, data)
    except ckpt.CheckpointError as e:
        fail(str(e))
        return None
    run = cert["run"]
    for t in cert["targets"]:
        name = t["target"]
        said = bytes(arrays.get(f"{name}_run", np.zeros(0, np.uint8)).tobytes()).decode(errors="replace")
        if said != run:
            fail(f"samples file {spath.name}: {name} is of run {said!r}, not {run!r}")
        if int(arrays.get(f"{name}_claim", [-1])[0]) != number:
            fail(f"samples file {spath.name}: {name} is of claim {int(arrays.get(f'{name}_claim', [-1])[0])}, not {number}")
    return arrays


def _levels(cert: dict, number: int, entry, fail) -> tuple[float, list[int]]:
    """The levels (the budget, the rule and the number) and the blocks the ledger gave the claim:
    (delta_j, the blocks the claim states)."""
    if cert.get("rule") != ledger.RULE:
        fail(f"rule {cert.get('rule')!r} is not {ledger.RULE!r}")
    delta = float(cert["delta"])
    delta_j = ledger.delta_of(number, delta)
    if not _close(cert["delta_claim"], delta_j):
        fail(f"delta_claim {cert['delta_claim']} is not delta_{number} = {delta_j:.6g} of delta = {delta}")
    so_far = cert["ledger"]["claims_so_far"]
    if number not in so_far or not _close(cert["ledger"]["joint_level_so_far"], 1 - ledger.spent(so_far, delta)):
        fail(f"joint level so far {cert['ledger']['joint_level_so_far']} does not follow from claims {so_far}")
    stated_blocks = sorted(int(i) for i in cert["ledger"]["blocks"])
    if entry is not None and stated_blocks != sorted(int(cert["seeds"]["first_iteration"]) + blk for blk in entry.used):
        fail(f"blocks {stated_blocks} are not the ledger's blocks of claim {number} (block numbers {list(entry.used)})")
    return delta_j, stated_blocks


def _task(cert: dict, fail) -> tuple[object, float]:
    """The task, as named (None when this host cannot build it), and b, its declared cost bound."""
    from rollout_worker.tasks import TaskSpecError, make_task

    task = None
    try:
        task = make_task(cert["task"])
    except TaskSpecError as e:
        fail(f"task: {e}")
    b = float(cert["b"])
    if task is not None and float(task.cost_bound) != b:
        fail(f"b = {b} is not the task's declared cost bound {task.cost_bound}")
    return task, b


def _training_seeds(cert: dict, fail) -> tuple[int, np.ndarray]:
    """(the first certification block, the training context seeds): the run's train streams,
    iterations 0 .. final + 1 (the look-ahead), M each."""
    seeds = cert["seeds"]
    train, first = seeds["training"], int(seeds["first_iteration"])
    if train["iterations"] != [0, int(cert["iteration"]) + 1] or first != int(cert["iteration"]) + certification.FIRST_OFFSET:
        fail(f"iteration {cert['iteration']}: training iterations {train['iterations']} or first certification block "
             f"{first} do not follow from it")
    training = np.concatenate([context_seeds(int(seeds["root"]), i, np.arange(int(train["M"])), "train")
                               for i in range(0, int(cert["iteration"]) + 2)])
    return first, training


def _audit_marks(cert: dict, run_dir: Path, fail) -> dict:
    """Which samples the audit's coins picked (not part of the claim: the bounds do not depend on it)."""
    audit_path = run_dir / cert["samples"].get("audit_file", "") if cert["samples"].get("audit_file") else None
    if audit_path is not None and audit_path.is_file():
        try:
            return ckpt.read_npz(audit_path, audit_path.read_bytes())
        except ckpt.CheckpointError as e:
            fail(str(e))
    return {}


def _bets(cert: dict, run_dir: Path, b: float, fail) -> None:
    """The bets' variances: stated, and those of the run's last training batch where it is at hand."""
    final_batch = run_dir / ckpt.FINAL_BATCH
    for t in cert["targets"]:
        bets = t["bets"]
        if bets["sha256"] is None:
            if bets["variance_cost"] != 0.25 or bets["variance_collision"] != 0.25:
                fail(f"{t['target']}: bets fixed with variances {bets['variance_cost']}, {bets['variance_collision']} "
                     "from no stated source (1/4 without one)")
        elif final_batch.is_file() and ckpt.sha256(final_batch.read_bytes()) == bets["sha256"]:
            again = certification.bet_variances(run_dir, b)
            if not (_close(again["cost"], bets["variance_cost"]) and _close(again["collision"], bets["variance_collision"])):
                fail(f"{t['target']}: bets fixed with variances {bets['variance_cost']}, {bets['variance_collision']}; "
                     f"{ckpt.FINAL_BATCH} gives {again['cost']}, {again['collision']}")
        elif final_batch.is_file():
            fail(f"{t['target']}: its bets name a last training batch (SHA-256 {bets['sha256'][:16]}...) that is not "
                 f"{final_batch}")


def _target_samples(t: dict, arrays: dict, audit: dict, fail) -> "certification.Samples | None":
    """A target's samples, one row each and K of them; None when they cannot be checked further."""
    name = t["target"]
    try:
        s = certification.Samples(*(arrays[f"{name}_{f}"] for f in certification.Samples.STORED),
                                  audit.get(f"{name}_audited", np.zeros(arrays[f"{name}_costs"].shape, bool)))
    except KeyError as e:
        fail(f"{name}: the samples file lacks {e.args[0]}")
        return None
    K = s.K
    if not (s.gains.ndim == 2 and all(getattr(s, f).shape == (K,) for f in certification.Samples.FIELDS if f != "gains")
            and s.gains.shape[0] == K):
        fail(f"{name}: arrays are not one row per sample")
        return None
    if K != int(t["K"]):
        fail(f"{name}: K = {t['K']} stated, {K} samples in the file")
    return s


def _blocks(t: dict, s, c: _Claim, blocks_seen: set[int]) -> None:
    """Seeds and gains: the stated certification blocks, complete, each index once, no training seed."""
    name, fail = t["target"], c.fail
    its = [int(i) for i in dict.fromkeys(s.iteration.tolist())]
    if [blk["iteration"] for blk in t["blocks"]] != its:
        fail(f"{name}: blocks {[blk['iteration'] for blk in t['blocks']]} stated, {its} in the samples")
    plan = certification.plan_of(t)
    for it in its:
        if it < c.first:
            fail(f"{name}: block {it} precedes the run's first certification block {c.first}")
        if it in blocks_seen:
            fail(f"{name}: block {it} is used twice in this claim")
        blocks_seen.add(it)
        rows = s.iteration == it
        idx = s.index[rows]
        if not np.array_equal(idx, np.arange(idx.size)):
            fail(f"{name}: block {it}'s indices are not 0 .. {idx.size - 1} in order")
            continue
        if not np.array_equal(s.seeds[rows], context_seeds(c.root, it, idx, "certify")):
            fail(f"{name}: the context seeds of block {it} are not its certification seeds")
        expected = gains_from_draws(plan, standard_draws(c.root, it, idx, plan.n, plan.antithetic, "certify"))
        if expected.shape != s.gains[rows].shape or not np.allclose(s.gains[rows], expected, rtol=1e-12, atol=1e-12):
            fail(f"{name}: the gains of block {it} are not the certified {'gains' if 'gains' in t else 'policy'}'s draws")
    reused = np.intersect1d(s.seeds, c.training).size
    if reused:
        fail(f"{name}: {reused} context seed(s) are the run's training seeds")
    if np.unique(s.seeds).size != s.K:
        fail(f"{name}: {s.K - np.unique(s.seeds).size} context seed(s) repeated")


def _bounds(t: dict, s, c: _Claim) -> int | None:
    """The target's deltas, and its bounds recomputed from the samples; the lie bound, None when its
    costs leave [0, b] (nothing more to check)."""
    name, fail, b, K = t["target"], c.fail, c.b, s.K
    p = float(t["audit"]["probability"])
    share = certification.shares(c.delta_j, len(c.cert["targets"]), p)
    if not _close(t["delta"], share["target"]) or any(not _close(t["deltas"][k], share[k]) for k in ("cost", "collision", "lies")):
        fail(f"{name}: deltas {t['delta']}, {t['deltas']} are not delta_{c.number} / {len(c.cert['targets'])} split by "
             f"the rule ({share})")
    if not np.all(np.isfinite(s.costs)) or np.any((s.costs < 0) | (s.costs > b)):
        fail(f"{name}: costs outside [0, b]")
        return None
    k = int(np.count_nonzero(s.collided))
    if int(t["collisions"]) != k or not _close(t["collision_rate"], k / K) or not _close(t["cost_mean"], min(b, s.costs.mean())):
        fail(f"{name}: collisions {t['collisions']}, rate {t['collision_rate']} or mean {t['cost_mean']} are not the samples' "
             f"({k}, {k / K}, {s.costs.mean()})")
    detected = int(t["audit"]["detected"])
    lies = lies_upper(detected, p, share["lies"]) if share["lies"] > 0 else 0
    if int(t["audit"]["lies_bound"]) != lies:
        fail(f"{name}: lie bound {t['audit']['lies_bound']} stated, {lies} recomputed")
    if int(t["audit"]["recomputed"]) != int(np.count_nonzero(s.recomputed)):
        fail(f"{name}: {t['audit']['recomputed']} recomputed stated, {int(np.count_nonzero(s.recomputed))} in the samples")
    unverified = ~s.recomputed
    hidden = min(lies, int(np.count_nonzero(unverified & ~s.collided)))
    robust = {"unverified": unverified, "lies": lies}
    v_cost, v_coll = float(t["bets"]["variance_cost"]), float(t["bets"]["variance_collision"])
    seq = t.get("sequential")
    if seq is None:
        if t["cost_method"] != "betting" or t["collision_method"] != "clopper-pearson":
            fail(f"{name}: methods {t['cost_method']}, {t['collision_method']} are not the fixed-K ones")
        cost = max(min(b, s.costs.mean()), betting_upper(s.costs, b, share["cost"], variance=v_cost, **robust))
        coll = max(k / K, _cp_upper(min(K, k + hidden), K, share["collision"]))
    else:
        horizon, first_look = int(seq["K_max"]), int(seq["block"])
        cost = max(min(b, s.costs.mean()), cost_cs_upper(s.costs, b, share["cost"], horizon, first_look,
                                                         variance=v_cost, **robust))
        coll = max(k / K, rate_cs_upper(s.collided, share["collision"], horizon, first_look, variance=v_coll, **robust))
        until = certification.Until(**seq["until"])
        if seq["proven"] != until.proven(coll, cost):
            fail(f"{name}: proven {seq['proven']} stated, {until.proven(coll, cost)} recomputed")
    if not _close(t["cost_bound"], cost):
        fail(f"{name}: cost bound {t['cost_bound']} stated, {cost} recomputed from the samples")
    if not _close(t["collision_bound"], coll):
        fail(f"{name}: collision bound {t['collision_bound']} stated, {coll} recomputed from the samples")
    if t.get("text") != certification.text(t, c.number):
        fail(f"{name}: its text does not say what its numbers say")
    return lies


def _resimulate(t: dict, s, c: _Claim, lies: int, resimulate: int, rng) -> int:
    """Re-simulation here of `resimulate` random samples; how many. A sample the coordinator
    computed itself (audited or recomputed) must be the truth; among the others up to lies (the lie
    bound) may be lies no coin caught, which the bounds allow for: only more than that (a
    hypergeometric test at level 1e-3) is a failure."""
    name, fail, b, K = t["target"], c.fail, c.b, s.K
    n_sim = min(int(resimulate), K)
    if c.task is None or n_sim <= 0:
        return 0
    pick = np.sort(rng.choice(K, size=n_sim, replace=False))
    truth = c.task.simulate(s.gains[pick], s.seeds[pick])
    bad = (np.abs(truth.costs - s.costs[pick]) > AUDIT_TOLERANCE * b) | (truth.collided != s.collided[pick])
    mine = (s.audited | s.recomputed)[pick]
    if (bad & mine).any():
        j = int(pick[np.flatnonzero(bad & mine)[0]])
        fail(f"{name}: {int((bad & mine).sum())} of {int(mine.sum())} re-simulated samples the coordinator "
             f"computed itself differ (sample {j} of block {int(s.iteration[j])}: cost {s.costs[j]} stated, "
             f"{truth.costs[np.flatnonzero(pick == j)[0]]} simulated)")
    m, n_u, N_u = int((bad & ~mine).sum()), int((~mine).sum()), int(np.count_nonzero(~(s.audited | s.recomputed)))
    if m:
        from scipy.stats import hypergeom

        p_more = float(hypergeom.sf(m - 1, N_u, min(lies, N_u), n_u))
        if p_more < 1e-3:
            fail(f"{name}: {m} of {n_u} re-simulated unaudited samples differ: more than its lie bound "
                 f"({lies} of {N_u}) allows (p = {p_more:.2g})")
        else:
            c.rep.notes.append(f"{name}: {m} of {n_u} re-simulated unaudited samples differ: lies no coin caught, "
                               f"within its lie bound ({lies} of {N_u}), which its bounds allow for")
    return n_sim


def verify(path: Path | str, resimulate: int = 0, rng: np.random.Generator | None = None) -> Report:
    """A certificate file, a run directory (its ledger and every claim in it) or its certificates/."""
    path = Path(path)
    rep = Report()
    if path.is_file():
        return verify_certificate(path, resimulate, rng)
    if not path.is_dir():
        rep.failures.append(f"{path}: no such certificate or directory")
        return rep
    run_dir = path.parent if path.name == ledger.DIRECTORY else path
    try:
        led = ledger.read(run_dir, signed=False)  # an auditor need not hold the run's state key: it re-checks every claim
    except ledger.LedgerError as e:
        rep.failures.append(str(e))
        return rep
    if led is None:
        if (run_dir / certification.CERTIFICATE).is_file():
            return verify_certificate(run_dir / certification.CERTIFICATE, resimulate, rng)
        rep.failures.append(f"{run_dir}: no ledger ({ledger.LEDGER}) and no {certification.CERTIFICATE}: nothing to verify")
        return rep
    if not led.claimed:
        rep.failures.append(f"{run_dir / ledger.LEDGER}: no claim made yet")
    for e in led.claimed:
        f = run_dir / e.file
        try:
            digest = ckpt.sha256(f.read_bytes())
        except OSError as err:
            rep.failures.append(f"{f}: claim {e.number} of the ledger unreadable ({err})")
            continue
        if digest != e.sha256:
            rep.failures.append(f"{f}: SHA-256 is not the ledger's for claim {e.number} (edited after it was made)")
        sub = verify_certificate(f, resimulate, rng, entry=e)
        rep.failures += sub.failures
        rep.checked += sub.checked
        rep.notes += sub.notes
    latest = certification.latest(run_dir)
    copy = run_dir / certification.CERTIFICATE
    if latest is not None and copy.is_file() and latest != copy:
        if json.loads(copy.read_bytes()) != json.loads(latest.read_bytes()):
            rep.failures.append(f"{copy}: is not a copy of the latest claim {latest.name}")
    return rep


def main(path: Path | str, resimulate: int = 100, out=None) -> int:
    """`props-coord verify`: print what held and one line per failure; 0 only when everything holds."""
    out = out or sys.stdout
    rep = verify(path, resimulate)
    for line in rep.checked:
        print(line, file=out)
    for line in rep.notes:
        print(f"note: {line}", file=out)
    for line in rep.failures:
        print(f"FAILED {line}", file=out)
    return EXIT_OK if rep.ok else EXIT_FAILED
