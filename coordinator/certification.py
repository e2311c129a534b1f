"""Held-out certification: what is certified, on which samples, at which level, and the files kept.

The paper's bound (eq. 5 on the replay window that chose the policy) steers the search; its 1 - delta
does not hold for a policy chosen on that same data. A certificate does: its samples are drawn
after the policy (or gain vector) was fixed, from the "certify" seed streams that no training batch
uses (props.sampling.PURPOSES), in seed blocks that no earlier certification of the run drew
(coordinator/ledger.py), so they are i.i.d. draws of the fixed target's cost, and a bound for
bounded i.i.d. samples holds by construction (props.certificate, props.confseq).

Two targets per certification (one claim, number j in the run's ledger, at delta_j):
  policy      the final Gaussian policy: gains drawn from it, one random context each;
  controller  one gain vector (by default the policy's mean): the controller a robot runs.
delta_j is split evenly over the targets; a target's share goes (1 - LIES_SHARE) / 2 to its cost
bound, as much to its collision bound, and LIES_SHARE to the bound on lies its audit missed (none
when every sample is audited). All of claim j's bounds hold together w.p. >= 1 - delta_j, and all
of the run's claims together w.p. >= 1 - sum_j delta_j >= 1 - delta.

A certificate names what it certifies (describe): the task's complete spec with the distribution
and version that simulate it, this project's version, the cost definition, the context
distribution, the gains or Gaussian, K, the deltas, the seed stream and blocks, the method of each
bound and the SHA-256 of its samples file, so `props-coord verify` (coordinator/verify.py) can
re-check it with nothing but the files and the task plugin.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import NamedTuple

import numpy as np

from props.certificate import COLLISION_METHOD, DEFAULT_METHOD, betting_upper, collision_upper, lies_upper, prior_variance
from props.confseq import cost_cs_upper, designs, rate_cs_upper
from props.sampling import PURPOSES, FixedGains, SamplingPlan
from protocol import records

from . import checkpoint as ckpt
from . import ledger as ledger_mod

CERTIFICATE = "certificate.json"  # a copy of the latest claim, for readers of one file
SCHEMA_FAMILY = "props.certificate/"  # records.CERTIFICATE is the one written; older ones: verify.OLDER
CERTIFICATE_BATCH = "certificate_batch.npz"  # its samples
TARGETS = ("policy", "controller")
FIRST_OFFSET = 2  # block 0 of a run stopped at iteration i is batch i + FIRST_OFFSET (i + 1: the look-ahead)
LIES_SHARE = 0.2  # of a target's delta, for the bound on lies the audit missed (when some samples are unaudited)
SEQUENTIAL_METHOD = "betting-cs"  # props.confseq: anytime-valid, for --certify-until
LIES_METHOD = "negative-binomial"  # props.certificate.lies_upper
PROJECT = "props-zenoh"
COST_DEFINITION = ("min(J, b): each rollout's cost J as the task computes it, saturated at the task's declared "
                   "bound b; a rollout that collides costs exactly b")
# Every method a certificate names, in words a reader of the file alone can look up (and verify.py
# recomputes each with its own calls).
METHODS = {
    DEFAULT_METHOD: "one-sided betting confidence bound on E[cost / b] (Waudby-Smith & Ramdas 2024, predictable "
                    "plug-in bets for the fixed K, fixed before any sample from the bets' variance), made robust to "
                    "lies_bound changed samples among those the coordinator did not simulate itself "
                    "(props.certificate.betting_upper)",
    COLLISION_METHOD: "exact one-sided Clopper-Pearson upper bound on P(collision) from the collisions counted, plus "
                      "lies_hiding_collisions (props.certificate.collision_upper)",
    SEQUENTIAL_METHOD: "anytime-valid betting confidence sequence (Waudby-Smith & Ramdas 2024; a mixture over design "
                       "sizes K_max, K_max/2, ... down to half a block), valid at whatever block the certification "
                       "stopped, made robust to lies_bound changed samples (props.confseq)",
    LIES_METHOD: "upper bound on the lies the audit's coins missed, from the lies they caught: negative-binomial "
                 "quantiles, valid at every time (props.certificate.lies_upper)",
}


class GainsError(ValueError):
    """A --gains value that names no gain vector of the task; the message names the gain."""


class Target(NamedTuple):
    """One thing certified: its name (TARGETS) and its distribution of gains."""

    name: str
    plan: SamplingPlan | FixedGains


@dataclass(frozen=True)
class Until:
    """--certify-until collision=P[,cost=X][,block=B]: draw blocks of B samples until the bounds prove
    P(collision) <= P (and E[cost] <= X), or K_max samples are in ("not proven")."""

    collision: float | None = None
    cost: float | None = None
    block: int | None = None

    def __post_init__(self) -> None:
        if self.collision is None and self.cost is None:
            raise ValueError("--certify-until needs collision=P or cost=X (or both)")
        if self.collision is not None and not 0.0 < self.collision < 1.0:
            raise ValueError(f"--certify-until collision={self.collision}: a probability in (0, 1)")
        if self.cost is not None and not (math.isfinite(self.cost) and self.cost > 0.0):
            raise ValueError(f"--certify-until cost={self.cost}: a finite number > 0")
        if self.block is not None and not (isinstance(self.block, int) and self.block >= 2):
            raise ValueError(f"--certify-until block={self.block}: an integer >= 2")

    def to_dict(self) -> dict:
        return {"collision": self.collision, "cost": self.cost, "block": self.block}

    def block_size(self, K_max: int) -> int:
        """The samples of one look: block=, else K_max / 20 (at least 50), never above K_max."""
        return min(K_max, self.block or max(50, math.ceil(K_max / 20)))

    def proven(self, collision_bound: float, cost_bound: float) -> dict:
        out = {}
        if self.collision is not None:
            out["collision"] = bool(collision_bound <= self.collision)
        if self.cost is not None:
            out["cost"] = bool(cost_bound <= self.cost)
        return out


def parse_until(text: str | None) -> Until | None:
    """"collision=0.05", "collision=0.05,cost=4.5", "cost=3,block=500" -> Until; None for None or ""."""
    if text is None or not text.strip():
        return None
    values: dict = {}
    for part in text.split(","):
        name, eq, value = part.partition("=")
        name = name.strip()
        if not eq or name not in ("collision", "cost", "block"):
            raise ValueError(f"--certify-until {text!r}: {part!r} is not collision=P, cost=X or block=B")
        if name in values:
            raise ValueError(f"--certify-until: {name} given twice")
        try:
            values[name] = int(value) if name == "block" else float(value)
        except ValueError:
            raise ValueError(f"--certify-until: {name} = {value!r} is not a number") from None
    return Until(**values)


class Targets(list):
    """[Target] with the sequential rule (until: None for a fixed K) they are certified under."""

    def __init__(self, items=(), until: Until | None = None):
        super().__init__(Target(*t) for t in items)
        self.until = until


def job_of(plan: SamplingPlan | FixedGains) -> str:
    return "certify/gains" if isinstance(plan, FixedGains) else "certify/policy"


def first_iteration(final_iteration: int) -> int:
    return final_iteration + FIRST_OFFSET


def iteration_of(final_iteration: int, target_index: int) -> int:
    """The first run's certification of target t (its block t): batch i + 2 + t, as ever."""
    return first_iteration(final_iteration) + target_index


def parse_gains(text: str | None, gain_names: list[str], mu) -> np.ndarray:
    """--gains: "mean" (or None) for the policy's mean, or "k1=0.7,k2=0.8,..." naming every gain once."""
    if text is None or text.strip() == "mean":
        return np.asarray(mu, dtype=np.float64)
    values: dict[str, float] = {}
    for part in text.split(","):
        name, eq, value = part.partition("=")
        name = name.strip()
        if not eq:
            raise GainsError(f"--gains {text!r}: {part!r} is not NAME=VALUE; use 'mean' or {','.join(f'{g}=...' for g in gain_names)}")
        if name not in gain_names:
            raise GainsError(f"--gains: unknown gain {name!r}; this task's gains are {gain_names}")
        if name in values:
            raise GainsError(f"--gains: gain {name!r} given twice")
        try:
            v = float(value)
        except ValueError:
            raise GainsError(f"--gains: gain {name!r} = {value!r} is not a number") from None
        if not math.isfinite(v):
            raise GainsError(f"--gains: gain {name!r} = {value!r} must be finite")
        values[name] = v
    missing = [g for g in gain_names if g not in values]
    if missing:
        raise GainsError(f"--gains: missing gain(s) {missing}; give every gain of {gain_names} (or 'mean')")
    return np.array([values[g] for g in gain_names])


def targets(final: dict, gains=None, until: Until | None = None) -> Targets:
    """The targets of a final policy record (final_policy.json): the policy and a fixed gain vector."""
    plan = SamplingPlan(np.asarray(final["mu"], float), np.asarray(final["factor"], float))
    return Targets([("policy", plan), ("controller", FixedGains(plan.mu if gains is None else np.asarray(gains, float)))], until)


def of_run(config, final: dict) -> list:
    """What `props-coord start` certifies: the final Gaussian policy, and its mean gains (the
    controller a robot runs), under --certify-until when set; none with certify_samples = 0."""
    if config.certify_samples == 0:
        return []
    until = getattr(config, "certify_until", None)  # RunConfig's --certify-until, where it has one
    return targets(final, gains=None, until=parse_until(until) if isinstance(until, str) else until)


# ---- the request, its blocks and its deltas ----------------------------------------------------------


def in_words(plan) -> str:
    """What a target's gains are, for a reader of the certificate alone."""
    if isinstance(plan, FixedGains):
        return "one fixed gain vector, `gains` (by name: gain_names), in every rollout"
    shape = ("F = diag(factor): factor is sigma, one per gain" if np.ndim(plan.factor) == 1 else
             "F = factor, lower triangular (n, n)")
    return (f"each rollout's gains drawn from the Gaussian N(mu, F F^T), {shape}"
            + ("; antithetic: samples 2k and 2k + 1 are mu + e_k and mu - e_k" if plan.antithetic else ""))


def what(plan) -> dict:
    """The gains certified, as a certificate names them."""
    if isinstance(plan, FixedGains):
        return {"gains": plan.mu.tolist()}
    return {"mu": plan.mu.tolist(), "factor": np.asarray(plan.factor).tolist(), "antithetic": bool(plan.antithetic)}


def plan_of(target: dict) -> SamplingPlan | FixedGains:
    """The inverse of what() on a certificate's target."""
    if "gains" in target:
        return FixedGains(np.asarray(target["gains"], float))
    return SamplingPlan(np.asarray(target["mu"], float), np.asarray(target["factor"], float), bool(target.get("antithetic", False)))


def blocks_per_target(K: int, until: Until | None) -> int:
    return 1 if until is None else math.ceil(K / until.block_size(K))


def request(tgts: Targets, K: int, audit_probability: float) -> dict:
    """What a certification is asked to do, all of it: its ledger fingerprint (the same request after a
    stop takes up its own reservation, and so draws the same samples)."""
    until = tgts.until
    return {"targets": [{"target": t.name, "job": job_of(t.plan), **what(t.plan)} for t in tgts], "K": int(K),
            "until": until.to_dict() if until else None, "block": until.block_size(K) if until else int(K),
            "cost_method": SEQUENTIAL_METHOD if until else DEFAULT_METHOD,
            "collision_method": SEQUENTIAL_METHOD if until else COLLISION_METHOD, "audit_probability": float(audit_probability)}


def shares(delta_claim: float, n_targets: int, audit_probability: float) -> dict:
    """delta_j split over one target's bounds: {target, cost, collision, lies}."""
    each = delta_claim / n_targets
    # p = 1: nothing escapes the audit; p = 0: no audit, and the claim trusts every worker (its text says so).
    lies = LIES_SHARE * each if 0.0 < audit_probability < 1.0 else 0.0
    return {"target": each, "cost": (each - lies) / 2.0, "collision": (each - lies) / 2.0, "lies": lies}


# ---- what a certificate is about ---------------------------------------------------------------------


def project_version() -> str | None:
    try:
        return metadata.version(PROJECT)
    except metadata.PackageNotFoundError:
        return None


def context_distribution(task) -> dict:
    """The distribution of a rollout's context in words and parameters. A task may say it itself
    (`context_distribution()` -> {"words", "parameters"}); otherwise the task's own description and
    its complete parameters, which determine the distribution its simulate draws from each seed."""
    own = getattr(task, "context_distribution", None)
    if callable(own):
        d = own()
        return {"words": str(d["words"]), "parameters": records._clean(d["parameters"]), "source": "the task"}
    doc = " ".join((type(task).__doc__ or "").split())
    words = (f"{task.name} (version {task.version}): {task.description or doc}. Each rollout's context (its start, "
             f"scene and noise) is what the task's simulate draws from the rollout's context seed, a 64-bit output of "
             f"the certification context stream; the task's parameters below fix that distribution completely.")
    return {"words": words, "parameters": records._clean(task.spec["params"]), "source": "the task's spec (the task "
            "declares no context_distribution of its own)"}


def describe(task, spec: dict, config, final_iteration: int) -> dict:
    """The self-description every certificate of a run carries (docs/protocol.md, "Certificate")."""
    gain_stream, context_stream = PURPOSES["certify"]
    return {
        "project": {"name": PROJECT, "version": project_version()},
        "task": spec,  # name, version, params and the distribution that provides it
        "task_description": task.description,
        "cost_definition": COST_DEFINITION,
        "b": float(task.cost_bound),
        "context_distribution": context_distribution(task),
        "seeds": {
            "root": int(config.seed), "purpose": "certify", "gain_stream": gain_stream, "context_stream": context_stream,
            "first_iteration": first_iteration(final_iteration),
            "rule": "sample j of block k: gains from standard_draws(root, first_iteration + k, j, purpose='certify'), "
                    "context seed context_seeds(root, first_iteration + k, j, 'certify') (props/sampling.py)",
            "training": {"purpose": "train", "streams": list(PURPOSES["train"]), "iterations": [0, final_iteration + 1],
                         "M": int(config.M)},
        },
        "delta": float(config.delta),
        "rule": ledger_mod.RULE,
        "methods": METHODS,
    }


# ---- one target's claim --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Samples:
    """One target's held-out samples in the order drawn (block by block): gains (K, n), seeds,
    costs, collided, iteration (the block's batch), index (within its block), recomputed (the
    coordinator simulated it again after a lie was found: a caught lie, or a caught worker's other
    samples), audited (its audit coin came up), all (K,).

    The claim depends on the audit only through the lies it caught: with none caught, the same
    samples give the same certificate whatever the coins (so a resumed or recomputed run certifies
    byte for byte as before); `audited` is kept beside the claim (certificates/NNNN.audit.npz)."""

    gains: np.ndarray
    seeds: np.ndarray
    costs: np.ndarray
    collided: np.ndarray
    iteration: np.ndarray
    index: np.ndarray
    recomputed: np.ndarray
    audited: np.ndarray

    FIELDS = ("gains", "seeds", "costs", "collided", "iteration", "index", "recomputed", "audited")
    STORED = FIELDS[:-1]  # the samples file (hashed into the certificate); audited goes to the audit file

    @property
    def K(self) -> int:
        return int(self.costs.shape[0])

    def arrays(self) -> dict:
        return {f: getattr(self, f) for f in self.STORED}

    @classmethod
    def concat(cls, parts: list["Samples"]) -> "Samples":
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls.FIELDS))


def bet_variances(run_dir: Path, b: float) -> dict:
    """The variances the bets are fixed with, before any certification sample: of the run's last
    training batch (final_batch.npz, written when the stopping rule fired), costs / b and collision
    flags (props.certificate.prior_variance); 1/4 each without it. {cost, collision, source, sha256}."""
    path = Path(run_dir) / ckpt.FINAL_BATCH
    if not path.is_file():
        return {"cost": 0.25, "collision": 0.25, "source": "none (1/4, the most a variance in [0, 1] can be)", "sha256": None}
    data = path.read_bytes()
    z = ckpt.read_npz(path, data)
    return {"cost": prior_variance(np.clip(z["costs"] / b, 0.0, 1.0)), "collision": prior_variance(z["collided"].astype(float)),
            "source": f"{ckpt.FINAL_BATCH}: the run's last training batch, fixed before any certification sample",
            "sha256": ckpt.sha256(data)}


def bounds(s: Samples, b: float, share: dict, audit_probability: float, detected: int,
           sequential: tuple[int, int] | None = None, variances: dict | None = None) -> dict:
    """Every bound of one target from its samples: the lies its audit may have missed
    (props.certificate.lies_upper on the lies its coins caught), then the cost and collision bounds
    that hold for the true costs whatever those lies were, on any sample the coordinator did not
    simulate again itself. sequential: (K_max, first look) for the anytime-valid bounds of
    props.confseq; None for the fixed-K ones. variances: {cost, collision} the bets are fixed with
    (bet_variances; default 1/4). verify.py recomputes each bound on its own, from the library."""
    lies = lies_upper(int(detected), audit_probability, share["lies"]) if share["lies"] > 0 else 0
    v = variances or {"cost": 0.25, "collision": 0.25}
    unverified = ~s.recomputed
    K, k = s.K, int(np.count_nonzero(s.collided))
    # The undetected lies that could hide collisions sit on samples reported collision-free.
    hidden = min(lies, int(np.count_nonzero(unverified & ~s.collided)))
    if sequential is None:
        cost = betting_upper(s.costs, b, share["cost"], unverified=unverified, lies=lies, variance=v["cost"])
        coll = collision_upper(k + hidden, K, share["collision"])
        methods = (DEFAULT_METHOD, COLLISION_METHOD)
    else:
        horizon, first = sequential
        cost = cost_cs_upper(s.costs, b, share["cost"], horizon, first, unverified=unverified, lies=lies, variance=v["cost"])
        coll = rate_cs_upper(s.collided, share["collision"], horizon, first, unverified=unverified, lies=lies,
                             variance=v["collision"])
        methods = (SEQUENTIAL_METHOD, SEQUENTIAL_METHOD)
    mean = min(b, float(s.costs.mean()))
    return {"K": K, "cost_mean": mean, "cost_bound": max(mean, cost), "cost_method": methods[0], "cost_vacuous": cost >= b,
            "collisions": k, "collision_rate": k / K, "collision_bound": max(k / K, coll), "collision_method": methods[1],
            "collision_vacuous": coll >= 1.0, "lies_bound": lies, "lies_hiding_collisions": hidden}


def claim(name: str, plan, s: Samples, b: float, share: dict, gain_names: list[str], audit_probability: float,
          detected: int, caught: list[str], until: Until | None = None, K_max: int | None = None,
          variances: dict | None = None) -> dict:
    """One target's claim from its held-out samples (text is set by save(), which knows the claim's number)."""
    seq = None if until is None else (int(K_max), until.block_size(int(K_max)))
    variances = variances or {"cost": 0.25, "collision": 0.25, "source": "none (1/4)", "sha256": None}
    bnd = bounds(s, b, share, audit_probability, detected, seq, variances)
    its = [int(i) for i in dict.fromkeys(s.iteration.tolist())]
    body = {"target": name, "job": job_of(plan), "iteration": its[0], "gain_names": list(gain_names), **what(plan),
            "certified": in_words(plan),
            "blocks": [{"iteration": it, "K": int(np.count_nonzero(s.iteration == it))} for it in its],
            "b": float(b), "delta": share["target"], "deltas": {k: v for k, v in share.items() if k != "target"},
            **{k: v for k, v in bnd.items() if k not in ("lies_bound", "lies_hiding_collisions")},
            "bets": {"variance_cost": float(variances["cost"]), "variance_collision": float(variances["collision"]),
                     "source": variances["source"], "sha256": variances["sha256"]},
            "audit": {"method": "an independent coin per sample, drawn from the OS's entropy once the block is in; "
                                "audited samples are re-simulated and corrected, a liar's other samples recomputed "
                                "(which samples were audited: the audit file beside the certificate)",
                      "probability": float(audit_probability), "detected": int(detected),
                      "recomputed": int(np.count_nonzero(s.recomputed)), "caught": sorted(caught),
                      "lies_bound": bnd["lies_bound"], "lies_method": LIES_METHOD,
                      "lies_hiding_collisions": bnd["lies_hiding_collisions"]}}
    if until is not None:
        body["sequential"] = {"until": until.to_dict(), "K_max": int(K_max), "block": until.block_size(int(K_max)),
                              "proven": until.proven(bnd["collision_bound"], bnd["cost_bound"]), "stopped_at": s.K}
    body["_samples"] = s
    return body


# ---- the words -----------------------------------------------------------------------------------------------


def _level(p: float) -> str:
    return f"{100.0 * p:.4g}%"


def text(target: dict, number: int) -> str:
    """One target of claim j as a person reads it, e.g. "claim 1, held-out, 3000 rollouts: the
    controller with gains (0.71, 0.8, 6.9, 8) collides in <= 7.9% of random contexts and its
    expected cost is <= 3.1 (see the joint level of claim 1)"."""
    from .display import bound_claim

    whom = (f"the controller with gains ({', '.join(f'{g:.3g}' for g in target['gains'])})" if "gains" in target
            else "the final policy (gains drawn from it)")
    coll = target["collision_bound"]
    coll_text = (f"collides in <= {100 * coll:.3g}% of random contexts" if not target["collision_vacuous"]
                 else "has a vacuous collision bound (>= 100%)")
    seq = target.get("sequential")
    tail = ""
    if seq is not None:
        asked = ", ".join(f"{k} <= {v:g}" for k, v in seq["until"].items() if k in ("collision", "cost") and v is not None)
        tail = (f"; {asked}: proven" if all(seq["proven"].values()) else
                f"; {asked}: not proven in {seq['K_max']} rollouts ({', '.join(k for k, v in seq['proven'].items() if not v)})")
    if target.get("audit", {}).get("probability", 1.0) <= 0.0:
        tail += "; no sample was audited: this holds only if every worker reported its rollouts truly"
    cost = bound_claim(target["cost_bound"], target["b"])
    cost_text = f"its expected cost is {cost}" if cost.startswith("<=") else f"its cost bound is {cost}"
    return f"claim {number}, held-out, {target['K']} rollouts: {whom} {coll_text} and {cost_text}{tail}"


def joint_text(number: int, names: list[str], delta_claim: float, so_far: float, numbers: list[int], budget: float) -> str:
    """The level of claim j and of everything claimed so far: what the CLI prints with the claims."""
    what_ = " and ".join(names)
    earlier = (f"claims {', '.join(map(str, numbers))} of this run hold jointly with probability >= {_level(so_far)}"
               if len(numbers) > 1 else f"it is this run's only claim so far")
    return (f"claim {number}: the {what_} certificate{'s' if len(names) > 1 else ''} hold{'' if len(names) > 1 else 's'} "
            f"jointly with probability >= {_level(1 - delta_claim)} (delta_{number} = {delta_claim:.4g} of the run's "
            f"budget {budget:g}, {ledger_mod.RULE}); {earlier}; every claim ever made for this run holds jointly with "
            f"probability >= {_level(1 - budget)}")


# ---- the files ---------------------------------------------------------------------------------------------


def _run_bytes(run: str) -> np.ndarray:
    return np.frombuffer(run.encode(), dtype=np.uint8).copy()


def samples_arrays(run: str, number: int, claims: list[dict]) -> dict:
    """The samples file: <target>_<field> (Samples.FIELDS) per target, and <target>_run (the run id
    as UTF-8 bytes) and <target>_claim (its number), so a file from another run or claim is refused
    by what it says (every array is a target's: readers split names at the last underscore)."""
    arrays = {f"{c['target']}_{k}": v for c in claims for k, v in c["_samples"].arrays().items()}
    for c in claims:
        arrays[f"{c['target']}_run"] = _run_bytes(run)
        arrays[f"{c['target']}_claim"] = np.array([number], dtype=np.int64)
    return arrays


def save(run_dir: Path, run: str, final_iteration: int, entry: ledger_mod.Entry, header: dict, claims: list[dict],
         key=ledger_mod.RUN_KEY) -> dict:
    """Claim `entry.number` made: certificates/NNNN.npz (its samples), certificates/NNNN.json (the
    certificate, schema records.CERTIFICATE: props.certificate/2), the ledger's entry claimed, certificates/latest.json,
    and copies of the latest as certificate.json and certificate_batch.npz. Returns the record as
    published. Nothing of an earlier claim is touched. key: the state key that signs the ledger
    (ledger.key_of)."""
    run_dir = Path(run_dir)
    number = entry.number
    data = ckpt.npz_bytes(samples_arrays(run, number, claims))
    npz_name, json_name = ledger_mod.file_of(number, "npz"), ledger_mod.file_of(number, "json")
    audit_name = ledger_mod.file_of(number, "audit.npz")
    with ckpt.writing(run_dir, run_dir / npz_name):
        ckpt.atomic_write(run_dir / npz_name, data)
    ckpt.save_arrays(run_dir / audit_name, **{f"{c['target']}_audited": c["_samples"].audited for c in claims})
    digest = ckpt.sha256(data)
    before = ledger_mod.read(run_dir, key=key)
    numbers = sorted({e.number for e in before.claimed} | {number})
    so_far = 1.0 - ledger_mod.spent(numbers, before.delta)
    targets_out = []
    for c in claims:
        t = {k: v for k, v in c.items() if not k.startswith("_")}
        t["text"] = text(t, number)
        targets_out.append(t)
    body = {**header, "claim": number, "delta_claim": entry.delta, "held_out": True,
            "joint": joint_text(number, [t["target"] for t in targets_out], entry.delta, so_far, numbers, before.delta),
            "ledger": {"file": ledger_mod.LEDGER, "claims_so_far": numbers, "joint_level_so_far": so_far,
                       "blocks": [before.iteration(b) for b in entry_blocks(claims, before)]},
            "batch_iteration": targets_out[0]["iteration"] if targets_out else None,
            "samples": {"file": npz_name, "sha256": digest, "format": "npz of plain arrays: <target>_{" +
                        ",".join(Samples.STORED) + ",run (UTF-8 bytes),claim}", "audit_file": audit_name},
            "targets": targets_out}
    raw = records.encode_record(records.CERTIFICATE, run, final_iteration, body)
    record = records.decode_record(raw, records.CERTIFICATE)
    ckpt.write_json(run_dir / json_name, record)
    file_digest = ckpt.sha256((run_dir / json_name).read_bytes())
    used = entry_blocks(claims, before)
    ledger_mod.commit(run_dir, number, used, json_name, file_digest,
                      "; ".join(f"{t['target']}: K={t['K']}" for t in targets_out), key=key)
    ckpt.write_json(run_dir / ledger_mod.LATEST, {"claim": number, "file": json_name, "sha256": file_digest,
                                                  "samples": npz_name})
    # For readers of one file (the dashboard, export, evaluate): the latest claim, copied.
    with ckpt.writing(run_dir, run_dir / CERTIFICATE_BATCH):
        ckpt.atomic_write(run_dir / CERTIFICATE_BATCH, data)
    ckpt.write_json(run_dir / CERTIFICATE, record)
    return record


def made(run_dir: Path, entry: ledger_mod.Entry) -> dict:
    """The certificate of a claim already made (its file, checked against the ledger's hash), as it was
    written: a claim made under an older schema is returned as it is, never rewritten (its hash is in
    the ledger), and `props-coord verify` says what to do with it (docs/run-directory.md)."""
    path = Path(run_dir) / entry.file
    data = path.read_bytes()
    if ckpt.sha256(data) != entry.sha256:
        raise ledger_mod.LedgerError(path, f"is not the file the ledger recorded for claim {entry.number} (SHA-256 differs)")
    record = json.loads(data)
    if not str(record.get("schema", "")).startswith(SCHEMA_FAMILY):
        raise ledger_mod.LedgerError(path, f"is not a certificate (schema {record.get('schema')!r})")
    return record


def entry_blocks(claims: list[dict], ledger: ledger_mod.Ledger) -> list[int]:
    """The block numbers the claims' samples were drawn from."""
    return sorted({int(it) - ledger.first_iteration for c in claims for it in np.unique(c["_samples"].iteration)})


def latest(run_dir: Path) -> Path | None:
    """The file of the run's latest claim (certificates/latest.json names it), else certificate.json
    of a run certified before the ledger, else None."""
    run_dir = Path(run_dir)
    pointer = run_dir / ledger_mod.LATEST
    if pointer.is_file():
        return run_dir / ckpt.read_json(pointer)["file"]
    return run_dir / CERTIFICATE if (run_dir / CERTIFICATE).is_file() else None
