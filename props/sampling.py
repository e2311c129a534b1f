"""Deterministic sampling: sample j of iteration i is a pure function of (seed_root, i, j).

This is the invariant that lets any worker, on any host, in any grouping, draw exactly the gains
and context the coordinator expects, and lets the coordinator recompute (and check) every sample.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Separate streams per purpose so that, e.g., changing the gain dimension never changes contexts.
# A purpose is the pair (gain stream, context stream). Held-out certification draws from streams no
# training batch uses, so its samples are independent of everything that chose the policy.
PURPOSES = {"train": (0, 1), "certify": (2, 3)}


def _streams(purpose: str) -> tuple[int, int]:
    try:
        return PURPOSES[purpose]
    except KeyError:
        raise ValueError(f"unknown sampling purpose {purpose!r}; known: {sorted(PURPOSES)}") from None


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

    def draws_as(self, other: "SamplingPlan") -> bool:
        """Whether `other` draws exactly the samples this plan does (the same mu and factor, bit for
        bit, and antithetic): a batch drawn from one was drawn from the other."""
        return (self.antithetic == other.antithetic and self.mu.shape == other.mu.shape
                and self.factor.shape == other.factor.shape and np.array_equal(self.mu, other.mu)
                and np.array_equal(self.factor, other.factor))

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


@dataclass(frozen=True)
class FixedGains:
    """A "distribution" whose every sample is the gain vector mu: (n,) (a certificate of the
    controller a robot runs, over random contexts). Draws are still taken, and ignored, so that a
    lease of it is computed like any other."""

    mu: np.ndarray
    antithetic: bool = False

    def __post_init__(self) -> None:
        mu = np.asarray(self.mu, dtype=np.float64)
        if mu.ndim != 1 or mu.size == 0 or not np.all(np.isfinite(mu)):
            raise ValueError(f"FixedGains.mu must be a finite (n,) array, got shape {mu.shape}")
        if self.antithetic:
            raise ValueError("FixedGains cannot be antithetic")
        object.__setattr__(self, "mu", mu)

    @property
    def n(self) -> int:
        return int(self.mu.shape[0])

    @property
    def factor(self) -> np.ndarray:
        return np.zeros_like(self.mu)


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


def _stream(seed_root: int, iteration: int, stream: int) -> np.random.SeedSequence:
    """np.random.SeedSequence([seed_root, iteration, stream]), given its words (SeedSequence coerces a
    list of ints to exactly these words; tested)."""
    return np.random.SeedSequence(np.array(_words(seed_root) + _words(iteration) + _words(stream), dtype=np.uint32))


def _blocks(seq: np.random.SeedSequence, keys: np.ndarray, width: int) -> np.ndarray:
    """(len(keys), width) uint64: row r is outputs keys[r]*width ... keys[r]*width + width - 1 of
    PCG64(seq). PCG64 can jump ahead (advance) in O(log distance), so each block is a pure function
    of (seq, key) however the keys are grouped: one jump per contiguous run of keys, then one
    vectorised draw. Computing one generator per sample instead (SeedSequence hashing, generator
    construction) cost ~14 us a sample, 4 ms a batch of 300 for the coordinator alone (measured).
    One generator serves every run: advance moves it forward from where the last run's draw left it
    (the runs are in increasing order): seeding a PCG64 again for each run cost 14 us a run, and an
    audit's picks are scattered, each a run of its own (600 a batch at M = 30000)."""
    keys = np.asarray(keys, dtype=np.int64)
    if keys.size == 0:
        return np.empty((0, width), dtype=np.uint64)
    ordered = bool(np.all(keys[1:] > keys[:-1]))  # a lease's range, a whole batch, an audit's sorted picks
    uniq = keys if ordered else np.unique(keys)  # (np.unique: 4 ms for a batch of 30000 keys already in order)
    raw = np.empty((uniq.size, width), dtype=np.uint64)
    breaks = np.flatnonzero(np.diff(uniq) != 1) + 1
    bits, at = np.random.PCG64(seq), 0  # at: the output the generator gives next
    for lo, hi in zip(np.r_[0, breaks].tolist(), np.r_[breaks, uniq.size].tolist()):
        start = int(uniq[lo]) * width
        bits.advance(start - at)
        raw[lo:hi] = bits.random_raw((hi - lo) * width).reshape(hi - lo, width)
        at = start + (hi - lo) * width
    return raw if ordered else raw[np.searchsorted(uniq, keys)]


def _check_indices(indices) -> np.ndarray:
    indices = np.asarray(indices, dtype=np.int64).reshape(-1)
    if np.any(indices < 0):
        raise ValueError(f"sample indices must be >= 0, got min {indices.min()}")
    return indices


def standard_draws(seed_root: int, iteration: int, indices, n: int, antithetic: bool = False, purpose: str = "train") -> np.ndarray:
    """z: (len(indices), n) standard normals of the given sample indices: what draw_gains scales.
    They do not depend on the policy, so a worker can draw them before the policy is out.

    Sample j (k = j, or k = j // 2 with sign (-1)^j when antithetic) takes the 2m outputs (m =
    ceil(n / 2)) from 2mk on of the iteration's gain stream PCG64(SeedSequence([seed_root, iteration,
    s])), s = 0 for training and 2 for certification (PURPOSES); each uint64 r maps to the open interval (0, 1) as u = ((r >> 11) + 1/2) 2^-53, and each pair
    (u1, u2) to two normals by Box-Muller, R cos(2 pi u2) and R sin(2 pi u2) with R = sqrt(-2 ln u1),
    of which the first n are kept. Box-Muller, not NumPy's ziggurat, because it uses a fixed number
    of outputs per normal, so a sample's place in the stream is known and a worker jumps to it; and
    any language with a PCG64 and libm reproduces it (the coordinator's check allows 1e-9)."""
    indices = _check_indices(indices)
    n = int(n)
    m = (n + 1) // 2
    keys, sign = (indices // 2, 1.0 - 2.0 * (indices % 2)) if antithetic else (indices, None)
    raw = _blocks(_stream(seed_root, iteration, _streams(purpose)[0]), keys, 2 * m)
    u = ((raw >> np.uint64(11)).astype(np.float64) + 0.5) * 2.0**-53
    radius, angle = np.sqrt(-2.0 * np.log(u[:, 0::2])), 2.0 * np.pi * u[:, 1::2]
    z = np.empty((indices.size, 2 * m))
    z[:, 0::2], z[:, 1::2] = radius * np.cos(angle), radius * np.sin(angle)
    z = z[:, :n]
    return z if sign is None else z * sign[:, None]


def gains_from_draws(plan: SamplingPlan | FixedGains, z: np.ndarray) -> np.ndarray:
    """xi = mu + F z for standard draws z (B, n) (mu itself for every row of FixedGains)."""
    if isinstance(plan, FixedGains):
        return np.repeat(plan.mu[None, :], np.asarray(z).shape[0], axis=0)
    if plan.is_diagonal:
        return plan.mu + z * plan.factor
    # Row by row so the result does not depend on how a BLAS blocks a batch.
    return plan.mu + np.einsum("ij,bj->bi", plan.factor, z)


def draw_gains(plan: SamplingPlan, seed_root: int, iteration: int, indices, purpose: str = "train") -> np.ndarray:
    """Gains xi: (len(indices), n) for the given sample indices of an iteration."""
    return gains_from_draws(plan, standard_draws(seed_root, iteration, indices, plan.n, plan.antithetic, purpose))


def context_seeds(seed_root: int, iteration: int, indices, purpose: str = "train") -> np.ndarray:
    """Context seeds: (len(indices),) uint64, one per sample index (start state, obstacles, noise):
    sample j's is output j of the iteration's context stream PCG64(SeedSequence([seed_root, iteration, s])),
    s = 1 for training and 3 for certification (PURPOSES)."""
    indices = _check_indices(indices)
    return _blocks(_stream(seed_root, iteration, _streams(purpose)[1]), indices, 1)[:, 0]
