"""PROPS's update: never outside the domain, certifies what it claims, locally optimal, warm-started,
and its predicted bound against the next batch's cost (the paper's Figs. 3 and 5)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from props.algorithms import make_algorithm
from props.algorithms.props import PROPSConfig, minimize_bound
from props.bound import BoundData, cost_bound, pac_bound
from props.policy import GaussianPolicy
from props.replay import Batch, Replay
from props.sampling import SamplingPlan, draw_gains


def _replay(rng, n, L, M, b, spread):
    replay = Replay(L)
    for i in range(L):
        plan = SamplingPlan(rng.normal(0, 0.5, n), np.exp(rng.uniform(-spread, spread, n)))
        xi = draw_gains(plan, int(rng.integers(1 << 30)), i, range(M))
        target = rng.normal(0, 1, n)
        costs = np.clip(np.sum((xi - target) ** 2, axis=1) * rng.uniform(0.1, 2.0), 0.0, b)
        costs[rng.random(M) < 0.2] = 0.0
        replay = replay.push(Batch(plan, xi, costs, costs > b / 2, b))
    return replay


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31), n=st.integers(1, 4), L=st.integers(1, 4), M=st.integers(3, 40),
    b=st.floats(0.5, 100.0), spread=st.floats(0.0, 1.0), start_scale=st.floats(0.3, 2.5),
)
def test_props_never_returns_a_policy_outside_the_domain(seed, n, L, M, b, spread, start_scale):
    rng = np.random.default_rng(seed)
    replay = _replay(rng, n, L, M, b, spread)
    # The start may even be outside the domain (start_scale > sqrt 2): PROPS must pull it in.
    newest = replay.newest.plan
    config = PROPSConfig(M=M, L=L)
    step = minimize_bound(replay, newest.mu, newest.factor * start_scale, config)
    sigma_min = np.min([bt.plan.factor for bt in replay], axis=0)
    assert np.all(step.sigma < math.sqrt(2.0) * sigma_min)
    assert np.all(step.sigma <= config.sigma_margin * math.sqrt(2.0) * sigma_min * (1 + 1e-12))
    assert np.all(np.abs(step.mu - newest.mu) <= config.mu_step * newest.factor * start_scale * (1 + 1e-12))
    got = pac_bound(GaussianPolicy(step.mu, step.sigma), replay, config.delta)
    assert got.defined and got.value == pytest.approx(step.bound, rel=1e-9)
    assert math.isfinite(step.bound) and step.bound > 0


def _run_props(config, iterations, seed, b=50.0, n=4, noise=0.1):
    alg = make_algorithm("props", config)
    state = alg.init(np.zeros(n), 1.0)
    replay = Replay(alg.config.L)
    rng = np.random.default_rng(seed)
    rows = []
    for it in range(iterations):
        plan = alg.plan(state)
        xi = draw_gains(plan, seed, it, range(alg.config.M))
        costs = np.clip(np.sum((xi - 1.0) ** 2, axis=1) + noise * rng.standard_normal(xi.shape[0]), 0.0, b)
        replay = replay.push(Batch(plan, xi, costs, costs > 4.0, b))
        rows.append((state, replay, float(costs.mean())))
        state, info = alg.tell(state, replay)
        rows[-1] += (info,)
    return alg, state, rows


def test_props_update_certifies_its_bound_and_improves_on_the_current_policy():
    alg, state, rows = _run_props({"M": 100, "L": 5}, iterations=8, seed=0)
    for (before, replay, _, info), after in zip(rows, [r[0] for r in rows[1:]] + [state]):
        window = replay.window(alg.config.L)
        certified = cost_bound(alg.policy(after), window, alg.config.delta)
        assert certified.value == pytest.approx(info["bound"], rel=1e-9)
        assert after.alpha == info["alpha"] and after.bound == info["bound"]
        # never worse than staying put (at the best alpha for the current policy)
        stay = cost_bound(alg.policy(before), window, alg.config.delta)
        assert info["bound"] <= stay.value * (1 + 1e-9)
    assert rows[-1][3]["bound"] < 0.8 * rows[0][3]["bound"]


def test_props_update_is_a_local_minimum_of_the_bound():
    alg, state, rows = _run_props({"M": 100, "L": 5}, iterations=4, seed=1)
    _, replay, _, info = rows[-1]
    data = BoundData(replay.window(5), "cost")
    c = math.log(1 / alg.config.delta)
    mu, sigma, la = state.mu, state.sigma, math.log(state.alpha)
    best = data.value_and_grad(mu, sigma, la, c)[0]
    assert best == pytest.approx(info["bound"], rel=1e-9)
    rng = np.random.default_rng(0)
    sigma_cap = math.sqrt(2) * np.min([b.plan.factor for b in replay], axis=0)
    worse = 0
    for _ in range(300):
        d = rng.normal(0, 1e-3, 2 * mu.size + 1)
        s = sigma * np.exp(d[mu.size:2 * mu.size])
        if np.any(s >= sigma_cap):
            continue
        v = data.value_and_grad(mu + sigma * d[:mu.size], s, la + d[-1], c)[0]
        worse += v >= best - 1e-9 * best
    assert worse >= 295  # no direction improves beyond the optimizer's tolerance


def test_props_predicted_bound_against_the_next_batch_cost():
    # The paper's empirical check (Figs. 3, 5): the bound predicted for nu_{i+1} vs the mean cost of
    # the fresh batch drawn from nu_{i+1}. With b = 50 truly bounding the cost it must (almost) never
    # be exceeded; allow 1 exceedance in 12 (delta = 0.05 per iteration).
    _, _, rows = _run_props({"M": 100, "L": 5}, iterations=13, seed=2)
    predicted = [r[3]["bound"] for r in rows[:-1]]
    next_cost = [r[2] for r in rows[1:]]
    exceeded = sum(c > p for p, c in zip(predicted, next_cost))
    assert exceeded <= 1, list(zip(predicted, next_cost))


def test_props_warm_starts_from_the_previous_alpha_and_refuses_full_covariance_batches():
    alg, state, rows = _run_props({"M": 60, "L": 3}, iterations=3, seed=3)
    assert rows[0][0].alpha is None and rows[1][0].alpha == rows[0][3]["alpha"]
    plan = SamplingPlan(np.zeros(4), np.eye(4))
    xi = draw_gains(plan, 0, 0, range(60))
    foreign = Replay(3).push(Batch(plan, xi, np.ones(60), np.zeros(60, bool), 2.0))
    with pytest.raises(ValueError, match="diagonal batch plans"):
        minimize_bound(foreign, np.zeros(4), np.ones(4), alg.config)


def test_props_keeps_sigma_above_the_floor():
    config = PROPSConfig(M=20, L=2, sigma_floor=0.05)
    replay = Replay(2)
    plan = SamplingPlan(np.zeros(2), np.full(2, 0.06))
    for i in range(2):
        xi = draw_gains(plan, 0, i, range(20))
        # cost rewards sigma -> 0 (zero at mu, steep around it)
        costs = np.clip(1e3 * np.sum(xi**2, axis=1), 0, 10.0)
        replay = replay.push(Batch(plan, xi, costs, costs > 5, 10.0))
    step = minimize_bound(replay, plan.mu, plan.factor, config)
    assert np.all(step.sigma >= 0.05 * (1 - 1e-12))
