"""REPS: relative entropy policy search, episodic (Peters, Muelling & Altun 2010; survey sec. 2.4.2).

Update (costs J_j of the newest batch, xi_j ~ nu, d_j = J_j - min J):

    g(eta) = eta eps - min J + eta log( (1/M) sum_j exp(-d_j / eta) )       (the dual, convex in eta > 0)
    eta*   = argmin g,   p_j ∝ exp(-d_j / eta*),   then the weighted MLE of base.weighted_mle

At eta* the weights satisfy KL(p || uniform) = sum_j p_j log(M p_j) = eps exactly: the new sample
distribution is eps away from the old one. The MEAN inside the log matters (a sum would shift eps
by log M). eta* is the root of g'(eta) = eps + log mean exp(-d/eta) + E_p[d] / eta, found by brentq
on log eta. eps must be < log M (the KL of the greedy weights); with ties at the minimum the bound
is log(M / ties), and above it the constraint is slack: the weights are uniform over the minima.
sigma is floored at config.sigma_floor. Uses only the newest batch.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq
from scipy.special import logsumexp

from ..replay import Replay
from .base import AlgorithmConfig, DiagonalAlgorithm, DiagState, _require, doc, frozen_array, info_dict, weighted_mle


@dataclass(frozen=True)
class REPSConfig(AlgorithmConfig):
    eps: float = doc(0.5, "KL bound between successive sample distributions (typ. 0.1 to 1; must be < log M)")
    unbiased: bool = doc(True, "divide the weighted variance by 1 - sum p_j^2 (unbiased; keeps small batches from collapsing sigma) instead of 1")

    def validate(self) -> None:
        super().validate()
        _require(self, "M", self.M >= 2, "must be >= 2 for a weighted MLE")
        _require(self, "eps", np.isfinite(self.eps) and 0 < self.eps < math.log(self.M),
                 f"must be in (0, log M) = (0, {math.log(self.M):.4g})")


def dual_gradient(log_eta: float, d: np.ndarray, eps: float) -> float:
    """g'(eta) = eps + log mean exp(-d/eta) + E_p[d]/eta (d: (M,) >= 0)."""
    eta = math.exp(log_eta)
    a = -d / eta
    log_z = logsumexp(a) - math.log(d.size)
    p = np.exp(a - logsumexp(a))
    return eps + log_z + float(p @ d) / eta


def reps_weights(costs: np.ndarray, eps: float) -> tuple[np.ndarray, float]:
    """(p (M,), eta*) for the REPS dual; eta* = 0 when the KL constraint cannot bind (ties).

    Solved on d / max d (the weights depend on d / eta only), so any cost scale, down to
    subnormal spreads, gives the same well-conditioned root problem on log eta in [-704, 704].
    """
    d = np.asarray(costs, dtype=np.float64) - np.min(costs)
    m = d.size
    top = float(d.max())
    if top == 0.0:
        return np.full(m, 1.0 / m), math.inf
    d = d / top
    lo, hi = -8.0, 8.0
    while dual_gradient(hi, d, eps) <= 0 and hi < 704.0:
        hi += 8.0
    while dual_gradient(lo, d, eps) >= 0 and lo > -704.0:
        lo -= 8.0
    if dual_gradient(lo, d, eps) >= 0:
        # Even near eta = 0 the KL stays below eps: the constraint is slack, greedy weights.
        ties = d == 0
        return ties / ties.sum(), 0.0
    log_eta = brentq(dual_gradient, lo, hi, args=(d, eps), xtol=1e-14, rtol=1e-14, maxiter=500)
    a = -d / math.exp(log_eta)
    return np.exp(a - logsumexp(a)), math.exp(log_eta) * top


@dataclass(frozen=True)
class REPSState(DiagState):
    """iteration, mu (n,), sigma (n,)."""


class REPS(DiagonalAlgorithm):
    name = "reps"
    config_class = REPSConfig
    state_class = REPSState

    def tell(self, state: REPSState, replay: Replay) -> tuple[REPSState, dict]:
        batch = self._newest(state, replay)
        cfg = self.config
        p, eta = reps_weights(batch.costs, cfg.eps)
        kl = float(np.sum(p[p > 0] * np.log(batch.M * p[p > 0])))
        mu, sigma, ess = weighted_mle(batch.xi, p, cfg.unbiased, cfg.sigma_floor)
        new = REPSState(state.iteration + 1, frozen_array(mu), frozen_array(sigma))
        return new, info_dict(**{"reps/eta": eta, "reps/kl": kl, "reps/ess": ess, "sigma/min": sigma.min(), "sigma/max": sigma.max()})
