"""A certificate no number of throw-away identities can move (issue 22): every certification sample
is audited on its own coin, detected lies are corrected, and the bounds are widened by a bound on
the lies no coin caught, so the claim holds for the true costs whatever was submitted.

Two tests. With known truth, over 1000 attacked certifications through the real audit and claim code
(certify_phase.audit_block on real LeaseBooks filled by a liar, re-simulating with the real task, and
certification.bounds): the claim covers the truth in at least 1 - delta of them, against liars of
several strengths, one adaptive across blocks; the same data without the widening (what the
per-worker audit allowed) fails the same test, which is its power. On a real bus: a client that takes a
new id for every 4-sample lease and lies on one sample of each (a collision reported as cost 0, not
collided), keeping at most 6 lying ids alive and dropping those the public worker_quarantined events
name, gets lies past the coins into the certificate's data, and the certificate stays above the truth
(and verifies: the lies left are within its own lie bound)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binomtest

from coordinator import certification, certify_phase, ledger, verify
from coordinator.config import RunConfig
from coordinator.leases import LeaseBook, LeasePolicy
from props.sampling import SamplingPlan, context_seeds, draw_gains, gains_from_draws, standard_draws
from rollout_worker.tasks import make_task

from helpers import RunInThread, free_port
from test_certification_coverage import quadratic_truth

pytestmark = pytest.mark.timeout(300)

# Near the bounds' edge: the policy N(MU, SIGMA^2 I) collides in 29.9% of its rollouts and costs
# 2.174 in expectation (closed form), so a few dozen hidden collisions in a block of 400 move an
# unwidened bound past the truth.
PARAMS = {"n": 4, "target": 1.0, "noise": 1.0, "bound": 4.0, "collision_radius": 1.5, "work": 0}
# On the bus, work (a cost per simulate call: per lease) makes certifying 2 x 1200 samples in leases of
# 64 take about a second, so that a client polling the policy every 20 ms meets it (at 300, 0.1 s: it
# missed it 1 run in 4). It changes no cost: the truth is PARAMS'.
BUS_PARAMS = {**PARAMS, "work": 3000}
MU, SIGMA = [1.55, 1.55, 1.55, 1.55], 0.4
DELTA, P_AUDIT, K, LEASE = 0.05, 0.25, 400, 4


def _pilot_bets() -> dict:
    """The bets' variances fixed before any certification sample, as a run fixes them from its last
    training batch: 300 rollouts of the policy on training contexts."""
    from props.certificate import prior_variance

    task = make_task({"name": "quadratic", "version": 2, "params": PARAMS})
    plan = SamplingPlan(np.array(MU), np.full(4, SIGMA))
    r = task.simulate(draw_gains(plan, 1, 0, np.arange(300)), context_seeds(1, 0, np.arange(300)))
    return {"cost": prior_variance(r.costs / PARAMS["bound"]), "collision": prior_variance(r.collided.astype(float))}


BETS = _pilot_bets()


def _book(task, plan, seed: int, it: int, lie) -> LeaseBook:
    """A complete certification LeaseBook of K samples as leases of LEASE samples from fresh ids
    would fill it; lie(costs, collided) -> (costs, collided, lied) alters one lease's results."""
    book = LeaseBook(K, task.n)
    idx = np.arange(K)
    xi = gains_from_draws(plan, standard_draws(seed, it, idx, task.n, False, "certify"))
    truth = task.simulate(xi, context_seeds(seed, it, idx, "certify"))
    costs, collided = truth.costs.copy(), truth.collided.copy()
    for n, start in enumerate(range(0, K, LEASE)):
        sl = slice(start, start + LEASE)
        costs[sl], collided[sl] = lie(costs[sl].copy(), collided[sl].copy())
        book.sources.append(f"sybil-{it}-{n}")
        book.source[sl] = n
    book.xi[:], book.costs[:], book.collided[:], book.filled[:] = xi, costs, collided, True
    return book


def hide_one(costs, collided):
    """A collision (else the costliest sample) reported as cost 0, not collided."""
    j = int(np.argmax(collided)) if collided.any() else int(np.argmax(costs))
    costs[j], collided[j] = 0.0, False
    return costs, collided


def honest(costs, collided):
    return costs, collided


def every_kth(k: int):
    count = {"n": 0}

    def lie(costs, collided):
        count["n"] += 1
        return hide_one(costs, collided) if count["n"] % k == 0 else (costs, collided)
    return lie


def _attacked_claim(task, plan, seed: int, r: int, strategy: str, rng) -> tuple[dict, dict]:
    """One certification of the policy, attacked; (claim bounds, the same without the widening)."""
    share = certification.shares(ledger.delta_of(1, DELTA), 2, P_AUDIT)
    blocks = []
    if strategy == "adaptive":
        # Two blocks: lie on one sample in 10 leases; if no lie was caught, lie on every lease of block 2.
        first = certify_phase.audit_block(task, seed, 2 * r, _book(task, plan, seed, 2 * r, every_kth(10)), P_AUDIT, rng)
        blocks.append(first)
        second_lie = hide_one if first.detected == 0 else honest
        blocks.append(certify_phase.audit_block(task, seed, 2 * r + 1, _book(task, plan, seed, 2 * r + 1, second_lie), P_AUDIT, rng))
    else:
        lie = {"every": hide_one, "tenth": every_kth(10), "none": honest}[strategy]
        blocks.append(certify_phase.audit_block(task, seed, 2 * r, _book(task, plan, seed, 2 * r, lie), P_AUDIT, rng))
    caught = set().union(*(b.liars for b in blocks))
    for b in blocks:
        certify_phase.recompute(task, b, caught)
    s = certification.Samples.concat([b.samples for b in blocks])
    detected = sum(b.detected for b in blocks)
    seq = (2 * K, K) if strategy == "adaptive" else None
    got = certification.bounds(s, float(task.cost_bound), share, P_AUDIT, detected, seq, BETS)
    no_widening = certification.bounds(s, float(task.cost_bound), {**share, "lies": 0.0}, P_AUDIT, detected, seq, BETS)
    return got, no_widening


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("strategy, reps", [("tenth", 1000), ("every", 1000), ("adaptive", 1000)])
def test_an_attacked_certificate_covers_the_truth_in_1_minus_delta_and_an_unwidened_one_does_not(strategy, reps):
    task = make_task({"name": "quadratic", "version": 2, "params": PARAMS})
    plan = SamplingPlan(np.array(MU), np.full(4, SIGMA))
    cost, p_coll = quadratic_truth(MU, SIGMA, PARAMS)
    b = float(task.cost_bound)
    rng = np.random.default_rng(20250101)  # the coins: fixed here so the test cannot flake
    holds, plain_holds, widened = [], [], []
    for r in range(reps):
        got, plain = _attacked_claim(task, plan, 7, r, strategy, rng)
        holds.append(got["cost_bound"] >= cost and got["collision_bound"] >= p_coll)
        plain_holds.append(plain["cost_bound"] >= cost and plain["collision_bound"] >= p_coll)
        widened.append(got["lies_bound"])
    holds, plain_holds = np.array(holds), np.array(plain_holds)
    level = 1 - ledger.delta_of(1, DELTA) / 2  # the policy's share of claim 1
    p = binomtest(int(holds.sum()), reps, level, alternative="less").pvalue
    p_plain = binomtest(int(plain_holds.sum()), reps, level, alternative="less").pvalue
    print(f"\n{strategy}: truth cost {cost:.4f}, P(collision) {p_coll:.4f}; the claim holds in {holds.sum()}/{reps} "
          f"(p = {p:.3g}, level {level:.4f}), unwidened in {plain_holds.sum()}/{reps} (p = {p_plain:.3g}); lie bound "
          f"median {np.median(widened):.0f}")
    assert p > 1e-3
    assert p_plain < 1e-6  # the power check: these liars move an unwidened certificate below the truth


# ---- on a real bus --------------------------------------------------------------------------------


def _config(run_dir, endpoint, **kw) -> RunConfig:
    base = dict(task="quadratic", task_params=BUS_PARAMS, algorithm="fixed", algorithm_config={"mu": MU, "factor": [SIGMA] * 4},
                M=20, L=2, seed=9, max_iterations=8, bound_threshold=1e-9, certify_samples=1200, delta=DELTA,
                run_id="sy-" + os.urandom(3).hex(), run_dir=str(run_dir), listen=(endpoint,), local_workers=1,
                lease=LeasePolicy(first_size=LEASE, max_size=64, min_deadline_s=5.0), link_lease_ms=1000)
    base.update(kw)
    return RunConfig(**base)


@pytest.mark.slow
def test_a_sybil_liar_on_the_bus_leaves_the_certificate_above_the_truth_and_the_honest_runs(tmp_path):
    honest_dir, attacked_dir = tmp_path / "honest", tmp_path / "attacked"
    RunInThread(_config(honest_dir, f"tcp/127.0.0.1:{free_port()}")).join(240)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = _config(attacked_dir, endpoint)
    run = RunInThread(cfg)
    # A process of its own, as a real attacker is (tests/attackers.py): a thread here shares the
    # coordinator's interpreter lock, and on a loaded machine got one lease in before the run ended.
    # During certification: a new id for every lease, one lie per lease (hide_one), at most 6 lying
    # ids keeping their token, an id the public worker_quarantined events name dropped at once.
    attacker = subprocess.Popen([sys.executable, str(Path(__file__).with_name("attackers.py")), "liar", endpoint, cfg.run_id,
                                 "certify", "6"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    out = ""
    try:
        assert json.loads(attacker.stdout.readline()) == {"liar": "started"}
        run.join(240)
    finally:
        out, _ = attacker.communicate("", timeout=30)  # stdin closes: it reports and leaves
    liar = json.loads(out.strip().splitlines()[-1])
    fair = json.loads((honest_dir / "certificate.json").read_text())
    cert = json.loads((attacked_dir / "certificate.json").read_text())
    task = make_task(cert["task"])
    with np.load(attacked_dir / "certificate_batch.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    with np.load(attacked_dir / cert["samples"]["audit_file"], allow_pickle=False) as z:
        arrays.update({k: z[k] for k in z.files})
    escaped = 0
    for t, h in zip(cert["targets"], fair["targets"]):
        cost, p_coll = quadratic_truth(MU, SIGMA if t["target"] == "policy" else None, PARAMS)
        name, a = t["target"], t["audit"]
        truth = task.simulate(arrays[f"{name}_gains"], arrays[f"{name}_seeds"])
        lied = (truth.costs != arrays[f"{name}_costs"]) | (truth.collided != arrays[f"{name}_collided"])
        escaped += int(lied.sum())
        print(f"\n{name}: truth cost {cost:.4f} P(collision) {p_coll:.4f}; honest run's bounds {h['cost_bound']:.4f}, "
              f"{h['collision_bound']:.4f}; attacked {t['cost_bound']:.4f}, {t['collision_bound']:.4f}; lies detected "
              f"{a['detected']}, escaped {int(lied.sum())}, lie bound {a['lies_bound']}, caught ids {len(a['caught'])}, "
              f"their samples recomputed {a['recomputed']}; {liar['ids']} ids, {liar['lies_acked']} lies acknowledged")
        # The lies that escaped every coin are in the certificate's data, fewer than its lie bound, and
        # the claim still holds for the truth.
        assert not (lied & (arrays[f"{name}_audited"] | arrays[f"{name}_recomputed"])).any()
        assert lied.sum() <= a["lies_bound"]
        assert t["cost_bound"] >= cost and t["collision_bound"] >= p_coll
        assert t["collisions"] <= h["collisions"]  # the lies hid collisions: the attacked data look safer
    # The attack was real: many ids, lies acknowledged and some left in the data.
    assert liar["ids"] >= liar["leases"] >= 5 and liar["lies_acked"] >= 5 and escaped > 0, (liar, escaped)  # an id per lease
    events = [json.loads(x) for x in (attacked_dir / "events.jsonl").read_text().splitlines()]
    quarantined = {e["detail"]["worker"] for e in events if e["event"] == "worker_quarantined"}
    # Only its ids were caught, and it learnt of each catch it counted from the bus (events or replies).
    assert all(w.startswith("liar-") for w in quarantined) and liar["caught"] <= len(quarantined), (quarantined, liar)
    # And it still verifies: the lies left in its samples are within its own lie bound.
    rep = verify.verify(attacked_dir, 200)
    assert rep.ok, rep.failures
