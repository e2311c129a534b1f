"""PROPS: PAC robust policy search ("Robust Policy Search with Applications to Safe Vehicle Navigation",
ICRA 2017: eq. 6 and sec. III-A).

Update: the new policy minimizes the PAC bound of eq. (5) over the last L batches, jointly with alpha:

    nu_{i+1} = argmin_nu min_{alpha > 0} J+(nu, alpha)
    J+(nu, a) = 1/(a L M) sum_ij psi(a l_ij(nu)) + a/(2L) sum_i b_i^2 exp(D2(nu || nu_i)) + log(1/delta)/(a L M)

(props.bound), with the domain of D2 (sigma_k < sqrt(2) sigma_ik for every batch i) enforced.

How (algorithms reference, "Choosing alpha and optimizing"):
- Whitened around the current policy nu_c = (mu_c, sigma_c): mu = mu_c + sigma_c u,
  sigma = sigma_c exp(v). Without it the first line search moves mu too far, the weights overflow
  and L-BFGS stops after one step.
- Box constraints: |u_k| <= mu_step, log(sigma_floor / sigma_ck) <= v_k <= log(margin sqrt(2)
  min_i sigma_ik / sigma_ck) with margin = 0.99, so every iterate is inside the domain; log alpha in a
  wide box around the closed-form seed.
- L-BFGS-B (scipy) over (u, v, log alpha) in float64 with the analytic gradients of sec. III-A
  (BoundData.value_and_grad, checked against torch autograd and finite differences in the tests),
  on J+ / max_i b_i so the tolerances are scale-free. Warm start: u = v = 0 (the current policy,
  which is the previous optimum) and the previous alpha.
- The certified value is then J+ at nu_{i+1} with alpha re-minimized by the 1-D search of
  props.bound (never above the optimizer's own value).

PROPS needs diagonal batch plans in its window (its own batches are). Its plan is i.i.d.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from ..bound import best_log_alpha, seed_alpha, window_data
from ..replay import Replay
from ..sampling import SamplingPlan
from .base import AlgorithmConfig, DiagonalAlgorithm, DiagState, _require, doc, frozen_array, info_dict


@dataclass(frozen=True)
class PROPSConfig(AlgorithmConfig):
    mu_step: float = doc(3.0, "trust region of the mean: |mu_k - mu_ck| <= mu_step * sigma_ck per update")
    sigma_margin: float = doc(0.99, "sigma_k <= sigma_margin * sqrt(2) * min_i sigma_ik keeps D2 finite")
    max_iter: int = doc(200, "L-BFGS-B iteration limit per update")
    gtol: float = doc(1e-7, "L-BFGS-B projected-gradient tolerance on J+ / max b")
    ftol: float = doc(1e-10, "L-BFGS-B relative decrease tolerance")

    def validate(self) -> None:
        super().validate()
        _require(self, "mu_step", math.isfinite(self.mu_step) and self.mu_step > 0, "must be finite and > 0")
        _require(self, "sigma_margin", 0.0 < self.sigma_margin < 1.0, "must be in (0, 1)")
        _require(self, "max_iter", self.max_iter >= 1, "must be >= 1")
        _require(self, "gtol", math.isfinite(self.gtol) and self.gtol > 0, "must be finite and > 0")
        _require(self, "ftol", math.isfinite(self.ftol) and self.ftol > 0, "must be finite and > 0")


@dataclass(frozen=True)
class PROPSState(DiagState):
    """iteration, mu (n,), sigma (n,); alpha and bound: the alpha and J+ value certified at the last
    update (None before the first)."""

    alpha: float | None = None
    bound: float | None = None


@dataclass(frozen=True)
class PROPSStep:
    """The result of one bound minimization: the new policy, alpha, the certified J+ and the optimizer's
    iterations, evaluations and whether it reported convergence."""

    mu: np.ndarray
    sigma: np.ndarray
    alpha: float
    bound: float
    iterations: int
    evaluations: int
    converged: bool
    bound_start: float


def minimize_bound(replay: Replay, mu_c, sigma_c, config: PROPSConfig, alpha0: float | None = None) -> PROPSStep:
    """Minimize J+(nu, alpha) over the replay, whitened around nu_c = (mu_c (n,), sigma_c (n,))."""
    data = window_data(replay, "cost")
    if data.L == 0:
        raise ValueError("PROPS needs at least one batch in the replay")
    if not data.diagonal:
        raise ValueError("PROPS needs diagonal batch plans in its window (got a full-covariance batch)")
    mu_c = np.asarray(mu_c, dtype=np.float64)
    sigma_c = np.asarray(sigma_c, dtype=np.float64)
    n = mu_c.size
    log_inv_delta = math.log(1.0 / config.delta)
    scale = float(data.b.max())

    v_hi = np.log(config.sigma_margin * math.sqrt(2.0) * data.sigma_i.min(axis=0) / sigma_c)
    # Where the floor and the domain disagree the domain wins: a bound must stay defined.
    v_lo = np.minimum(np.log(config.sigma_floor / sigma_c), v_hi)
    # Start at the current policy, pulled inside the domain if a foreign batch put it outside.
    v0 = np.clip(np.zeros(n), v_lo, v_hi)
    d2_0, reason = data.d2(SamplingPlan(mu_c, sigma_c * np.exp(v0)))
    if reason is not None:
        raise RuntimeError(f"PROPS: the start point left the domain: {reason}")
    # alpha's box: wide around the seed at the start; at fixed nu the optimum is >= its seed.
    la_seed = math.log(seed_alpha(float(np.logaddexp.reduce(data.log_mb2 + d2_0)), config.delta))
    la_lo, la_hi = la_seed - 30.0, la_seed + 30.0
    la0 = la_seed if alpha0 is None else min(max(math.log(alpha0), la_lo), la_hi)

    bounds = [(-config.mu_step, config.mu_step)] * n + list(zip(v_lo, v_hi)) + [(la_lo, la_hi)]

    last: list = [None, None]  # (x as bytes, its result): L-BFGS-B's first point is x0, evaluated just before

    def objective(x):
        key = np.asarray(x, dtype=np.float64).tobytes()
        if last[0] != key:  # a pass over every sample of the window (M = 30000, L = 20: 9 ms)
            u, v, la = x[:n], x[n:2 * n], x[2 * n]
            value, g_mu, g_ls, g_la = data.value_and_grad(mu_c + sigma_c * u, sigma_c * np.exp(v), la, log_inv_delta, extend=True)
            last[:] = key, (value / scale, np.concatenate([sigma_c * g_mu, g_ls, [g_la]]) / scale)
        value, grad = last[1]
        return value, grad.copy()

    x0 = np.concatenate([np.zeros(n), v0, [la0]])
    f0 = objective(x0)[0]
    res = minimize(objective, x0, jac=True, method="L-BFGS-B", bounds=bounds,
                   options={"maxiter": config.max_iter, "gtol": config.gtol, "ftol": config.ftol})
    x = res.x if res.fun <= f0 else x0
    mu = mu_c + sigma_c * x[:n]
    sigma = sigma_c * np.exp(x[n:2 * n])
    # Certify nu*: alpha re-minimized exactly (1-D), no linear extension.
    plan = SamplingPlan(mu, sigma)
    d2, reason = data.d2(plan)
    if reason is not None:  # the box keeps every iterate inside the domain: this is a bug
        raise RuntimeError(f"PROPS: the optimizer left the domain: {reason}")
    log_s = float(np.logaddexp.reduce(data.log_mb2 + d2))
    # The optimizer's own alpha is the hint: the 1-D search then needs a dozen evaluations, not 45.
    la, value = best_log_alpha(data, data.log_l(plan), log_s, config.delta, hint=float(x[2 * n]))
    return PROPSStep(mu, sigma, math.exp(la), float(value), int(res.nit), int(res.nfev), bool(res.success), float(f0 * scale))


class PROPS(DiagonalAlgorithm):
    """PROPS behind ask/tell. tell's info: "bound" (J+ certified for the new policy on this window
    at config.delta: the paper's predicted bound, to compare with the next batch's mean cost),
    "alpha", "props/bound_start" (J+ of the old policy at the previous alpha on this window),
    "optimizer/iterations", "optimizer/evaluations", "optimizer/converged", "sigma/min", "sigma/max"."""

    name = "props"
    config_class = PROPSConfig
    state_class = PROPSState

    def tell(self, state: PROPSState, replay: Replay, lagged: bool = False) -> tuple[PROPSState, dict]:
        """lagged: the replay ends one batch before the one plan(state) draws (pipeline_depth 1). The
        update does not need it to end there: the bound weighs every batch by its own policy, and the
        state is only the search's starting point (mu, sigma, alpha)."""
        if lagged:
            self._full(replay)
        else:
            self._newest(state, replay)
        step = minimize_bound(replay.window(self.config.L), state.mu, state.sigma, self.config, state.alpha)
        new = PROPSState(state.iteration + 1, frozen_array(step.mu), frozen_array(step.sigma), step.alpha, step.bound)
        return new, info_dict(**{
            "bound": step.bound, "alpha": step.alpha, "props/bound_start": step.bound_start,
            "optimizer/iterations": step.iterations, "optimizer/evaluations": step.evaluations,
            "optimizer/converged": step.converged, "sigma/min": step.sigma.min(), "sigma/max": step.sigma.max(),
        })
