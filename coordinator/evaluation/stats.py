"""Statistics for the paper's tables, from the saved per-sample test costs and the training progress.

Pure functions of arrays (scipy only), so a test can recompute every number independently.

- Table I (`cost_differences`): matched pairs on common random numbers. Every trained policy of
  trial t ran on the same K test contexts with the same normal draws, so d_tk = J_ref,tk - J_B,tk
  pairs sample k of trial t of the reference (PROPS) with the same sample of baseline B. Two tests:
    pooled:  the paper's: a paired t-test over all T*K pairs (scipy.stats.ttest_rel), its 95% CI of
             the mean difference (.confidence_interval()). It treats the T trained policies as fixed.
    trials:  the T per-trial mean differences as T independent replicates (ttest_rel on the per-trial
             means): the test that also counts the variability of training over seeds.
  p-values of each family (one per baseline) are Holm-adjusted (`holm`); CIs are the plain 95%
  intervals, as in the paper.
- Table II (`collision_table`): the collision probability of each algorithm's final policies. The
  T x K test flags are not T K independent trials: every policy of a task meets the same K test
  contexts (common random numbers), so a context that is hard for one is hard for all, and the T
  policies are themselves draws of the algorithm's training. The pooled rate's interval is therefore
  two-way cluster-robust (`two_way_ci`: Cameron, Gelbach & Miller 2011, clusters = policies and
  contexts, a t quantile with T - 1 degrees of freedom), for the algorithm's expected collision
  probability over training seeds and contexts (`ci_two_way`); the Clopper-Pearson interval of the
  pooled flags, which assumes independence and is too narrow (car CMA-ES: above the truth in 10 of
  10 trials), stays `ci` (alias `ci_iid`) for the readers written before. Per trial, each policy's own Clopper-Pearson interval is valid: its K contexts
  are i.i.d. given the policy. McNemar's exact test of the reference against each algorithm on the
  paired collision flags (a binomial test on the discordant pairs).
- `bound_exceedance`: how often the bound PROPS predicted for nu_{i+1} (progress record i+1's
  `predicted_bound`) was exceeded by the empirical mean cost of the fresh batch drawn from nu_{i+1}
  (record i+1's `cost.mean`): the paper's measure of the certificate (never in 100 car iterations,
  once in 100 quadrotor iterations).
"""
from __future__ import annotations

import math

import numpy as np
from scipy import stats


def holm(pvalues) -> np.ndarray:
    """Holm's step-down adjusted p-values (Holm 1979), in the input order.

    With p_(1) <= ... <= p_(m) sorted, adjusted p_(i) = max_{j <= i} min(1, (m - j + 1) p_(j)).
    Rejecting every hypothesis whose adjusted p is <= alpha controls the family-wise error rate at
    alpha under any dependence. NaN p-values (a degenerate test) stay NaN and do not count in m.
    """
    p = np.asarray(pvalues, dtype=np.float64).reshape(-1)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(~np.isnan(p))
    m = ok.size
    running = 0.0
    for rank, i in enumerate(ok[np.argsort(p[ok], kind="stable")]):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out


def _float(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def paired_difference(a, b, confidence: float = 0.95) -> dict:
    """Paired t-test of mean(a - b): {n, mean, std, ci: [lo, hi], t, p} (None where undefined)."""
    a, b = np.asarray(a, dtype=np.float64).reshape(-1), np.asarray(b, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"paired_difference: a {a.shape} and b {b.shape} must pair up")
    d = a - b
    out = {"n": int(d.size), "mean": _float(d.mean()), "std": _float(d.std(ddof=1)) if d.size > 1 else None}
    if d.size < 2 or not np.any(d != d[0]):
        # A zero-variance difference has no t-test (scipy returns NaN): say so instead of a number.
        return {**out, "ci": [out["mean"], out["mean"]] if d.size else [None, None], "t": None, "p": None}
    res = stats.ttest_rel(a, b)
    ci = res.confidence_interval(confidence)
    return {**out, "ci": [_float(ci.low), _float(ci.high)], "t": _float(res.statistic), "p": _float(res.pvalue)}


def cost_differences(costs: dict[str, np.ndarray], reference: str = "props", confidence: float = 0.95) -> list[dict]:
    """Table I: one row per other algorithm of `costs` ({name: (T, K) test costs}), reference minus it."""
    if reference not in costs:
        raise ValueError(f"cost_differences: no reference algorithm {reference!r} among {sorted(costs)}")
    ref = np.asarray(costs[reference], dtype=np.float64)
    rows = []
    for name, c in costs.items():
        if name == reference:
            continue
        c = np.asarray(c, dtype=np.float64)
        if c.shape != ref.shape:
            raise ValueError(f"cost_differences: {name} costs {c.shape} do not pair with {reference} {ref.shape}")
        rows.append({
            "algorithm": name,
            "pooled": paired_difference(ref, c, confidence),
            "trials": paired_difference(ref.mean(axis=1), c.mean(axis=1), confidence),
            "per_trial": [paired_difference(ref[t], c[t], confidence) for t in range(ref.shape[0])],
        })
    for family in ("pooled", "trials"):
        adjusted = holm([np.nan if r[family]["p"] is None else r[family]["p"] for r in rows])
        for r, p in zip(rows, adjusted):
            r[family]["p_holm"] = _float(p)
    return rows


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    ci = stats.binomtest(int(k), int(n)).proportion_ci(confidence_level=confidence, method="exact")
    return float(ci.low), float(ci.high)


def mcnemar_exact(a, b) -> dict:
    """McNemar's exact test on paired booleans: {a_only, b_only, p} (p = 1 with no discordant pair)."""
    a, b = np.asarray(a, dtype=bool).reshape(-1), np.asarray(b, dtype=bool).reshape(-1)
    a_only, b_only = int(np.sum(a & ~b)), int(np.sum(~a & b))
    p = 1.0 if a_only + b_only == 0 else float(stats.binomtest(a_only, a_only + b_only, 0.5).pvalue)
    return {"a_only": a_only, "b_only": b_only, "p": p}


TWO_WAY = "two-way cluster-robust (policies x shared test contexts), t with T - 1 degrees of freedom"


def two_way_ci(x, confidence: float = 0.95) -> dict:
    """The mean of x: (T, K) (T policies, each on the same K contexts) with a two-way cluster-robust
    interval: {mean, se, df, ci, v_policies, v_contexts}.

    With e = x - mean and N = T K, V = c_T sum_t (sum_k e_tk)^2 / N^2 + c_K sum_k (sum_t e_tk)^2 / N^2
    - c_N sum_tk e_tk^2 / N^2 (Cameron, Gelbach & Miller 2011, eq. 2.11 for a mean; c_G = G / (G - 1)),
    or the sum of the first two if that is not positive; the interval is mean +- t_{1-a/2, min(T,K)-1}
    sqrt(V), clipped to [0, 1]. The first term is the spread of the policies (training seeds, and
    their own contexts' noise), the second what the shared contexts add to every policy at once. With
    T = 10 clusters it is an approximation (tests/test_stats_shared_contexts.py measures its coverage);
    when every flag is equal (V = 0) it is each policy's one observation, Clopper-Pearson on T."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or min(x.shape) < 2:
        raise ValueError(f"two_way_ci needs (T, K) with T, K >= 2, got {x.shape}")
    T, K = x.shape
    N = T * K
    mean = float(x.mean())
    e = x - mean
    v_t = T / (T - 1) * float((e.sum(axis=1) ** 2).sum()) / N**2
    v_k = K / (K - 1) * float((e.sum(axis=0) ** 2).sum()) / N**2
    v_n = N / (N - 1) * float((e**2).sum()) / N**2
    v = v_t + v_k - v_n
    if v <= 0:
        v = v_t + v_k
    df = min(T, K) - 1
    if v <= 0:
        lo, hi = clopper_pearson(int(round(mean * T)), T, confidence)
        return {"mean": mean, "se": 0.0, "df": df, "ci": [lo, hi], "v_policies": v_t, "v_contexts": v_k}
    half = float(stats.t.ppf(0.5 + confidence / 2, df)) * math.sqrt(v)
    return {"mean": mean, "se": math.sqrt(v), "df": df, "ci": [max(0.0, mean - half), min(1.0, mean + half)],
            "v_policies": v_t, "v_contexts": v_k}


def collision_table(collided: dict[str, np.ndarray], reference: str = "props", confidence: float = 0.95) -> list[dict]:
    """Table II: one row per algorithm of `collided` ({name: (T, K) bool}): rate, ci_two_way (the
    interval to report: two-way cluster-robust, `ci_two_way_method`), ci and its alias ci_iid (the
    pooled Clopper-Pearson interval, which assumes independent flags: too narrow), per_trial (each
    policy's own Clopper-Pearson interval), mcnemar_vs_reference."""
    rows = []
    for name, c in collided.items():
        c = np.asarray(c, dtype=bool)
        k, n = int(c.sum()), int(c.size)
        per_trial = []
        for t in range(c.shape[0]):
            kt, nt = int(c[t].sum()), int(c[t].size)
            per_trial.append({"k": kt, "n": nt, "rate": kt / nt, "ci": list(clopper_pearson(kt, nt, confidence))})
        two = two_way_ci(c, confidence) if min(c.shape) >= 2 else None
        pooled = list(clopper_pearson(k, n, confidence))
        row = {"algorithm": name, "k": k, "n": n, "rate": k / n, "ci": pooled, "ci_iid": pooled,
               "ci_two_way": two["ci"] if two else pooled, "ci_two_way_method": TWO_WAY if two else "clopper-pearson (one policy)",
               "per_trial": per_trial}
        if reference in collided and name != reference:
            row["mcnemar_vs_reference"] = mcnemar_exact(collided[reference], c)
        rows.append(row)
    if any("mcnemar_vs_reference" in r for r in rows):
        ps = [r["mcnemar_vs_reference"]["p"] if "mcnemar_vs_reference" in r else np.nan for r in rows]
        for r, p in zip(rows, holm(ps)):
            if "mcnemar_vs_reference" in r:
                r["mcnemar_vs_reference"]["p_holm"] = _float(p)
    return rows


def bound_exceedance(runs: list[list[dict]]) -> dict:
    """Over training runs (each its list of progress records): records with a predicted bound, and
    those whose batch's empirical mean cost exceeded it. {checked, exceeded, rate, per_run: [...],
    where: [(run index, iteration, predicted, cost)]}."""
    per_run, where = [], []
    for r, records in enumerate(runs):
        checked = exceeded = 0
        for rec in records:
            predicted = rec.get("predicted_bound")
            if predicted is None:
                continue
            checked += 1
            if rec["cost"]["mean"] > predicted:
                exceeded += 1
                where.append((r, int(rec["iteration"]), float(predicted), float(rec["cost"]["mean"])))
        per_run.append({"checked": checked, "exceeded": exceeded})
    checked = sum(p["checked"] for p in per_run)
    exceeded = sum(p["exceeded"] for p in per_run)
    return {"checked": checked, "exceeded": exceeded, "rate": exceeded / checked if checked else None, "per_run": per_run, "where": where}


def series(records: list[dict], iterations: int, get) -> np.ndarray:
    """(iterations,) values per iteration; NaN where undefined (null) or not reached."""
    out = np.full(iterations, np.nan)
    for rec in records:
        i = int(rec["iteration"])
        if 0 <= i < iterations:
            v = get(rec)
            out[i] = np.nan if v is None else float(v)
    return out


CONVERGENCE = {
    "cost": lambda r: r["cost"]["mean"],
    "collision_rate": lambda r: r["collision_rate"],
    "bound_cost": lambda r: r["bound"]["cost"],
    "bound_collision": lambda r: r["bound"]["collision"],
    "predicted_bound": lambda r: r.get("predicted_bound"),
}


def convergence(runs: list[list[dict]], iterations: int) -> dict[str, np.ndarray]:
    """{quantity: (T, iterations)} over an algorithm's T training runs (NaN: undefined)."""
    return {name: np.stack([series(records, iterations, get) for records in runs]) for name, get in CONVERGENCE.items()}
