"""Benchmark: Table II's intervals against fresh contexts. Run by hand:

    python bench/bench_table2.py [--tasks car quadrotor] [--fresh 4000]

For each task, the final policies of the stored evaluation (docs/results/<task>/results.json: each
training run's certified policy, mu and factor) are run again here on the evaluation's test contexts
(the `fixed` algorithm's one batch of K = 1000 on seed root eval_seed: the same flags the evaluation
counted, checked against its per-trial rates), and on `--fresh` new contexts per policy (seed root
eval_seed + 1, a stream no evaluation uses). Per algorithm: the pooled rate with the pooled
Clopper-Pearson interval (which treats the 10 x 1000 flags as independent) and with the two-way
cluster-robust interval (coordinator/evaluation/stats.py), against the fresh-context estimate of
the same quantity, the mean over its 10 policies of their collision probability.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine  # noqa: E402
from coordinator import certification, ledger  # noqa: E402
from coordinator.certification import Samples  # noqa: E402
from coordinator.evaluation.stats import clopper_pearson, two_way_ci  # noqa: E402
from props.sampling import FixedGains, SamplingPlan, context_seeds, draw_gains  # noqa: E402
from rollout_worker.tasks import default_task  # noqa: E402

ROOT = Path(__file__).resolve().parents[1] / "docs" / "results"
CHUNK = 2000


def flags(task, plan, seed: int, n: int) -> np.ndarray:
    out = np.empty(n, bool)
    for a in range(0, n, CHUNK):
        idx = np.arange(a, min(n, a + CHUNK))
        out[idx] = task.simulate(draw_gains(plan, seed, 0, idx), context_seeds(seed, 0, idx)).collided
    return out


def recertify_best(name: str, res: dict, task, K: int) -> None:
    """Table III names "the best certified controller" among every run's certificates: a pick among
    60 claims at 95% each, which no single one covers. Certify the pick again, after it was made, on
    K rollouts of seed blocks its run never drew (block 2: its ledger's first free block), through the
    claim code (every sample simulated here: audit probability 1), as claim 1 of its ledger."""
    best = min(((c["collision_bound"], alg, t, c) for alg, a in res["algorithms"].items()
                for t, c in enumerate(a["certified"]["controller"])), key=lambda x: x[0])
    bound, alg, trial, c = best
    seed = res["train_seeds"][trial]
    first = int(c["iteration"]) - 1  # the controller was block 1: batch final + 3
    it = first + 2
    gains = np.asarray(c["gains"], float)
    seeds = context_seeds(seed, it, np.arange(K), "certify")
    r = task.simulate(np.repeat(gains[None], K, 0), seeds)
    ones = np.ones(K, bool)
    s = Samples(np.repeat(gains[None], K, 0), seeds, r.costs, r.collided, np.full(K, it), np.arange(K), ones, ones)
    share = certification.shares(ledger.delta_of(1, 0.05), 1, 1.0)
    got = certification.bounds(s, float(task.cost_bound), share, 1.0, 0)
    print(f"best certified controller: {alg.upper()} trial {trial}, certified P(collision) <= {100 * bound:.1f}% and cost <= "
          f"{c['cost_bound']:.3g} on its own {c['K']} samples (picked among {sum(len(a['certified']['controller']) for a in res['algorithms'].values())}); "
          f"recertified after the pick on {K} fresh rollouts (block 2 of its run, claim 1 of its ledger, w.p. >= "
          f"{100 * (1 - ledger.delta_of(1, 0.05)):.2f}%): P(collision) <= {100 * got['collision_bound']:.1f}% "
          f"({got['collisions']} collisions), cost <= {got['cost_bound']:.3g} (mean {got['cost_mean']:.3g})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["car", "quadrotor"])
    ap.add_argument("--fresh", type=int, default=4000)
    ap.add_argument("--recertify", type=int, default=3000, help="fresh rollouts for the best certified controller")
    args = ap.parse_args()
    print(machine())
    for name in args.tasks:
        res = json.loads((ROOT / name / "results.json").read_text())
        task, K, seed = default_task(name), res["config"]["test_contexts"], res["eval_seed"]
        print(f"\n{name}: {res['config']['trials']} policies per algorithm, K = {K} shared test contexts, {args.fresh} fresh "
              "contexts per policy")
        recertify_best(name, res, task, args.recertify)
        print("| algorithm | pooled rate | pooled Clopper-Pearson 95% | two-way cluster-robust 95% | fresh contexts: mean of "
              "the policies' rates (+- 2 se) | per-policy test rate above its fresh rate |")
        print("|---|---|---|---|---|---|")
        for alg, a in res["algorithms"].items():
            policies = [SamplingPlan(np.asarray(c["mu"]), np.asarray(c["factor"])) for c in a["certified"]["policy"]]
            test = np.stack([flags(task, p, seed, K) for p in policies])
            stored = np.asarray(a["test_collision_per_trial"])
            if not np.allclose(test.mean(axis=1), stored, atol=1e-12):
                print(f"| {alg} | (these are not the evaluation's test flags: {test.mean(axis=1)} vs {stored}) |")
                continue
            fresh = np.array([flags(task, p, seed + 1, args.fresh).mean() for p in policies])
            lo, hi = clopper_pearson(int(test.sum()), test.size)
            two = two_way_ci(test)["ci"]
            se = np.sqrt(np.mean(fresh * (1 - fresh) / args.fresh) / len(fresh))
            truth = fresh.mean()
            mark = lambda ci: "" if ci[0] <= truth <= ci[1] else " (misses)"  # noqa: E731
            print(f"| {alg.upper()} | {100 * test.mean():.1f}% | [{100 * lo:.1f}%, {100 * hi:.1f}%]{mark((lo, hi))} | "
                  f"[{100 * two[0]:.1f}%, {100 * two[1]:.1f}%]{mark(two)} | {100 * truth:.1f}% +- {200 * se:.1f} | "
                  f"{int((test.mean(axis=1) > fresh).sum())} of {len(fresh)} |")


if __name__ == "__main__":
    main()
