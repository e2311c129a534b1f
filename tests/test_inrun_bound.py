"""The in-run bound against a held-out certificate of the same policy, with the truth known in closed
form (issue 12): the eq. 5 bound PROPS publishes for the policy it chose on its window (info["bound"]
for nu_{i+1}, the minimized J+) falls below that policy's true expected cost far more often than
delta, while a bound on fresh i.i.d. samples of the same policy holds in >= 1 - delta of the trials.

The task, written here so that its truth is exact: a rollout with gains xi fails (collides, cost b)
with probability 1 - exp(-|xi - c|^2 / (2 w^2)) and otherwise costs 0; c = (1, ..., 1), the search
starts at N(0, I). Under a diagonal nu = N(mu, sigma^2) the expected cost is

    J(nu) = b (1 - prod_k w / sqrt(w^2 + sigma_k^2) exp(-(mu_k - c_k)^2 / (2 (w^2 + sigma_k^2)))).

Why eq. 5 misses here: minimizing J+ over (mu, sigma) on the window moves nu (a shifted mu, a smaller
sigma in some coordinates) to where the window happens to hold few samples. There the importance
weights average well below their expectation 1 (0.3 to 0.7 in the n = 8 trials inspected) and the
importance-weighted cost is a third to a half of the truth, a deficit the penalty's exp(D2) does not
make up. The theorem is for nu fixed before the data, and the control shows it: the same eq. 5 at
the same chosen (nu, alpha), on a fresh batch of the window's plan, holds. docs/algorithms.md, "The
in-run bound under selection: measured", has the figures.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binomtest
from threadpoolctl import threadpool_limits

from props.algorithms import make_algorithm
from props.bound import pac_bound
from props.certificate import cost_upper
from props.replay import Batch, Replay
from props.sampling import SamplingPlan, draw_gains

B = 10.0
DELTA = 0.05
M = 300          # the paper's batch size
K = 300          # held-out rollouts of the chosen policy
SEED = 12        # trial t is the run with seed root SEED * 10_000 + t
STREAM = {"train": 0, "certify": 1}  # the failure draws, apart like the gain streams


def _not_above(misses: int, trials: int, delta: float) -> float:
    """p-value of H0 "miss rate <= delta" against "> delta" (exact one-sided binomial test)."""
    return binomtest(misses, trials, delta, alternative="greater").pvalue


def fail_probability(xi: np.ndarray, width: float) -> np.ndarray:
    """xi: (B, n) -> (B,) probability that the rollout fails."""
    return 1.0 - np.exp(-np.sum((xi - 1.0) ** 2, axis=1) / (2.0 * width**2))


def true_cost(mu: np.ndarray, sigma: np.ndarray, width: float) -> float:
    """J(nu) of nu = N(mu, diag sigma^2) in closed form (the module docstring)."""
    v = width**2 + np.asarray(sigma) ** 2
    return float(B * (1.0 - np.prod(width / np.sqrt(v) * np.exp(-((np.asarray(mu) - 1.0) ** 2) / (2.0 * v)))))


def rollouts(plan: SamplingPlan, seed_root: int, iteration: int, size: int, width: float, purpose: str = "train") -> Batch:
    """`size` rollouts of `plan`, drawn (gains and failures) from (seed_root, iteration, purpose) alone."""
    xi = draw_gains(plan, seed_root, iteration, range(size), purpose)
    collided = np.random.default_rng([seed_root, iteration, STREAM[purpose]]).random(size) < fail_probability(xi, width)
    return Batch(plan, xi, B * collided, collided, B)


def test_the_closed_form_truth_is_the_monte_carlo_mean_of_a_million_rollouts():
    rng = np.random.default_rng(SEED)
    for width in (1.0, 1.5, 2.0):
        mu, sigma = rng.normal(0.5, 0.5, 8), rng.uniform(0.3, 1.3, 8)
        xi = mu + sigma * rng.standard_normal((10**6, 8))
        costs = B * (rng.random(10**6) < fail_probability(xi, width))
        se = costs.std() / np.sqrt(costs.size)
        assert abs(costs.mean() - true_cost(mu, sigma, width)) < 4.0 * se, (width, costs.mean(), true_cost(mu, sigma, width))


# (n, L, updates, width, trials): one update on a one-batch window at n = 8 and at the quadratic
# task's n = 4, and the bound after three updates on a window of L = 3.
SETTINGS = [
    pytest.param(8, 1, 1, 2.0, 400, id="n8-L1-one-update"),
    pytest.param(8, 3, 3, 1.5, 200, id="n8-L3-three-updates"),
    pytest.param(4, 1, 1, 1.0, 400, id="n4-L1-one-update"),
]


def measure(n: int, L: int, updates: int, width: float, trials: int) -> dict:
    """Run PROPS `trials` times (each its own seed root) for `updates` updates and count, against the
    chosen policy's truth: misses of the in-run bound, of the held-out cost bound and of the control."""
    alg = make_algorithm("props", {"M": M, "L": L, "delta": DELTA})
    in_run = held_out = control = 0
    held_out_bounds = []
    # One BLAS thread, as the coordinator runs its updates: on a loaded machine a spinning OpenBLAS
    # thread beside L-BFGS-B made this loop about 10x slower.
    with threadpool_limits(limits=1):
        for t in range(trials):
            seed_root = SEED * 10_000 + t
            state = alg.init(np.zeros(n), 1.0)
            replay = Replay(L)
            for it in range(updates):
                plan = alg.plan(state)
                replay = replay.push(rollouts(plan, seed_root, it, M, width))
                state, info = alg.tell(state, replay)
            chosen = alg.policy(state)
            truth = true_cost(state.mu, state.sigma, width)
            # What PROPS publishes for nu_{i+1}: eq. 5 on the window that chose it, minimized.
            in_run += info["bound"] < truth
            # The held-out certificate's cost bound: K fresh rollouts of the chosen policy, at the same delta.
            fresh = rollouts(chosen, seed_root, updates, K, width, "certify")
            bound = cost_upper(fresh.costs, B, DELTA)
            held_out += bound < truth
            held_out_bounds.append(bound)
            # Control: eq. 5 at the same (nu_{i+1}, alpha), both fixed before a fresh batch of the last plan.
            again = pac_bound(chosen, Replay(1).push(rollouts(plan, seed_root, updates + 1, M, width, "certify")),
                              DELTA, alpha=info["alpha"])
            control += again.value < truth
    # The published bound is eq. 5 of its window (the last trial's, recomputed).
    assert pac_bound(chosen, replay.window(L), DELTA).value == pytest.approx(info["bound"], rel=1e-9)
    return {"in_run": in_run, "held_out": held_out, "control": control, "trials": trials,
            "held_out_median": float(np.median(held_out_bounds))}


@pytest.mark.slow
@pytest.mark.parametrize("n, L, updates, width, trials", SETTINGS)
def test_the_in_run_bound_falls_below_the_truth_of_the_policy_it_chose_and_a_held_out_bound_does_not(
        n, L, updates, width, trials):
    got = measure(n, L, updates, width, trials)
    in_run, held_out, control = got["in_run"], got["held_out"], got["control"]
    assert in_run / trials > 4 * DELTA, got
    assert _not_above(in_run, trials, DELTA) < 1e-10, got
    assert _not_above(held_out, trials, DELTA) > 1e-3, got
    assert _not_above(control, trials, DELTA) > 1e-3, got
    # It holds by saying something: the held-out bound is well under the trivial b.
    assert got["held_out_median"] < 0.95 * B, got
