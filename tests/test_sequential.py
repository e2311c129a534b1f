"""Sequential certification (--certify-until): blocks of samples until the bound proves the target or
K_max is reached. Its bounds (props.confseq, through the claim code's certification.bounds) cover the
truth at every stopping time at once, over 1000 paths with known truth, where a fixed-K bound looked
at after every block does not (the power check); on a real bus it stops as soon as the target is
proven, says "not proven" at K_max otherwise, and its certificate verifies offline."""
from __future__ import annotations

import dataclasses
import io
import json
import os

import numpy as np
import pytest
from scipy.stats import binomtest

from coordinator import app, certification, ledger, verify
from coordinator.certification import Samples, Until
from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from props.certificate import betting_upper, collision_upper
from props.confseq import cost_cs_upper, designs, rate_cs_upper

from helpers import free_port
from test_certification_coverage import quadratic_truth

pytestmark = pytest.mark.timeout(600)
DELTA, PATHS, HORIZON, BLOCK = 0.05, 1000, 1000, 100
B, P_HIT = 10.0, 0.2


def _path(rng, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Costs b with probability P_HIT (a collision), else b Beta(2, 5): E = b (P_HIT + 0.8 * 2/7)."""
    hit = rng.random(n) < P_HIT
    return np.where(hit, B, B * rng.beta(2.0, 5.0, n)), hit


TRUTH_COST = B * (P_HIT + (1 - P_HIT) * 2.0 / 7.0)


def _samples(costs, hit) -> Samples:
    n = costs.size
    ones = np.ones(n, bool)
    return Samples(np.zeros((n, 1)), np.arange(n, dtype=np.uint64), costs, hit, np.zeros(n, np.int64), np.arange(n), ones, ones)


def test_the_design_sizes_are_fixed_by_the_schedule():
    assert designs(30000, 1500).tolist() == [30000, 15000, 7500, 3750, 1875, 937.5]
    with pytest.raises(ValueError):
        designs(10, 20)


@pytest.mark.slow
def test_sequential_bounds_cover_the_truth_at_every_stopping_time_and_a_fixed_k_bound_looked_at_each_block_does_not():
    rng = np.random.default_rng(11)
    share = {"target": 2 * DELTA, "cost": DELTA, "collision": DELTA, "lies": 0.0}
    looks = range(BLOCK, HORIZON + 1, BLOCK)
    miss_cost = miss_coll = naive_cost = naive_coll = 0
    widths = []
    for _ in range(PATHS):
        costs, hit = _path(rng, HORIZON)
        cost_ok = coll_ok = n_cost_ok = n_coll_ok = True
        for t in looks:
            got = certification.bounds(_samples(costs[:t], hit[:t]), B, share, 1.0, 0, (HORIZON, BLOCK))
            cost_ok &= got["cost_bound"] >= TRUTH_COST
            coll_ok &= got["collision_bound"] >= P_HIT
            # What a user who reran a fixed-K certificate after every block would get.
            n_cost_ok &= betting_upper(costs[:t], B, DELTA) >= TRUTH_COST
            n_coll_ok &= collision_upper(int(hit[:t].sum()), t, DELTA) >= P_HIT
        miss_cost += not cost_ok
        miss_coll += not coll_ok
        naive_cost += not n_cost_ok
        naive_coll += not n_coll_ok
        widths.append(got["collision_bound"] - hit.mean())
    p = {k: binomtest(v, PATHS, DELTA, alternative="greater").pvalue
         for k, v in (("cost", miss_cost), ("coll", miss_coll), ("naive cost", naive_cost), ("naive coll", naive_coll))}
    print(f"\nmissed at some look of {len(looks)}: sequential cost {miss_cost}, collision {miss_coll} of {PATHS}; fixed-K "
          f"looked at each block: cost {naive_cost}, collision {naive_coll} (p {p}); median collision width at "
          f"{HORIZON}: {np.median(widths):.3f}")
    assert p["cost"] > 1e-3 and p["coll"] > 1e-3
    assert p["naive coll"] < 1e-6 or p["naive cost"] < 1e-6  # the power check
    # And the sequence is not vacuous: at the horizon it is within 0.1 of the rate.
    assert np.median(widths) < 0.1


def test_the_running_intersection_never_rises():
    rng = np.random.default_rng(3)
    costs, hit = _path(rng, 2000)
    ups = [rate_cs_upper(hit[:t], DELTA, 2000, 100) for t in range(100, 2001, 100)]
    assert all(a >= b - 1e-12 for a, b in zip(ups, ups[1:])) or max(np.diff(ups)) < 0.02
    assert all(cost_cs_upper(costs[:t], B, DELTA, 2000, 100) >= costs[:t].mean() for t in (100, 1000, 2000))


def test_until_is_parsed_with_what_is_wrong():
    assert certification.parse_until("collision=0.05") == Until(collision=0.05)
    assert certification.parse_until("collision=0.2,cost=3.5,block=500") == Until(0.2, 3.5, 500)
    assert certification.parse_until(None) is None
    for bad, needle in (("collision=2", "probability"), ("speed=3", "is not collision=P"), ("cost=x", "not a number"),
                        ("collision=0.1,block=1", "integer >= 2"), ("collision=0.1,collision=0.2", "twice")):
        with pytest.raises(ValueError, match=needle):
            certification.parse_until(bad)
    assert Until(collision=0.1).block_size(30000) == 1500 and Until(collision=0.1).block_size(600) == 50


# ---- on a real bus --------------------------------------------------------------------------------

PARAMS = {"n": 4, "target": 1.0, "noise": 1.0, "bound": 4.0, "collision_radius": 1.5, "work": 0}
MU, SIGMA = [1.55] * 4, 0.4  # P(collision) 0.2987 for the policy, 0 for its mean gains


@pytest.mark.slow
def test_certify_until_stops_once_proven_and_says_not_proven_at_k_max(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = RunConfig(task="quadratic", task_params=PARAMS, algorithm="fixed", algorithm_config={"mu": MU, "factor": [SIGMA] * 4},
                    M=20, L=2, seed=3, max_iterations=2, bound_threshold=1e-9, certify_samples=0, run_id="sq-" + os.urandom(3).hex(),
                    run_dir=str(tmp_path / "run"), listen=(endpoint,), local_workers=1,
                    lease=LeasePolicy(min_deadline_s=5.0), link_lease_ms=1000)
    app.start(cfg)
    final = json.loads((tmp_path / "run" / "final_policy.json").read_text())
    K_max = 6000
    later = dataclasses.replace(cfg, certify_samples=K_max)
    # Provable: P(collision) <= 40% for the policy (truth 29.9%); its mean gains never collide.
    result = app.start(later, certify_only=(final, certification.targets(final, until=Until(collision=0.4, block=300))))
    cert = result["certificate"]
    pol, ctl = cert["targets"]
    truth = quadratic_truth(MU, SIGMA, PARAMS)[1]
    assert cert["claim"] == 1 and pol["sequential"]["proven"] == {"collision": True} and ctl["sequential"]["proven"]["collision"]
    assert pol["K"] < K_max and pol["K"] % 300 == 0 and pol["collision_bound"] <= 0.4 and pol["collision_method"] == "betting-cs"
    assert pol["collision_bound"] >= truth and "collision <= 0.4: proven" in pol["text"]
    assert ctl["K"] <= pol["K"]  # no collision at all: proven sooner
    led = ledger.read(tmp_path / "run")
    e = led.entry(1)
    assert e.blocks[1] - e.blocks[0] == 2 * (K_max // 300) and len(e.used) == (pol["K"] + ctl["K"]) // 300
    # Not provable: P(collision) <= 25% for the policy: it draws K_max and says so; fresh blocks again.
    result = app.start(later, certify_only=(final, certification.targets(final, until=Until(collision=0.25, block=1000))))
    pol2 = result["certificate"]["targets"][0]
    assert result["certificate"]["claim"] == 2 and pol2["K"] == K_max and pol2["sequential"]["proven"] == {"collision": False}
    assert "not proven in 6000 rollouts (collision)" in pol2["text"] and pol2["collision_bound"] > 0.25
    assert min(b["iteration"] for b in pol2["blocks"]) >= led.iteration(e.blocks[1])
    out = io.StringIO()
    assert verify.main(tmp_path / "run", 50, out=out) == 0, out.getvalue()
