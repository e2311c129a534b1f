"""The ask/tell algorithms: the factory and configs, immutable picklable state, convergence on a
noisy quadratic, and each method's defining identity (REPS's KL, PGPE's and LSFD's gradients,
CMA-ES's sampling distribution)."""
from __future__ import annotations

import copy
import json
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from props.algorithms import ALGORITHM_NAMES, PROPSConfig, config_class, make_algorithm
from props.algorithms.base import weighted_mle
from props.algorithms.lsfd import fit_gradient
from props.algorithms.pgpe import symmetric_pairs
from props.algorithms.reps import reps_weights
from props.replay import Batch, Replay
from props.sampling import SamplingPlan, draw_gains

N = 5
TARGET = 1.0


def sphere(xi):
    return np.sum((xi - TARGET) ** 2, axis=1)


def run(name, config, iterations=100, seed=0, noise=0.0, b=100.0, adaptive_b=False, n=N):
    """The coordinator's loop, in process: plan -> draw_gains (as workers do) -> costs -> tell.

    Costs are |xi - 1|^2 plus Gaussian noise, saturated to [0, b]. adaptive_b uses the batch's
    observed max as b (the heuristic the algorithms reference used for PROPS's sanity budget; not
    a true bound). Returns (|mu - 1|^2 of the final policy, the states, the infos).
    """
    alg = make_algorithm(name, config)
    state = alg.init(np.zeros(n), 1.0)
    replay = Replay(alg.config.L)
    rng = np.random.default_rng(10_000 + seed)
    states, infos = [state], []
    for it in range(iterations):
        plan = alg.plan(state)
        xi = draw_gains(plan, seed, it, range(alg.config.M))
        costs = np.clip(sphere(xi) + noise * rng.standard_normal(xi.shape[0]), 0.0, b)
        bb = max(float(costs.max()), 1e-300) if adaptive_b else b
        replay = replay.push(Batch(plan, xi, costs, costs > 4.0, bb))
        state, info = alg.tell(state, replay)
        states.append(state)
        infos.append(info)
    mu = alg.policy(state).mu
    return float(np.sum((mu - TARGET) ** 2)), states, infos


# Budget: 5-D sphere |xi - 1|^2, mu0 = 0, sigma0 = 1 (initial error 5), M = 20, 100 iterations,
# seeds 0..4, median final |mu - 1|^2. Noise-free thresholds follow the algorithms reference's
# sanity budget (its medians: RWR 2e-8, REPS 3e-17, PGPE 1e-6, LSFD 1.7e-3, PROPS(L=3) 3e-6) with
# our defaults (sigma_floor = 1e-6 caps how far below ~1e-11 any method gets); measured medians in
# the comments. With noise std 0.01 every method is noise-limited near 1e-3.
BUDGET = {
    #        config                      noise-free  (measured)   noisy 0.01  (measured)
    "rwr": ({"M": 20},                   1e-6,       # 1.8e-10
            2e-2),                                   # 2.2e-3
    "reps": ({"M": 20},                  1e-8,       # 2.4e-13
             2e-2),                                  # 1.6e-3
    "pgpe": ({"M": 20},                  1e-5,       # 4.5e-8
             5e-3),                                  # 2.5e-4
    "lsfd": ({"M": 20},                  5e-3,       # 2.1e-4
             1e-2),                                  # 1.4e-3
    "cmaes": ({"M": 20},                 1e-9,       # 4.4e-13
              1e-2),                                 # 1.3e-3
    "props": ({"M": 20, "L": 3},         1e-4,       # 1.5e-6
              1e-2),                                 # 8.6e-4
}
SEEDS = range(5)


@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_converges_on_a_noisy_quadratic_within_budget(name):
    config, _, noisy = BUDGET[name]
    errors = [run(name, config, seed=s, noise=0.01, adaptive_b=(name == "props"))[0] for s in SEEDS]
    assert np.median(errors) < noisy, errors


@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_meets_the_reference_sanity_budget_without_noise(name):
    config, clean, _ = BUDGET[name]
    errors = [run(name, config, seed=s, adaptive_b=(name == "props"))[0] for s in SEEDS]
    assert np.median(errors) < clean, errors


# -- factory and configs --------------------------------------------------------------------------

def test_make_algorithm_knows_every_name_and_refuses_others():
    assert ALGORITHM_NAMES == ("props", "rwr", "reps", "pgpe", "lsfd", "cmaes")
    for name in ALGORITHM_NAMES:
        assert make_algorithm(name).name == name
    with pytest.raises(ValueError, match=r"unknown algorithm 'ppo'; valid names: \['props', 'rwr', 'reps', 'pgpe', 'lsfd', 'cmaes'\]"):
        make_algorithm("ppo")


def test_config_defaults_are_the_papers():
    cfg = make_algorithm("props").config
    assert (cfg.M, cfg.L, cfg.delta) == (300, 20, 0.05)
    assert isinstance(cfg, PROPSConfig)
    assert all(doc for doc in PROPSConfig.field_docs().values())  # one-line doc per field


@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_config_round_trips_through_a_plain_dict(name):
    alg = make_algorithm(name, {"M": 40})
    as_dict = alg.config.to_dict()
    json.dumps(as_dict)
    assert config_class(name).from_dict(as_dict) == alg.config
    assert make_algorithm(name, as_dict).config == alg.config


def test_config_refuses_unknown_and_mistyped_keys_by_name():
    with pytest.raises(ValueError, match=r"unknown REPSConfig key\(s\) \['epsilon'\]; valid keys: \[.*'eps'.*\]"):
        make_algorithm("reps", {"epsilon": 0.5})
    with pytest.raises(ValueError, match=r"PROPSConfig.M must be int, got '300' \(str\)"):
        make_algorithm("props", {"M": "300"})
    with pytest.raises(ValueError, match=r"PROPSConfig.M must be int, got 300.0"):
        make_algorithm("props", {"M": 300.0})
    with pytest.raises(ValueError, match=r"CMAESConfig.separable must be bool, got 1"):
        make_algorithm("cmaes", {"separable": 1})
    with pytest.raises(ValueError, match=r"RWRConfig.beta must be float \| None"):
        make_algorithm("rwr", {"beta": "hot"})
    assert make_algorithm("rwr", {"beta": 2}).config.beta == 2.0  # an int is a fine float
    with pytest.raises(ValueError, match=r"PROPSConfig.delta must be in \(0, 1\)"):
        make_algorithm("props", {"delta": 1.5})


def test_requirements_that_depend_on_M_and_n_are_checked_with_a_clear_error():
    with pytest.raises(ValueError, match=r"PGPEConfig.M must be even"):
        make_algorithm("pgpe", {"M": 21})
    with pytest.raises(ValueError, match=r"REPSConfig.eps must be in \(0, log M\) = \(0, 1.609\)"):
        make_algorithm("reps", {"M": 5, "eps": 2.0})
    with pytest.raises(ValueError, match=r"LSFDConfig.M = 5 must be >= n \+ 1 = 6"):
        make_algorithm("lsfd", {"M": 5}).init(np.zeros(5), 1.0)
    with pytest.raises(ValueError, match=r"sigma0 must be a scalar or have shape \(3,\)"):
        make_algorithm("rwr").init(np.zeros(3), np.ones(2))
    with pytest.raises(ValueError, match=r"below sigma_floor"):
        make_algorithm("rwr", {"sigma_floor": 0.1}).init(np.zeros(3), 0.01)


# -- the contract: immutable, picklable, deterministic --------------------------------------------

def _comparable(state):
    """A state's bytes; for CMA-ES its plan (the pickled pycma object also holds a wall-clock timer)."""
    if hasattr(state, "es"):
        return (state.iteration, state.mu.tobytes(), state.factor.tobytes())
    return pickle.dumps(state)


@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_state_is_immutable_picklable_and_tell_is_deterministic(name):
    alg = make_algorithm(name, {"M": 20, "L": 3})
    state = alg.init(np.zeros(3), 1.0)
    before = pickle.dumps(state)
    replay = Replay(3)
    for it in range(3):
        plan = alg.plan(state)
        xi = draw_gains(plan, 1, it, range(20))
        replay = replay.push(Batch(plan, xi, np.clip(sphere(xi), 0, 50), sphere(xi) > 4, 50.0))
        if it == 0:
            first = state
        new, info = alg.tell(state, replay)
        again, info2 = alg.tell(copy.deepcopy(pickle.loads(pickle.dumps(state))), replay)
        assert _comparable(new) == _comparable(again) and info == info2
        json.dumps(info)
        assert all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in info.values())
        state = new
    assert _comparable(first) == _comparable(pickle.loads(before))  # tell never changed the state it was given
    with pytest.raises(AttributeError):
        state.iteration = 0
    assert state.iteration == 3
    restored = pickle.loads(pickle.dumps(state))
    np.testing.assert_array_equal(alg.plan(restored).mu, alg.plan(state).mu)
    pickle.loads(pickle.dumps(alg))  # the algorithm object (config only) pickles too


@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_tell_refuses_a_batch_not_drawn_from_plan_or_of_the_wrong_size(name):
    alg = make_algorithm(name, {"M": 20})
    state = alg.init(np.zeros(3), 1.0)
    plan = alg.plan(state)
    other = SamplingPlan(plan.mu + 0.1, plan.factor, antithetic=plan.antithetic)
    xi = draw_gains(other, 0, 0, range(20))
    with pytest.raises(ValueError, match="not drawn from plan"):
        alg.tell(state, Replay(1).push(Batch(other, xi, np.ones(20), np.zeros(20, bool), 10.0)))
    xi = draw_gains(plan, 0, 0, range(10))
    with pytest.raises(ValueError, match="M = 10 samples, config.M = 20"):
        alg.tell(state, Replay(1).push(Batch(plan, xi, np.ones(10), np.zeros(10, bool), 10.0)))


@pytest.mark.parametrize("name", ALGORITHM_NAMES)
def test_every_algorithm_bounds_its_current_policy(name):
    alg = make_algorithm(name, {"M": 40, "L": 5, "delta": 0.1})
    _, states, _ = run(name, {"M": 40, "L": 5, "delta": 0.1}, iterations=4, b=50.0)
    state = states[-2]
    plan = alg.plan(state)
    xi = draw_gains(plan, 3, 0, range(40))
    replay = Replay(5).push(Batch(plan, xi, np.clip(sphere(xi), 0, 50), sphere(xi) > 4, 50.0))
    cost, collision = alg.inrun_bound(state, replay.window(alg.config.L), alg.config.delta)
    # the policy that drew the batch is inside its own domain: both bounds are numbers
    assert cost.defined and collision.defined and cost.delta == collision.delta == 0.05
    assert 0 < collision.value and cost.value > np.mean(replay.newest.costs) * 0.5


def test_a_baseline_whose_sigma_grows_past_sqrt2_reports_the_bound_undefined():
    # PGPE rewarded for far-off samples grows sigma by up to x1.5 > sqrt 2 in one step.
    alg = make_algorithm("pgpe", {"M": 40, "lr_sigma": 5.0, "max_sigma_change": 0.5})
    state = alg.init(np.zeros(2), 1.0)
    plan = alg.plan(state)
    xi = draw_gains(plan, 0, 0, range(40))
    costs = 10.0 * np.exp(-np.sum(xi**2, axis=1))  # low cost far from mu
    replay = Replay(20).push(Batch(plan, xi, costs, costs > 5, 10.0))
    new, _ = alg.tell(state, replay)
    assert np.any(new.sigma >= math.sqrt(2.0) * state.sigma)
    cost, collision = alg.inrun_bound(new, replay.window(alg.config.L), alg.config.delta)
    assert cost.value is None and collision.value is None and "D2" in cost.reason


# -- RWR and the weighted MLE --------------------------------------------------------------------

def test_weighted_mle_is_the_weighted_mean_and_variance_with_the_ess_guard():
    rng = np.random.default_rng(4)
    xi = rng.normal(size=(30, 3))
    # Uniform weights: the sample mean and the variance with ddof = 1 (unbiased) or ddof = 0.
    p = np.full(30, 1 / 30)
    mu, sigma, ess = weighted_mle(xi, p, True, 1e-6)
    np.testing.assert_allclose(mu, xi.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(sigma, xi.std(axis=0, ddof=1), rtol=1e-12)
    assert ess == pytest.approx(30)
    np.testing.assert_allclose(weighted_mle(xi, p, False, 1e-6)[1], xi.std(axis=0), rtol=1e-12)
    # Below ESS 1.5 the unbiased Z = 1 - sum p^2 -> 0 is ill-posed: the biased form is used.
    p = np.r_[0.9, np.full(29, 0.1 / 29)]
    assert weighted_mle(xi, p, True, 1e-6)[2] < 1.5
    np.testing.assert_array_equal(weighted_mle(xi, p, True, 1e-6)[1], weighted_mle(xi, p, False, 1e-6)[1])
    # One sample takes all the weight: sigma' = 0, floored.
    p = np.r_[1.0, np.zeros(29)]
    np.testing.assert_array_equal(weighted_mle(xi, p, True, 0.01)[1], 0.01)


@pytest.mark.parametrize("cfg", [{"h": 10.0}, {"beta": 0.5, "unbiased": False}])
def test_rwr_tell_is_the_weighted_mle_with_exponential_cost_weights(cfg):
    # d_j = exp(-beta (J_j - min J)), beta = h / (max J - min J) unless fixed; then the weighted MLE.
    alg = make_algorithm("rwr", {"M": 25, **cfg})
    state = alg.init(np.zeros(3), np.array([1.0, 0.5, 2.0]))
    plan = alg.plan(state)
    xi = draw_gains(plan, 2, 0, range(25))
    costs = sphere(xi)
    new, info = alg.tell(state, Replay(1).push(Batch(plan, xi, costs, np.zeros(25, bool), 1e3)))
    beta = cfg.get("beta") or cfg["h"] / (costs.max() - costs.min())
    d = np.exp(-beta * (costs - costs.min()))
    p = d / d.sum()
    mu = p @ xi
    var = p @ (xi - mu) ** 2 / ((1 - np.sum(p**2)) if alg.config.unbiased else 1.0)
    np.testing.assert_allclose(new.mu, mu, rtol=1e-12)
    np.testing.assert_allclose(new.sigma, np.sqrt(var), rtol=1e-12)
    assert info["rwr/beta"] == pytest.approx(beta, rel=1e-12) and info["rwr/ess"] == pytest.approx(1 / np.sum(p**2))


# -- REPS -----------------------------------------------------------------------------------------

@settings(max_examples=60, deadline=None)
@given(
    # No subnormal costs: a gap of 1e-313 between two costs would need eta ~ 1e-313, where exp(-c / eta)
    # is all underflow; costs are in [0, b] with b ~ 10, and such gaps mean nothing there.
    costs=st.lists(st.floats(0.0, 100.0, allow_subnormal=False), min_size=5, max_size=60).filter(lambda c: max(c) > min(c)),
    eps=st.floats(0.05, 1.0),
)
def test_reps_weights_at_eta_star_have_kl_equal_to_eps(costs, eps):
    costs = np.array(costs)
    m = costs.size
    ties = int(np.sum(costs == costs.min()))
    p, eta = reps_weights(costs, eps)
    assert p.sum() == pytest.approx(1.0, abs=1e-12)
    kl = float(np.sum(p[p > 0] * np.log(m * p[p > 0])))
    if eps < math.log(m / ties) - 1e-9:
        assert kl == pytest.approx(eps, abs=1e-8)
        assert eta > 0
    else:  # the constraint cannot bind: the weights are uniform over the minima
        assert kl == pytest.approx(math.log(m / ties), abs=1e-9)


def test_reps_tell_reports_kl_eps():
    _, _, infos = run("reps", {"M": 20, "eps": 0.3}, iterations=5)
    assert all(info["reps/kl"] == pytest.approx(0.3, abs=1e-8) for info in infos)


# -- PGPE -----------------------------------------------------------------------------------------

def test_pgpe_plan_is_antithetic_and_matches_draw_gains_pairing():
    alg = make_algorithm("pgpe", {"M": 10})
    state = alg.init(np.array([1.0, -1.0]), np.array([0.5, 2.0]))
    plan = alg.plan(state)
    assert plan.antithetic and not alg.policy(state).antithetic
    xi = draw_gains(plan, 5, 0, range(10))
    np.testing.assert_allclose(xi[0::2] + xi[1::2], np.tile(2 * plan.mu, (5, 1)), atol=1e-12)
    e, r_plus, r_minus = symmetric_pairs(xi, sphere(xi), plan.mu)
    np.testing.assert_allclose(plan.mu + e, xi[0::2])
    np.testing.assert_allclose(-r_minus, sphere(plan.mu - e))


def _pgpe_step(alg, state, cost, seed=0):
    """One tell on a batch drawn from plan(state) with costs cost(xi): (new state, xi, costs)."""
    plan = alg.plan(state)
    xi = draw_gains(plan, seed, state.iteration, range(alg.config.M))
    costs = cost(xi)
    new, _ = alg.tell(state, Replay(1).push(Batch(plan, xi, costs, np.zeros(xi.shape[0], bool), 1e6)))
    return new, xi, costs


def test_pgpe_mean_step_on_a_linear_cost_is_minus_lr_times_sigma_squared_c():
    # Unnormalized, J = c . xi: tell's mean step is lr_mu mean_k(e_k (r+ - r-)/2) = -lr_mu mean_k(e_k e_k^T) c
    # exactly, -lr_mu sigma^2 c in expectation.
    c = np.array([1.0, -2.0, 0.5])
    sigma = np.array([0.5, 1.0, 2.0])
    mu0 = np.array([0.3, 0.0, -1.0])
    alg = make_algorithm("pgpe", {"M": 20_000, "normalize": False, "lr_mu": 0.7, "lr_sigma": 0.0})
    new, xi, _ = _pgpe_step(alg, alg.init(mu0, sigma), lambda x: x @ c + 100.0)  # kept inside [0, b]
    e = xi[0::2] - mu0
    step = new.mu - mu0
    np.testing.assert_allclose(step, -0.7 * (e.T @ e / e.shape[0]) @ c, rtol=1e-10)
    se = 0.7 * np.sqrt(np.mean((e * (e @ c)[:, None]) ** 2, axis=0) / e.shape[0])
    assert np.all(np.abs(step - (-0.7 * sigma**2 * c)) < 5 * se)
    np.testing.assert_array_equal(new.sigma, sigma)  # lr_sigma = 0


def test_pgpe_tell_is_sehnkes_symmetric_update_with_pybrain_normalization():
    # Three tells, each against the rule written out from Sehnke et al. 2010 (symmetric sampling,
    # reward baseline, normalization by the best reward m seen so far), sigma clip and all.
    cfg = {"M": 10, "lr_mu": 0.8, "lr_sigma": 0.3, "baseline_decay": 0.9, "max_sigma_change": 0.5}
    alg = make_algorithm("pgpe", cfg)
    state = alg.init(np.zeros(3), np.array([1.0, 0.5, 2.0]))
    mu, sigma, b, m = state.mu.copy(), state.sigma.copy(), None, -np.inf
    for _ in range(3):
        state, xi, costs = _pgpe_step(alg, state, sphere)
        e, r_p, r_m = xi[0::2] - mu, -costs[0::2], -costs[1::2]
        b = np.mean((r_p + r_m) / 2) if b is None else b
        m = max(m, r_p.max(), r_m.max())
        r_t = (r_p - r_m) / 2 / (2 * m - r_p - r_m)
        r_s = ((r_p + r_m) / 2 - b) / (m - b)
        mu = mu + 0.8 * np.mean(r_t[:, None] * e, axis=0)
        sigma = np.clip(sigma + 0.3 * np.mean(r_s[:, None] * (e**2 - sigma**2) / sigma, axis=0), 0.5 * sigma, 1.5 * sigma)
        b = 0.9 * b + 0.1 * np.mean((r_p + r_m) / 2)
        np.testing.assert_allclose(state.mu, mu, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(state.sigma, sigma, rtol=1e-12)
        assert state.baseline == pytest.approx(b, rel=1e-12) and state.best == m


# -- LSFD -----------------------------------------------------------------------------------------

def test_lsfd_recovers_an_affine_cost_exactly():
    rng = np.random.default_rng(0)
    j0, c = 3.5, np.array([1.0, -2.0, 0.5, 4.0])
    dxi = rng.normal(0, 0.3, (12, 4))
    for ridge in (0.0, 1e-9):
        got_j0, got_c = fit_gradient(dxi, j0 + dxi @ c, ridge)
        assert got_j0 == pytest.approx(j0, rel=1e-6)
        np.testing.assert_allclose(got_c, c, rtol=1e-6)
    # and tell steps against it by step * |sigma|
    alg = make_algorithm("lsfd", {"M": 12, "step": 0.5})
    state = alg.init(np.zeros(4), 0.3)
    plan = alg.plan(state)
    xi = draw_gains(plan, 0, 0, range(12))
    costs = 20.0 + xi @ c
    new, info = alg.tell(state, Replay(1).push(Batch(plan, xi, costs, costs > 100, 100.0)))
    step = np.linalg.norm(state.sigma) * 0.5
    np.testing.assert_allclose(new.mu, -step * c / np.linalg.norm(c), rtol=1e-6)
    assert info["lsfd/grad_norm"] == pytest.approx(np.linalg.norm(c), rel=1e-6)
    np.testing.assert_allclose(new.sigma, 0.3 * alg.config.sigma_decay)


# -- CMA-ES ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("separable", [False, True])
def test_cmaes_full_and_separable_run_and_are_deterministic(separable):
    cfg = {"M": 20, "separable": separable}
    err_a, states_a, _ = run("cmaes", cfg, iterations=40, seed=3)
    err_b, states_b, _ = run("cmaes", cfg, iterations=40, seed=3)
    assert err_a == err_b and err_a < 1e-3
    for a, b in zip(states_a, states_b):
        np.testing.assert_array_equal(a.mu, b.mu)
        np.testing.assert_array_equal(a.factor, b.factor)
    plan = make_algorithm("cmaes", cfg).plan(states_a[-1])
    if separable:
        assert plan.is_diagonal
    else:
        assert plan.factor.shape == (N, N) and np.all(np.triu(plan.factor, 1) == 0)


@pytest.mark.parametrize("separable", [False, True])
def test_cmaes_tell_with_our_samples_is_pycmas_own_ask_tell_loop(separable):
    # pycma run the usual way (its own ask draws the samples) and our CMAES told those same samples:
    # the same states, to the bit, so the plan/tell split changes nothing in pycma's update.
    import warnings

    import cma

    n, m, sigma0 = 4, 12, [1.0, 2.0, 0.5, 1.0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        es = cma.CMAEvolutionStrategy([0.0] * n, 1.0, {"popsize": m, "CMA_stds": sigma0, "CMA_diagonal": separable,
                                                        "seed": 3, "verbose": -9, "verb_log": 0, "verb_disp": 0})
    alg = make_algorithm("cmaes", {"M": m, "separable": separable})
    state = alg.init(np.zeros(n), np.array(sigma0))
    for _ in range(25):
        x = np.array(es.ask())
        costs = sphere(x)
        plan = alg.plan(state)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            es.tell(list(x), costs.tolist())
        state, _ = alg.tell(state, Replay(1).push(Batch(plan, x, costs, np.zeros(m, bool), 1e6)))
        np.testing.assert_array_equal(state.mu, es.mean)
        assert state.es.sigma == es.sigma


@pytest.mark.parametrize("separable", [False, True])
def test_cmaes_plan_is_pycmas_own_sampling_distribution(separable):
    # The published plan must be what pycma's ask would sample from: compare with pycma's samples.
    _, states, _ = run("cmaes", {"M": 20, "separable": separable}, iterations=15, seed=1, n=3)
    state = states[-1]
    es = copy.deepcopy(state.es)  # the state's own es stays as it is
    rng = np.random.default_rng(0)
    es.opts["randn"] = es.sm.randn = lambda lam, n: rng.standard_normal((lam, n))
    x = np.array(es.ask(40_000))
    plan = make_algorithm("cmaes", {"M": 20, "separable": separable}).plan(state)
    np.testing.assert_allclose(x.mean(axis=0), plan.mu, atol=4 * np.sqrt(np.diag(plan.covariance).max() / 40_000))
    np.testing.assert_allclose(np.cov(x.T), plan.covariance, rtol=0.05, atol=0.05 * np.abs(plan.covariance).max())
