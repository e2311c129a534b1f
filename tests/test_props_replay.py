"""Batch and Replay: refusing what the bound cannot certify, and the window of the last L batches."""
from __future__ import annotations

import pickle

import numpy as np
import pytest

from props.policy import GaussianPolicy
from props.replay import Batch, Replay
from props.sampling import SamplingPlan, draw_gains


def _batch(m=6, n=2, b=10.0, antithetic=False, seed=0, mu=None):
    plan = SamplingPlan(np.zeros(n) if mu is None else mu, np.ones(n), antithetic=antithetic)
    xi = draw_gains(plan, seed, 0, range(m))
    costs = np.linspace(0.0, b, m)
    return Batch(plan, xi, costs, costs > b / 2, b)


def test_batch_accepts_costs_at_both_ends_of_0_b_and_freezes_its_arrays():
    batch = _batch()
    assert batch.M == 6 and batch.n == 2 and batch.costs[0] == 0.0 and batch.costs[-1] == 10.0
    assert batch.collided.dtype == np.bool_
    with pytest.raises(ValueError):
        batch.costs[0] = 1.0
    assert pickle.loads(pickle.dumps(batch)).costs.tolist() == batch.costs.tolist()


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("xi", np.zeros((6, 3)), r"Batch.xi must have shape \(M, 2\).*got \(6, 3\)"),
        ("xi", np.zeros(6), r"Batch.xi must have shape \(M, 2\).*got \(6,\)"),
        ("costs", np.zeros(5), r"Batch.costs must have shape \(6,\) like xi \(6, 2\), got \(5,\)"),
        ("collided", np.zeros(7, bool), r"Batch.collided must have shape \(6,\) like xi \(6, 2\), got \(7,\)"),
        ("costs", np.array([0, 1, 2, 3, 4, 10.5]), r"Batch.costs must lie in \[0, b\] = \[0, 10.0\], got \[10.5\] at \[5\]"),
        ("costs", np.array([0, -1e-9, 2, 3, 4, 5.0]), r"Batch.costs must lie in \[0, b\].*at \[1\]"),
        ("costs", np.array([0, 1, np.nan, 3, 4, 5.0]), r"Batch.costs must be finite.*\[2\]"),
        ("costs", np.array([0, 1, np.inf, 3, 4, 5.0]), r"Batch.costs must be finite"),
        ("xi", np.full((6, 2), np.nan), r"Batch.xi must be finite"),
        ("collided", np.array([0, 1, 2, 0, 0, 0]), r"Batch.collided must be bool"),
        ("collided", np.zeros(6, dtype=float), r"Batch.collided must be bool"),
        ("b", 0.0, r"Batch.b must be finite and > 0"),
        ("b", float("nan"), r"Batch.b must be finite and > 0"),
        ("b", "ten", r"Batch.b must be a real number"),
    ],
)
def test_batch_refuses_bad_input_naming_the_field(field, value, message):
    good = _batch()
    kwargs = dict(plan=good.plan, xi=good.xi, costs=good.costs, collided=good.collided, b=good.b)
    kwargs[field] = value
    with pytest.raises(ValueError, match=message):
        Batch(**kwargs)


def test_batch_accepts_integer_collision_flags():
    good = _batch()
    batch = Batch(good.plan, good.xi, good.costs, good.collided.astype(np.int64), good.b)
    assert batch.collided.dtype == np.bool_ and batch.collided.tolist() == good.collided.tolist()


def test_antithetic_batches_must_be_in_pair_order():
    good = _batch(antithetic=True, mu=np.array([1.0, -1.0]))
    assert np.allclose(good.xi[0] + good.xi[1], 2 * good.plan.mu)
    swapped = good.xi[[1, 2, 0, 3, 4, 5]]
    with pytest.raises(ValueError, match="pairs mu \\+- e_k"):
        Batch(good.plan, swapped, good.costs, good.collided, good.b)


def test_replay_keeps_the_last_L_batches_and_is_immutable():
    r0 = Replay(3)
    batches = [_batch(seed=s) for s in range(5)]
    r = r0
    for b in batches:
        r = r.push(b)
    assert len(r0) == 0 and len(r) == 3
    assert [id(b) for b in r] == [id(b) for b in batches[2:]]
    assert r.newest is batches[-1]
    assert len(r.window(2)) == 2 and r.window(2).batches == tuple(batches[3:])
    with pytest.raises(ValueError, match="at most L = 2 batches, got 3"):
        Replay(2, tuple(batches[:3]))
    with pytest.raises(ValueError, match="Replay.L must be an integer >= 1"):
        Replay(0)
    with pytest.raises(ValueError, match="empty"):
        Replay(2).newest
    with pytest.raises(ValueError, match="n = 3, but the replay holds n = 2"):
        r.push(_batch(n=3))
    with pytest.raises(AttributeError):
        r.batches = ()
    assert len(pickle.loads(pickle.dumps(r))) == 3


def test_batch_from_policy_sampling_round_trip():
    nu = GaussianPolicy(np.array([0.5, -0.5]), np.array([0.2, 0.3]))
    xi = nu.sample(1, 4)
    batch = Batch(nu.to_plan(), xi, np.zeros(4), np.zeros(4, bool), 1.0)
    np.testing.assert_array_equal(batch.xi, xi)
