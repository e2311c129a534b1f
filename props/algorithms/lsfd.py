"""LSFD: least-squares finite differences (survey: Deisenroth, Neumann & Peters 2013, sec. 2.2.1).

Perturbations dxi_j = xi_j - mu with xi_j ~ N(mu, sigma^2) (the plan). A ridge least-squares fit of
the costs on [1, dxi_j] gives (J(mu), g), the local value and gradient:

    [J0, g] = argmin sum_j (J_j - J0 - g . dxi_j)^2 + ridge |g|^2      (the intercept is not penalized)
    mu <- mu - step |sigma| g / |g|

a step of fixed length step * |sigma| along the estimated descent direction. sigma does not adapt:
it follows the user's schedule sigma_i = sigma_0 decay^i (decay = 1: fixed), floored at sigma_floor
(that the user must choose it is the seed paper's point against LSFD). Needs M >= n + 1. The fit is
scipy.linalg.lstsq on the ridge-augmented system. Uses only the newest batch.

Identity (tested): for an affine cost J = J0 + c . xi the fit recovers J(mu) and g = c exactly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lstsq

from ..replay import Replay
from .base import AlgorithmConfig, DiagonalAlgorithm, DiagState, _require, doc, frozen_array, info_dict


@dataclass(frozen=True)
class LSFDConfig(AlgorithmConfig):
    step: float = doc(0.5, "mean step length in units of |sigma| (Euclidean norm of the sigma vector)")
    sigma_decay: float = doc(0.96, "sigma schedule: sigma_i = sigma_0 * sigma_decay^i (1.0 keeps sigma fixed)")
    ridge: float = doc(1e-9, "ridge penalty on the gradient coefficients, relative to the scale of the design")

    def validate(self) -> None:
        super().validate()
        _require(self, "step", np.isfinite(self.step) and self.step > 0, "must be finite and > 0")
        _require(self, "sigma_decay", 0.0 < self.sigma_decay <= 1.0, "must be in (0, 1]")
        _require(self, "ridge", np.isfinite(self.ridge) and self.ridge >= 0, "must be finite and >= 0")


def fit_gradient(dxi: np.ndarray, costs: np.ndarray, ridge: float) -> tuple[float, np.ndarray]:
    """(J0, g (n,)) of the ridge fit J ~ J0 + g . dxi. dxi: (M, n), costs: (M,)."""
    m, n = dxi.shape
    design = np.hstack([np.ones((m, 1)), dxi])
    if ridge > 0:
        # ridge relative to the design's scale, so it means the same whatever sigma is.
        lam = ridge * float(np.mean(dxi * dxi)) * m
        design = np.vstack([design, np.hstack([np.zeros((n, 1)), np.sqrt(lam) * np.eye(n)])])
        costs = np.concatenate([costs, np.zeros(n)])
    coef = lstsq(design, costs)[0]
    return float(coef[0]), coef[1:]


@dataclass(frozen=True)
class LSFDState(DiagState):
    """iteration, mu (n,), sigma (n,) (= sigma_0 decay^iteration, floored)."""

    sigma0: np.ndarray | None = None


class LSFD(DiagonalAlgorithm):
    name = "lsfd"
    config_class = LSFDConfig
    state_class = LSFDState

    def init(self, mu0, sigma0) -> LSFDState:
        mu, sigma = self._initial(mu0, sigma0)
        if self.config.M < mu.size + 1:
            raise ValueError(f"LSFDConfig.M = {self.config.M} must be >= n + 1 = {mu.size + 1} for the least-squares fit")
        return LSFDState(0, mu, sigma, sigma)

    def _check_state(self, state: LSFDState) -> None:
        super()._check_state(state)
        s0 = state.sigma0
        if s0 is None or s0.shape != state.mu.shape or np.any(s0 <= 0):
            raise ValueError(f"lsfd state: sigma0 must be > 0 with shape {state.mu.shape} like mu, got "
                             f"{None if s0 is None else s0.shape}")

    def tell(self, state: LSFDState, replay: Replay) -> tuple[LSFDState, dict]:
        batch = self._newest(state, replay)
        cfg = self.config
        j0, g = fit_gradient(batch.xi - state.mu, batch.costs, cfg.ridge)
        g_norm = float(np.linalg.norm(g))
        mu = state.mu - cfg.step * np.linalg.norm(state.sigma) * g / g_norm if g_norm > 0 else state.mu
        it = state.iteration + 1
        sigma = np.maximum(state.sigma0 * cfg.sigma_decay**it, cfg.sigma_floor)
        new = LSFDState(it, frozen_array(mu), frozen_array(sigma), state.sigma0)
        return new, info_dict(**{"lsfd/J_mu": j0, "lsfd/grad_norm": g_norm, "sigma/min": sigma.min(), "sigma/max": sigma.max()})
