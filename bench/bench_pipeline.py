"""Pipelined iterations (issue 15): what --pipeline-depth 1 buys and what it costs. Run by hand:

    python bench/bench_pipeline.py [--part ceiling|learning|both] [--workers W] [--seeds 5] [--json out.json]

(ceiling) The coordinator's ceiling: rollouts/s end to end that one coordinator sustains with a task
    whose rollouts cost almost nothing (the quadratic), W local worker processes, for M in
    {300, 3000, 30000} and D in {0, 1}, side by side in one session (interleaved, so load drifts hit
    both). Rollouts/s = M x iterations / (first policy to last report), from the run's progress.
    Coordinator CPU per batch: the median over the iterations whose window is full (L = 20 batches:
    the update's and the bound's work grow with the window, so a shorter run flatters the ceiling).
(learning) What pipelining costs in learning: iterations and wall time to the car's and the
    quadrotor's default bound thresholds for D = 0 and D = 1 over --seeds seeds (a run that does not
    reach it within --max-iterations counts as that many).

Runs go through coordinator.api.run: the real embedded router, workers and PROPS. The machine and
its load are printed with the figures; on a shared machine compare the ratios, not the absolute rates.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import free_port, machine  # noqa: E402

from coordinator.api import run  # noqa: E402

L = 20  # the replay window of every run here (the default)


def one(task: str, D: int, *, M: int, iterations: int, workers: int, seed: int = 0, threshold: float | None = 1e-9,
        task_params: dict | None = None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        settings = dict(M=M, L=L, max_iterations=iterations, pipeline_depth=D, seed=seed, certify_samples=0, local_workers=workers,
                        listen=f"tcp/127.0.0.1:{free_port()}", run_dir=str(Path(tmp) / "run"), task_params=task_params or {})
        if threshold is not None:
            settings["bound_threshold"] = threshold
        cpu = []  # this process's CPU seconds (the coordinator: local workers are processes of their own) at each report
        result = run(task, "props", **settings, on_progress=lambda r: cpu.append(time.process_time()))
        wall = time.perf_counter() - t0
    records = result.progress
    inside = records[-1]["elapsed_s"] - (records[0]["elapsed_s"] - records[0]["batch_wall_s"])
    # The coordinator's CPU per batch in steady state: from the first report on a full window (L
    # batches: the update and the bound cost in proportion to the window, so a run shorter than L
    # measures a cheaper coordinator than a long one has), else from iteration 1 on (no start-up).
    full = [b - a for a, b in zip(cpu[L - 1:], cpu[L:])]
    steady = full or [b - a for a, b in zip(cpu[1:], cpu[2:])]
    cpu_per_it = statistics.median(steady) if steady else float("nan")
    return {"task": task, "D": D, "M": M, "seed": seed, "iterations": len(records), "wall_s": wall, "full_window": bool(full),
            "rollouts_per_s": M * len(records) / inside, "stopped_by": result.stopped_by,
            "final_bound": records[-1]["bound"]["cost"], "coordinator_cpu_s_per_iteration": cpu_per_it,
            # What one coordinator core sustains if it had that core to itself: M / its CPU per batch.
            "coordinator_ceiling": M / cpu_per_it if cpu_per_it > 0 else float("nan")}


def ceiling(workers: int, repeats: int) -> list[dict]:
    rows = []
    plan = [(300, 300), (3000, 60), (30000, 30)]  # (M, iterations): seconds each, L + 10 batches at least
    for _ in range(repeats):
        for M, iterations in plan:
            for D in (0, 1):
                rows.append(one("quadratic", D, M=M, iterations=iterations, workers=workers))
                r = rows[-1]
                print(f"  quadratic M={M:>6} D={D}: {r['rollouts_per_s']:>10.0f} rollouts/s end to end; coordinator "
                      f"{1e3 * r['coordinator_cpu_s_per_iteration']:.1f} ms CPU per batch -> {r['coordinator_ceiling']:.0f} "
                      "rollouts/s on a core of its own" + ("" if r["full_window"] else f" (the window never held L = {L} batches)"),
                      flush=True)
    return rows


def learning(workers: int, seeds: int, max_iterations: int) -> list[dict]:
    rows = []
    for task in ("car", "quadrotor"):
        for seed in range(seeds):
            for D in (0, 1):
                rows.append(one(task, D, M=300, iterations=max_iterations, workers=workers, seed=seed, threshold=None))
                r = rows[-1]
                print(f"  {task:<9} seed {seed} D={D}: {r['iterations']:>3} iterations, {r['wall_s']:6.1f} s, "
                      f"reached: {r['stopped_by'].get('bound_threshold')}", flush=True)
    return rows


def summary(rows: list[dict], part: str) -> str:
    out = []
    if part == "ceiling":
        out.append("| M | D = 0 rollouts/s | D = 1 rollouts/s | D1 / D0 | coordinator CPU ms per batch (D = 0 / 1) "
                   "| M / that: rollouts/s on a core of its own (D = 0 / 1) | the same, D = 0: [min, max] over repeats |")
        out.append("|---|---|---|---|---|---|---|")
        for M in sorted({r["M"] for r in rows}):
            med = lambda key, D: statistics.median(r[key] for r in rows if r["M"] == M and r["D"] == D)  # noqa: E731
            r0, r1 = med("rollouts_per_s", 0), med("rollouts_per_s", 1)
            c0, c1 = med("coordinator_cpu_s_per_iteration", 0), med("coordinator_cpu_s_per_iteration", 1)
            each = [M / r["coordinator_cpu_s_per_iteration"] for r in rows if r["M"] == M and r["D"] == 0]
            out.append(f"| {M} | {r0:.0f} | {r1:.0f} | {r1 / r0:.2f} | {1e3 * c0:.1f} / {1e3 * c1:.1f} | {M / c0:.0f} / {M / c1:.0f} "
                       f"| [{min(each):.0f}, {max(each):.0f}] |")
    else:
        out.append("| task | D | iterations to threshold: median [min, max] | wall s: median | reached |")
        out.append("|---|---|---|---|---|")
        for task in sorted({r["task"] for r in rows}):
            for D in (0, 1):
                sel = [r for r in rows if r["task"] == task and r["D"] == D]
                its = [r["iterations"] for r in sel]
                out.append(f"| {task} | {D} | {statistics.median(its):.0f} [{min(its)}, {max(its)}] | "
                           f"{statistics.median(r['wall_s'] for r in sel):.1f} | "
                           f"{sum(bool(r['stopped_by'].get('bound_threshold')) for r in sel)} of {len(sel)} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", choices=("ceiling", "learning", "both"), default="both")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--max-iterations", type=int, default=200)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    print(machine(), flush=True)
    out = {"machine": machine()}
    if args.part in ("ceiling", "both"):
        out["ceiling"] = ceiling(args.workers, args.repeats)
        print(summary(out["ceiling"], "ceiling"))
    if args.part in ("learning", "both"):
        out["learning"] = learning(args.workers, args.seeds, args.max_iterations)
        print(summary(out["learning"], "learning"))
    print(machine())
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
