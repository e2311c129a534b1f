"""Deterministic sampling: sample j of iteration i is a pure function of (seed_root, i, j).

This is the invariant that lets any worker, on any host, in any grouping, draw exactly the gains
and context the coordinator expects, and lets the coordinator recompute (and check) every sample.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Separate streams per purpose so that, e.g., changing the gain dimension never changes contexts.
_GAINS_STREAM = 0
_CONTEXT_STREAM = 1


@dataclass(frozen=True)
class SamplingPlan:
    """The distribution a batch is drawn from: N(mu, F F^T).

    mu: (n,). factor: (n,) for a diagonal Gaussian (F = diag(factor), i.e. sigma) or (n, n) lower
    triangular for a full covariance (CMA-ES). antithetic: samples 2k and 2k+1 are mu + e_k and
    mu - e_k (PGPE's symmetric sampling); each is still marginally N(mu, F F^T).
    """

    mu: np.ndarray
    factor: np.ndarray
    antithetic: bool = False

    def __post_init__(self) -> None:
        mu = np.asarray(self.mu, dtype=np.float64)
        factor = np.asarray(self.factor, dtype=np.float64)
        if mu.ndim != 1 or mu.size == 0:
            raise ValueError(f"SamplingPlan.mu must have shape (n,), got {mu.shape}")
        n = mu.shape[0]
        if factor.shape not in ((n,), (n, n)):
            raise ValueError(f"SamplingPlan.factor must have shape ({n},) or ({n}, {n}), got {factor.shape}")
        if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(factor))):
            raise ValueError("SamplingPlan.mu and factor must be finite")
        if factor.ndim == 1 and np.any(factor <= 0):
            raise ValueError(f"SamplingPlan.factor (sigma) must be > 0, got {factor}")
        if factor.ndim == 2:
            if np.any(np.triu(factor, 1) != 0):
                raise ValueError("SamplingPlan.factor (n, n) must be lower triangular")
            if np.any(np.diag(factor) <= 0):
                raise ValueError("SamplingPlan.factor (n, n) must have a positive diagonal")
        object.__setattr__(self, "mu", mu)
        object.__setattr__(self, "factor", factor)
        object.__setattr__(self, "antithetic", bool(self.antithetic))

    @property
    def n(self) -> int:
        return int(self.mu.shape[0])

    @property
    def is_diagonal(self) -> bool:
        return self.factor.ndim == 1

    @property
    def covariance(self) -> np.ndarray:
        """(n, n)."""
        if self.is_diagonal:
            return np.diag(self.factor**2)
        return self.factor @ self.factor.T

    def log_pdf(self, xi: np.ndarray) -> np.ndarray:
        """log N(xi | mu, F F^T) for xi: (B, n) -> (B,)."""
        xi = np.atleast_2d(np.asarray(xi, dtype=np.float64))
        d = xi - self.mu
        if self.is_diagonal:
            z = d / self.factor
            log_det = 2.0 * np.sum(np.log(self.factor))
        else:
            # Imported here: workers import this module for draw_gains and never evaluate a density.
            from scipy.linalg import solve_triangular

            z = solve_triangular(self.factor, d.T, lower=True).T
            log_det = 2.0 * np.sum(np.log(np.diag(self.factor)))
        return -0.5 * (np.sum(z * z, axis=1) + log_det + self.n * np.log(2.0 * np.pi))


def _words(value: int) -> list[int]:
    """A non-negative int as SeedSequence reads it: its little-endian 32-bit words, at least one."""
    value = int(value)
    if value < 0:
        raise ValueError(f"seed words must be >= 0, got {value}")
    out = [value & 0xFFFFFFFF]
    value >>= 32
    while value:
        out.append(value & 0xFFFFFFFF)
        value >>= 32
    return out


def _seed_sequence(prefix: list[int], index: int, stream: int) -> np.random.SeedSequence:
    """np.random.SeedSequence([seed_root, iteration, index, stream]), given its words: the same
    sequence (SeedSequence coerces a list of ints to exactly these words; tested), but 3x faster,
    which matters since every sample of every batch is drawn here by a worker and again by the
    coordinator to check it."""
    return np.random.SeedSequence(np.array(prefix + _words(index) + _words(stream), dtype=np.uint32))


def sample_rng(seed_root: int, iteration: int, index: int, stream: int) -> np.random.Generator:
    """The generator of one sample, independent of every other (SeedSequence hashing of
    [seed_root, iteration, index, stream])."""
    return np.random.Generator(np.random.PCG64(_seed_sequence(_words(seed_root) + _words(iteration), index, stream)))


def standard_draws(seed_root: int, iteration: int, indices, n: int, antithetic: bool = False) -> np.ndarray:
    """z: (len(indices), n) standard normals of the given sample indices: what draw_gains scales.
    They do not depend on the policy, so a worker can draw them before the policy is out."""
    indices = np.asarray(indices, dtype=np.int64).reshape(-1)
    if np.any(indices < 0):
        raise ValueError(f"sample indices must be >= 0, got min {indices.min()}")
    prefix = _words(seed_root) + _words(iteration)
    z = np.empty((indices.size, int(n)))
    for row, j in enumerate(indices):
        k, sign = (int(j) // 2, 1.0 - 2.0 * (int(j) % 2)) if antithetic else (int(j), 1.0)
        rng = np.random.Generator(np.random.PCG64(_seed_sequence(prefix, k, _GAINS_STREAM)))
        z[row] = sign * rng.standard_normal(int(n))
    return z


def gains_from_draws(plan: SamplingPlan, z: np.ndarray) -> np.ndarray:
    """xi = mu + F z for standard draws z (B, n)."""
    if plan.is_diagonal:
        return plan.mu + z * plan.factor
    # Row by row so the result does not depend on how a BLAS blocks a batch.
    return plan.mu + np.einsum("ij,bj->bi", plan.factor, z)


def draw_gains(plan: SamplingPlan, seed_root: int, iteration: int, indices) -> np.ndarray:
    """Gains xi: (len(indices), n) for the given sample indices of an iteration."""
    return gains_from_draws(plan, standard_draws(seed_root, iteration, indices, plan.n, plan.antithetic))


def context_seeds(seed_root: int, iteration: int, indices) -> np.ndarray:
    """Context seeds: (len(indices),) uint64, one per sample index (start state, obstacles, noise)."""
    indices = np.asarray(indices, dtype=np.int64).reshape(-1)
    prefix = _words(seed_root) + _words(iteration)
    return np.array(
        [_seed_sequence(prefix, int(j), _CONTEXT_STREAM).generate_state(1, np.uint64)[0] for j in indices],
        dtype=np.uint64,
    )
