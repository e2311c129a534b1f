"""Benchmark: the held-out certificate of real final policies against the truth, and its wall time.
Run by hand:

    python bench/bench_certification.py [--tasks car quadrotor] [--truth 100000]

For each task: `props-coord start` on its defaults (to the stopping rule, no certificate), then the
truth of the final policy and of its mean gains from `--truth` fresh rollouts (simulated here, on
contexts from the training streams of an iteration no run reaches, so disjoint from the
certificate's), then for K in {1000, 3000, 10000, 30000} the certificate on the first K held-out
samples (the very samples `props-coord certify --samples K` draws: the certification streams) and
certificate / truth for cost and collision, and the wall time of `props-coord certify --samples K`
with 2 local workers, end to end. The goal (issue 12) at K = 10000: collision certificate within
1.3x of the true rate, cost certificate within 1.2x of the true mean.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import free_port, machine  # noqa: E402
from coordinator import certification  # noqa: E402
from props.certificate import certify_held_out  # noqa: E402
from props.sampling import context_seeds, gains_from_draws, standard_draws  # noqa: E402
from rollout_worker.tasks import make_task  # noqa: E402

KS = (1000, 3000, 10000, 30000)
TRUTH_ITERATION = 10**9  # contexts of the truth: an iteration no run reaches, training streams
CHUNK = 5000


def simulate(task, plan, seed, it, n, purpose):
    """costs, collided of samples 0..n-1 of batch `it` of `plan` (chunked to bound memory)."""
    costs, collided = np.empty(n), np.empty(n, bool)
    for a in range(0, n, CHUNK):
        idx = np.arange(a, min(n, a + CHUNK))
        z = standard_draws(seed, it, idx, plan.n, plan.antithetic, purpose)
        res = task.simulate(gains_from_draws(plan, z), context_seeds(seed, it, idx, purpose))
        costs[idx], collided[idx] = res.costs, res.collided
    return costs, collided


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=["car", "quadrotor"])
    ap.add_argument("--truth", type=int, default=100_000)
    args = ap.parse_args()
    print(machine())
    for name in args.tasks:
        run_dir = Path(tempfile.mkdtemp(prefix=f"bench-cert-{name}-")) / "run"
        port = free_port()
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "coordinator.cli", "start", "--task", name, "--certify-samples", "0", "--no-display",
                        "--listen", f"tcp/127.0.0.1:{port}", "--run-dir", str(run_dir), "--local-workers", "2"],
                       check=True, stdout=subprocess.DEVNULL)
        final = json.loads((run_dir / "final_policy.json").read_text())
        config = json.loads((run_dir / "config.json").read_text())
        task, seed = make_task(config["task_spec"]), config["config"]["seed"]
        print(f"\n## {name}: run to iteration {final['iteration']} in {time.perf_counter() - t:.1f} s; b = {task.cost_bound}")
        targets = certification.targets(final)
        for index, (target, plan) in enumerate(targets):
            t = time.perf_counter()
            true_cost, true_coll = simulate(task, plan, seed, TRUTH_ITERATION, args.truth, "train")
            truth_s = time.perf_counter() - t
            mean, rate = true_cost.mean(), true_coll.mean()
            se = true_cost.std() / np.sqrt(args.truth)
            it = certification.iteration_of(final["iteration"], index)
            held_cost, held_coll = simulate(task, plan, seed, it, max(KS), "certify")
            print(f"\n{target}: truth from {args.truth} rollouts ({truth_s:.0f} s): cost {mean:.4f} (se {se:.4f}), "
                  f"P(collision) {rate:.4f}")
            print("| K | cost certificate | / truth | collision certificate | / truth | goal (K = 10000) |")
            print("|---|---|---|---|---|---|")
            for K in KS:
                c = certify_held_out(held_cost[:K], held_coll[:K], task.cost_bound, 0.05)
                rc, rp = c.cost_bound / mean, (c.collision_bound / rate if rate > 0 else float("inf"))
                goal = ("met" if rc <= 1.2 and rp <= 1.3 else "not met") if K == 10000 else ""
                print(f"| {K} | {c.cost_bound:.4f} | {rc:.3f} | {c.collision_bound:.4f} | {rp:.3f} | {goal} |")
        print("\nwall time of `props-coord certify --samples K` (both targets, 2 local workers, end to end):")
        for K in KS:
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "coordinator.cli", "certify", str(run_dir), "--samples", str(K),
                            "--listen", f"tcp/127.0.0.1:{port}", "--local-workers", "2"], check=True, stdout=subprocess.DEVNULL)
            print(f"  K = {K}: {time.perf_counter() - t:.1f} s for {2 * K} rollouts")


if __name__ == "__main__":
    main()
