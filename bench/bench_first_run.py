"""Benchmark: a first `props-coord start` on a host, from launch to its first line and its first progress line.

    python bench/bench_first_run.py [--tasks car quadrotor] [--trials 2] [--baseline DIR] [--json out.json]

Each trial is `python -m coordinator.cli start --task T --max-iterations 2 --certify-samples 0` with
its two local workers (the quick start's run, cut short) on a loopback port, its stdout and stderr
pipes (the live view then draws nothing until the end, and the starting notices go to stderr):
  fresh   NUMBA_CACHE_DIR is a new empty directory: a host that never compiled the kernels
  warm    the directory the fresh trial just filled: every later run on that host
For each: seconds from launch to the first byte on stdout or stderr ("line"), and to the first record
in progress.jsonl ("progress": the first iteration's batch simulated, the update made, the record
written). With --baseline DIR (an export of an earlier commit, e.g. `git archive HEAD~1 | tar -x -C
DIR`), DIR's code runs the same trials, interleaved with this checkout's, so that both see the same
load. The goal (issue 25), quiet 2-core machine, empty cache: first progress <= 8 s, a line within 2 s.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from common import free_port, machine  # noqa: E402  (bench/, the script's own folder)


def trial(tree: Path, task: str, cache: str, timeout: float) -> dict:
    """One run: {"line": s, "progress": s, "exit": code}."""
    run_dir = Path(tempfile.mkdtemp(prefix="props-first-run-")) / "run"
    env = {**os.environ, "PYTHONPATH": str(tree), "NUMBA_CACHE_DIR": cache, "PYTHONUNBUFFERED": "1"}
    t0 = time.monotonic()
    p = subprocess.Popen([sys.executable, "-m", "coordinator.cli", "start", "--task", task, "--max-iterations", "2",
                          "--certify-samples", "0", "--local-workers", "2", "--listen", f"tcp/127.0.0.1:{free_port()}",
                          "--run-dir", str(run_dir)], cwd=tree, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first: list[float] = []

    def read(stream) -> None:
        if stream.read(1):
            first.append(time.monotonic() - t0)
        stream.read()

    readers = [threading.Thread(target=read, args=(s,), daemon=True) for s in (p.stdout, p.stderr)]
    for r in readers:
        r.start()
    progress, out = run_dir / "progress.jsonl", {}
    while time.monotonic() - t0 < timeout and p.poll() is None:
        if progress.exists() and progress.stat().st_size:
            out["progress"] = time.monotonic() - t0
            break
        time.sleep(0.02)
    out["exit"] = p.wait(timeout)
    for r in readers:
        r.join(5)
    out["line"] = min(first) if first else None
    if out["exit"] != 0 or "progress" not in out:
        raise SystemExit(f"{tree}: {task} run exited {out['exit']} ({out})")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["car", "quadrotor"])
    ap.add_argument("--trials", type=int, default=2, help="fresh + warm pairs per task and tree")
    ap.add_argument("--baseline", type=Path, help="an earlier checkout to time beside this one")
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    trees = {"this": ROOT} | ({"before": args.baseline.resolve()} if args.baseline else {})
    print(machine())
    runs: dict[tuple[str, str, str], list[dict]] = {}
    for i in range(args.trials):
        for task in args.tasks:
            for tree in trees:
                cache = tempfile.mkdtemp(prefix="props-numba-")
                for case in ("fresh", "warm"):
                    r = trial(trees[tree], task, cache, args.timeout)
                    runs.setdefault((task, tree, case), []).append(r)
                    print(f"trial {i + 1} {task:<10}{tree:<8}{case:<6} line {r['line']:6.2f} s  progress {r['progress']:6.2f} s"
                          f"  (load {os.getloadavg()[0]:.2f})", flush=True)
    print(f"\n{args.trials} trials each; seconds from launch (median [min, max])")
    print(f"{'task':<11}{'tree':<8}{'cache':<7}{'first line':>22}{'first progress':>24}")
    rows = []
    for (task, tree, case), rs in runs.items():
        line, prog = [r["line"] for r in rs], [r["progress"] for r in rs]
        rows.append({"task": task, "tree": tree, "cache": case, "line_s": line, "progress_s": prog})
        print(f"{task:<11}{tree:<8}{case:<7}{statistics.median(line):8.2f} [{min(line):5.2f}, {max(line):5.2f}]"
              f"{statistics.median(prog):10.2f} [{min(prog):5.2f}, {max(prog):5.2f}]")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
