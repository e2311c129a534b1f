"""Deterministic sampling: the fast paths in props.sampling give exactly the draws that
docs/protocol.md defines with np.random.SeedSequence([seed_root, iteration, index, stream])."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from props.sampling import SamplingPlan, context_seeds, draw_gains, gains_from_draws, sample_rng, standard_draws


def _reference_gains(plan: SamplingPlan, seed: int, it: int, indices) -> np.ndarray:
    """The protocol's definition, written plainly (one SeedSequence from the list of ints)."""
    rows = []
    for j in indices:
        k, sign = (j // 2, 1.0 - 2.0 * (j % 2)) if plan.antithetic else (j, 1.0)
        z = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, it, k, 0]))).standard_normal(plan.n)
        rows.append(sign * z)
    z = np.array(rows).reshape(len(indices), plan.n)
    return plan.mu + (z * plan.factor if plan.is_diagonal else np.einsum("ij,bj->bi", plan.factor, z))


def _reference_context_seeds(seed: int, it: int, indices) -> np.ndarray:
    return np.array([np.random.SeedSequence([seed, it, j, 1]).generate_state(1, np.uint64)[0] for j in indices], dtype=np.uint64)


_big = st.one_of(st.integers(0, 2**32 - 1), st.integers(2**32, 2**64 - 1), st.integers(2**64, 2**100), st.sampled_from([0, 2**32 - 1, 2**32]))


@settings(max_examples=60, deadline=None)
@given(seed=_big, it=_big, start=st.one_of(st.integers(0, 400), st.integers(2**32 - 3, 2**32 + 3)), antithetic=st.booleans(), full=st.booleans())
def test_gains_and_context_seeds_equal_the_protocol_definition_bit_for_bit(seed, it, start, antithetic, full):
    n = 3
    factor = np.tril(np.full((n, n), 0.3)) + np.eye(n) if full else np.array([0.5, 1.0, 2.0])
    plan = SamplingPlan(np.array([1.0, -2.0, 0.5]), factor, antithetic)
    idx = list(range(start, start + 5))
    assert np.array_equal(draw_gains(plan, seed, it, idx), _reference_gains(plan, seed, it, idx))
    assert np.array_equal(context_seeds(seed, it, idx), _reference_context_seeds(seed, it, idx))
    z = standard_draws(seed, it, idx, n, antithetic)
    assert np.array_equal(gains_from_draws(plan, z), draw_gains(plan, seed, it, idx))
    ref = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, it, start, 7]))).random(3)
    assert np.array_equal(sample_rng(seed, it, start, 7).random(3), ref)


def test_negative_indices_are_refused():
    plan = SamplingPlan(np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match=">= 0"):
        draw_gains(plan, 1, 0, [-1])
    with pytest.raises(ValueError, match=">= 0"):
        context_seeds(1, 0, [-1])
