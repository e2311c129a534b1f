"""Benchmark: the coordinator's bound work per sample, before and after the compiled, blocked, threaded
kernels (props/bound_kernel.py), side by side in one process. Run by hand:

    python bench/bench_bound.py [--M 300 3000 30000] [--threads 1 2] [--repeats 7]

For each M (L = 20 batches of a car-like window, n = 4 gains, b = 20) it prints, per implementation
("before": the code as it was, kept below; "after" at each thread count):
- J+ eval: one J+-and-gradient evaluation on prepared data (the L-BFGS-B objective's call), and the
  numba kernel inside it alone;
- update: one PROPS update (cold window data, as each new batch makes it), the time of it spent in
  the compiled passes ("kernels": before, only the J+-and-gradient kernel was compiled), and per
  L-BFGS-B evaluation its wall time (the figure the issue measured) and what is outside the kernels;
- inrun_bound: the cost and collision bounds of the new policy, alpha searched without a hint (grid,
  then Brent), and hinted: from alphas 10% off the optimum, as the coordinator passes the last
  iteration's ("after": Newton's steps from the hint, 3-5 passes; "before": Brent on a bracket
  around it, 10-15 evaluations).
Repeats are interleaved across the implementations (so that load on a shared machine falls on all
alike); each figure is the median. It then checks that "after" gives the same bits at every thread
count, and how far it is from "before".

The window is a real PROPS run: L iterations on a car-like cost (gains start at the car's default
policy; a rollout collides with a probability that grows with the distance of |xi| from good gains,
and then costs b; otherwise a cost of 2 to ~8), so it holds 20 successive policies as in a run.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import props.algorithms.props as props_module  # noqa: E402
import props.bound as bound  # noqa: E402
from bench.common import machine  # noqa: E402
from props import bound_kernel  # noqa: E402
from props.algorithms import make_algorithm  # noqa: E402
from props.replay import Batch, Replay  # noqa: E402
from props.sampling import draw_gains  # noqa: E402

GOOD = np.array([0.72, 0.75, 7.0, 8.1])  # gains that rarely collide (rollout_worker/tasks/car.py)
WIDTH = np.array([0.5, 0.5, 5.0, 5.0])
B = 20.0  # the car's cost bound


def car_like(xi: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """(costs (M,), collided (M,)): collisions cost b; P(collision) ~ 83% at the car's default policy."""
    d2 = np.sum(((np.abs(xi) - GOOD) / WIDTH) ** 2, axis=1)
    collided = rng.random(xi.shape[0]) < 0.06 + 0.94 * (1.0 - np.exp(-0.5 * d2))
    costs = np.minimum(2.0 + 0.3 * d2 + rng.gamma(2.0, 0.5, xi.shape[0]), B)
    return np.where(collided, B, costs), collided


def build(M: int, L: int, seed: int = 0):
    """A PROPS run of L iterations on the car-like cost: (alg, state to update, full replay)."""
    alg = make_algorithm("props", {"M": M, "L": L})
    state = alg.init(np.array([0.5, 1.0, 1.0, 2.0]), np.array([0.3, 0.5, 1.0, 1.5]))
    replay = Replay(L)
    for it in range(L):
        plan = alg.plan(state)
        xi = draw_gains(plan, seed, it, range(M))
        costs, collided = car_like(xi, np.random.default_rng((seed, it)))
        replay = replay.push(Batch(plan, xi, costs, collided, B))
        if it < L - 1:
            state, _ = alg.tell(state, replay)
    return alg, state, replay


# -- "before": the bound's per-sample passes as they were (numpy log density and psi, the single-loop
# kernel, the window's samples stacked again by every call) ------------------------------------------

def _before_log_l(self, plan):
    t = self.log_c + plan.log_pdf(self.xi) + 0.5 * self.n * bound._LOG2PI if self.xi.shape[0] else self.log_c
    return t if self.starts is None else np.logaddexp.reduceat(t, self.starts)


def _before_value(self, log_l, log_s, log_alpha, log_inv_delta, l=None):
    la = np.asarray(log_alpha, dtype=np.float64)
    psi = bound._psi_log(la[..., None] + log_l).sum(axis=-1)
    return (psi + log_inv_delta) / (np.exp(la) * self.N) + np.exp(la + log_s - np.log(2.0 * self.N))


def _before_window_data(replay, kind="cost"):
    return bound.BoundData(replay, kind)


IN_KERNELS = [0.0]  # seconds spent inside the compiled passes since the last reset


def _clocked(kernel):
    def call(*args):
        t = time.perf_counter()
        try:
            return kernel(*args)
        finally:
            IN_KERNELS[0] += time.perf_counter() - t
    return call


@contextlib.contextmanager
def implementation(name: str, threads: int):
    """Run the bound as `name` ("before" or "after") with `threads` kernel threads ("after" only), its
    compiled passes clocked into IN_KERNELS."""
    saved = [(bound.BoundData, "log_l"), (bound.BoundData, "value"), (bound, "psi_sums"), (bound, "exp_l"),
             (bound, "window_data"), (props_module, "window_data"), (bound, "log_l_diag"), (bound, "psi_sum_at"),
             (bound, "_newton_log_alpha"), (bound, "psi_derivs_at")]
    old = [getattr(o, a) for o, a in saved]
    old_threads = bound_kernel.threads()
    bound.clear_window_cache()
    try:
        if name == "before":
            # Before: no Newton step in the alpha search (Brent from the hint, as it was).
            new = [_before_log_l, _before_value, _clocked(bound_kernel.psi_sums_serial), lambda log_l: None,
                   _before_window_data, _before_window_data, None, None, lambda *a: None, None]
        else:
            bound_kernel.set_threads(threads)
            new = old[:2] + [_clocked(bound_kernel.psi_sums)] + old[3:6] + [_clocked(bound_kernel.log_l_diag),
                                                                           _clocked(bound_kernel.psi_sum_at), old[8],
                                                                           _clocked(bound_kernel.psi_derivs_at)]
        for (o, a), v in zip(saved, new):
            setattr(o, a, v)
        yield
    finally:
        for (o, a), v in zip(saved, old):
            setattr(o, a, v)
        bound_kernel.set_threads(old_threads)
        bound.clear_window_cache()


def kernel_of(name: str):
    return bound_kernel.psi_sums_serial if name == "before" else bound_kernel.psi_sums


def timed(fn, inner: int = 1):
    """(mean wall time of `inner` calls of fn, its result): short calls are timed in bursts."""
    t = time.perf_counter()
    for _ in range(inner):
        out = fn()
    return (time.perf_counter() - t) / inner, out


def run_m(M: int, L: int, thread_counts: list[int], repeats: int) -> None:
    t_build = time.perf_counter()
    alg, state, replay = build(M, L)
    t_build = time.perf_counter() - t_build
    delta = alg.config.delta
    c = math.log(1.0 / delta)
    data = bound.BoundData(replay, "cost")
    U = data.xi.shape[0]
    print(f"\nM = {M}, L = {L}: U = {U} kept samples (cost > 0) of {M * L}, {bound_kernel.n_blocks(U)} block(s) of "
          f"{bound_kernel.BLOCK}; window built in {t_build:.1f} s")
    impls = [("before", 1)] + [("after", t) for t in thread_counts]
    columns = ("eval", "kernel", "update", "update_k", "inrun", "inrun_k", "hinted")
    times = {k: {c: [] for c in columns} for k in impls}
    inner = max(1, 200_000 // max(U, 1))  # calls per burst for the J+ eval and kernel figures
    with implementation("after", thread_counts[0]):
        cost0, collision0 = bound.inrun_bound(alg.policy(alg.tell(state, replay)[0]), replay, delta)
    # The coordinator passes the last iteration's alphas as hints: here, the ones found without, 10% off.
    hints = (1.1 * cost0.alpha, 0.9 * collision0.alpha)
    outputs = {}
    mu, sigma, la = state.mu, state.sigma, math.log(state.alpha)
    for rep in range(repeats + 1):  # the first round warms up (kernels loaded, threads started)
        for key in impls:
            name, threads = key
            with implementation(name, threads):
                kernel = kernel_of(name)
                d = bound.BoundData(replay, "cost")
                t_eval, grad = timed(lambda: d.value_and_grad(mu, sigma, la, c, extend=True), inner)
                t_kernel, _ = timed(lambda: kernel(d.xi, d.log_c, mu, sigma, la), inner)
                bound.clear_window_cache()
                IN_KERNELS[0] = 0.0
                t_update, (new, info) = timed(lambda: alg.tell(state, replay))
                k_update = IN_KERNELS[0]
                bound.clear_window_cache()
                policy = alg.policy(new)
                IN_KERNELS[0] = 0.0
                t_inrun, (cost, collision) = timed(lambda: bound.inrun_bound(policy, replay, delta))
                k_inrun = IN_KERNELS[0]
                bound.clear_window_cache()
                t_hinted, hinted = timed(lambda: bound.inrun_bound(policy, replay, delta, alpha_hints=hints))
            if rep:
                for k, v in zip(columns, (t_eval, t_kernel, t_update, k_update, t_inrun, k_inrun, t_hinted)):
                    times[key][k].append(v)
            outputs[key] = (grad, new, info, cost, collision, hinted)
    ms = lambda key, k: 1e3 * statistics.median(times[key][k])  # noqa: E731
    print(f"  {'':16} {'J+ eval':>8} {'kernel':>8} | {'update':>8} {'kernels':>8} {'evals':>5} {'upd/eval':>8} "
          f"{'outside':>8} | {'inrun':>8} {'kernels':>8} {'hinted':>8}")
    for key in impls:
        name, threads = key
        evals = outputs[key][2]["optimizer/evaluations"]
        label = f"{name}" + (f", {threads} thr" if name == "after" else " (1 thr)")
        print(f"  {label:16} {ms(key, 'eval'):8.3f} {ms(key, 'kernel'):8.3f} | {ms(key, 'update'):8.2f} "
              f"{ms(key, 'update_k'):8.2f} {evals:5d} {ms(key, 'update') / evals:8.3f} "
              f"{(ms(key, 'update') - ms(key, 'update_k')) / evals:8.3f} | {ms(key, 'inrun'):8.2f} "
              f"{ms(key, 'inrun_k'):8.2f} {ms(key, 'hinted'):8.2f}")
    print(f"  (ms, median of {repeats}; J+ eval and kernel: mean of bursts of {inner}; kernels: time inside the compiled "
          f"passes; outside: (update - kernels) / evals)")
    base = impls[0]
    for key in impls[1:]:
        r = {k: ms(base, k) / ms(key, k) for k in ("eval", "kernel", "update", "inrun", "hinted")}
        print(f"  speed-up {key[0]}, {key[1]} thr: J+ eval x{r['eval']:.2f}, kernel x{r['kernel']:.2f}, "
              f"update x{r['update']:.2f}, inrun_bound x{r['inrun']:.2f}, hinted x{r['hinted']:.2f}")
    # Determinism: "after" must give the same bits whatever the thread count.
    def numbers(o):
        grad, new, _, cost, collision, hinted = o
        values = [grad[0], grad[1], grad[2], grad[3], new.mu, new.sigma, new.bound, cost.value, collision.value,
                  hinted[0].value, hinted[1].value]
        alphas = [new.alpha, cost.alpha, collision.alpha, hinted[0].alpha, hinted[1].alpha]
        return tuple(np.concatenate([np.atleast_1d(np.asarray(v, dtype=np.float64)) for v in group]) for group in (values, alphas))

    afters = [numbers(outputs[k]) for k in impls[1:]]
    same = all(np.array_equal(afters[0][g], a[g]) for a in afters[1:] for g in (0, 1))
    print(f"  after, threads {thread_counts}: J+, gradient, update (mu, sigma, alpha, bound) and in-run bounds "
          f"{'bit-identical' if same else 'DIFFER'}")
    before = numbers(outputs[base])
    rel = [np.max(np.abs(afters[0][g] - before[g]) / np.maximum(np.abs(before[g]), 1e-300)) for g in (0, 1)]
    grad_same = np.array_equal(afters[0][0][:10], before[0][:10])
    print(f"  after vs before, max relative difference: {rel[0]:.1e} in J+, gradient, mu, sigma and bounds "
          f"(J+ and gradient {'bit-identical' if grad_same else 'differ'}), {rel[1]:.1e} in the alphas (the 1-D search "
          f"stops within 1e-7 in log alpha); bound {outputs[base][1].bound:.6f} -> {outputs[impls[1]][1].bound:.6f}, "
          f"in-run cost bound {outputs[base][3].value:.6f} -> {outputs[impls[1]][3].value:.6f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--M", type=int, nargs="+", default=[300, 3000, 30000])
    parser.add_argument("--L", type=int, default=20)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    print(f"machine: {machine()}")
    print(f"numba {numba.__version__}: default_threads() = {bound_kernel.default_threads()}, BLOCK = {bound_kernel.BLOCK}; "
          f"BLAS threads as the coordinator's: 1")
    for M in args.M:
        run_m(M, args.L, args.threads, args.repeats)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):  # as the coordinator runs (coordinator/run.py)
        main()
