"""Table II's interval (coordinator/evaluation/stats.py): every policy of a task meets the same test
contexts, and the policies are draws of their algorithm's training, so the pooled flags are not
independent. With known truth (a collision with probability sigmoid(a_t + b_k): a_t the policy's
log-odds, drawn per training seed, b_k the context's difficulty, shared by every policy), over 1000
evaluations per scenario: the two-way cluster-robust interval covers the algorithm's expected
collision probability in about 95% of them (an approximation with 10 policies: at least 90% in every
scenario measured), where the pooled Clopper-Pearson interval covers it in 18-73% (the power check)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, stats

from coordinator.evaluation.stats import TWO_WAY, clopper_pearson, collision_table, two_way_ci

T, K, REPS = 10, 1000, 1000


def truth(mu: float, s: float) -> float:
    """E[sigmoid(Z)], Z ~ N(mu, s^2): a_t + b_k's law."""
    return integrate.quad(lambda z: stats.norm.pdf(z) / (1.0 + math.exp(-(mu + s * z))), -12, 12, epsabs=1e-12)[0]


def test_the_two_way_variance_is_cameron_gelbach_miller_written_out():
    rng = np.random.default_rng(1)
    x = (rng.random((4, 7)) < 0.3).astype(float)
    m, N = x.mean(), x.size
    e = x - m
    vt = sum(e[t].sum() ** 2 for t in range(4)) / N**2 * 4 / 3
    vk = sum(e[:, k].sum() ** 2 for k in range(7)) / N**2 * 7 / 6
    vn = (e**2).sum() / N**2 * N / (N - 1)
    got = two_way_ci(x)
    assert got["se"] == pytest.approx(math.sqrt(vt + vk - vn if vt + vk - vn > 0 else vt + vk))
    half = stats.t.ppf(0.975, 3) * got["se"]
    assert got["ci"] == pytest.approx([max(0, m - half), min(1, m + half)])
    # Constant flags: one observation per policy.
    assert two_way_ci(np.zeros((10, 50)))["ci"] == pytest.approx(list(clopper_pearson(0, 10)))


@pytest.mark.slow
@pytest.mark.parametrize("mu, s_policy, s_context", [
    (-2.0, 0.3, 1.5),   # hard contexts are hard for every policy (the car's CMA-ES case)
    (-2.0, 0.0, 1.5),   # no spread over training seeds at all
    (-2.0, 0.8, 0.5),   # the training seed matters most
    (-3.5, 0.5, 1.0),   # rare collisions
])
def test_the_two_way_interval_covers_the_truth_and_the_pooled_clopper_pearson_does_not(mu, s_policy, s_context):
    rng = np.random.default_rng(2024)
    theta = truth(mu, math.hypot(s_policy, s_context))
    two = pooled = 0
    for _ in range(REPS):
        a = mu + s_policy * rng.standard_normal(T)
        b = s_context * rng.standard_normal(K)
        flags = rng.random((T, K)) < 1.0 / (1.0 + np.exp(-(a[:, None] + b[None, :])))
        lo, hi = two_way_ci(flags)["ci"]
        two += lo <= theta <= hi
        k, n = int(flags.sum()), flags.size  # the pooled Clopper-Pearson interval, as a beta quantile (fast)
        pooled += stats.beta.ppf(0.025, k, n - k + 1) <= theta <= stats.beta.ppf(0.975, k + 1, n - k)
    row = collision_table({"x": flags}, reference="x")[0]
    assert row["ci_two_way_method"] == TWO_WAY and row["ci_two_way"] == pytest.approx([lo, hi])
    assert row["ci_iid"] == pytest.approx([stats.beta.ppf(0.025, k, n - k + 1), stats.beta.ppf(0.975, k + 1, n - k)])
    print(f"\nmu {mu}, policy sd {s_policy}, context sd {s_context}: truth {theta:.4f}; two-way covers in {two}/{REPS}, "
          f"pooled Clopper-Pearson in {pooled}/{REPS}")
    assert two >= 0.90 * REPS
    assert pooled <= 0.8 * REPS
