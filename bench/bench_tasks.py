"""Benchmark: rollout-steps per second per core of each task at B = 300 with its default obstacle count,
side by side with a naive loop over one rollout at a time, and peak memory. Run by hand:

    python bench/bench_tasks.py [--batch 300] [--repeats 5] [--naive 8]

Rows per task:
  batched         task.simulate on the whole batch (contexts, kernel, fcl, costs: what a worker does)
  kernel alone    task.simulate(prepared=task.prepare(seeds)): the same with the seed-only work
                  (contexts, the quadrotor's noise) done ahead, i.e. the compiled rollout loop with
                  its fcl calls and costs; measured interleaved with `batched`, in CPU time of this
                  process (time.process_time: what another process on a shared core does not add)
                  and wall time; "simulate / kernel" is their ratio (goal: <= 1.10)
  one at a time   the same compiled simulate called once per rollout (B = 1)
  naive           one rollout at a time through plain Python: for the car, the very same code with
                  numba disabled (NUMBA_DISABLE_JIT=1, in a subprocess); for the quadrotor, its
                  plain-numpy reference model (quadrotor_reference.rollout, no collision checks)
rollout-steps = rollouts x n_steps (what a worker delivers). The car also reports the steps it
integrated (a collided rollout stops early) and its fcl calls per batch. Everything is single
threaded, so steps/s is per core. Policies: each task's default policy (many collisions) and, for
the car, a learned-like policy with few collisions (full-length rollouts: the slower case).
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))  # common.py, also when imported as bench.bench_tasks

from common import machine  # noqa: E402  (bench/, the script's own folder)

from rollout_worker.tasks import default_task  # noqa: E402

CAR_LEARNED = np.array([0.72, 0.75, 7.0, 8.1])


def policy_batch(task, b: int, mu=None, seed: int = 0):
    mu0, sigma = task.default_policy()
    mu = mu0 if mu is None else mu
    sigma = sigma if mu is mu0 else 0.05 * np.abs(mu) + 0.01
    rng = np.random.default_rng(seed)
    return mu + sigma * rng.standard_normal((b, task.n)), rng.integers(0, 2**63, b, dtype=np.uint64)


def timed(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def versus_kernel(task, gains, seeds, repeats: int) -> dict:
    """simulate against simulate(prepared=...) (the kernel alone), interleaved, median CPU and wall seconds."""
    prepared = task.prepare(seeds)
    cpu_s, cpu_k, wall_s, wall_k, prep = [], [], [], [], []
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        task.simulate(gains, seeds)
        c1, w1 = time.process_time(), time.perf_counter()
        task.simulate(gains, seeds, prepared=prepared)
        c2, w2 = time.process_time(), time.perf_counter()
        task.prepare(seeds)
        c3 = time.process_time()
        cpu_s.append(c1 - c0), cpu_k.append(c2 - c1), wall_s.append(w1 - w0), wall_k.append(w2 - w1), prep.append(c3 - c2)
    med = statistics.median
    nominal = len(seeds) * task.n_steps
    return {"simulate_cpu_s": med(cpu_s), "kernel_cpu_s": med(cpu_k), "prepare_cpu_s": med(prep),
            "simulate_steps_per_cpu_s": nominal / med(cpu_s), "kernel_steps_per_cpu_s": nominal / med(cpu_k),
            "simulate_over_kernel_cpu": med(cpu_s) / med(cpu_k), "simulate_over_kernel_wall": med(wall_s) / med(wall_k)}


def peak_memory(fn) -> float:
    """MiB allocated at peak (tracemalloc: Python and numpy buffers) during one call."""
    tracemalloc.start()
    fn()
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2**20


def naive_car(n: int, mu: list | None) -> dict:
    """Run in a subprocess with NUMBA_DISABLE_JIT=1: the car's own code, interpreted, B = 1 at a time."""
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    code = (
        "import json, sys, time, numpy as np\n"
        f"sys.path.insert(0, {str(ROOT)!r})\n"
        "from bench.bench_tasks import policy_batch\n"
        "from rollout_worker.tasks import default_task\n"
        "t = default_task('car')\n"
        f"mu = None if {mu!r} is None else np.array({mu!r})\n"
        f"g, s = policy_batch(t, {n}, mu)\n"
        "t0 = time.perf_counter()\n"
        f"for i in range({n}): t.simulate(g[i:i+1], s[i:i+1])\n"
        "print(json.dumps({'seconds': time.perf_counter() - t0}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_car(b: int, repeats: int, n_naive: int) -> list[dict]:
    task = default_task("car")
    rows = []
    for label, mu in (("default policy", None), ("learned-like policy", CAR_LEARNED)):
        gains, seeds = policy_batch(task, b, mu)
        task.simulate(gains[:2], seeds[:2])  # compile (or load numba's cache)
        t_batch = timed(lambda: task.simulate(gains, seeds), repeats)
        stats: dict = {}
        res, steps = task._run(task.check_inputs(gains, seeds)[0], seeds, task.contexts(seeds), False, stats)
        t_one = timed(lambda: [task.simulate(gains[i:i + 1], seeds[i:i + 1]) for i in range(b)], 1)
        vs = versus_kernel(task, gains, seeds, 3 * repeats)
        naive = naive_car(n_naive, None if mu is None else mu.tolist())
        t_naive_per = naive["seconds"] / n_naive
        nominal = b * task.n_steps
        rows.append({
            "task": "car", "policy": label, "B": b, "n_steps": task.n_steps,
            "obstacles": task.params.n_obstacles,
            "collision_rate": float(res.collided.mean()),
            "batched_s": t_batch, "batched_steps_per_s": nominal / t_batch,
            "integrated_steps_per_s": int(steps.sum()) / t_batch,
            "integrated_fraction": int(steps.sum()) / nominal,
            "fcl_calls_per_batch": stats.get("fcl_calls", 0),
            "one_at_a_time_steps_per_s": nominal / t_one,
            "naive_steps_per_s": task.n_steps / t_naive_per, "naive_rollouts": n_naive,
            "ratio_batched_vs_naive": (nominal / t_batch) / (task.n_steps / t_naive_per),
            "peak_traced_MiB": peak_memory(lambda: task.simulate(gains, seeds)),
            "peak_traced_MiB_with_trajectories": peak_memory(lambda: task.simulate(gains, seeds, trajectories=True)),
            **vs,
        })
    return rows


def bench_quadrotor(b: int, repeats: int, n_naive: int) -> list[dict]:
    try:
        from rollout_worker.tasks import quadrotor as Q
        from rollout_worker.tasks import quadrotor_reference as ref
    except ImportError:
        return []
    task = default_task("quadrotor")
    gains, seeds = policy_batch(task, b)
    task.simulate(gains[:2], seeds[:2])
    t_batch = timed(lambda: task.simulate(gains, seeds), repeats)
    res = task.simulate(gains, seeds)
    vs = versus_kernel(task, gains, seeds, 3 * repeats)
    t_one = timed(lambda: [task.simulate(gains[i:i + 1], seeds[i:i + 1]) for i in range(b)], 1)
    ctxs = task.contexts(seeds[:n_naive])
    t0 = time.perf_counter()
    for i in range(n_naive):
        ref.rollout(ctxs.start[i], gains[i], ctxs.obstacles[i], Q.force_noise(task.params, int(seeds[i])), task.params)
    t_naive_per = (time.perf_counter() - t0) / n_naive
    nominal = b * task.n_steps
    return [{
        "task": "quadrotor", "policy": "default policy", "B": b, "n_steps": task.n_steps,
        "collision_rate": float(res.collided.mean()),
        "batched_s": t_batch, "batched_steps_per_s": nominal / t_batch,
        "one_at_a_time_steps_per_s": nominal / t_one,
        "naive_steps_per_s": task.n_steps / t_naive_per, "naive_rollouts": n_naive,
        "ratio_batched_vs_naive": (nominal / t_batch) / (task.n_steps / t_naive_per),
        "peak_traced_MiB": peak_memory(lambda: task.simulate(gains, seeds)),
        "peak_traced_MiB_with_trajectories": peak_memory(lambda: task.simulate(gains, seeds, trajectories=True)),
        **vs,
    }]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--naive", type=int, default=8, help="rollouts in the naive loop")
    ap.add_argument("--json", action="store_true", help="print the rows as JSON too")
    args = ap.parse_args()
    rows = bench_car(args.batch, args.repeats, args.naive) + bench_quadrotor(args.batch, args.repeats, args.naive)
    print(f"# {machine()}, single-threaded")
    head = f"{'task':10s} {'policy':20s} {'coll':>5s} {'batched':>12s} {'one-at-a-time':>14s} {'naive':>10s} {'ratio':>7s} {'peak MiB':>9s}"
    print(head)
    for r in rows:
        print(f"{r['task']:10s} {r['policy']:20s} {r['collision_rate']:5.2f} {r['batched_steps_per_s'] / 1e6:9.2f} M/s "
              f"{r['one_at_a_time_steps_per_s'] / 1e6:11.2f} M/s {r['naive_steps_per_s'] / 1e3:7.1f} k/s "
              f"{r['ratio_batched_vs_naive']:6.0f}x {r['peak_traced_MiB']:6.1f} ({r['peak_traced_MiB_with_trajectories']:.1f} w/ traj)")
        if r["task"] == "car":
            print(f"{'':31s} integrated {r['integrated_steps_per_s'] / 1e6:.2f} M/s ({100 * r['integrated_fraction']:.0f}% of "
                  f"nominal steps), {r['fcl_calls_per_batch']} fcl calls per batch of {r['B']}, "
                  f"batch time {1e3 * r['batched_s']:.1f} ms")
        else:
            print(f"{'':31s} batch time {1e3 * r['batched_s']:.1f} ms")
        print(f"{'':31s} simulate {r['simulate_steps_per_cpu_s'] / 1e6:.2f} M/s against the kernel alone "
              f"{r['kernel_steps_per_cpu_s'] / 1e6:.2f} M/s (CPU time): simulate / kernel {r['simulate_over_kernel_cpu']:.3f} "
              f"(wall {r['simulate_over_kernel_wall']:.3f}); prepare {1e3 * r['prepare_cpu_s']:.2f} ms a batch")
    print(f"process max RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    if args.json:
        print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
