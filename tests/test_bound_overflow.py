"""Regression: the PAC bound of a policy far from its window (J+ near the top of float64) is a value
or undefined, never an exception (it crashed a quadrotor LSFD run of bench/tune_baselines.py)."""
from __future__ import annotations

import warnings

import numpy as np

from props.bound import pac_bound
from props.replay import Batch, Replay
from props.sampling import SamplingPlan, draw_gains


def test_bound_near_float64_overflow_is_a_value_or_undefined_never_an_error():
    plan = SamplingPlan(np.zeros(1), np.ones(1))
    xi = draw_gains(plan, 0, 0, range(10))
    replay = Replay(1).push(Batch(plan=plan, xi=xi, costs=np.full(10, 0.5), collided=np.zeros(10, bool), b=1.0))
    seen = set()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        # D2 = m^2: around m = 37.6 the bound at the seed alpha is finite but 2 N J+ overflows.
        for m in np.linspace(37.0, 38.5, 151):
            result = pac_bound(SamplingPlan(np.array([m]), np.ones(1)), replay, 0.05)
            assert (result.value is None) == (result.reason is not None)
            assert result.value is None or (np.isfinite(result.value) and result.value > 0)
            seen.add(result.value is None)
    assert seen == {True, False}
