"""The PAC bound J+ of eq. (5) in torch, for autograd cross-checks of props.bound's analytic gradients.

Imported only by tests and benchmarks: nothing in props/ that a worker or the coordinator loads
imports this module, so torch stays off their import path. Written directly from the formula (no
shared code with props.bound) so the two implementations check each other; diagonal policies and
diagonal batch plans only, float64.
"""
from __future__ import annotations

import math

import torch

from .replay import Replay


def _psi(x: torch.Tensor) -> torch.Tensor:
    """psi(x) = log(1 + x + x^2/2), from log x for stability: logsumexp(0, log x, 2 log x - log 2)."""
    lx = torch.log(x)
    return torch.logsumexp(torch.stack([torch.zeros_like(lx), lx, 2.0 * lx - math.log(2.0)]), dim=0)


def bound_torch(mu: torch.Tensor, log_sigma: torch.Tensor, log_alpha: torch.Tensor, replay: Replay,
                delta: float, kind: str = "cost") -> torch.Tensor:
    """J+(nu, alpha) as a differentiable float64 scalar. mu, log_sigma: (n,). log_alpha: ().

    l_u = J * pi_nu / pi_i per i.i.d. sample, or the pair mean for antithetic batches;
    J+ = 1/(a N) sum psi(a l) + a/(2N) sum_i M_i b_i^2 exp(D2_i) + log(1/delta)/(a N), N = sum_i M_i.
    """
    sigma = torch.exp(log_sigma)
    alpha = torch.exp(log_alpha)
    psi_sum = torch.zeros((), dtype=torch.float64)
    var_sum = torch.zeros((), dtype=torch.float64)
    n_units = 0
    for batch in replay:
        if not batch.plan.is_diagonal:
            raise ValueError("bound_torch supports diagonal batch plans only")
        xi = torch.tensor(batch.xi.copy(), dtype=torch.float64)
        if kind == "cost":
            cost, b = torch.tensor(batch.costs.copy(), dtype=torch.float64), batch.b
        else:
            cost, b = torch.tensor(batch.collided.astype(float), dtype=torch.float64), 1.0
        mu_i = torch.tensor(batch.plan.mu.copy(), dtype=torch.float64)
        sigma_i = torch.tensor(batch.plan.factor.copy(), dtype=torch.float64)
        log_p = torch.distributions.Normal(mu, sigma).log_prob(xi).sum(dim=1)
        log_q = torch.distributions.Normal(mu_i, sigma_i).log_prob(xi).sum(dim=1)
        l = cost * torch.exp(log_p - log_q)
        if batch.plan.antithetic:
            m = batch.M
            pairs = 0.5 * (l[0 : 2 * (m // 2) : 2] + l[1 : 2 * (m // 2) : 2])
            l = torch.cat([pairs, l[2 * (m // 2):]])
        # psi(0) = 0: zero costs add nothing (and log 0 would poison the gradient).
        pos = l[l > 0]
        psi_sum = psi_sum + _psi(alpha * pos).sum()
        u = 2.0 * sigma_i**2 - sigma**2
        d2 = torch.sum((mu - mu_i) ** 2 / u + 2.0 * torch.log(sigma_i) - log_sigma - 0.5 * torch.log(u))
        var_sum = var_sum + l.shape[0] * b**2 * torch.exp(d2)
        n_units += l.shape[0]
    return psi_sum / (alpha * n_units) + alpha / (2.0 * n_units) * var_sum + math.log(1.0 / delta) / (alpha * n_units)
