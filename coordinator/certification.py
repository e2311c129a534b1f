"""Held-out certification: what is certified, on which samples, and the certificate that is kept.

The paper's bound (eq. 5 on the replay window that chose the policy) steers the search; its 1 - delta
does not hold for a policy chosen on that same data. A certificate does: its K samples are drawn
after the policy (or gain vector) was fixed, from the "certify" seed streams that no training batch
uses (props.sampling.PURPOSES), so they are i.i.d. draws of the fixed target's cost, and a bound for
bounded i.i.d. samples holds by construction (props.certificate; docs/algorithms.md says which).

Two targets, each its own claim, cost and collision claimed jointly at delta/2 each:
  policy      the final Gaussian policy: gains drawn from it, one random context each;
  controller  one gain vector (by default the policy's mean): the controller a robot runs.
Target t of a run that stopped at iteration i is batch i + 2 + t: after the look-ahead batch i + 1
the run may have published and abandoned, so no worker can mistake one for the other.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from props.certificate import certify_held_out
from props.sampling import FixedGains, SamplingPlan, context_seeds
from protocol import records

from . import checkpoint as ckpt

CERTIFICATE = "certificate.json"
CERTIFICATE_BATCH = "certificate_batch.npz"
TARGETS = ("policy", "controller")
FIRST_OFFSET = 2  # target t of a run stopped at iteration i is batch i + FIRST_OFFSET + t


class GainsError(ValueError):
    """A --gains value that names no gain vector of the task; the message names the gain."""


def iteration_of(final_iteration: int, target_index: int) -> int:
    return final_iteration + FIRST_OFFSET + target_index


def job_of(plan: SamplingPlan | FixedGains) -> str:
    return "certify/gains" if isinstance(plan, FixedGains) else "certify/policy"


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


def targets(final: dict, gains=None) -> list[tuple[str, SamplingPlan | FixedGains]]:
    """[(name, plan)] of a final policy record (final_policy.json): the policy and a fixed gain vector."""
    plan = SamplingPlan(np.asarray(final["mu"], float), np.asarray(final["factor"], float))
    return [("policy", plan), ("controller", FixedGains(plan.mu if gains is None else np.asarray(gains, float)))]


def claim(name: str, plan, it: int, seed: int, xi: np.ndarray, costs: np.ndarray, collided: np.ndarray, b: float,
          delta: float, gain_names: list[str]) -> dict:
    """One target's certificate from its K held-out samples (xi: (K, n), costs: (K,), collided: (K,))."""
    cert = certify_held_out(costs, collided, b, delta, joint=True).to_dict()
    body = {"target": name, "job": job_of(plan), "iteration": it, "gain_names": gain_names,
            **{k: v for k, v in cert.items() if k not in ("schema", "text")}}
    if isinstance(plan, FixedGains):
        body["gains"] = plan.mu.tolist()
    else:
        body["mu"], body["factor"] = plan.mu.tolist(), plan.factor.tolist()
    body["text"] = text(body)
    K = body["K"]
    body["_arrays"] = {"gains": xi, "seeds": context_seeds(seed, it, np.arange(K), "certify"), "costs": costs, "collided": collided}
    return body


def save(run_dir: Path, run: str, claims: list[dict], delta: float) -> dict:
    """certificate.json (schema props.certificate/1) and certificate_batch.npz (<target>_gains, _seeds,
    _costs, _collided) in the run directory; returns the record as published."""
    arrays = {f"{c['target']}_{key}": value for c in claims for key, value in c["_arrays"].items()}
    body = {"delta": delta, "joint": "cost and collision bounds of a target hold jointly w.p. >= 1 - delta (delta/2 each)",
            "held_out": True, "targets": [{k: v for k, v in c.items() if k != "_arrays"} for c in claims]}
    raw = records.encode_record(records.CERTIFICATE, run, claims[0]["iteration"] if claims else 0, body)
    ckpt.save_arrays(Path(run_dir) / CERTIFICATE_BATCH, **arrays)
    record = records.decode_record(raw, records.CERTIFICATE)
    ckpt.write_json(Path(run_dir) / CERTIFICATE, record)  # a full disk: CheckpointWriteError, as for the run's files
    return record


def text(target: dict) -> str:
    """One claim as a person reads it, e.g. "held-out, 3000 rollouts: with probability >= 95% the
    controller with gains (0.71, 0.80, 6.9, 8.0) collides in <= 7.9% of random contexts and its
    expected cost is <= 3.1"."""
    from .display import bound_text

    what = (f"the controller with gains ({', '.join(f'{g:.3g}' for g in target['gains'])})" if target["target"] == "controller"
            else "the final policy (gains drawn from it)")
    coll = target["collision_bound"]
    coll_text = f"collides in <= {100 * coll:.3g}% of random contexts" if not target["collision_vacuous"] else "has a vacuous collision bound (>= 100%)"
    return (f"held-out, {target['K']} rollouts: with probability >= {1 - target['delta']:.0%} {what} {coll_text} "
            f"and its expected cost is <= {bound_text(target['cost_bound'], target['b'])}")
