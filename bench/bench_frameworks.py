"""The project against the plain ways to parallelize the same PROPS loop. Run by hand:

    python bench/bench_frameworks.py [--M 300 3000] [--workers 1 2] [--iterations N] [--repeats 5]
                                     [--seed 0] [--runners project pool ray] [--to-stop] [--json out.json]

The same PROPS rollouts and updates on the car task (M samples per iteration, L = 20, delta = 0.05,
N iterations, no held-out certification), executed three ways, side by side in one session
(interleaved repeats, the runners' order rotated each repeat, so load drifts hit all of them):

(project) coordinator.api.run: the embedded Zenoh router, W local worker processes, leases,
    audits (2% of each worker's samples re-simulated in the coordinator), checkpoints at the
    default cadence (at most one a second, --checkpoint-seconds), progress records. Its pipelining: the next policy is published before the current
    one is bounded, so workers simulate while the coordinator computes the in-run bound.
(pool) a multiprocessing "spawn" Pool of W processes, each building the task once (initializer):
    per iteration, the M sample indices in W contiguous chunks, one pool task each (gains by
    props.sampling.draw_gains, contexts by context_seeds, task.simulate); the main process
    assembles the Batch, pushes it into the Replay, tells the algorithm and computes the in-run
    bound, in sequence.
(ray) the same loop on W Ray actors (each builds the task once), ray.get of the W chunk results
    per iteration; ray.init and ray.shutdown are inside each run's end-to-end time. Ray is not a
    project dependency: without it this runner is skipped with a note. To run it:
        python3 -m venv /work/raybench-venv && . /work/raybench-venv/bin/activate &&
        pip install -c constraints.txt -e . ray && python bench/bench_frameworks.py

Per iteration, in steady state: the median over iterations >= 3 of the time between consecutive
iteration reports (for the project, consecutive progress records' elapsed_s; for pool and ray the
same point of the loop: after the in-run bound). End to end: the wall clock around the whole run,
start of the processes included. Memory: PSS of the process and all its descendants (workers,
router, Ray's daemons) at the last iteration.

--to-stop: every runner runs to the car's stopping rule (in-run bound on cost <= 4.5, the task's
default threshold, checked after each iteration as coordinator/run.py does; --iterations is then the
most), so "end to end" is the time from launch to the stopping rule.

The runs are checked to be the same computation: pool's and ray's policy after every iteration and
their final mu and factor must equal the project's bit for bit (a FAIL line, and exit status 1).
The machine and its load are printed with the figures; on a shared machine compare the ratios.
"""
from __future__ import annotations

import argparse
import importlib
import itertools
import json
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import free_port, machine  # noqa: E402

# Only what a simulation process needs is imported at the top: spawn's children import this module
# again (as __mp_main__), and the project's workers do not import zenoh's coordinator, scipy or the
# bound either. The rest is imported where it is used.
from props.sampling import context_seeds, draw_gains  # noqa: E402
from rollout_worker.tasks import default_task  # noqa: E402

TASK = "car"
L, DELTA = 20, 0.05  # the project's defaults (RunConfig), passed to the pool's and ray's PROPS too


def default_iterations(M: int) -> int:
    """A few seconds of work per run on 2 cores: 30 iterations of M = 300, 12 of M = 3000."""
    return max(8, min(30, round(30 * (300 / M) ** 0.4)))


# ---- the simulation side (pool processes and Ray actors) --------------------------------------
class Simulator:
    """One simulation process's task, built once (as a project worker does), warmed up so that the
    first chunk does not pay for loading the compiled kernels from numba's cache."""

    def __init__(self) -> None:
        self.task = default_task(TASK)
        mu, _ = self.task.default_policy()
        self.task.simulate(np.tile(np.asarray(mu, float), (2, 1)), np.arange(2, dtype=np.uint64))

    def run(self, plan, seed: int, it: int, lo: int, hi: int):
        """Samples [lo, hi) of iteration `it`: their gains, costs and collision flags. Sample j depends
        on (seed, it, j) alone, so any split of the indices gives the same rows."""
        idx = np.arange(lo, hi)
        xi = draw_gains(plan, seed, it, idx)
        res = self.task.simulate(xi, context_seeds(seed, it, idx))
        return xi, np.asarray(res.costs), np.asarray(res.collided)


_SIM: Simulator | None = None


def _pool_init() -> None:
    global _SIM
    _SIM = Simulator()


def _pool_chunk(args):
    return _SIM.run(*args)


def chunks(M: int, W: int) -> list[tuple[int, int]]:
    """W contiguous ranges of [0, M), sizes within one of each other. Contiguous, like the project's
    leases: concatenated in order they give the batch in sample-index order, row j = sample j, which
    the bound's sums need to come out bit-identical (a strided split would reorder the rows)."""
    edges = np.linspace(0, M, W + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in itertools.pairwise(edges) if b > a]


# ---- the loop the pool and ray runners share -----------------------------------------------------
def props_loop(simulate, M: int, W: int, N: int, t0: float, memory=None, threshold: float | None = None) -> dict:
    """N iterations of PROPS as coordinator/run.py `train` does them (pipeline_depth 0), with
    simulate(plan, it, ranges) -> [(xi, costs, collided)] per range, in range order; with a
    threshold, stopped once the in-run bound on cost is at or below it (the stopping rule)."""
    from threadpoolctl import threadpool_limits

    from props.algorithms import make_algorithm
    from props.bound import inrun_bound, set_threads, warm_up
    from props.replay import Batch, Replay

    task = default_task(TASK)
    b = float(task.cost_bound)
    alg = make_algorithm("props", {"M": M, "L": L, "delta": DELTA})
    mu0, sigma0 = task.default_policy()
    state = alg.init(np.asarray(mu0, float), np.asarray(sigma0, float))
    replay, hints = Replay(L), (None, None)
    ranges = chunks(M, W)
    elapsed, walls, mus, factors, bounds = [], [], [], [], []
    mem = None
    # As the coordinator: one BLAS thread in the main process (L-BFGS-B's small products gain nothing
    # from threads, which spin beside the workers), the bound's kernels on the cores the workers leave.
    with threadpool_limits(limits=1):
        set_threads(max(1, (os.cpu_count() or 1) - W))
        warm_up()
        for it in range(N):
            plan = alg.plan(state)
            tb = time.perf_counter()
            parts = simulate(plan, it, ranges)
            walls.append(time.perf_counter() - tb)
            batch = Batch(plan=plan, xi=np.concatenate([p[0] for p in parts]), costs=np.concatenate([p[1] for p in parts]),
                          collided=np.concatenate([p[2] for p in parts]), b=b)
            replay = replay.push(batch)  # close_batch
            # tell_ahead: the next policy, from the window with this batch (none after the last one).
            ahead = alg.tell(state, replay) if it + 1 < N else None
            # report: the paper's bound of the policy that drew this batch, jointly at delta, its
            # alpha searches started from the last iteration's. Included because the coordinator
            # computes it every iteration (progress, the stopping rule): the same work on both sides.
            cost_bound, collision_bound = inrun_bound(alg.policy(state), replay, DELTA, alpha_hints=hints)
            hints = (cost_bound.alpha, collision_bound.alpha)
            policy = alg.policy(state)
            mus.append(np.array(policy.mu))
            factors.append(np.array(policy.factor))
            bounds.append(cost_bound.value)
            elapsed.append(time.perf_counter() - t0)
            stopping = threshold is not None and cost_bound.value <= threshold
            if (it == N - 1 or stopping) and memory is not None:
                mem = memory()
            if ahead is None or stopping:
                break
            state, _ = ahead
    return {"elapsed": elapsed, "batch_walls": walls, "mus": mus, "factors": factors, "bounds": bounds,
            "mu": mus[-1], "factor": factors[-1], "pss_mb": mem}


# ---- the runners ------------------------------------------------------------------------------------
def steady_ms(elapsed: list[float]) -> float:
    """Median time between consecutive iteration reports, iterations 0-2 (start, warm-up) left out."""
    periods = np.diff(np.asarray(elapsed))[2:]
    return 1e3 * float(np.median(periods)) if periods.size else float("nan")


def tree_pss_mb() -> float:
    """PSS (or RSS where smaps_rollup is unreadable) of this process and all its descendants, in MB:
    shared pages are divided among the processes that map them, so the sum is not inflated."""
    parent = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    tree, todo = set(), [os.getpid()]
    while todo:
        p = todo.pop()
        tree.add(p)
        todo.extend(c for c, pp in parent.items() if pp == p and c not in tree)
    kb = 0
    for p in tree:
        for name, key in (("smaps_rollup", "Pss:"), ("status", "VmRSS:")):
            try:
                line = next(x for x in Path(f"/proc/{p}/{name}").read_text().splitlines() if x.startswith(key))
                kb += int(line.split()[1])
                break
            except (OSError, StopIteration, ValueError):
                continue
    return kb / 1024


def run_project(M: int, W: int, N: int, seed: int, threshold: float | None = None) -> dict:
    from coordinator.api import run

    mem = {}

    def on_progress(record: dict) -> None:
        mem["pss_mb"] = tree_pss_mb() if record["iteration"] == N - 1 or (threshold and record["bound"]["cost"] <= threshold) else mem.get("pss_mb")

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        result = run(TASK, "props", M=M, L=L, delta=DELTA, local_workers=W, certify_samples=0, bound_threshold=threshold or 1e-9,
                     max_iterations=N, seed=seed, listen=f"tcp/127.0.0.1:{free_port()}", run_dir=str(Path(tmp) / "run"),
                     on_progress=on_progress)
        wall = time.perf_counter() - t0
    recs = result.progress
    return {"elapsed": [r["elapsed_s"] for r in recs], "batch_walls": [r["batch_wall_s"] for r in recs],
            "mus": [np.asarray(r["policy"]["mu"], float) for r in recs],
            "factors": [np.asarray(r["policy"]["factor"], float) for r in recs],
            "bounds": [r["bound"]["cost"] for r in recs], "mu": result.mu, "factor": result.factor,
            "pss_mb": mem.get("pss_mb"), "wall_s": wall, "interrupted": result.interrupted}


def run_pool(M: int, W: int, N: int, seed: int, threshold: float | None = None) -> dict:
    # spawn, not fork: fork copies a process that holds threads (zenoh's from the project runs, the
    # bound's helpers, OpenBLAS), which can deadlock its children; and the project's workers are
    # fresh interpreters too, so both sides pay a real process start inside the end-to-end time.
    ctx = multiprocessing.get_context("spawn")
    t0 = time.perf_counter()
    with ctx.Pool(W, initializer=_pool_init) as pool:
        out = props_loop(lambda plan, it, ranges: pool.map(_pool_chunk, [(plan, seed, it, lo, hi) for lo, hi in ranges]),
                         M, W, N, t0, tree_pss_mb, threshold)
    out["wall_s"] = time.perf_counter() - t0  # the pool's teardown included
    return out


def run_ray(ray, M: int, W: int, N: int, seed: int, threshold: float | None = None) -> dict:
    import logging

    t0 = time.perf_counter()
    ray.init(num_cpus=W, include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    init_s = time.perf_counter() - t0
    try:
        actor = ray.remote(num_cpus=1)(Simulator)
        actors = [actor.remote() for _ in range(W)]

        def simulate(plan, it, ranges):
            return ray.get([a.run.remote(plan, seed, it, lo, hi) for a, (lo, hi) in zip(actors, ranges)])

        out = props_loop(simulate, M, W, N, t0, tree_pss_mb, threshold)
    finally:
        ts = time.perf_counter()
        ray.shutdown()
        shutdown_s = time.perf_counter() - ts
    out.update(wall_s=time.perf_counter() - t0, ray_init_s=init_s, ray_shutdown_s=shutdown_s)
    return out


# ---- checks, table -----------------------------------------------------------------------------------
def same_policies(ref: dict, got: dict) -> list[str]:
    """What differs between two runs' policies, bit for bit (empty: identical)."""
    bad = []
    for name in ("mu", "factor"):
        if ref[name] is None or got[name] is None or not np.array_equal(ref[name], got[name]):
            bad.append(f"final {name}")
    if len(ref["mus"]) != len(got["mus"]):
        bad.append(f"{len(got['mus'])} iterations, not {len(ref['mus'])}")
    for it, (a, b, fa, fb) in enumerate(zip(ref["mus"], got["mus"], ref["factors"], got["factors"])):
        if not (np.array_equal(a, b) and np.array_equal(fa, fb)):
            bad.append(f"policy of iteration {it} (max |d mu| = {np.max(np.abs(a - b)):.3g})")
            break
    return bad


def table(rows: list[dict], runners: list[str]) -> str:
    out = []
    for M, W, N in sorted({(r["M"], r["W"], r["N"]) for r in rows}):
        sel = {k: [r for r in rows if (r["M"], r["W"], r["N"], r["runner"]) == (M, W, N, k)] for k in runners}
        med = {k: (statistics.median(r["steady_ms"] for r in v), statistics.median(r["wall_s"] for r in v)) for k, v in sel.items() if v}
        R = max(len(v) for v in sel.values())
        done = sorted({r["iterations"] for v in sel.values() for r in v})
        ran = f"{N} iterations" if done == [N] else f"to the stopping rule: {'/'.join(map(str, done))} iterations (at most {N})"
        out += [f"\nM = {M}, W = {W}, {ran}, {R} repeat(s)\n",
                "| runner | steady ms / iteration: median [min, max] | end to end s: median | memory MB (PSS) |",
                "|---|---|---|---|"]
        for k, v in sel.items():
            if v:
                s = [r["steady_ms"] for r in v]
                mem = [r["pss_mb"] for r in v if r.get("pss_mb")]
                out.append(f"| {k} | {med[k][0]:.1f} [{min(s):.1f}, {max(s):.1f}] | {med[k][1]:.2f} | "
                           f"{statistics.median(mem) if mem else float('nan'):.0f} |")
        if "project" in med:
            others = [k for k in ("pool", "ray") if k in med]
            for k in others:
                out.append(f"| project / {k} | {med['project'][0] / med[k][0]:.2f} | {med['project'][1] / med[k][1]:.2f} | |")
            if len(others) == 2:
                out.append(f"| project / min(pool, ray) | {med['project'][0] / min(med[k][0] for k in others):.2f} | "
                           f"{med['project'][1] / min(med[k][1] for k in others):.2f} | |")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--M", type=int, nargs="+", default=[300, 3000], help="samples per iteration (several: each)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker processes (several: each)")
    ap.add_argument("--iterations", type=int, default=None, help="per run (default: 30 for M = 300, 12 for M = 3000)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runners", nargs="+", choices=("project", "pool", "ray"), default=["project", "pool", "ray"])
    ap.add_argument("--to-stop", action="store_true", help="run to the car's stopping rule (bound <= its default threshold); "
                    "--iterations is then the most (default 1000)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    threshold = default_task(TASK).default_bound_threshold if args.to_stop else None
    if args.to_stop and args.iterations is None:
        args.iterations = 1000
    print(f"machine: {machine()}", flush=True)
    runners, ray = [k for k in ("project", "pool", "ray") if k in args.runners], None
    if "ray" in runners:
        try:
            import ray
        except ImportError as e:
            print(f"NOTE: ray runner skipped: `import ray` failed ({e}); see this file's docstring to install it", flush=True)
            runners.remove("ray")
        else:
            print(f"ray {ray.__version__}", flush=True)
    if args.iterations is not None and args.iterations < 5:
        ap.error("--iterations must be >= 5 (steady state leaves out iterations 0-2)")
    # Imported once before any run, so that the first run of the session does not pay for loading
    # zenoh, scipy and the bound's modules in this process (end to end is about starting the runs).
    for module in ("coordinator.api", "props.algorithms", "props.bound", "threadpoolctl"):
        importlib.import_module(module)

    rows, failures, refs = [], [], {}
    for rep in range(args.repeats):
        order = runners[rep % len(runners):] + runners[:rep % len(runners)]  # rotated: no runner always first
        for M in args.M:
            N = args.iterations or default_iterations(M)
            for W in args.workers:
                for k in order:
                    if k == "project":
                        out = run_project(M, W, N, args.seed, threshold)
                    elif k == "pool":
                        out = run_pool(M, W, N, args.seed, threshold)
                    else:
                        out = run_ray(ray, M, W, N, args.seed, threshold)
                    # Every run of the same (M, seed, N) must give the same policies, whatever the
                    # runner, W or repeat: each is compared with the first (the project's, which runs
                    # first in repeat 0).
                    key = (M, args.seed, N)
                    ref = refs.setdefault(key, (k, W, out))
                    bad = same_policies(ref[2], out) if ref[2] is not out else []
                    if bad:
                        failures.append(f"M={M} W={W} seed={args.seed} N={N} repeat {rep}: {k} differs from {ref[0]} "
                                        f"(W={ref[1]}, repeat 0): {', '.join(bad)}")
                        print(f"FAIL: {failures[-1]}", flush=True)
                    row = {"runner": k, "M": M, "W": W, "N": N, "seed": args.seed, "repeat": rep,
                           "steady_ms": steady_ms(out["elapsed"]), "wall_s": out["wall_s"], "pss_mb": out["pss_mb"],
                           "batch_wall_ms": 1e3 * float(np.median(out["batch_walls"][3:] or out["batch_walls"])),
                           "iterations": len(out["elapsed"]), "final_bound": out["bounds"][-1], "identical": not bad,
                           "load": os.getloadavg()[0]}
                    row.update({x: out[x] for x in ("ray_init_s", "ray_shutdown_s") if x in out})
                    rows.append(row)
                    extra = f", ray.init {row['ray_init_s']:.2f} s, shutdown {row['ray_shutdown_s']:.2f} s" if k == "ray" else ""
                    print(f"  repeat {rep} M={M:>5} W={W} {k:<7}: {row['steady_ms']:7.1f} ms/iteration (batch "
                          f"{row['batch_wall_ms']:6.1f} ms), {row['wall_s']:6.2f} s end to end, "
                          f"{row['pss_mb'] or 0:5.0f} MB{extra}{'' if not bad else '  FAIL'}", flush=True)
    print(table(rows, runners))
    compared = len(rows) - len(refs)
    print(f"\npolicies: {'FAIL, ' + str(len(failures)) + ' run(s) differ' if failures else 'bit-identical'} "
          f"across runners, workers and repeats ({compared} run(s) compared with a reference)")
    for f in failures:
        print(f"FAIL: {f}")
    print(f"machine: {machine()}")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "runners": runners, "rows": rows, "failures": failures},
                                        indent=1, default=str) + "\n")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
