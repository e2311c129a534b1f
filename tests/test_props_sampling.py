"""Deterministic sampling: the fast paths in props.sampling give exactly the draws that
docs/protocol.md defines (the gain and context streams PCG64(SeedSequence([seed_root, iteration,
stream])), sample j at a fixed place in its stream), whatever the grouping of the indices."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from props.sampling import SamplingPlan, context_seeds, draw_gains, gains_from_draws, standard_draws


def _outputs(seed: int, it: int, stream: int, first: int, count: int) -> np.ndarray:
    """Outputs first ... first + count - 1 of the stream, by stepping through all of them (no jump)."""
    bits = np.random.PCG64(np.random.SeedSequence([seed, it, stream]))
    return bits.random_raw(first + count)[first:]


def _reference_z(seed: int, it: int, j: int, n: int, antithetic: bool) -> list[float]:
    """The protocol's definition for one sample, written plainly with Python floats, as a worker in
    another language would compute it."""
    k, sign = (j // 2, 1.0 - 2.0 * (j % 2)) if antithetic else (j, 1.0)
    m = (n + 1) // 2
    u = [((int(r) >> 11) + 0.5) * 2.0**-53 for r in _outputs(seed, it, 0, 2 * m * k, 2 * m)]
    z = []
    for u1, u2 in zip(u[0::2], u[1::2]):
        radius = math.sqrt(-2.0 * math.log(u1))
        z += [radius * math.cos(2.0 * math.pi * u2), radius * math.sin(2.0 * math.pi * u2)]
    return [sign * v for v in z[:n]]


_big = st.one_of(st.integers(0, 2**32 - 1), st.integers(2**32, 2**64 - 1), st.sampled_from([0, 2**32 - 1, 2**32]))


@settings(max_examples=40, deadline=None)
@given(seed=_big, it=_big, start=st.integers(0, 300), n=st.integers(1, 6), antithetic=st.booleans(), full=st.booleans())
def test_draws_and_context_seeds_follow_the_protocol_definition(seed, it, start, n, antithetic, full):
    idx = list(range(start, start + 5))
    z = standard_draws(seed, it, idx, n, antithetic)
    ref = np.array([_reference_z(seed, it, j, n, antithetic) for j in idx])
    # The check the coordinator applies to a worker's gains is 1e-9; libm and NumPy's vector log and
    # cos agree to a few ulps.
    np.testing.assert_allclose(z, ref, rtol=1e-13, atol=1e-13)
    assert np.array_equal(context_seeds(seed, it, idx), _outputs(seed, it, 1, start, 5))
    factor = np.tril(np.full((n, n), 0.3)) + np.eye(n) if full else np.linspace(0.5, 2.0, n)
    plan = SamplingPlan(np.linspace(-1.0, 1.0, n), factor, antithetic)
    assert np.array_equal(draw_gains(plan, seed, it, idx), gains_from_draws(plan, z))


@settings(max_examples=40, deadline=None)
@given(seed=_big, it=st.integers(0, 1000), picks=st.lists(st.integers(0, 400), min_size=1, max_size=40), antithetic=st.booleans())
def test_a_sample_draws_the_same_bits_whatever_it_is_grouped_with(seed, it, picks, antithetic):
    # Workers draw their lease's range, the coordinator the whole batch or scattered rows: each
    # sample's draws must be bit-identical (the determinism invariant, and the gain check).
    whole = standard_draws(seed, it, np.arange(401), 9, antithetic)
    assert np.array_equal(standard_draws(seed, it, picks, 9, antithetic), whole[picks])
    for j in picks[:3]:
        assert np.array_equal(standard_draws(seed, it, [j], 9, antithetic)[0], whole[j])
    assert np.array_equal(context_seeds(seed, it, picks), context_seeds(seed, it, np.arange(401))[picks])


def test_draws_are_standard_normal_and_streams_independent():
    z = standard_draws(7, 3, np.arange(20000), 5)
    for col in range(5):
        assert stats.kstest(z[:, col], "norm").pvalue > 1e-3, col
    corr = np.corrcoef(z.T)
    assert np.max(np.abs(corr - np.eye(5))) < 0.05
    # Another iteration, another seed root: other draws.
    assert not np.allclose(standard_draws(7, 4, [0], 5), z[0])
    assert not np.allclose(standard_draws(8, 3, [0], 5), z[0])
    anti = standard_draws(7, 3, np.arange(6), 5, antithetic=True)
    assert np.array_equal(anti[0::2], -anti[1::2]) and np.array_equal(anti[0::2], z[:3])


def test_negative_indices_are_refused():
    plan = SamplingPlan(np.zeros(2), np.ones(2))
    with pytest.raises(ValueError, match=">= 0"):
        draw_gains(plan, 1, 0, [-1])
    with pytest.raises(ValueError, match=">= 0"):
        context_seeds(1, 0, [-1])
