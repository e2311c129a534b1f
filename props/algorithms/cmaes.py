"""CMA-ES through pycma (Hansen 2016, "The CMA Evolution Strategy: A Tutorial"), full or separable.

The modern reference a user would pick instead of PROPS. pycma does the whole update (rank-based
recombination, cumulative step-size adaptation, rank-one and rank-mu covariance updates; with
separable=True, CMA_diagonal, a diagonal covariance); nothing of it is rewritten here. popsize = M.

The ask/tell split across machines: pycma's ask is never used to draw samples. The plan publishes
pycma's own sampling distribution, N(m, sigma^2 diag(s) C diag(s)) with m the mean, sigma the step
size, s pycma's coordinate scaling (CMA_stds = sigma0) and C the covariance as its sampler holds it
(after the lazy eigendecomposition update pycma would do before sampling): the full variant as the
lower-triangular Cholesky factor, the separable one as a diagonal sigma. Workers draw from it; tell
passes pycma exactly those solutions (check_points=False: they are genuine samples of its
distribution, so pycma's repair of "injected" solutions must not clip them) and their costs.

Determinism: pycma holds no randomness we use. Before each plan we call es.ask(1) with a zero
`randn` only so pycma runs its pre-sampling bookkeeping (eigen update, the told-flag); it draws
nothing and never touches numpy's global generator (seed=nan). The same samples therefore give the
same states on any machine. Immutability: the state holds the pickled pycma object (bytes); tell
unpickles a private copy. (The bytes also hold pycma's wall-clock timer, so two identical runs
give equal plans and states but not byte-identical pickles.) Rank-based, so the cost scale does not matter. sigma_floor is pycma's
minstd. The PAC bound of the full variant uses the full-covariance D2 (props.policy.d2_full).
"""
from __future__ import annotations

import pickle
import warnings
from dataclasses import dataclass

import numpy as np

from ..replay import Replay
from ..sampling import SamplingPlan
from .base import Algorithm, AlgorithmConfig, _require, doc, frozen_array, info_dict


def _zero_randn(lam: int, n: int) -> np.ndarray:
    """pycma's randn option: ask(1) only runs bookkeeping, so it must draw nothing."""
    return np.zeros((lam, n))


@dataclass(frozen=True)
class CMAESConfig(AlgorithmConfig):
    separable: bool = doc(False, "diagonal covariance (pycma CMA_diagonal, sep-CMA-ES) instead of full")

    def validate(self) -> None:
        super().validate()
        _require(self, "M", self.M >= 4, "must be >= 4 (pycma's population size)")


@dataclass(frozen=True)
class CMAESState:
    """iteration, es: the pickled pycma CMAEvolutionStrategy, and its sampling distribution
    mu (n,), factor (n,) (separable) or (n, n) lower triangular (full)."""

    iteration: int
    es: bytes
    mu: np.ndarray
    factor: np.ndarray


class CMAES(Algorithm):
    name = "cmaes"
    config_class = CMAESConfig

    def init(self, mu0, sigma0) -> CMAESState:
        import cma

        mu, sigma = self._initial(mu0, sigma0)
        opts = {
            "popsize": self.config.M,
            "CMA_stds": sigma.tolist(),
            "CMA_diagonal": bool(self.config.separable),
            "minstd": self.config.sigma_floor,
            "randn": _zero_randn,
            "seed": np.nan,
            "verbose": -9,
            "verb_disp": 0,
            "verb_log": 0,  # pycma would otherwise write outcmaes/ files
            "verb_time": False,
        }
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            es = cma.CMAEvolutionStrategy(mu.tolist(), 1.0, opts)
        if not es.gp.isidentity:
            raise RuntimeError("pycma's genotype-phenotype map is not the identity; the plan would not match it")
        return self._state(0, es)

    def _state(self, iteration: int, es) -> CMAESState:
        es.ask(1)  # pycma's pre-sampling bookkeeping, see the module docstring
        scale = es.sigma * np.asarray(es.sigma_vec.scaling, dtype=np.float64) * np.ones(es.N)
        if self.config.separable:
            std = np.asarray(getattr(es.sm, "standard_deviations", 1.0), dtype=np.float64) * np.ones(es.N)
            factor = scale * std
        else:
            a = scale[:, None] * (es.sm.B * es.sm.D)  # x = m + a z, z ~ N(0, I), as pycma samples
            r = np.linalg.qr(a.T, mode="r")  # a a^T = r^T r: the Cholesky factor without forming a a^T
            factor = np.tril(r.T * np.sign(np.diag(r)))
        return CMAESState(iteration, pickle.dumps(es), frozen_array(es.mean), frozen_array(factor))

    def plan(self, state: CMAESState) -> SamplingPlan:
        return SamplingPlan(state.mu, state.factor)

    def policy(self, state: CMAESState) -> SamplingPlan:
        return SamplingPlan(state.mu, state.factor)

    def tell(self, state: CMAESState, replay: Replay) -> tuple[CMAESState, dict]:
        batch = self._newest(state, replay)
        es = pickle.loads(state.es)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            es.tell([row.copy() for row in batch.xi], batch.costs.tolist(), check_points=False)
        new = self._state(state.iteration + 1, es)
        return new, info_dict(**{"cmaes/sigma": es.sigma, "cmaes/condition": es.sm.condition_number})
