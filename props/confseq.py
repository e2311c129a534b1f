"""Anytime-valid upper confidence sequences by betting (Waudby-Smith & Ramdas 2024): bounds on a mean
in [0, b] that hold at every sample size at once, so a certification may look after every block of
samples and stop as soon as its target is proven, at no cost in validity.

    cs_upper(x, delta, horizon, first)      the upper end U_t at t = len(x) of a (1 - delta)
                                            confidence sequence for E[x], x in [0, 1]
    cost_cs_upper(costs, b, delta, ...)     the same for costs in [0, b]
    rate_cs_upper(collided, delta, ...)     the same for P(collision) from 0/1 flags

P(exists t: E[x] > U_t) <= delta. The capital is a mixture, with equal weights, of G one-sided
capitals of props.certificate's form, K_t^g(m) = prod_{i<=t} (1 + lambda_i^g(m) (m - x_i)),
lambda_i^g(m) = min(lambda_i^g, c / (1 - m)), each with the predictable plug-in bet tuned to one
design size n_g, lambda_t^g = sqrt(2 log(G/delta) / (n_g sigma2_{t-1})) (sigma2: Waudby-Smith &
Ramdas's regularised running variance), over the designs n_g = horizon, horizon/2, horizon/4, ...
down to first/2 (fixed before any sample: they depend on the schedule, never on the data). A mixture
of test martingales is one, so at the true mean the mixed capital ever reaches 1/delta with
probability <= delta (Ville), and U_t = inf{m >= mean_t : max_{s<=t} K_s(m) >= 1/delta} is above the
mean at every t at once; the running maximum is the running intersection, so U_t never rises.
Why a mixture over designs rather than their t log(1 + t) bet: it proves a collision target in about
a third of the rollouts at the sizes a certification meets (docs/algorithms.md, "Sequential
certification"), for log(G) nats, about 2, over a bet tuned to the stopping time in hindsight.

The lie-robust form (verified, unverified, lies) is props.certificate.betting_upper's: bets from the
verified samples only, and each capital lowered by what `lies` changes among the unverified samples
could take from it.
"""
from __future__ import annotations

import math

import numpy as np

from .certificate import (BET_TRUNCATION, _candidates, _check_b, _check_costs, _check_delta, _check_lies, _check_variance,
                          _invert, _running_estimates)


def designs(horizon: int, first: int) -> np.ndarray:
    """n_g = horizon / 2^g for g = 0, 1, ... while n_g >= first / 2: the sizes the bets are tuned to."""
    if not (isinstance(horizon, (int, np.integer)) and isinstance(first, (int, np.integer)) and 1 <= first <= horizon):
        raise ValueError(f"need integers 1 <= first <= horizon, got first = {first!r}, horizon = {horizon!r}")
    out = [float(horizon)]
    while out[-1] / 2.0 >= first / 2.0 and len(out) < 40:
        out.append(out[-1] / 2.0)
    return np.array(out)


def _mixed_log_wealth(m: float, x: np.ndarray, lams: np.ndarray, c: float, cand, lies: int) -> float:
    """max_t log of the mixed capital (1/G) sum_g K_t^g(m), each K^g lowered by what `lies` changes
    among the positions `cand` could take from it (props.certificate._log_wealth)."""
    lam_m = lams if m >= 1.0 else np.minimum(lams, c / (1.0 - m))
    f = np.log1p(lam_m * (m - x))  # (G, t)
    log_k = np.cumsum(f, axis=1)
    if lies > 0 and cand is not None and cand.size:
        drop = f[:, cand] - np.log1p(lam_m[:, cand] * (m - 1.0))
        k = min(int(lies), cand.size)
        log_k = log_k - np.partition(drop, cand.size - k, axis=1)[:, cand.size - k:].sum(axis=1)[:, None]
    mixed = np.logaddexp.reduce(log_k, axis=0) - math.log(lams.shape[0])
    return max(0.0, float(mixed.max()))


def cs_upper(x, delta: float, horizon: int, first: int, *, verified=None, unverified=None, lies: int = 0,
             c: float = BET_TRUNCATION, variance: float | None = None) -> float:
    """U_t at t = len(x) of the (1 - delta) upper confidence sequence for E[x], x: (t,) in [0, 1] in
    the order drawn, with bets tuned to the schedule (horizon: the most samples it may take; first:
    its first look). variance: each design's bet fixed before any sample from this variance of x
    (props.certificate.betting_upper), instead of the running estimate. 1 means vacuous."""
    delta = _check_delta(delta)
    lies = _check_lies(lies)
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1 or not np.all(np.isfinite(x)) or np.any((x < 0) | (x > 1)):
        raise ValueError(f"x must be a finite (t,) array in [0, 1], got shape {x.shape}")
    n = x.shape[0]
    if n == 0:
        return 1.0
    if verified is not None and np.asarray(verified).shape != (n,):
        raise ValueError(f"verified must have shape ({n},), got {np.asarray(verified).shape}")
    sizes = designs(horizon, first)
    sigma2 = (_running_estimates(x, verified) if variance is None
              else np.full(n, _check_variance(variance)))
    lams = np.sqrt(2.0 * math.log(sizes.size / delta) / (sizes[:, None] * sigma2[None, :]))
    cand = _candidates(n, lies, unverified)
    target = math.log(1.0 / delta)
    f = lambda m: _mixed_log_wealth(m, x, lams, c, cand, lies) - target  # noqa: E731
    lo = min(1.0, float(x.mean()))
    hi = lo + math.sqrt((target + math.log(sizes.size)) / (2.0 * n)) + lies / n
    return max(float(x.mean()), _invert(f, lo, hi))


def cost_cs_upper(costs, b: float, delta: float, horizon: int, first: int, **kw) -> float:
    """cs_upper on costs / b, in cost units: at most b (b is vacuous)."""
    b = _check_b(b)
    x = _check_costs(costs, b)
    u = cs_upper(x / b, delta, horizon, first, **kw)
    return b if u >= 1.0 else min(b, max(float(x.mean()), b * u))


def rate_cs_upper(collided, delta: float, horizon: int, first: int, **kw) -> float:
    """cs_upper on 0/1 collision flags: an anytime-valid upper bound on P(collision)."""
    hit = np.asarray(collided)
    if hit.dtype != np.bool_ and not (np.issubdtype(hit.dtype, np.integer) and np.all((hit == 0) | (hit == 1))):
        raise ValueError(f"collided must be bool (or 0/1), got dtype {hit.dtype}")
    return min(1.0, cs_upper(hit.astype(np.float64), delta, horizon, first, **kw))
