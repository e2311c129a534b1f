"""The PAC bound J+ of eq. (5): golden values, gradients (paper, torch, finite differences), alpha,
undefined cases, and the statistical guarantee itself (coverage) with its tightness."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import binomtest

from props.bound import BoundData, BoundResult, bound_grad, collision_bound, cost_bound, inrun_bound, pac_bound
from props.bound_torch import bound_torch
from props.policy import DomainError, GaussianPolicy
from props.replay import Batch, Replay
from props.sampling import SamplingPlan, draw_gains


# -- helpers written from the formula, independently of props.bound -------------------------------

def _normal_pdf(x, mu, sigma):
    p = 1.0
    for xk, mk, sk in zip(x, mu, sigma):
        p *= math.exp(-0.5 * ((xk - mk) / sk) ** 2) / (sk * math.sqrt(2 * math.pi))
    return p


def _d2(mu, sigma, mu_i, sigma_i):
    out = 0.0
    for m, s, mi, si in zip(mu, sigma, mu_i, sigma_i):
        u = 2 * si**2 - s**2
        out += (m - mi) ** 2 / u + 2 * math.log(si) - math.log(s) - 0.5 * math.log(u)
    return out


def _bound_by_loop(mu, sigma, alpha, batches, delta):
    """Eq. (5) literally: batches = [(mu_i, sigma_i, xi (M, n), J (M,), b_i)], all with the same M."""
    L = len(batches)
    M = len(batches[0][3])
    psi_sum, var_sum = 0.0, 0.0
    for mu_i, sigma_i, xi, J, b in batches:
        for x, j in zip(xi, J):
            l = j * _normal_pdf(x, mu, sigma) / _normal_pdf(x, mu_i, sigma_i)
            a_l = alpha * l
            psi_sum += math.log(1 + a_l + a_l**2 / 2)
        var_sum += b**2 * math.exp(_d2(mu, sigma, mu_i, sigma_i))
    return psi_sum / (alpha * L * M) + alpha / (2 * L) * var_sum + math.log(1 / delta) / (alpha * L * M)


GOLDEN = [
    # (mu_i, sigma_i, xi rows, costs, b)
    ([0.0, 0.0], [1.0, 1.0], [[0.5, -0.3], [1.2, 0.4], [-0.7, 0.9]], [1.5, 0.0, 3.25], 4.0),
    ([0.2, -0.1], [0.8, 1.2], [[0.1, 0.1], [0.9, -1.5], [0.3, 0.2]], [0.75, 2.0, 4.0], 4.0),
]


def _golden_replay():
    r = Replay(2)
    for mu_i, sigma_i, xi, j, b in GOLDEN:
        r = r.push(Batch(SamplingPlan(np.array(mu_i), np.array(sigma_i)), np.array(xi), np.array(j), np.array(j) > 2, b))
    return r


def test_golden_bound_value_equals_the_formula_computed_by_hand():
    replay = _golden_replay()
    mu, sigma, alpha, delta = [0.1, 0.05], [0.9, 1.0], 0.07, 0.05
    expected = _bound_by_loop(mu, sigma, alpha, GOLDEN, delta)
    got = pac_bound(GaussianPolicy(np.array(mu), np.array(sigma)), replay, delta, alpha=alpha)
    assert got.defined and got.alpha == alpha and got.delta == delta and got.kind == "cost"
    assert got.value == pytest.approx(expected, rel=1e-12)
    # The collision bound is the same formula with J = 1{collided}, b = 1.
    golden_c = [(m, s, x, [float(c > 2) for c in j], 1.0) for m, s, x, j, _ in GOLDEN]
    got_c = collision_bound(GaussianPolicy(np.array(mu), np.array(sigma)), replay, delta, alpha=alpha)
    assert got_c.kind == "collision"
    assert got_c.value == pytest.approx(_bound_by_loop(mu, sigma, alpha, golden_c, delta), rel=1e-12)


def test_best_alpha_is_the_minimum_over_a_dense_grid():
    replay = _golden_replay()
    mu, sigma, delta = [0.1, 0.05], [0.9, 1.0], 0.05
    grid = np.exp(np.linspace(math.log(1e-4), math.log(10.0), 4001))
    values = [_bound_by_loop(mu, sigma, a, GOLDEN, delta) for a in grid]
    best = pac_bound(GaussianPolicy(np.array(mu), np.array(sigma)), replay, delta)
    assert best.value <= min(values) + 1e-12
    assert best.value >= min(values) - 1e-4 * min(values)
    assert best.value == pytest.approx(_bound_by_loop(mu, sigma, best.alpha, GOLDEN, delta), rel=1e-12)


@pytest.mark.parametrize("hint", [None, 0.5, 1.0, 2.0, 1e-3, 1e3])
def test_a_hinted_alpha_search_finds_the_same_minimum_and_a_bad_hint_falls_back_to_the_grid(hint):
    replay = _golden_replay()
    mu, sigma, delta = [0.1, 0.05], [0.9, 1.0], 0.05
    grid = np.exp(np.linspace(math.log(1e-4), math.log(10.0), 4001))
    best_on_grid = min(_bound_by_loop(mu, sigma, a, GOLDEN, delta) for a in grid)
    nu = GaussianPolicy(np.array(mu), np.array(sigma))
    plain, hinted = pac_bound(nu, replay, delta), pac_bound(nu, replay, delta, alpha_hint=hint)
    # Near the optimum or far from it (the minimum then lies on the hint's bracket edge): the same bound.
    assert hinted.value == pytest.approx(plain.value, rel=1e-9) and hinted.value <= best_on_grid + 1e-12
    assert hinted.value == pytest.approx(_bound_by_loop(mu, sigma, hinted.alpha, GOLDEN, delta), rel=1e-12)


def test_bound_with_no_positive_cost_is_the_closed_form_margin():
    # All J = 0: J+ = min_a [a S / (2N) + log(1/delta) / (a N)] = sqrt(2 log(1/delta) S) / N, and on
    # policy (D2 = 0, one batch) that is b sqrt(2 log(1/delta) / M): twice Hoeffding's margin.
    plan = SamplingPlan(np.zeros(3), np.ones(3))
    m, b, delta = 300, 2.0, 0.05
    xi = draw_gains(plan, 0, 0, range(m))
    replay = Replay(1).push(Batch(plan, xi, np.zeros(m), np.zeros(m, bool), b))
    got = pac_bound(plan, replay, delta)
    assert got.value == pytest.approx(b * math.sqrt(2 * math.log(1 / delta) / m), rel=1e-9)
    assert got.alpha == pytest.approx(math.sqrt(2 * math.log(1 / delta) / (m * b**2)), rel=1e-6)


def test_antithetic_pairs_count_as_one_sample_each():
    m, b, delta = 300, 1.0, 0.05
    plan = SamplingPlan(np.zeros(2), np.ones(2), antithetic=True)
    xi = draw_gains(plan, 0, 0, range(m))
    zero = Replay(1).push(Batch(plan, xi, np.zeros(m), np.zeros(m, bool), b))
    assert pac_bound(plan, zero, delta).value == pytest.approx(math.sqrt(2 * math.log(1 / delta) / (m // 2)), rel=1e-9)
    # With costs: each unit's l is the pair mean; check against the formula on pair means.
    rng = np.random.default_rng(0)
    costs = rng.uniform(0, b, m)
    replay = Replay(1).push(Batch(plan, xi, costs, costs > 0.5, b))
    nu = GaussianPolicy(np.array([0.1, -0.1]), np.array([0.9, 1.05]))
    alpha = 0.3
    w = np.exp(nu.log_pdf(xi) - plan.log_pdf(xi))
    l = 0.5 * (costs[0::2] * w[0::2] + costs[1::2] * w[1::2])
    n_units = m // 2
    expected = (np.sum(np.log1p(alpha * l + (alpha * l) ** 2 / 2)) / (alpha * n_units)
                + alpha / 2 * b**2 * math.exp(nu.renyi_d2(plan)) + math.log(1 / delta) / (alpha * n_units))
    assert pac_bound(nu, replay, delta, alpha=alpha).value == pytest.approx(expected, rel=1e-12)


def test_bound_is_undefined_outside_the_domain_and_on_an_empty_replay():
    replay = _golden_replay()
    # sigma_0 = 1.5 >= sqrt(2) * 1.0 for batch 0.
    out = cost_bound(GaussianPolicy(np.zeros(2), np.array([1.5, 0.5])), replay, 0.05)
    assert out.value is None and out.alpha is None and not out.defined
    assert "batch 0" in out.reason and "coordinate 0" in out.reason
    # batch 1 has sigma_i[0] = 0.8: sigma_0 = 1.2 is outside for it only.
    out = cost_bound(GaussianPolicy(np.zeros(2), np.array([1.2, 1.0])), replay, 0.05)
    assert out.value is None and "batch 1" in out.reason
    empty = pac_bound(GaussianPolicy(np.zeros(2), np.ones(2)), Replay(3), 0.05)
    assert empty.value is None and "empty" in empty.reason
    with pytest.raises(DomainError):
        bound_grad(GaussianPolicy(np.zeros(2), np.array([1.5, 0.5])), replay, 0.1, 0.05)
    with pytest.raises(ValueError, match="exactly one of value and reason"):
        BoundResult(None, None, None)
    with pytest.raises(ValueError, match="n = 3"):
        cost_bound(GaussianPolicy(np.zeros(3), np.ones(3)), replay, 0.05)


def test_inrun_bound_splits_delta_for_a_joint_claim():
    replay = _golden_replay()
    nu = GaussianPolicy(np.array([0.1, 0.0]), np.array([0.9, 1.0]))
    cost, collision = inrun_bound(nu, replay, 0.05)
    assert cost.delta == collision.delta == 0.025
    assert cost.value == pytest.approx(cost_bound(nu, replay, 0.025).value, rel=1e-12)
    assert collision.value == pytest.approx(collision_bound(nu, replay, 0.025).value, rel=1e-12)
    cost_1, _ = inrun_bound(nu, replay, 0.05, joint=False)
    assert cost_1.delta == 0.05 and cost_1.value < cost.value  # a smaller delta costs margin
    assert cost.to_dict()["kind"] == "cost"


def test_full_covariance_policy_bound_reduces_to_the_diagonal_one():
    replay = _golden_replay()
    nu = GaussianPolicy(np.array([0.1, 0.05]), np.array([0.9, 1.0]))
    full = SamplingPlan(nu.mu, np.diag(nu.sigma))
    assert pac_bound(full, replay, 0.05, alpha=0.07).value == pytest.approx(pac_bound(nu, replay, 0.05, alpha=0.07).value, rel=1e-12)


# -- gradients ------------------------------------------------------------------------------------

def _random_replay(rng, n=3, L=3, M=40, antithetic=(False, True, False), zeros=True):
    replay = Replay(L)
    for i in range(L):
        plan = SamplingPlan(rng.normal(0, 0.2, n), rng.uniform(0.8, 1.2, n), antithetic=antithetic[i % len(antithetic)])
        xi = draw_gains(plan, 7, i, range(M))
        costs = np.clip(np.sum((xi - 0.5) ** 2, axis=1), 0, 6.0)
        if zeros:
            costs[::5] = 0.0
        replay = replay.push(Batch(plan, xi, costs, costs > 3, 6.0))
    return replay


def _paper_gradients(mu, sigma, alpha, replay, delta):
    """Section III-A of the seed paper, as plain loops over i, j (equal M, i.i.d. batches)."""
    L = len(replay)
    M = replay.batches[0].M
    g_mu = np.zeros_like(mu)
    g_ls = np.zeros_like(mu)
    dj_dalpha = 0.0
    var = 0.0
    for batch in replay:
        mu_i, sigma_i = batch.plan.mu, batch.plan.factor
        for x, j in zip(batch.xi, batch.costs):
            l = j * _normal_pdf(x, mu, sigma) / _normal_pdf(x, mu_i, sigma_i)
            xa = alpha * l
            psi = math.log(1 + xa + xa**2 / 2)
            dpsi = (1 + xa) / (1 + xa + xa**2 / 2)
            dj_dalpha += (dpsi * l - psi / alpha) / (alpha * L * M)
            # grad_nu l = J / pi_i grad_nu pi = l grad_nu log pi
            g_mu += dpsi * l * (x - mu) / sigma**2 / (L * M)
            g_ls += dpsi * l * (((x - mu) / sigma) ** 2 - 1) / (L * M)
        e = batch.b**2 * math.exp(_d2(mu, sigma, mu_i, sigma_i))
        var += e
        s, u, d = sigma**2, 2 * sigma_i**2 - sigma**2, mu - mu_i
        g_mu += alpha / (2 * L) * e * 2 * d / u
        g_ls += alpha / (2 * L) * e * (2 * d**2 * s / u**2 + s / u - 1)
    dj_dalpha += var / (2 * L) - math.log(1 / delta) / (alpha**2 * L * M)
    return g_mu, g_ls, alpha * dj_dalpha


def test_analytic_gradient_matches_the_papers_section_3a_formulas():
    rng = np.random.default_rng(1)
    replay = _random_replay(rng, antithetic=(False,))
    mu, sigma, alpha = np.array([0.1, -0.05, 0.2]), np.array([0.95, 1.0, 0.9]), 0.2
    value, g_mu, g_ls, g_la = bound_grad(GaussianPolicy(mu, sigma), replay, alpha, 0.05)
    p_mu, p_ls, p_la = _paper_gradients(mu, sigma, alpha, replay, 0.05)
    np.testing.assert_allclose(g_mu, p_mu, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(g_ls, p_ls, rtol=1e-10, atol=1e-13)
    assert g_la == pytest.approx(p_la, rel=1e-10)


@pytest.mark.parametrize("kind", ["cost", "collision"])
@pytest.mark.parametrize("alpha", [0.01, 0.5, 30.0])
def test_analytic_gradient_matches_torch_autograd(kind, alpha):
    rng = np.random.default_rng(2)
    replay = _random_replay(rng)  # includes an antithetic batch and zero costs
    mu, sigma = np.array([0.15, -0.1, 0.3]), np.array([0.9, 1.1, 0.85])
    value, g_mu, g_ls, g_la = bound_grad(GaussianPolicy(mu, sigma), replay, alpha, 0.05, kind)
    t_mu = torch.tensor(mu, requires_grad=True)
    t_ls = torch.tensor(np.log(sigma), requires_grad=True)
    t_la = torch.tensor(math.log(alpha), dtype=torch.float64, requires_grad=True)
    j = bound_torch(t_mu, t_ls, t_la, replay, 0.05, kind)
    j.backward()
    assert value == pytest.approx(j.item(), rel=1e-12)
    np.testing.assert_allclose(g_mu, t_mu.grad.numpy(), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(g_ls, t_ls.grad.numpy(), rtol=1e-9, atol=1e-12)
    assert g_la == pytest.approx(t_la.grad.item(), rel=1e-9, abs=1e-12)


def test_analytic_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    replay = _random_replay(rng)
    mu, sigma, alpha = np.array([0.15, -0.1, 0.3]), np.array([0.9, 1.1, 0.85]), 0.4
    data = BoundData(replay, "cost")
    c = math.log(1 / 0.05)
    f = lambda m, ls, la: data.value_and_grad(m, np.exp(ls), la, c)[0]  # noqa: E731
    value, g_mu, g_ls, g_la = data.value_and_grad(mu, sigma, math.log(alpha), c)
    h = 1e-6
    ls, la = np.log(sigma), math.log(alpha)
    for k in range(3):
        e = np.eye(3)[k] * h
        assert g_mu[k] == pytest.approx((f(mu + e, ls, la) - f(mu - e, ls, la)) / (2 * h), rel=1e-6, abs=1e-9)
        assert g_ls[k] == pytest.approx((f(mu, ls + e, la) - f(mu, ls - e, la)) / (2 * h), rel=1e-6, abs=1e-9)
    assert g_la == pytest.approx((f(mu, ls, la + h) - f(mu, ls, la - h)) / (2 * h), rel=1e-6, abs=1e-9)
    # and the value is the reported bound
    assert value == pytest.approx(pac_bound(GaussianPolicy(mu, sigma), replay, 0.05, alpha=alpha).value, rel=1e-12)


def test_bound_stays_finite_in_log_space_where_a_naive_product_overflows():
    # Weights pi_nu / pi_i ~ exp(800) for a far-off sample: the naive l overflows, log space does not.
    plan = SamplingPlan(np.zeros(1), np.array([0.05]))
    xi = np.array([[2.0], [0.0]])
    replay = Replay(1).push(Batch(plan, xi, np.array([1.0, 1.0]), np.zeros(2, bool), 1.0))
    nu = GaussianPolicy(np.array([0.06]), np.array([0.0705]))
    with np.errstate(over="ignore"):
        naive_weight = np.exp(nu.log_pdf(xi[:1]) - plan.log_pdf(xi[:1]))[0]
    got = pac_bound(nu, replay, 0.05)
    assert got.defined and math.isfinite(got.value) and got.value > 0
    assert naive_weight > 1e100


# -- the guarantee --------------------------------------------------------------------------------

TAU = 1.0
C = np.array([1.0, 0.5])


def _true_cost(mu, sigma, b):
    """E[J] for J = b 1{U < exp(-|xi - C|^2 / (2 tau^2))}, xi ~ N(mu, sigma^2): a Gaussian integral."""
    v = TAU**2 + sigma**2
    return b * float(np.prod(np.sqrt(TAU**2 / v) * np.exp(-((mu - C) ** 2) / (2 * v))))


def _coverage_trials(trials, delta, m, seed, optimize_alpha=False, antithetic=False):
    """(bounds, IS means, true J(nu)) over independent trials; alpha fixed before the data unless
    optimize_alpha (then minimized on each trial's data, as reported in a run). antithetic: the
    batches are drawn in pairs mu +- e_k (PGPE's plan), which the bound counts as m/2 samples."""
    rng = np.random.default_rng(seed)
    b = 1.0
    olds = [GaussianPolicy(np.zeros(2), np.ones(2)), GaussianPolicy(np.array([0.3, -0.2]), np.array([0.9, 0.9]))]
    nu = GaussianPolicy(np.array([0.5, 0.3]), np.array([0.8, 0.85]))
    # alpha fixed before any data: the seed a0 depends on D2, b, M, L and delta only.
    units = m // 2 if antithetic else m
    s = sum(units * b**2 * math.exp(nu.renyi_d2(o)) for o in olds)
    alpha = math.sqrt(2 * math.log(1 / delta) / s)
    truth = _true_cost(nu.mu, nu.sigma, b)
    bounds, means = np.empty(trials), np.empty(trials)
    for t in range(trials):
        replay = Replay(2)
        w_sum = 0.0
        for o in olds:
            if antithetic:
                e = o.sigma * rng.standard_normal((m // 2, 2))
                xi = np.empty((m, 2))
                xi[0::2], xi[1::2] = o.mu + e, o.mu - e
            else:
                xi = o.sample(rng, m)
            p = np.exp(-np.sum((xi - C) ** 2, axis=1) / (2 * TAU**2))
            j = b * (rng.random(m) < p)
            replay = replay.push(Batch(o.to_plan(antithetic=antithetic), xi, j, j > 0, b))
            w_sum += np.sum(j * np.exp(nu.log_pdf(xi) - o.log_pdf(xi)))
        bounds[t] = pac_bound(nu, replay, delta, alpha=None if optimize_alpha else alpha).value
        means[t] = w_sum / (2 * m)
    return bounds, means, truth


@pytest.mark.parametrize("delta, antithetic", [(0.05, False), (0.3, False), (0.3, True)])
def test_bound_holds_with_probability_at_least_one_minus_delta(delta, antithetic):
    trials = 2000
    bounds, means, truth = _coverage_trials(trials, delta, m=40, seed=int(delta * 1000) + antithetic, antithetic=antithetic)
    failures = int(np.sum(bounds < truth))
    # H0: failure rate <= delta. Reject (fail the test) only on strong evidence it is above.
    assert binomtest(failures, trials, delta, alternative="greater").pvalue > 1e-3, (failures, trials)
    # The same test has power: the plain importance-sampling mean, with no margin, fails it.
    naive = int(np.sum(means < truth))
    assert binomtest(naive, trials, delta, alternative="greater").pvalue < 1e-6, (naive, trials)


def test_bound_is_not_vacuous_mean_margin_over_the_true_cost():
    # A paper-sized batch (M = 300, L = 2 here), delta = 0.05, costs in [0, 1], true cost 0.545,
    # alpha minimized as in a run. Measured mean margin J+ - J(nu): 0.118 (on policy, the PROPS
    # margin b sqrt(2 log(1/delta) / N) would be 0.100, Hoeffding's 0.050). Since psi(x) <= x, the
    # mean margin at the seed alpha is at most sqrt(2 log(1/delta) S) / N: check both.
    m, delta = 300, 0.05
    bounds, _, truth = _coverage_trials(60, delta, m=m, seed=9, optimize_alpha=True)
    margin = float(np.mean(bounds - truth))
    olds = [GaussianPolicy(np.zeros(2), np.ones(2)), GaussianPolicy(np.array([0.3, -0.2]), np.array([0.9, 0.9]))]
    nu = GaussianPolicy(np.array([0.5, 0.3]), np.array([0.8, 0.85]))
    s = sum(m * math.exp(nu.renyi_d2(o)) for o in olds)
    cap = math.sqrt(2 * math.log(1 / delta) * s) / (2 * m)
    se = float(np.std(bounds) / math.sqrt(bounds.size))
    print(f"mean margin of the bound over the true cost: {margin:.4f} (cap {cap:.4f}, true cost {truth:.4f}, b = 1)")
    assert 0 < margin < 0.15
    assert margin < cap + 3 * se


def test_psi_and_its_derivative_match_high_precision_across_the_float64_range():
    """psi(x) = log(1 + x + x^2/2) and x psi'(x) from log x, on both sides of the switch to the
    asymptote (log x = 300) and at the ends of float64, against 60-digit arithmetic."""
    import mpmath

    from props.bound import _psi_log, _x_dpsi

    mpmath.mp.dps = 60
    lx = np.r_[np.linspace(-745.0, 709.0, 4001), -40.0, -1e-9, 0.0, 1e-9, 299.999, 300.0, 300.001, 1e4, 1e300]
    psi, xdpsi = _psi_log(lx), _x_dpsi(lx)
    for k, v in enumerate(lx):
        x = mpmath.exp(mpmath.mpf(float(v)))
        want = mpmath.log(1 + x + x**2 / 2)
        want_d = (x + x**2) / (1 + x + x**2 / 2)
        assert abs(psi[k] - float(want)) <= 4e-16 * max(1.0, abs(float(want))) + 1e-300, (v, psi[k], want)
        assert abs(xdpsi[k] - float(want_d)) <= 4e-16 * max(1.0, float(want_d)), (v, xdpsi[k], want_d)
    assert _psi_log(np.array([-np.inf]))[0] == 0.0 and _x_dpsi(np.array([-np.inf]))[0] == 0.0


@pytest.mark.parametrize("log_alpha", [-40.0, -5.0, 0.0, 5.0, 320.0])
def test_fused_kernel_sums_equal_the_numpy_expressions(log_alpha):
    """props.bound_kernel.psi_sums against the numpy formulas it replaces, across the switch to psi's
    asymptote (log x > 300 at the largest alpha)."""
    from props.bound import _psi_log, _x_dpsi
    from props.bound_kernel import psi_sums

    rng = np.random.default_rng(5)
    U, n = 3000, 4
    xi = rng.normal(0.3, 1.2, (U, n))
    log_c = rng.normal(-1.0, 2.0, U)
    mu, sigma = np.array([0.1, -0.2, 0.3, 0.0]), np.array([0.8, 1.1, 0.9, 1.3])
    z = (xi - mu) / sigma
    lx = log_alpha + log_c - 0.5 * (z * z).sum(axis=1) - np.log(sigma).sum()
    xd = _x_dpsi(lx)
    want = (_psi_log(lx).sum(), xd.sum(), np.einsum("s,sk->k", xd, z), np.einsum("s,sk->k", xd, z * z))
    got = psi_sums(xi, log_c, mu, sigma, log_alpha)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-300)


@pytest.mark.parametrize("log_alpha", [-40.0, -5.0, 0.0, 5.0, 299.0, 320.0])
def test_the_alpha_derivative_sums_match_mpmath(log_alpha):
    """psi_derivs_at: (sum psi, sum x psi', sum x^2 psi'') against 50-digit arithmetic, across the
    switch to psi's asymptote."""
    import mpmath

    from props.bound import exp_l
    from props.bound_kernel import psi_derivs_at

    mpmath.mp.dps = 50
    log_l = np.random.default_rng(3).normal(-1.0, 3.0, 2000)
    log_l[:5] = -np.inf  # zero costs
    got = psi_derivs_at(log_l, exp_l(log_l), log_alpha)
    want = [mpmath.mpf(0)] * 3
    for v in log_l[5:]:
        lx = mpmath.mpf(float(log_alpha)) + mpmath.mpf(float(v))
        x = mpmath.exp(lx)
        q = 1 + x + x**2 / 2
        want[0] += 2 * lx - mpmath.log(2) if lx > 300 else mpmath.log(q)
        want[1] += 2 if lx > 300 else x * (1 + x) / q
        want[2] += -2 if lx > 300 else -x**2 * (x + x**2 / 2) / q**2
    for g, w in zip(got, want):
        assert abs(g - float(w)) <= 1e-12 * abs(float(w)), (g, w)  # relative: at log alpha -40, C is ~1e-39


@pytest.mark.parametrize("offset", [0.0, 0.3, -0.6, 0.95])
def test_the_newton_alpha_search_finds_brents_minimum_in_a_few_passes(offset, monkeypatch):
    """From a hint within the bracket, Newton's steps reach the minimum the bounded Brent search finds
    (the search before them), to 1e-12 of J+, in a handful of passes over the samples."""
    import props.bound as B
    from props.bound import _prepare, best_log_alpha, exp_l

    rng = np.random.default_rng(11)
    replay = Replay(5)
    for i in range(5):
        plan = SamplingPlan(np.array([0.1 * i, -0.05 * i, 0.0]), np.array([1.0, 0.9, 1.1]))
        xi = draw_gains(plan, 7, i, range(4000))
        costs = np.minimum(np.sum((xi - 0.5) ** 2, axis=1) + rng.gamma(2.0, 0.3, 4000), 10.0)
        replay = replay.push(Batch(plan, xi, costs, costs >= 10.0, 10.0))
    nu = GaussianPolicy(np.array([0.45, -0.2, 0.05]), np.array([0.8, 0.85, 1.0]))
    for kind in ("cost", "collision"):
        _, data, log_l, log_s, undefined = _prepare(nu, replay, 0.025, kind)
        assert undefined is None
        t_brent, j_brent = best_log_alpha(data, log_l, log_s, 0.025)  # no hint: the grid, then Brent
        passes = []
        real = B.psi_derivs_at
        monkeypatch.setattr(B, "psi_derivs_at", lambda *a: passes.append(1) or real(*a))

        def no_brent(*a, **k):
            raise AssertionError("Brent ran: Newton's result was not taken")

        monkeypatch.setattr(B, "minimize_scalar", no_brent)  # the answer must be Newton's
        t, j = best_log_alpha(data, log_l, log_s, 0.025, hint=t_brent + offset)
        monkeypatch.undo()
        assert 1 <= len(passes) <= 8, (kind, len(passes))
        assert j == pytest.approx(j_brent, rel=1e-12) and j <= j_brent * (1 + 1e-12)
        assert t == pytest.approx(t_brent, abs=1e-4)
        assert j == float(data.value(log_l, log_s, t, math.log(1 / 0.025), exp_l(log_l)))  # J+ as reported


def test_the_newton_alpha_search_falls_back_to_brent_where_it_cannot_run(monkeypatch):
    """A Newton step that leaves the bracket (here: every pass answering nonsense) gives way to the
    bounded Brent search, with the same minimum as without a hint."""
    import props.bound as B
    from props.bound import _prepare, best_log_alpha

    replay = _golden_replay()
    nu = GaussianPolicy(np.array([0.1, 0.05]), np.array([0.9, 1.0]))
    _, data, log_l, log_s, _ = _prepare(nu, replay, 0.05, "cost")
    plain = best_log_alpha(data, log_l, log_s, 0.05)
    monkeypatch.setattr(B, "psi_derivs_at", lambda *a: np.array([0.0, 1e300, -1e300]))
    t, j = best_log_alpha(data, log_l, log_s, 0.05, hint=plain[0] + 0.2)
    assert j == pytest.approx(plain[1], rel=1e-9) and t == pytest.approx(plain[0], abs=1e-3)
