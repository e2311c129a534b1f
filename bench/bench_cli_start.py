"""Benchmark: how long props-coord takes to answer when it has nothing to run.

    python bench/bench_cli_start.py [--repeats 10] [--baseline DIR] [--json out.json]

Each case is a fresh `python -m coordinator.cli ...` process, timed from launch to exit (wall clock):
  python       `python -c pass`: the interpreter alone, the floor of every row
  help         `props-coord --help`
  status       `props-coord status --connect EP --timeout 0.2` against a real Zenoh router (this
               script opens it on loopback) on which no coordinator runs: its refusal, exit 1; the
               row includes the 0.2 s it waits for answers
  refuse -M 0  `props-coord start -M 0`: a refused setting, exit 2
With --baseline DIR (an export of an earlier commit, e.g. `git archive HEAD~1 | tar -x -C DIR`) the
same commands also run from DIR, interleaved with this checkout's, repeat by repeat, so that both
see the same load. Each process's exit status is checked. The machine line gives the load average
before; the table ends with the load average after. The goal (issue 25): --help <= 0.5 s and the
refusal of -M 0 <= 1 s on a quiet machine.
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
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from common import free_port, machine  # noqa: E402  (bench/, the script's own folder)

CASES = {
    "python": (["-c", "pass"], 0),
    "help": (["-m", "coordinator.cli", "--help"], 0),
    "status": (["-m", "coordinator.cli", "status", "--connect", "{ep}", "--timeout", "0.2"], 1),
    "refuse -M 0": (["-m", "coordinator.cli", "start", "-M", "0", "--no-display"], 2),
}


def once(tree: Path, args: list[str], code: int) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of one process: its CPU time (user + system, its children
    included) is what a quiet machine's wall time would be, near enough, when the load is high."""
    env = {**os.environ, "PYTHONPATH": str(tree), "COLUMNS": "100"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    p = subprocess.run([sys.executable, *args], cwd=tree, env=env, capture_output=True, text=True, timeout=120)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != code:
        raise SystemExit(f"{tree}: {' '.join(args)} exited {p.returncode}, expected {code}:\n{p.stdout[-800:]}{p.stderr[-800:]}")
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--baseline", type=Path, help="an earlier checkout to time beside this one")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    from protocol import bus

    trees = {"this": ROOT} | ({"before": args.baseline.resolve()} if args.baseline else {})
    print(machine())
    ep = f"tcp/127.0.0.1:{free_port()}"
    times: dict[tuple[str, str], list[tuple[float, float]]] = {(t, c): [] for t in trees for c in CASES}
    with bus.open_session(bus.make_config("router", listen=[ep])):
        for tree, case in times:  # one warm-up each: the page cache, .pyc files
            once(trees[tree], [a.format(ep=ep) for a in CASES[case][0]], CASES[case][1])
        for _ in range(args.repeats):
            for (tree, case), out in times.items():
                out.append(once(trees[tree], [a.format(ep=ep) for a in CASES[case][0]], CASES[case][1]))
    print(f"\n{args.repeats} runs each; wall: seconds from launch to exit; cpu: the process's user + system seconds")
    print(f"{'case':<14}{'tree':<8}{'wall median':>12}{'min':>8}{'max':>8}{'cpu median':>12}")
    rows = []
    for (tree, case), runs in times.items():
        ts, cpu = [w for w, _ in runs], [c for _, c in runs]
        rows.append({"case": case, "tree": tree, "median_s": statistics.median(ts), "min_s": min(ts), "max_s": max(ts),
                     "cpu_median_s": statistics.median(cpu), "runs": ts, "cpu": cpu})
        print(f"{case:<14}{tree:<8}{statistics.median(ts):12.3f}{min(ts):8.3f}{max(ts):8.3f}{statistics.median(cpu):12.3f}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
