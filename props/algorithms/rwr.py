"""RWR: reward-weighted regression, episodic, on costs (Deisenroth, Neumann & Peters 2013, sec. 2.4.3).

Update (costs J_j of the newest batch, xi_j ~ nu):

    d_j = exp(-beta (J_j - min_k J_k)),   p_j = d_j / sum_k d_k
    mu' = sum_j p_j xi_j,   sigma'^2 = sum_j p_j (xi_j - mu')^2 / Z     (weighted MLE, base.weighted_mle)

beta is either fixed (config.beta; depends on the cost scale, the paper tuned it by hand) or the
scale-free beta = h / (max J - min J) (config.h, used when beta is None). sigma shrinks
geometrically, so it is floored at config.sigma_floor. Uses only the newest batch.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..replay import Replay
from .base import AlgorithmConfig, DiagonalAlgorithm, DiagState, _require, doc, frozen_array, info_dict, weighted_mle


@dataclass(frozen=True)
class RWRConfig(AlgorithmConfig):
    beta: float | None = doc(None, "fixed inverse temperature on costs; None: scale-free beta = h / (max J - min J)")
    h: float = doc(10.0, "scale-free temperature: beta = h / (max J - min J) when beta is None")
    unbiased: bool = doc(True, "divide the weighted variance by 1 - sum p_j^2 (unbiased; keeps small batches from collapsing sigma) instead of 1")

    def validate(self) -> None:
        super().validate()
        _require(self, "beta", self.beta is None or (np.isfinite(self.beta) and self.beta > 0), "must be None or finite and > 0")
        _require(self, "h", np.isfinite(self.h) and self.h > 0, "must be finite and > 0")
        _require(self, "M", self.M >= 2, "must be >= 2 for a weighted MLE")


@dataclass(frozen=True)
class RWRState(DiagState):
    """iteration, mu (n,), sigma (n,)."""


class RWR(DiagonalAlgorithm):
    name = "rwr"
    config_class = RWRConfig
    state_class = RWRState

    def tell(self, state: RWRState, replay: Replay) -> tuple[RWRState, dict]:
        batch = self._newest(state, replay)
        cfg = self.config
        d = batch.costs - batch.costs.min()
        spread = float(d.max())
        if cfg.beta is not None:
            beta = cfg.beta
        else:
            # All costs equal: nothing to prefer, so uniform weights (beta = 0).
            beta = cfg.h / spread if spread > 0 else 0.0
        log_d = -beta * d
        p = np.exp(log_d - np.logaddexp.reduce(log_d))
        mu, sigma, ess = weighted_mle(batch.xi, p, cfg.unbiased, cfg.sigma_floor)
        new = RWRState(state.iteration + 1, frozen_array(mu), frozen_array(sigma))
        return new, info_dict(**{"rwr/beta": beta, "rwr/ess": ess, "sigma/min": sigma.min(), "sigma/max": sigma.max()})
