"""The held-out certificate (props.certificate): each bound against a second reference, coverage with
known truth over 2000 trials (and the test's power to see a bound that is too small), the
difference between a bound on the data that chose the policy and one on fresh samples, the
certificate value and its JSON, and the time to certify 10^6 samples."""
from __future__ import annotations

import json
import math
import zlib

import numpy as np
import pytest
from scipy.optimize import minimize_scalar
from scipy.stats import binomtest

from props.certificate import (
    DEFAULT_METHOD,
    METHODS,
    SCHEMA,
    Certificate,
    certify_held_out,
    collision_upper,
    cost_upper,
)

B = 20.0
TRIALS = 2000
# (name, draw(rng, n) -> costs in [0, B], true mean in closed form)
DISTRIBUTIONS = [
    ("bernoulli", lambda rng, n: B * (rng.random(n) < 0.3), 0.3 * B),
    ("beta", lambda rng, n: B * rng.beta(2.0, 5.0, n), B * 2.0 / 7.0),
    ("two_point_mostly_zero", lambda rng, n: B * (rng.random(n) < 0.08), 0.08 * B),
]


def _not_above(misses: int, trials: int, delta: float) -> float:
    """p-value of H0 "miss rate <= delta" against "> delta" (one-sided binomial test)."""
    return binomtest(misses, trials, delta, alternative="greater").pvalue


# -- against a second reference ----------------------------------------------------------------

@pytest.mark.parametrize("n", [1, 7, 300, 10_000])
@pytest.mark.parametrize("delta", [0.025, 0.05, 0.3])
def test_clopper_pearson_equals_scipys_exact_one_sided_interval(n, delta):
    for k in sorted({0, 1, n // 13, n // 2, n - 1, n}):
        if not 0 <= k <= n:
            continue
        ref = binomtest(k, n, 0.5, alternative="less").proportion_ci(confidence_level=1 - delta, method="exact").high
        assert collision_upper(k, n, delta) == pytest.approx(ref, rel=1e-10, abs=1e-14), (k, n, delta)
    assert collision_upper(0, n, delta) == pytest.approx(1 - delta ** (1 / n), rel=1e-10)
    assert collision_upper(n, n, delta) == 1.0


def test_empirical_bernstein_is_maurer_pontil_theorem_4_written_out():
    rng = np.random.default_rng(3)
    for n in (2, 5, 60):
        costs = B * rng.beta(0.5, 2.0, n)
        x = costs / B
        delta = 0.05
        # V_n = 1/(n (n-1)) sum_{i<j} (x_i - x_j)^2, the form in their Theorem 4.
        v = sum((x[i] - x[j]) ** 2 for i in range(n) for j in range(i + 1, n)) / (n * (n - 1))
        bound = x.mean() + math.sqrt(2 * v * math.log(2 / delta) / n) + 7 * math.log(2 / delta) / (3 * (n - 1))
        assert cost_upper(costs, B, delta, "bernstein") == pytest.approx(B * min(bound, 1.0), rel=1e-12)
        hoeffding = x.mean() + math.sqrt(math.log(1 / delta) / (2 * n))
        assert cost_upper(costs, B, delta, "hoeffding") == pytest.approx(B * min(hoeffding, 1.0), rel=1e-12)


def test_pac_method_is_the_papers_eq5_with_unit_weights_minimised_over_alpha():
    rng = np.random.default_rng(4)
    costs = B * rng.beta(2.0, 5.0, 500)
    delta = 0.05
    n = costs.size

    def j_plus(log_a):
        a = math.exp(log_a)
        return np.sum(np.log1p(a * costs + (a * costs) ** 2 / 2)) / (a * n) + a * B**2 / 2 + math.log(1 / delta) / (a * n)

    a0 = math.log(math.sqrt(2 * math.log(1 / delta) / (n * B**2)))
    ref = minimize_scalar(j_plus, bounds=(a0 - 5, a0 + 5), method="bounded", options={"xatol": 1e-10}).fun
    assert cost_upper(costs, B, delta, "pac") == pytest.approx(ref, rel=1e-8)
    # On the policy that drew the batch its margin is b sqrt(2 log(1/delta) / n) to first order:
    # twice Hoeffding's (the reference's note), the price of the reweighting it never uses here.
    margin = cost_upper(costs, B, delta, "pac") - costs.mean()
    assert margin == pytest.approx(B * math.sqrt(2 * math.log(1 / delta) / n), rel=0.1)


def _betting_by_grid(x: np.ndarray, delta: float, grid: np.ndarray, c: float = 0.5):
    """Waudby-Smith & Ramdas's one-sided capital written out on a grid of m (G,): (running-max log
    capital (G,), the smallest grid m >= mean whose capital reaches 1/delta)."""
    n = x.size
    mu_hat, s2_hat = [0.5], [0.25]
    total, sq = 0.0, 0.0
    for t, xt in enumerate(x, start=1):
        total += xt
        mu_t = (0.5 + total) / (t + 1)
        sq += (xt - mu_t) ** 2
        mu_hat.append(mu_t)
        s2_hat.append((0.25 + sq) / (t + 1))
    lam = np.sqrt(2 * math.log(1 / delta) / (n * np.array(s2_hat[:-1])))
    with np.errstate(divide="ignore"):
        cap = np.where(grid[:, None] < 1, c / (1 - grid[:, None]), np.inf)
    lam_m = np.minimum(lam[None, :], cap)
    log_k = np.cumsum(np.log1p(lam_m * (grid[:, None] - x[None, :])), axis=1)
    running = np.maximum(log_k.max(axis=1), 0.0)
    ok = (running >= math.log(1 / delta)) & (grid >= x.mean())
    return running, (grid[np.argmax(ok)] if ok.any() else 1.0)


@pytest.mark.parametrize("n, shape", [(12, (0.3, 6.0)), (200, (2.0, 5.0)), (3000, (0.5, 0.5))])
def test_betting_bound_is_the_grid_inversion_of_its_capital(n, shape):
    rng = np.random.default_rng(n)
    x = rng.beta(*shape, n)
    delta = 0.05
    # A coarse grid over [0, 1] and a fine one from the mean up to past Hoeffding's bound.
    top = min(1.0, x.mean() + 2 * math.sqrt(math.log(1 / delta) / (2 * n)))
    fine = np.linspace(x.mean(), top, 4001)
    grid = np.union1d(np.linspace(0.0, 1.0, 1001), fine)
    running, u_grid = _betting_by_grid(x, delta, grid)
    # The inversion relies on the capital being nondecreasing in m, truncation included (n = 12
    # has large bets, so lambda <= c / (1 - m) binds there).
    assert np.all(np.diff(running) >= -1e-12)
    assert fine[0] < u_grid <= fine[-1]
    u = cost_upper(B * x, B, delta, "betting")
    h = fine[1] - fine[0]
    assert u_grid - h - 1e-9 <= u / B <= u_grid + 1e-9, (u / B, u_grid)


def test_betting_bound_is_never_below_the_mean_and_below_hoeffding_on_cost_like_data():
    rng = np.random.default_rng(5)
    below_hoeffding, cases = 0, 0
    for name, draw, _ in DISTRIBUTIONS:
        for n in (2, 10, 100, 1000):
            for _ in range(40):
                costs = draw(rng, n).astype(float)
                u = cost_upper(costs, B, 0.05, "betting")
                assert costs.mean() <= u <= B
                if n >= 100 and name != "bernoulli":
                    cases += 1
                    below_hoeffding += u <= cost_upper(costs, B, 0.05, "hoeffding")
    # Cost-like data (variance well under the maximum b^2/4): the betting bound is the tighter one.
    assert below_hoeffding == cases
    # At near-maximal variance (Bernoulli(0.3)) it is Hoeffding's to first order, so the mean margin
    # over the truth is what is compared there: at most 3% above Hoeffding's.
    costs = [B * (rng.random(300) < 0.3) for _ in range(200)]
    bet = np.mean([cost_upper(c, B, 0.05, "betting") - c.mean() for c in costs])
    hoe = np.mean([cost_upper(c, B, 0.05, "hoeffding") - c.mean() for c in costs])
    assert bet <= 1.03 * hoe


# -- coverage with known truth -----------------------------------------------------------------

@pytest.mark.parametrize("delta", [0.05, 0.1])
@pytest.mark.parametrize("name, draw, truth", DISTRIBUTIONS, ids=[d[0] for d in DISTRIBUTIONS])
def test_default_cost_bound_holds_with_probability_at_least_one_minus_delta(name, draw, truth, delta):
    rng = np.random.default_rng([zlib.crc32(name.encode()), int(delta * 1000)])
    n = 200
    misses = shrunk = 0
    for _ in range(TRIALS):
        costs = draw(rng, n).astype(float)
        u = cost_upper(costs, B, delta)
        misses += u < truth
        # Power: the same test fails a bound whose margin over the mean is 40% of the real one.
        shrunk += costs.mean() + 0.4 * (u - costs.mean()) < truth
    assert _not_above(misses, TRIALS, delta) > 1e-3, (misses, TRIALS)
    assert _not_above(shrunk, TRIALS, delta) < 1e-6, (shrunk, TRIALS)


@pytest.mark.parametrize("p, n", [(0.08, 200), (0.3, 50), (0.01, 1000)])
@pytest.mark.parametrize("delta", [0.05, 0.1])
def test_collision_bound_holds_with_probability_at_least_one_minus_delta(p, n, delta):
    rng = np.random.default_rng(int(p * 1000) + n)
    k = rng.binomial(n, p, TRIALS)
    upper = np.array([collision_upper(int(kk), n, delta) for kk in k])
    misses = int(np.sum(upper < p))
    assert _not_above(misses, TRIALS, delta) > 1e-3, (misses, TRIALS)
    rate = k / n
    shrunk = int(np.sum(rate + 0.4 * (upper - rate) < p))
    assert _not_above(shrunk, TRIALS, delta) < 1e-6, (shrunk, TRIALS)


# -- why held out: a bound on the data that chose the policy ------------------------------------

def test_a_bound_on_the_data_that_chose_the_policy_falls_below_the_truth_and_a_held_out_one_does_not():
    # 60 candidate "policies" whose costs are i.i.d. b * Beta(2, 5), the same true mean for all.
    # Choosing the one with the smallest bound on its own 200 samples (what a search does with its
    # window) selects the luckiest sample: that bound falls below the truth far more often than
    # delta. The chosen policy's bound on 200 fresh samples holds. The bound is the default one
    # (betting): eq. 5 on the same one-batch windows (method "pac") is so conservative (twice
    # Hoeffding's margin) that 60 candidates never pull it below the truth; PROPS's search over a
    # continuum of reweighted policies is where the paper's in-run bound pays for it.
    rng = np.random.default_rng(6)
    candidates, n, trials, delta = 60, 200, 300, 0.05
    truth = B * 2.0 / 7.0
    selected_misses = fresh_misses = 0
    for _ in range(trials):
        windows = B * rng.beta(2.0, 5.0, (candidates, n))
        bounds = [cost_upper(w, B, delta) for w in windows]
        chosen = int(np.argmin(bounds))
        selected_misses += bounds[chosen] < truth
        fresh = B * rng.beta(2.0, 5.0, n)  # held-out samples of the chosen policy
        fresh_misses += cost_upper(fresh, B, delta) < truth
    assert selected_misses / trials > 4 * delta, selected_misses
    assert _not_above(selected_misses, trials, delta) < 1e-10
    assert _not_above(fresh_misses, trials, delta) > 1e-3, fresh_misses


# -- the certificate value ---------------------------------------------------------------------

def _sample(rng, K, p=0.08):
    collided = rng.random(K) < p
    return np.where(collided, B, 6.0 * rng.beta(2.0, 5.0, K)), collided


def test_certificate_claims_cost_and_collision_jointly_at_delta_over_two():
    rng = np.random.default_rng(7)
    costs, collided = _sample(rng, 3000)
    cert = certify_held_out(costs, collided, B, delta=0.05)
    k = int(collided.sum())
    assert cert.K == 3000 and cert.collisions == k and cert.collision_rate == k / 3000
    assert cert.cost_method == DEFAULT_METHOD == "betting"
    assert cert.delta_each == 0.025
    assert cert.cost_bound == cost_upper(costs, B, 0.025)
    assert cert.collision_bound == collision_upper(k, 3000, 0.025)
    assert cert.cost_mean == pytest.approx(costs.mean(), rel=1e-15)
    alone = certify_held_out(costs, collided, B, delta=0.05, joint=False, method="hoeffding")
    assert alone.cost_bound == cost_upper(costs, B, 0.05, "hoeffding") < cost_upper(costs, B, 0.025, "hoeffding")
    assert alone.collision_bound == collision_upper(k, 3000, 0.05) < cert.collision_bound
    assert "each with probability >= 95%" in alone.text


def test_certificate_json_round_trips_and_its_text_states_the_claim():
    rng = np.random.default_rng(8)
    costs, collided = _sample(rng, 3000)
    cert = certify_held_out(costs, collided, B)
    d = json.loads(json.dumps(cert.to_dict()))
    assert d["schema"] == SCHEMA == "props.certificate-bounds/1"
    assert set(d) == {"schema", "held_out", "K", "delta", "joint", "delta_each", "b", "cost_mean", "cost_bound",
                      "cost_method", "cost_vacuous", "collisions", "collision_rate", "collision_bound",
                      "collision_method", "collision_vacuous", "text"}
    assert d["held_out"] is True and d["collision_method"] == "clopper-pearson"
    assert Certificate.from_dict(d) == cert
    assert cert.text == (f"held-out, 3000 rollouts: with probability >= 95% the controller collides in <= "
                         f"{100 * cert.collision_bound:.3g}% of random contexts and its expected cost is <= "
                         f"{cert.cost_bound:.3g}")
    tampered = dict(d, text=d["text"].replace("95%", "99%"))
    with pytest.raises(ValueError, match="text"):
        Certificate.from_dict(tampered)
    with pytest.raises(ValueError, match="schema"):
        Certificate.from_dict(dict(d, schema="props.certificate/0"))


def test_a_bound_at_the_trivial_one_is_reported_as_vacuous():
    costs = np.full(5, B)
    cert = certify_held_out(costs, np.ones(5, dtype=bool), B)
    assert cert.cost_bound == B and cert.collision_bound == 1.0
    assert cert.cost_vacuous and cert.collision_vacuous
    assert "collision bound is vacuous" in cert.text and "expected-cost bound is vacuous (>= b = 20)" in cert.text
    few = certify_held_out(np.zeros(3), np.zeros(3, dtype=bool), B)  # 3 clean rollouts certify little
    assert not few.collision_vacuous and few.collision_bound == pytest.approx(1 - 0.025 ** (1 / 3))
    assert "collides in <= 70.8%" in few.text


def test_bad_input_is_refused_with_what_is_wrong():
    with pytest.raises(ValueError, match=r"\[0, b\] = \[0, 20.0\]"):
        cost_upper(np.array([1.0, 21.0]), B, 0.05)
    with pytest.raises(ValueError, match="method must be one of"):
        cost_upper(np.ones(4), B, 0.05, method="chebyshev")
    with pytest.raises(ValueError, match="delta"):
        collision_upper(1, 10, 1.5)
    with pytest.raises(ValueError, match="0 <= k <= n"):
        collision_upper(11, 10, 0.05)
    with pytest.raises(ValueError, match="collided must have shape"):
        certify_held_out(np.ones(4), np.zeros(3, dtype=bool), B)
    with pytest.raises(ValueError, match="non-finite"):
        cost_upper(np.array([1.0, np.nan]), B, 0.05)
    assert set(METHODS) == {"betting", "bernstein", "hoeffding", "pac"}


def test_a_million_samples_certify_close_to_the_truth():
    # Its speed (0.12-0.35 s on 2 shared cores) is measured in bench/bench_certificate_bounds.py, not here.
    rng = np.random.default_rng(9)
    costs, collided = _sample(rng, 10**6)
    cert = certify_held_out(costs, collided, B)
    truth = 0.08 * B + 0.92 * 6 * 2 / 7
    assert truth <= cert.cost_bound < 1.01 * truth
