"""The held-out certificate covers the truth in at least 1 - delta of 2000 trials, through the bus.

One real certification (a `fixed`-algorithm run of the quadratic task: real Zenoh router on loopback,
real coordinator, two real worker processes) stores K = 100 000 held-out samples per target in
certificate_batch.npz. Given the target they are i.i.d. (seeds of the certification streams), so
cut in their stored order into 2000 disjoint chunks of 50 they are 2000 independent trials: one
certificate per chunk, computed by the coordinator's own function with its delta split
(props.certificate.certify_held_out, joint: delta/2 each), is compared with the expected cost and
the collision probability known in closed form. Anything the pipeline did wrong with the samples
(lost, duplicated, reordered by value, drawn from training streams, costs not the task's) shows
either in the coverage or in the direct checks of the samples beside it.

K is the most one batch may hold (protocol.messages.MAX_SAMPLES), which sets the chunk at 50.
The samples depend on (seed, iteration, index) alone, so the numbers below are the same on every
run: the binomial test cannot flake.
"""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
from scipy import integrate, stats

from coordinator.config import RunConfig
from coordinator import certification, ledger
from props.certificate import certify_held_out
from props.sampling import SamplingPlan, context_seeds, gains_from_draws, standard_draws
from protocol.messages import MAX_SAMPLES
from rollout_worker.tasks import make_task

from helpers import RunInThread, free_port

pytestmark = pytest.mark.timeout(240)

# The truth is not far from the bounds: the policy collides in 19.6% of its draws (|xi - 1|^2 is
# 0.25 x a non-central chi-square with 4 degrees of freedom and non-centrality 2, against r^2 =
# 2.25), and noise = 3 with b = 4 clips the cost at 0 and at b often (the controller, |mu - 1|^2 =
# 0.5: 43% and 12% of its rollouts). Measured: a chunk's bounds are a median 0.55-0.59 (cost) and
# 0.14 (collision) above the truth, and the policy's joint claim fails in 3.6% of the chunks, against
# the 5% it may: a pipeline that loses the claim's slack is caught (the power test).
PARAMS = {"n": 4, "target": 1.0, "noise": 3.0, "bound": 4.0, "collision_radius": 1.5, "work": 0}
MU, SIGMA = [1.5, 1.5, 1.0, 1.0], [0.5, 0.5, 0.5, 0.5]
SEED, M, ITERATIONS, DELTA = 7, 50, 3, 0.05
K = MAX_SAMPLES
TRIALS = 2000
CHUNK = K // TRIALS
LEVEL = 1e-3  # a binomial test p-value below this rejects "coverage >= 1 - delta"


# ---- the truth --------------------------------------------------------------------------------
def clipped_normal_mean(m, s: float, b: float):
    """E[clip(m + s Z, 0, b)], Z ~ N(0, 1): m (Phi(be) - Phi(a)) + s (phi(a) - phi(be)) + b (1 - Phi(be)),
    a = -m / s, be = (b - m) / s."""
    a, be = -np.asarray(m) / s, (b - np.asarray(m)) / s
    n = stats.norm
    return m * (n.cdf(be) - n.cdf(a)) + s * (n.pdf(a) - n.pdf(be)) + b * n.sf(be)


def quadratic_truth(mu, sigma: float | None, p: dict) -> tuple[float, float]:
    """(E[cost], P(collision)) of the quadratic task (rollout_worker/tasks/quadratic.py) for gains
    xi ~ N(mu, sigma^2 I), or xi = mu when sigma is None. With D = |xi - target|^2: collided iff
    D > r^2, costing b; else cost = clip(D + noise Z, 0, b). D / sigma^2 is non-central chi-square
    (df n, non-centrality |mu - target|^2 / sigma^2), so P(collision) is its survival function at
    r^2 / sigma^2 and E[cost] = b P(collision) + int_0^{r^2} E[clip(d + noise Z, 0, b)] f_D(d) dd,
    a one-dimensional quadrature of a smooth integrand (error ~1e-12)."""
    b, s, r2 = p["bound"], p["noise"], p["collision_radius"] ** 2
    d0 = float(np.sum((np.asarray(mu) - p["target"]) ** 2))
    if sigma is None:
        return (b, 1.0) if d0 > r2 else (float(clipped_normal_mean(d0, s, b)), 0.0)
    df, nc = p["n"], d0 / sigma**2
    p_coll = float(stats.ncx2.sf(r2 / sigma**2, df, nc))
    inside, _ = integrate.quad(lambda q: clipped_normal_mean(sigma**2 * q, s, b) * stats.ncx2.pdf(q, df, nc),
                               0.0, r2 / sigma**2, epsabs=1e-13, epsrel=1e-12, limit=200)
    return b * p_coll + inside, p_coll


def quadratic_costs(gains: np.ndarray, z: np.ndarray, p: dict) -> tuple[np.ndarray, np.ndarray]:
    """The task's cost function as numpy (gains: (B, n), z: (B,) its standard normal noise)."""
    d = np.sum((gains - p["target"]) ** 2, axis=1)
    collided = d > p["collision_radius"] ** 2
    return np.where(collided, p["bound"], np.clip(d + p["noise"] * z, 0.0, p["bound"])), collided


def test_the_closed_form_truth_agrees_with_monte_carlo_of_the_task_cost():
    # The truth is the closed form; 2e6 fresh samples of the task's cost function check the formula
    # (their standard errors, ~1.2e-3 on E[cost] and ~2.8e-4 on P(collision), are what the 5 sigma
    # allows, and negligible against the bounds' slack of ~0.5 and ~0.14).
    rng = np.random.default_rng(2024)
    for sigma in (SIGMA[0], None):
        cost, p_coll = quadratic_truth(MU, sigma, PARAMS)
        n, sums = 0, np.zeros(3)
        for _ in range(4):  # 2e6 fresh samples, in parts of 5e5
            xi = np.asarray(MU) + (0.0 if sigma is None else sigma) * rng.standard_normal((500_000, 4))
            c, hit = quadratic_costs(xi, rng.standard_normal(500_000), PARAMS)
            n, sums = n + c.size, sums + [c.sum(), (c * c).sum(), hit.sum()]
        mean, var, rate = sums[0] / n, sums[1] / n - (sums[0] / n) ** 2, sums[2] / n
        assert abs(mean - cost) < 5 * np.sqrt(var / n), (sigma, mean, cost)
        assert abs(rate - p_coll) < 5 * np.sqrt(p_coll * (1 - p_coll) / n) + 1e-12, (sigma, rate, p_coll)
    assert quadratic_truth(MU, SIGMA[0], PARAMS)[1] == pytest.approx(0.19579, abs=1e-5)


# ---- one certification through the bus --------------------------------------------------------
@pytest.fixture(scope="module")
def certified(tmp_path_factory) -> dict:
    """A finished quadratic run of the fixed policy N(MU, SIGMA^2) whose final certification drew K
    samples per target through the leases of two worker processes."""
    run_dir = tmp_path_factory.mktemp("coverage") / "run"
    cfg = RunConfig(task="quadratic", task_params=PARAMS, algorithm="fixed", algorithm_config={"mu": MU, "factor": SIGMA},
                    M=M, L=ITERATIONS, delta=DELTA, seed=SEED, max_iterations=ITERATIONS, bound_threshold=1e-9,
                    certify_samples=K, run_id="cov-" + os.urandom(3).hex(), run_dir=str(run_dir),
                    listen=(f"tcp/127.0.0.1:{free_port()}",), local_workers=2, link_lease_ms=1000)
    result = RunInThread(cfg).join(180)
    assert "certificate" in result, result
    with np.load(run_dir / certification.CERTIFICATE_BATCH, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    config = json.loads((run_dir / "config.json").read_text())
    return {"run_dir": run_dir, "final": json.loads((run_dir / "final_policy.json").read_text()), "arrays": arrays,
            "cert": json.loads((run_dir / certification.CERTIFICATE).read_text()), "task": make_task(config["task_spec"]),
            "manifest": json.loads((run_dir / "checkpoint.json").read_text())}


def target_samples(certified, name: str):
    a = certified["arrays"]
    return tuple(a[f"{name}_{key}"] for key in ("gains", "seeds", "costs", "collided"))


def truth_of(certified, name: str) -> tuple[float, float]:
    final = certified["final"]
    sigma = np.asarray(final["factor"])
    assert sigma.shape == (4,) and np.all(sigma == sigma[0]), "the closed form needs an isotropic policy"
    return quadratic_truth(final["mu"], float(sigma[0]) if name == "policy" else None, PARAMS)


def chunk_certificates(costs, collided, b: float):
    """(cost_mean, cost_bound, collision_rate, collision_bound): (TRIALS,) each, one certificate per
    disjoint chunk of CHUNK samples in the given order, as the coordinator computes its own."""
    certs = [certify_held_out(c, h, b, DELTA, joint=True)
             for c, h in zip(costs.reshape(TRIALS, CHUNK), collided.reshape(TRIALS, CHUNK))]
    return tuple(np.array([getattr(c, f) for c in certs]) for f in ("cost_mean", "cost_bound", "collision_rate", "collision_bound"))


def below(holds: np.ndarray, level: float) -> float:
    """One-sided binomial test of H0 "P(hold) >= level": its p-value."""
    return stats.binomtest(int(np.count_nonzero(holds)), holds.size, level, alternative="less").pvalue


@pytest.mark.slow
def test_the_certified_samples_are_held_out_distinct_and_the_tasks_own(certified):
    final, task, manifest = certified["final"], certified["task"], certified["manifest"]
    assert final["mu"] == MU and final["factor"] == SIGMA and final["iteration"] == ITERATIONS - 1
    b = float(task.cost_bound)
    plan = SamplingPlan(np.asarray(final["mu"]), np.asarray(final["factor"]))
    # Every training batch of the run: the checkpoint's (L = ITERATIONS keeps them all), each
    # re-simulated from the training context seeds, which proves those were its seeds; and the
    # look-ahead batch a run may publish and abandon.
    entries = manifest["batches"]
    assert [e["iteration"] for e in entries] == list(range(ITERATIONS))
    train_seeds, train_gains = [], []
    for e in entries:
        with np.load(certified["run_dir"] / e["file"], allow_pickle=False) as z:
            xi, costs, collided = z["xi"], z["costs"], z["collided"]
        seeds = context_seeds(SEED, e["iteration"], np.arange(M), "train")
        again = task.simulate(xi, seeds)
        np.testing.assert_array_equal(again.costs, costs)
        np.testing.assert_array_equal(again.collided, collided)
        train_seeds.append(seeds)
        train_gains.append(xi)
    train_seeds.append(context_seeds(SEED, ITERATIONS, np.arange(M), "train"))
    train_seeds = np.concatenate(train_seeds)
    train_rows = {row.tobytes() for row in np.concatenate(train_gains)}

    seen = []
    for t, claim in enumerate(certified["cert"]["targets"]):
        name = claim["target"]
        gains, seeds, costs, collided = target_samples(certified, name)
        it = final["iteration"] + 2 + t
        assert (name, claim["iteration"], claim["K"]) == (("policy", "controller")[t], it, K)
        assert gains.shape == (K, 4) and seeds.shape == costs.shape == collided.shape == (K,) and seeds.dtype == np.uint64
        # Held out: the certification context stream of this batch, no seed twice, none of training's.
        idx = np.arange(K)
        np.testing.assert_array_equal(seeds, context_seeds(SEED, it, idx, "certify"))
        assert np.unique(seeds).size == K
        assert np.intersect1d(seeds, train_seeds).size == 0
        seen.append(seeds)
        if name == "policy":
            expected = gains_from_draws(plan, standard_draws(SEED, it, idx, 4, False, "certify"))
            np.testing.assert_allclose(gains, expected, rtol=1e-12, atol=1e-12)
            assert not train_rows & {row.tobytes() for row in gains}
        else:
            assert np.all(gains == plan.mu)
        # The costs are the task's: one sample of every chunk re-simulated, and the formula the
        # truth is computed from gives the same numbers with the task's own noise of each seed.
        pick = idx[::CHUNK]
        again = task.simulate(gains[pick], seeds[pick])
        np.testing.assert_array_equal(again.costs, costs[pick])
        np.testing.assert_array_equal(again.collided, collided[pick])
        z = np.array([np.random.default_rng(int(s)).standard_normal() for s in seeds[pick]])
        model_costs, model_collided = quadratic_costs(gains[pick], z, PARAMS)
        np.testing.assert_allclose(costs[pick], model_costs, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(collided, quadratic_costs(gains, np.zeros(K), PARAMS)[1])
        assert np.all(costs[collided] == b) and np.all((costs >= 0) & (costs <= b))
        # The published claim is the coordinator's function of all K at its share of claim 1's delta
        # (coordinator/ledger.py), widened for the lies its audit may have missed.
        share = certification.shares(ledger.delta_of(1, DELTA), 2, claim["audit"]["probability"])
        s = certification.Samples(*(certified["arrays"][f"{name}_{f}"] for f in certification.Samples.STORED), np.zeros(K, bool))
        bets = {"cost": claim["bets"]["variance_cost"], "collision": claim["bets"]["variance_collision"]}
        whole = certification.bounds(s, b, share, claim["audit"]["probability"], claim["audit"]["detected"], None, bets)
        assert claim["cost_bound"] == whole["cost_bound"] and claim["collision_bound"] == whole["collision_bound"]
        assert claim["delta"] == share["target"] and claim["collisions"] == whole["collisions"] == int(collided.sum())
        assert claim["audit"]["detected"] == 0 and claim["audit"]["recomputed"] == 0
    assert np.intersect1d(*seen).size == 0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["policy", "controller"])
def test_the_held_out_certificate_covers_the_known_truth_in_1_minus_delta_of_2000_trials(certified, name):
    cost, p_coll = truth_of(certified, name)
    _, _, costs, collided = target_samples(certified, name)
    b = float(certified["task"].cost_bound)
    _, cost_bound, _, collision_bound = chunk_certificates(costs, collided, b)
    cost_holds, collision_holds = cost_bound >= cost, collision_bound >= p_coll
    joint = cost_holds & collision_holds
    p_joint, p_cost, p_coll_test = below(joint, 1 - DELTA), below(cost_holds, 1 - DELTA / 2), below(collision_holds, 1 - DELTA / 2)
    print(f"\n{name}: E[cost] = {cost:.6f}, P(collision) = {p_coll:.6f}; of {TRIALS} chunks of {CHUNK}: "
          f"joint holds in {joint.sum()} (binomial p = {p_joint:.3g}), cost in {cost_holds.sum()} (p = {p_cost:.3g}), "
          f"collision in {collision_holds.sum()} (p = {p_coll_test:.3g}); median slack cost {np.median(cost_bound - cost):.3f}, "
          f"collision {np.median(collision_bound - p_coll):.3f}")
    # The claims are not vacuous: the truth is near enough to be missed (the power test shows how).
    assert np.median(cost_bound) < 0.8 * b and np.median(collision_bound) < 0.5
    assert p_joint > LEVEL, f"the joint claim held in {joint.sum()} of {TRIALS}, p = {p_joint:.3g}"
    # Each claim alone is made at delta/2.
    assert p_cost > LEVEL and p_coll_test > LEVEL, (cost_holds.sum(), collision_holds.sum())
    # Each claim can fail: the truth is near the bounds (the controller's P(collision) is 0, so its
    # collision claim, the Clopper-Pearson bound of 0 collisions, is sure to hold).
    assert not cost_holds.all() and (name == "controller" or not collision_holds.all())


@pytest.mark.slow
@pytest.mark.parametrize("name", ["policy", "controller"])
def test_a_certificate_without_slack_or_of_reordered_or_duplicated_samples_fails_the_same_test(certified, name):
    """The power check: the test above rejects certificates that are wrong."""
    cost, p_coll = truth_of(certified, name)
    _, _, costs, collided = target_samples(certified, name)
    b = float(certified["task"].cost_bound)
    # The point estimate as its own bound holds about half the time.
    cost_mean, _, collision_rate, _ = chunk_certificates(costs, collided, b)
    point = (cost_mean >= cost) & (collision_rate >= p_coll)
    assert below(point, 1 - DELTA) < 1e-6, point.sum()
    # Samples a pipeline sorted by cost: the same function on chunks of them is wrong most of the time.
    order = np.argsort(costs, kind="stable")
    _, cost_bound, _, collision_bound = chunk_certificates(costs[order], collided[order], b)
    sorted_holds = (cost_bound >= cost) & (collision_bound >= p_coll)
    assert below(sorted_holds, 1 - DELTA) < 1e-6, sorted_holds.sum()
    # Every sample counted twice (the first K / 2, each twice in a row): chunks of 25 claimed as 50.
    # Rejected for the policy; the controller's one claim that can fail, its cost, still holds in
    # ~94% of such chunks (p ~ 0.09): there the distinct-seed check above is what catches it.
    _, cost_bound, _, collision_bound = chunk_certificates(np.repeat(costs[: K // 2], 2), np.repeat(collided[: K // 2], 2), b)
    twice_holds = (cost_bound >= cost) & (collision_bound >= p_coll)
    if name == "policy":
        assert below(twice_holds, 1 - DELTA) < 1e-6, twice_holds.sum()
    print(f"\n{name}: of {TRIALS}, the point estimate holds in {point.sum()}, chunks of cost-sorted samples in "
          f"{sorted_holds.sum()}, chunks of samples counted twice in {twice_holds.sum()}")
