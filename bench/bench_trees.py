"""Two source trees side by side (a refactor "costs nothing measurable"): the coordinator's CPU per
batch and the wall time per iteration of the same car runs, on each tree in turn. Run by hand:

    git worktree add /tmp/before <commit>
    python bench/bench_trees.py --before /tmp/before [--after .] [--repeats 3] [--json out.json]
    python bench/bench_trees.py --before /tmp/before --task quadratic --plan 30000:20 3000:60   # the ceiling

--task quadratic, whose rollouts cost almost nothing, measures the coordinator's ceiling as
bench/bench_pipeline.py --part ceiling does (M / its CPU per batch: what one coordinator core sustains).

Each run is a fresh interpreter (`python -c` with the tree first on sys.path) driving
coordinator.api.run: the real embedded router, W local workers, PROPS, audits and checkpoints on.
Runs alternate before/after within each repeat, so load drifts hit both; the table gives the
medians and the after/before ratio. The machine and its load are printed with the figures.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import free_port, machine  # noqa: E402

ONE = r"""
import json, statistics, sys, tempfile, time
from pathlib import Path
sys.path.insert(0, {tree!r})
from coordinator.api import run
cpu = []
with tempfile.TemporaryDirectory() as tmp:
    result = run({task!r}, "props", M={M}, max_iterations={iterations}, bound_threshold=1e-9, seed=3, certify_samples=0,
                 local_workers={workers}, listen="tcp/127.0.0.1:{port}", run_dir=str(Path(tmp) / "run"),
                 on_progress=lambda r: cpu.append(time.process_time()))
records = result.progress
steady = [b - a for a, b in zip(cpu[1:], cpu[2:])]  # from iteration 1 on: no start-up, no first compile
walls = [b["elapsed_s"] - a["elapsed_s"] for a, b in zip(records[1:], records[2:])]
print("RESULT " + json.dumps({{"cpu_ms": 1e3 * statistics.median(steady), "wall_ms": 1e3 * statistics.median(walls),
                              "final_mu": records[-1]["policy"]["mu"]}}))
"""


def one(tree: Path, M: int, iterations: int, workers: int, task: str = "car") -> dict:
    code = ONE.format(tree=str(tree.resolve()), task=task, M=M, iterations=iterations, workers=workers, port=free_port())
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tree, timeout=900)
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    if out.returncode != 0 or not line:
        raise RuntimeError(f"run in {tree} failed ({out.returncode}): {out.stderr[-2000:]}")
    return json.loads(line[-1][len("RESULT "):])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", type=Path, required=True, help="the tree to compare against (a git worktree)")
    ap.add_argument("--after", type=Path, default=Path(__file__).resolve().parents[1])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--task", default="car", help="the task of every run (quadratic: the coordinator's ceiling)")
    ap.add_argument("--plan", nargs="+", default=["300:40", "3000:8"], metavar="M:ITERATIONS",
                    help="batch sizes, each with its number of iterations (default: 300:40 3000:8)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    print(machine())
    plan = [tuple(int(v) for v in item.split(":")) for item in args.plan]
    rows = []
    for r in range(args.repeats):
        for M, iterations in plan:
            order = [("before", args.before), ("after", args.after)]
            for name, tree in (order if r % 2 == 0 else order[::-1]):
                res = one(tree, M, iterations, args.workers, args.task)
                rows.append({"tree": name, "M": M, **res})
                ceiling = f"  -> {M / res['cpu_ms'] * 1e3:9.0f} rollouts/s a core" if args.task == "quadratic" else ""
                print(f"  repeat {r}: {name:6s} M={M:5d}  coordinator CPU {res['cpu_ms']:7.1f} ms/batch  "
                      f"wall {res['wall_ms']:7.1f} ms/iteration{ceiling}", flush=True)
    print(machine())
    quad = args.task == "quadratic"
    print(f"\n{args.task}, {args.repeats} repeats, medians" + (" (M / CPU per batch: rollouts/s one coordinator core sustains)" if quad else ""))
    print("| M, W | CPU/batch before | after | ratio |" + (" M/CPU before | after |" if quad else "")
          + " wall/iteration before | after | ratio | same final policy |")
    print("|---|---|---|---|" + ("---|---|" if quad else "") + "---|---|---|---|")
    for M, _ in plan:
        med = {(t, k): statistics.median(x[k] for x in rows if x["tree"] == t and x["M"] == M)
               for t in ("before", "after") for k in ("cpu_ms", "wall_ms")}
        same = len({json.dumps(x["final_mu"]) for x in rows if x["M"] == M}) == 1
        rates = f" {1e3 * M / med['before', 'cpu_ms']:,.0f} | {1e3 * M / med['after', 'cpu_ms']:,.0f} |" if quad else ""
        print(f"| {M}, {args.workers} | {med['before', 'cpu_ms']:.1f} ms | {med['after', 'cpu_ms']:.1f} ms | "
              f"{med['after', 'cpu_ms'] / med['before', 'cpu_ms']:.2f} |{rates} {med['before', 'wall_ms']:.1f} ms | "
              f"{med['after', 'wall_ms']:.1f} ms | {med['after', 'wall_ms'] / med['before', 'wall_ms']:.2f} | {same} |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
