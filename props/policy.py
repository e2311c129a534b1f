"""The Gaussian policy nu = (mu, sigma) and the Renyi divergence D2 that the PAC bound needs.

A policy is a diagonal Gaussian over controller gains, xi ~ N(mu, diag sigma^2). The bound of the
seed paper (eq. 5) reweights old samples, and its variance term is exp(D2(nu || nu_i)), finite only
inside a domain (2 sigma_i^2 - sigma^2 > 0). Outside it the divergence is +inf and there is no bound:
`renyi_d2` then raises `DomainError` rather than hand back a number, so no caller can publish a
made-up certificate by accident. `d2_diag` is the vectorized, non-raising form the bound uses: it
returns a mask of where the domain holds next to the values.

Full-covariance Gaussians (CMA-ES's policies, a `SamplingPlan` with an (n, n) factor) get the same
treatment with the matrix domain 2 S_i - S positive definite.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from .sampling import SamplingPlan


class DomainError(ValueError):
    """The Renyi divergence D2(nu || nu_i) is infinite: nu is outside the bound's domain."""


def _as_vector(name: str, value, n: int | None = None) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"GaussianPolicy.{name} must have shape (n,), got {arr.shape}")
    if n is not None and arr.shape != (n,):
        raise ValueError(f"GaussianPolicy.{name} must have shape ({n},) like mu, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.flatnonzero(~np.isfinite(arr)).tolist()
        raise ValueError(f"GaussianPolicy.{name} must be finite, got non-finite entries at {bad}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class GaussianPolicy:
    """nu = (mu, sigma): xi ~ N(mu, diag sigma^2).

    mu: (n,) finite. sigma: (n,) finite, > 0 (standard deviations, not variances).
    Both are stored as read-only float64 copies, so a policy is a value.
    """

    mu: np.ndarray
    sigma: np.ndarray

    def __post_init__(self) -> None:
        mu = _as_vector("mu", self.mu)
        sigma = _as_vector("sigma", self.sigma, mu.shape[0])
        if np.any(sigma <= 0):
            bad = np.flatnonzero(sigma <= 0).tolist()
            raise ValueError(f"GaussianPolicy.sigma must be > 0, got {sigma[bad].tolist()} at {bad}")
        object.__setattr__(self, "mu", mu)
        object.__setattr__(self, "sigma", sigma)

    @property
    def n(self) -> int:
        return int(self.mu.shape[0])

    def __eq__(self, other) -> bool:
        if not isinstance(other, GaussianPolicy):
            return NotImplemented
        return np.array_equal(self.mu, other.mu) and np.array_equal(self.sigma, other.sigma)

    __hash__ = None  # a value with array fields: equal by content, not hashable

    @classmethod
    def from_plan(cls, plan: SamplingPlan) -> "GaussianPolicy":
        """The diagonal policy of a diagonal plan (its antithetic flag only pairs samples)."""
        if not plan.is_diagonal:
            raise ValueError(f"GaussianPolicy.from_plan needs a diagonal plan (factor (n,)), got factor {plan.factor.shape}")
        return cls(plan.mu, plan.factor)

    def to_plan(self, antithetic: bool = False) -> SamplingPlan:
        """The SamplingPlan workers draw from: N(mu, diag sigma^2), optionally in +- pairs."""
        return SamplingPlan(self.mu.copy(), self.sigma.copy(), antithetic=antithetic)

    def sample(self, rng: np.random.Generator | int, m: int) -> np.ndarray:
        """xi: (m, n), i.i.d. from nu. rng: a Generator or an int seed.

        For tests and local experiments: in a run, workers draw with props.sampling.draw_gains so
        that sample j of iteration i does not depend on who draws it.
        """
        if isinstance(rng, (int, np.integer)):
            rng = np.random.default_rng(int(rng))
        if int(m) != m or m < 0:
            raise ValueError(f"sample size m must be an integer >= 0, got {m!r}")
        return self.mu + self.sigma * rng.standard_normal((int(m), self.n))

    def log_pdf(self, xi: np.ndarray) -> np.ndarray:
        """log N(xi | mu, diag sigma^2) for xi: (B, n) -> (B,)."""
        xi = np.atleast_2d(np.asarray(xi, dtype=np.float64))
        if xi.ndim != 2 or xi.shape[1] != self.n:
            raise ValueError(f"xi must have shape (B, {self.n}), got {xi.shape}")
        return self.to_plan().log_pdf(xi)

    def renyi_d2(self, other: "GaussianPolicy | SamplingPlan") -> float:
        """D2(self || other); raises DomainError outside the domain. See `renyi_d2`."""
        return renyi_d2(self, other)


def d2_diag(mu, sigma, mu_i, sigma_i) -> tuple[np.ndarray, np.ndarray]:
    """D2(N(mu, sigma^2) || N(mu_i, sigma_i^2)) for diagonal Gaussians, vectorized over old policies.

    mu, sigma: (n,). mu_i, sigma_i: (L, n) (or (n,)). Returns (d2 (L,), ok (L,) bool): d2 is +inf
    where ok is False, i.e. where some coordinate has u = 2 sigma_i^2 - sigma^2 <= 0.

        D2 = sum_k [ Delta_k^2 / u_k + 2 log sigma_ik - log sigma_k - 0.5 log u_k ],  Delta = mu - mu_i
    """
    mu_i = np.atleast_2d(np.asarray(mu_i, dtype=np.float64))
    sigma_i = np.atleast_2d(np.asarray(sigma_i, dtype=np.float64))
    s = np.asarray(sigma, dtype=np.float64) ** 2
    u = 2.0 * sigma_i**2 - s
    ok = np.all(u > 0, axis=1)
    d2 = np.full(mu_i.shape[0], np.inf)
    if np.any(ok):
        uo = u[ok]
        delta = np.asarray(mu, dtype=np.float64) - mu_i[ok]
        d2[ok] = np.sum(delta**2 / uo + 2.0 * np.log(sigma_i[ok]) - 0.5 * np.log(s) - 0.5 * np.log(uo), axis=1)
    return d2, ok


def _mean_cov(p) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(mu, sigma or None, covariance) of a GaussianPolicy or SamplingPlan."""
    if isinstance(p, GaussianPolicy):
        return p.mu, p.sigma, np.diag(p.sigma**2)
    if isinstance(p, SamplingPlan):
        return p.mu, (p.factor if p.is_diagonal else None), p.covariance
    raise TypeError(f"expected GaussianPolicy or SamplingPlan, got {type(p).__name__}")


def d2_full(mu, cov, mu_i, cov_i) -> float:
    """D2(N(mu, S) || N(mu_i, S_i)) for full covariances; +inf unless U = 2 S_i - S is positive definite.

    mu, mu_i: (n,). cov, cov_i: (n, n) symmetric positive definite.

        D2 = Delta^T U^-1 Delta - 0.5 log|U| - 0.5 log|S| + log|S_i|

    (the diagonal formula is the special case). Cholesky is the positive-definiteness test.
    """
    cov = np.asarray(cov, dtype=np.float64)
    cov_i = np.asarray(cov_i, dtype=np.float64)
    u = 2.0 * cov_i - cov
    try:
        cu = cho_factor(u, lower=True)
        cs = cho_factor(cov, lower=True)
        ci = cho_factor(cov_i, lower=True)
    except LinAlgError:
        return np.inf
    logdet = lambda c: 2.0 * np.sum(np.log(np.diag(c[0])))  # noqa: E731
    delta = np.asarray(mu, dtype=np.float64) - np.asarray(mu_i, dtype=np.float64)
    return float(delta @ cho_solve(cu, delta) - 0.5 * logdet(cu) - 0.5 * logdet(cs) + logdet(ci))


def renyi_d2(p: GaussianPolicy | SamplingPlan, q: GaussianPolicy | SamplingPlan) -> float:
    """D2(p || q) = log E_q[(p/q)^2] for Gaussians p (new policy nu) and q (old policy nu_i).

    Diagonal when both are diagonal, otherwise the full-covariance formula. A plan's antithetic flag
    is ignored: it pairs samples but each is marginally N(mu, F F^T).

    Raises DomainError when the divergence is infinite (2 sigma_i^2 - sigma^2 <= 0 in some coordinate,
    or 2 S_i - S not positive definite): this is the "undefined" the bound reports.
    """
    mu, sigma, cov = _mean_cov(p)
    mu_i, sigma_i, cov_i = _mean_cov(q)
    if mu.shape != mu_i.shape:
        raise ValueError(f"renyi_d2: p.mu has shape {mu.shape} but q.mu has shape {mu_i.shape}")
    if sigma is not None and sigma_i is not None:
        d2, ok = d2_diag(mu, sigma, mu_i, sigma_i)
        if not ok[0]:
            u = 2.0 * sigma_i**2 - sigma**2
            k = int(np.argmin(u))
            raise DomainError(
                f"D2(nu || nu_i) is infinite: 2 sigma_i^2 - sigma^2 = {u[k]:.6g} <= 0 at coordinate {k} "
                f"(sigma={sigma[k]:.6g}, sigma_i={sigma_i[k]:.6g}); the domain is sigma < sqrt(2) sigma_i"
            )
        return float(d2[0])
    d2 = d2_full(mu, cov, mu_i, cov_i)
    if not np.isfinite(d2):
        lam = float(np.linalg.eigvalsh(2.0 * cov_i - cov).min())
        raise DomainError(
            f"D2(nu || nu_i) is infinite: 2 S_i - S is not positive definite (smallest eigenvalue {lam:.6g})"
        )
    return d2
