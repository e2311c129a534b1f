"""Benchmark: the PROPS update at the paper's size (L = 20 batches of M = 300) for n = 9 (the
quadrotor's gains) and n = 4, and the bound evaluation it is built on. Run by hand:

    python bench/bench_props_update.py [--repeats 21]
    OPENBLAS_NUM_THREADS=1 python bench/bench_props_update.py     # what a coordinator next to workers should use

(scipy's L-BFGS-B wakes its OpenBLAS worker thread, which spins during the objective: with other
load on a 2-core machine that alone made updates 5-8x slower.)

The replay is the real one of a PROPS run: 20 iterations on a noisy quadratic with the cost
saturated at b = 50, so the window holds 20 successive policies as in a run. Each figure is the
median over repeats of the same call (the update is deterministic, so every repeat does the
same work).
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from props.algorithms import make_algorithm  # noqa: E402
from props.bound import BoundData, inrun_bound, pac_bound  # noqa: E402
from props.replay import Batch, Replay  # noqa: E402
from props.sampling import draw_gains  # noqa: E402


def build(n: int, M: int, L: int, b: float = 50.0, seed: int = 0):
    """A PROPS run of L iterations: (alg, state to update, full replay)."""
    alg = make_algorithm("props", {"M": M, "L": L})
    state = alg.init(np.zeros(n), 1.0)
    replay = Replay(L)
    rng = np.random.default_rng(seed)
    for it in range(L):
        plan = alg.plan(state)
        xi = draw_gains(plan, seed, it, range(M))
        costs = np.clip(np.sum((xi - 1.0) ** 2, axis=1) + 0.1 * rng.standard_normal(M), 0.0, b)
        replay = replay.push(Batch(plan, xi, costs, costs > 4.0, b))
        if it < L - 1:
            state, _ = alg.tell(state, replay)
    return alg, state, replay


CPU_TIMES: dict[int, float] = {}


def median_time(fn, repeats: int) -> tuple[float, object]:
    """Median wall time of fn() over repeats (its median process CPU time goes to CPU_TIMES)."""
    out = fn()  # warm-up (imports, caches)
    times, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    CPU_TIMES[id(fn)] = statistics.median(cpu)
    return statistics.median(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=21)
    parser.add_argument("--M", type=int, default=300)
    parser.add_argument("--L", type=int, default=20)
    args = parser.parse_args()
    print(f"machine: {platform.platform()} | {platform.processor() or platform.machine()} | "
          f"os.cpu_count() = {os.cpu_count()} | python {platform.python_version()} | numpy {np.__version__} | scipy {scipy.__version__}")
    print(f"load average {os.getloadavg()[0]:.2f} (wall times grow with other load; CPU time less so)")
    print(f"PROPS update, L = {args.L}, M = {args.M}, median of {args.repeats} repeats")
    for n in (9, 4):
        alg, state, replay = build(n, args.M, args.L)
        update = lambda: alg.tell(state, replay)  # noqa: E731
        t_update, (new, info) = median_time(update, args.repeats)
        cpu_update = CPU_TIMES[id(update)]
        policy = alg.policy(new)
        t_inrun, (cost, collision) = median_time(lambda: inrun_bound(policy, replay, alg.config.delta), args.repeats)
        t_fixed, _ = median_time(lambda: pac_bound(policy, replay, alg.config.delta, alpha=new.alpha), args.repeats)
        data = BoundData(replay, "cost")
        c = np.log(1 / alg.config.delta)
        t_eval, _ = median_time(lambda: data.value_and_grad(new.mu, new.sigma, np.log(new.alpha), c), args.repeats)
        mean_cost = float(np.mean([b.costs.mean() for b in replay]))
        print(f"  n = {n}: update {t_update * 1e3:7.2f} ms wall, {cpu_update * 1e3:7.2f} ms CPU | L-BFGS-B iterations {info['optimizer/iterations']}, "
              f"evaluations {info['optimizer/evaluations']}, converged {bool(info['optimizer/converged'])} | "
              f"bound {info['props/bound_start']:.4f} -> {info['bound']:.4f} (alpha {info['alpha']:.3g}; "
              f"window mean cost {mean_cost:.4f}, b = 50)")
        print(f"          bound evaluation: J+ at fixed alpha {t_fixed * 1e3:6.2f} ms | J+ and gradient "
              f"(prepared data) {t_eval * 1e3:6.3f} ms | inrun_bound (cost and collision, alpha searched) "
              f"{t_inrun * 1e3:6.2f} ms -> cost {cost.value:.4f}, collision {collision.value:.4f} at delta/2 each")


if __name__ == "__main__":
    main()
