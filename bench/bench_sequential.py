"""Benchmark: rollouts to prove P(collision) <= 20% and <= 16% for the car's final controller,
sequential certification (--certify-until) against a fixed K. Run by hand:

    python bench/bench_sequential.py [--streams 10] [--k-max 30000] [--block 500]

The controller is PROPS's final mean gains of the car evaluation's trial 0 (docs/results/car/
results.json; its certificate: 13.7% of 3000 held-out rollouts collided). Each stream is one
certification's samples (the certification streams of its own seed root), simulated here block by
block with the task itself. Both rules use the claim code's own bounds (certification.bounds) at the
level the run's first claim gives one target (delta_1 / 2, audit share included), with bets fixed from
a 300-rollout pilot as a run fixes them from its last training batch, on samples audited with p = 0.25
like a run's (honest workers: no lie found, the lie bound widens the bounds) and with p = 1 (every
sample re-simulated, no widening):

  sequential   the first block end at which the anytime-valid bound (props.confseq) is <= the target,
               at most K_max;
  fixed K      the smallest K, on the same samples and the same block grid, at which the fixed-K
               bound (Clopper-Pearson) is <= the target: an oracle, the least a user who fixes K in
               advance could have chosen on this stream; "fixed K, 90%" is the K that proves it on 90%
               of the streams, the K such a user would need to choose to be fairly sure.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine  # noqa: E402
from coordinator import certification, ledger  # noqa: E402
from coordinator.certification import Samples  # noqa: E402
from props.certificate import prior_variance  # noqa: E402
from props.sampling import context_seeds  # noqa: E402
from rollout_worker.tasks import default_task  # noqa: E402

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "car" / "results.json"


def controller() -> np.ndarray:
    claims = json.loads(RESULTS.read_text())["algorithms"]["props"]["certified"]["controller"]
    return np.asarray(claims[0]["gains"], float)


def stream(task, gains, seed: int, k_max: int, block: int, p: float, rng):
    """The samples of one certification, block by block (Samples of the prefix after each block)."""
    parts = []
    for k, start in enumerate(range(0, k_max, block)):
        n = min(block, k_max - start)
        seeds = context_seeds(seed, 10 + k, np.arange(n), "certify")
        r = task.simulate(np.repeat(gains[None], n, 0), seeds)
        audited = rng.random(n) < p if p < 1 else np.ones(n, bool)
        parts.append(Samples(np.repeat(gains[None], n, 0), seeds, r.costs, r.collided, np.full(n, 10 + k), np.arange(n),
                             np.zeros(n, bool), audited))
        yield Samples.concat(parts)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--streams", type=int, default=10)
    ap.add_argument("--k-max", type=int, default=30000)
    ap.add_argument("--block", type=int, default=500)
    ap.add_argument("--targets", type=float, nargs="+", default=[0.20, 0.16])
    args = ap.parse_args()
    print(machine())
    task, gains = default_task("car"), controller()
    b = float(task.cost_bound)
    # The bets' variances, fixed before any certification sample as a run fixes them from its last
    # training batch: here from 300 rollouts of the controller on training contexts.
    pilot = task.simulate(np.repeat(gains[None], 300, 0), context_seeds(1, 10**6, np.arange(300), "train"))
    bets = {"cost": prior_variance(pilot.costs / b), "collision": prior_variance(pilot.collided.astype(float))}
    print(f"car controller {np.round(gains, 4).tolist()}, K_max {args.k_max}, blocks of {args.block}, {args.streams} streams")
    print("| audit p | target | sequential: median [min, max] | fixed K (oracle): median [min, max] | fixed K, 90% | "
          "sequential / fixed 90% | collision rate at K_max |")
    print("|---|---|---|---|---|---|---|")
    for p in (0.25, 1.0):
        share = certification.shares(ledger.delta_of(1, 0.05), 2, p)
        seq = {t: [] for t in args.targets}
        fixed = {t: [] for t in args.targets}
        rates = []
        t0 = time.perf_counter()
        for r in range(args.streams):
            rng = np.random.default_rng(r)
            for s in stream(task, gains, 1000 + r, args.k_max, args.block, p, rng):
                for t in args.targets:
                    if len(seq[t]) <= r:
                        got = certification.bounds(s, b, share, p, 0, (args.k_max, args.block), bets)
                        if got["collision_bound"] <= t or s.K == args.k_max:
                            seq[t].append(s.K if got["collision_bound"] <= t else np.inf)
                    if len(fixed[t]) <= r:
                        got = certification.bounds(s, b, share, p, 0, None, bets)
                        if got["collision_bound"] <= t or s.K == args.k_max:
                            fixed[t].append(s.K if got["collision_bound"] <= t else np.inf)
                if all(len(seq[t]) > r and len(fixed[t]) > r for t in args.targets):
                    break
            rates.append(float(s.collided.mean()))
        for t in args.targets:
            a, f = np.array(seq[t]), np.array(fixed[t])
            f90 = float(np.quantile(f, 0.9, method="higher"))
            fmt = lambda v: "not proven" if not np.isfinite(v) else f"{v:.0f}"  # noqa: E731
            print(f"| {p:g} | {100 * t:.0f}% | {fmt(np.median(a))} [{fmt(a.min())}, {fmt(a.max())}] | {fmt(np.median(f))} "
                  f"[{fmt(f.min())}, {fmt(f.max())}] | {fmt(f90)} | {np.median(a) / f90:.2f} | "
                  f"{100 * np.mean(rates):.1f}% (of the samples drawn) |")
        print(f"(p = {p:g}: {time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
