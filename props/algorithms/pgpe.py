"""PGPE: policy gradients with parameter-based exploration, symmetric sampling (Sehnke et al. 2010).

The plan is antithetic: samples 2k, 2k+1 are mu + e_k and mu - e_k with e_k ~ N(0, sigma^2), exactly
as props.sampling.draw_gains pairs them. Rewards r = -J. Per pair:

    r_T = (r+ - r-) / 2,   r_S = (r+ + r-) / 2 - b            (b: the reward baseline)
    mu    <- mu    + lr_mu    mean_k( r_T,k e_k )
    sigma <- sigma + lr_sigma mean_k( r_S,k (e_k^2 - sigma^2) / sigma )
    b     <- 0.9 b + 0.1 mean_k( (r+ + r-) / 2 )

With normalize=True (PyBrain's PGPE; the default) r_T is divided by 2m - r+ - r- and r_S by
m - b, where m is the best reward seen so far, which makes the steps scale-free. Choices where the
papers are silent: b starts at the first batch's mean reward (so the first sigma step is centred);
each sigma step is limited to a factor in [1 - max_sigma_change, 1 + max_sigma_change] and floored
at sigma_floor, which keeps sigma positive. M must be even (whole pairs).

For the bound, each antithetic pair counts as one sample (props.bound): the pair is not two
independent draws.

Identity (tested): for a linear cost J = c . xi, mean_k(e_k r_T,k) = -mean_k(e_k e_k^T) c,
whose expectation is -sigma^2 c.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..replay import Replay
from .base import AlgorithmConfig, DiagonalAlgorithm, DiagState, _require, doc, frozen_array, info_dict


@dataclass(frozen=True)
class PGPEConfig(AlgorithmConfig):
    lr_mu: float = doc(1.0, "step size of the mean update")
    lr_sigma: float = doc(0.2, "step size of the sigma update")
    baseline_decay: float = doc(0.9, "b <- decay b + (1 - decay) mean pair reward")
    normalize: bool = doc(True, "PyBrain's reward normalization by the best reward seen (scale-free steps)")
    max_sigma_change: float = doc(0.5, "largest relative change of any sigma_k in one step (keeps sigma > 0)")

    def validate(self) -> None:
        super().validate()
        _require(self, "M", self.M >= 2 and self.M % 2 == 0, "must be even and >= 2 (symmetric pairs)")
        _require(self, "lr_mu", np.isfinite(self.lr_mu) and self.lr_mu > 0, "must be finite and > 0")
        _require(self, "lr_sigma", np.isfinite(self.lr_sigma) and self.lr_sigma >= 0, "must be finite and >= 0")
        _require(self, "baseline_decay", 0.0 <= self.baseline_decay < 1.0, "must be in [0, 1)")
        _require(self, "max_sigma_change", 0.0 < self.max_sigma_change < 1.0, "must be in (0, 1)")


@dataclass(frozen=True)
class PGPEState(DiagState):
    """iteration, mu (n,), sigma (n,), baseline b (reward) and best reward m (None before the first batch)."""

    baseline: float | None = None
    best: float | None = None


def symmetric_pairs(xi: np.ndarray, costs: np.ndarray, mu: np.ndarray):
    """(e (M/2, n), r_plus (M/2,), r_minus (M/2,)) from an antithetic batch in sample-index order."""
    e = xi[0::2] - mu
    return e, -costs[0::2], -costs[1::2]


class PGPE(DiagonalAlgorithm):
    name = "pgpe"
    config_class = PGPEConfig
    state_class = PGPEState
    antithetic = True  # symmetric sampling: samples 2k, 2k + 1 are mu + e_k, mu - e_k

    def tell(self, state: PGPEState, replay: Replay) -> tuple[PGPEState, dict]:
        batch = self._newest(state, replay)
        cfg = self.config
        mu, sigma = state.mu, state.sigma
        e, r_plus, r_minus = symmetric_pairs(batch.xi, batch.costs, mu)
        r_mean = 0.5 * (r_plus + r_minus)
        baseline = float(r_mean.mean()) if state.baseline is None else state.baseline
        best = float(max(r_plus.max(), r_minus.max(), -np.inf if state.best is None else state.best))
        r_t = 0.5 * (r_plus - r_minus)
        r_s = r_mean - baseline
        if cfg.normalize:
            # m >= r+, r- and m >= b, so both denominators are >= 0; 0 means no signal.
            den_t = 2.0 * best - r_plus - r_minus
            r_t = np.divide(r_t, den_t, out=np.zeros_like(r_t), where=den_t > 0)
            den_s = best - baseline
            r_s = r_s / den_s if den_s > 0 else np.zeros_like(r_s)
        grad_mu = r_t @ e / e.shape[0]
        grad_sigma = r_s @ ((e * e - sigma * sigma) / sigma) / e.shape[0]
        new_mu = mu + cfg.lr_mu * grad_mu
        step = cfg.lr_sigma * grad_sigma
        new_sigma = np.clip(sigma + step, (1.0 - cfg.max_sigma_change) * sigma, (1.0 + cfg.max_sigma_change) * sigma)
        new_sigma = np.maximum(new_sigma, cfg.sigma_floor)
        new_baseline = cfg.baseline_decay * baseline + (1.0 - cfg.baseline_decay) * float(r_mean.mean())
        new = PGPEState(state.iteration + 1, frozen_array(new_mu), frozen_array(new_sigma), new_baseline, best)
        return new, info_dict(**{
            "pgpe/baseline": new_baseline, "pgpe/best": best,
            "pgpe/grad_mu_norm": np.linalg.norm(grad_mu), "sigma/min": new_sigma.min(), "sigma/max": new_sigma.max(),
        })
