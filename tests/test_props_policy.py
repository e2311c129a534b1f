"""GaussianPolicy and the Renyi divergence D2: validation, sampling, density, closed form, domain."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, stats

from props.policy import DomainError, GaussianPolicy, d2_diag, d2_full, renyi_d2
from props.sampling import SamplingPlan


def test_policy_validation_names_the_field_and_shapes():
    with pytest.raises(ValueError, match=r"sigma must have shape \(3,\) like mu, got \(2,\)"):
        GaussianPolicy(np.zeros(3), np.ones(2))
    with pytest.raises(ValueError, match=r"mu must have shape \(n,\), got \(2, 2\)"):
        GaussianPolicy(np.zeros((2, 2)), np.ones(2))
    with pytest.raises(ValueError, match=r"sigma must be > 0"):
        GaussianPolicy(np.zeros(2), np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match=r"mu must be finite.*\[1\]"):
        GaussianPolicy(np.array([0.0, np.nan]), np.ones(2))
    with pytest.raises(ValueError, match=r"sigma must be finite"):
        GaussianPolicy(np.zeros(2), np.array([1.0, np.inf]))


def test_policy_is_an_immutable_value():
    mu = np.zeros(2)
    nu = GaussianPolicy(mu, np.ones(2))
    mu[0] = 5.0  # the caller's array is copied
    assert nu.mu[0] == 0.0
    with pytest.raises(ValueError):
        nu.mu[0] = 1.0
    with pytest.raises(AttributeError):
        nu.mu = np.ones(2)
    assert nu == GaussianPolicy(np.zeros(2), np.ones(2)) and nu != GaussianPolicy(np.zeros(2), 2 * np.ones(2))


def test_sample_is_seeded_and_has_the_policy_moments():
    nu = GaussianPolicy(np.array([1.0, -2.0, 0.5]), np.array([0.5, 2.0, 1.0]))
    a, b = nu.sample(np.random.default_rng(3), 50_000), nu.sample(3, 50_000)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (50_000, 3)
    np.testing.assert_allclose(a.mean(axis=0), nu.mu, atol=4 * 2.0 / math.sqrt(50_000))
    np.testing.assert_allclose(a.std(axis=0), nu.sigma, rtol=0.02)


def test_log_pdf_matches_scipy_and_the_plan():
    nu = GaussianPolicy(np.array([1.0, -2.0]), np.array([0.5, 2.0]))
    xi = nu.sample(0, 7)
    expected = stats.multivariate_normal(nu.mu, np.diag(nu.sigma**2)).logpdf(xi)
    np.testing.assert_allclose(nu.log_pdf(xi), expected, rtol=1e-12)
    np.testing.assert_allclose(nu.to_plan().log_pdf(xi), expected, rtol=1e-12)
    with pytest.raises(ValueError, match=r"xi must have shape \(B, 2\), got \(7, 3\)"):
        nu.log_pdf(np.zeros((7, 3)))


def test_to_plan_and_back():
    nu = GaussianPolicy(np.array([1.0, 2.0]), np.array([0.1, 0.2]))
    plan = nu.to_plan(antithetic=True)
    assert plan.antithetic and plan.is_diagonal
    np.testing.assert_array_equal(plan.factor, nu.sigma)
    back = GaussianPolicy.from_plan(plan)
    np.testing.assert_array_equal(back.mu, nu.mu)
    with pytest.raises(ValueError, match="diagonal plan"):
        GaussianPolicy.from_plan(SamplingPlan(np.zeros(2), np.eye(2)))


def _d2_1d_by_quadrature(mu, s, mu_i, s_i):
    """log of the integral of p^2 / q over the real line, 1-D, by adaptive quadrature."""
    p = stats.norm(mu, s)
    q = stats.norm(mu_i, s_i)
    f = lambda x: math.exp(2 * p.logpdf(x) - q.logpdf(x))  # noqa: E731
    lo, hi = min(mu, mu_i) - 40 * max(s, s_i), max(mu, mu_i) + 40 * max(s, s_i)
    val, _ = integrate.quad(f, lo, hi, points=[mu, mu_i], limit=400, epsabs=0, epsrel=1e-11)
    return math.log(val)


@settings(max_examples=40, deadline=None)
@given(
    mu=st.floats(-2, 2), mu_i=st.floats(-2, 2), sigma_i=st.floats(0.2, 3.0),
    ratio=st.floats(0.2, 1.3),  # sigma / sigma_i, inside the domain (< sqrt 2)
)
def test_d2_closed_form_matches_quadrature(mu, mu_i, sigma_i, ratio):
    sigma = ratio * sigma_i
    d2, ok = d2_diag(np.array([mu]), np.array([sigma]), np.array([[mu_i]]), np.array([[sigma_i]]))
    assert ok[0]
    assert d2[0] == pytest.approx(_d2_1d_by_quadrature(mu, sigma, mu_i, sigma_i), rel=1e-7, abs=1e-9)


def test_d2_of_diagonal_gaussians_is_the_sum_over_coordinates_and_zero_at_equality():
    nu = GaussianPolicy(np.array([0.3, -0.1, 1.0]), np.array([0.9, 1.1, 0.5]))
    nu_i = GaussianPolicy(np.array([0.0, 0.2, 0.8]), np.array([1.0, 1.0, 0.6]))
    per = [renyi_d2(GaussianPolicy(nu.mu[[k]], nu.sigma[[k]]), GaussianPolicy(nu_i.mu[[k]], nu_i.sigma[[k]])) for k in range(3)]
    assert renyi_d2(nu, nu_i) == pytest.approx(sum(per), rel=1e-13)
    assert renyi_d2(nu, nu) == pytest.approx(0.0, abs=1e-14)
    assert renyi_d2(nu, nu_i) > 0


@pytest.mark.parametrize("ratio", [0.6, 1.0, 1.1])
def test_exp_d2_equals_monte_carlo_second_moment_of_the_likelihood_ratio(ratio):
    # E_{nu_i}[(pi_nu / pi_nu_i)^2] = exp(D2). The MC estimator has finite variance only for
    # sigma < (2/sqrt 3) sigma_i ~ 1.155 sigma_i, so the ratios stay below that.
    rng = np.random.default_rng(11)
    nu_i = GaussianPolicy(np.array([0.0, 0.5]), np.array([1.0, 0.7]))
    nu = GaussianPolicy(np.array([0.3, 0.4]), ratio * nu_i.sigma)
    xi = nu_i.sample(rng, 400_000)
    w2 = np.exp(2.0 * (nu.log_pdf(xi) - nu_i.log_pdf(xi)))
    se = w2.std() / math.sqrt(w2.size)
    assert abs(w2.mean() - math.exp(renyi_d2(nu, nu_i))) < 5 * se


def test_d2_domain_edge_finite_just_inside_undefined_at_and_outside():
    sigma_i = np.array([0.7, 1.3])
    mu = np.array([0.1, -0.2])
    # Walk sigma_0 to the float64 edge of u = 2 sigma_i^2 - sigma^2 > 0.
    s = math.sqrt(2.0) * sigma_i[0]
    while 2.0 * sigma_i[0] ** 2 - s**2 > 0:
        s = np.nextafter(s, np.inf)
    while 2.0 * sigma_i[0] ** 2 - s**2 <= 0:
        s = np.nextafter(s, 0.0)
    inside = np.array([s, 1.0])
    at = np.array([np.nextafter(s, np.inf), 1.0])
    assert 2.0 * sigma_i[0] ** 2 - at[0] ** 2 <= 0
    q = GaussianPolicy(np.zeros(2), sigma_i)
    d_inside = renyi_d2(GaussianPolicy(mu, inside), q)
    assert math.isfinite(d_inside) and d_inside > 10  # D2 -> inf at the boundary
    with pytest.raises(DomainError, match=r"2 sigma_i\^2 - sigma\^2 = .* <= 0 at coordinate 0"):
        renyi_d2(GaussianPolicy(mu, at), q)
    with pytest.raises(DomainError, match="coordinate 1"):
        renyi_d2(GaussianPolicy(mu, np.array([0.5, 1.5 * 1.3])), q)
    d2, ok = d2_diag(mu, at, np.zeros((2, 2)), np.stack([sigma_i, 2 * sigma_i]))
    assert ok.tolist() == [False, True] and d2[0] == np.inf and math.isfinite(d2[1])


def _random_spd(rng, n, scale=1.0):
    a = rng.standard_normal((n, n))
    return scale * (a @ a.T / n + 0.5 * np.eye(n))


def test_full_covariance_d2_reduces_to_the_diagonal_formula():
    nu = GaussianPolicy(np.array([0.3, -0.1, 1.0]), np.array([0.9, 1.1, 0.5]))
    nu_i = GaussianPolicy(np.array([0.0, 0.2, 0.8]), np.array([1.0, 1.0, 0.6]))
    full = d2_full(nu.mu, np.diag(nu.sigma**2), nu_i.mu, np.diag(nu_i.sigma**2))
    assert full == pytest.approx(renyi_d2(nu, nu_i), rel=1e-12)
    # and through plans with (n, n) Cholesky factors
    p = SamplingPlan(nu.mu, np.diag(nu.sigma))
    assert renyi_d2(p, nu_i) == pytest.approx(full, rel=1e-12)


def test_full_covariance_d2_matches_monte_carlo():
    rng = np.random.default_rng(5)
    n = 3
    cov_i = _random_spd(rng, n)
    cov = 0.8 * cov_i + 0.05 * _random_spd(rng, n)
    mu_i, mu = np.zeros(n), np.array([0.2, -0.1, 0.15])
    plan = SamplingPlan(mu, np.linalg.cholesky(cov))
    plan_i = SamplingPlan(mu_i, np.linalg.cholesky(cov_i))
    xi = rng.multivariate_normal(mu_i, cov_i, size=400_000)
    w2 = np.exp(2.0 * (plan.log_pdf(xi) - plan_i.log_pdf(xi)))
    se = w2.std() / math.sqrt(w2.size)
    assert abs(w2.mean() - math.exp(renyi_d2(plan, plan_i))) < 5 * se


def test_full_covariance_domain_is_positive_definiteness_not_the_diagonal():
    cov_i = np.array([[1.0, 0.9], [0.9, 1.0]])
    # Same variances as cov_i (diagonal test would pass) but the opposite correlation:
    # 2 cov_i - cov = [[1, 2.7], [2.7, 1]] is indefinite.
    cov = np.array([[1.0, -0.9], [-0.9, 1.0]])
    assert d2_full(np.zeros(2), cov, np.zeros(2), cov_i) == np.inf
    with pytest.raises(DomainError, match="2 S_i - S is not positive definite"):
        renyi_d2(SamplingPlan(np.zeros(2), np.linalg.cholesky(cov)), SamplingPlan(np.zeros(2), np.linalg.cholesky(cov_i)))
    assert math.isfinite(d2_full(np.zeros(2), 0.5 * cov_i, np.zeros(2), cov_i))
