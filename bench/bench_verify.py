"""Benchmark: the time of offline verification (`props-coord verify`, coordinator/verify.py) of a car
certificate of K = 3000 and 30000 held-out rollouts per target, re-simulating N = 100 and 1000 of
them (issue 23's benchmark). Run by hand:

    python bench/bench_verify.py [--ks 3000 30000] [--ns 0 100 1000] [--repeats 3]

Each K: a short car run (M = 60, 2 iterations) certified with K samples per target on a real bus
with 2 local workers (its wall time is printed too), then verify on the run directory, which checks
the ledger, the samples file's hash, every seed and gain against the certification streams, no
training seed, every bound recomputed, and N random samples of each target (2 N in all: the policy
and the controller) re-simulated here. In this process (whose certification already compiled the
task's kernels) each verify is timed `repeats` times (median, and the range); `props-coord verify` as
a fresh process, once, is what an auditor waits for (imports, kernels compiled or loaded from numba's
cache, then the checks). The load average is printed with every row: the machine may be shared.
"""
from __future__ import annotations

import argparse
import io
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import free_port, machine  # noqa: E402
from coordinator import app, verify  # noqa: E402
from coordinator.config import RunConfig  # noqa: E402


def fresh(run_dir: Path, n: int) -> tuple[float, int]:
    """`props-coord verify RUN_DIR --resimulate N` as an auditor runs it: a new process, which imports
    the project and compiles (or loads from numba's cache) the task's kernels before it checks anything."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "coordinator.cli", "verify", str(run_dir), "--resimulate", str(n)],
                       capture_output=True, text=True, cwd=ROOT)
    return time.perf_counter() - t0, r.returncode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ks", type=int, nargs="+", default=[3000, 30000])
    ap.add_argument("--ns", type=int, nargs="+", default=[0, 100, 1000])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(machine())
    print("| K per target | certification wall (2 local workers) | N re-simulated per target | verify wall: median [min, max] "
          "| props-coord verify, a fresh process | load average (1 min) | result |")
    print("|---|---|---|---|---|---|---|")
    for K in args.ks:
        run_dir = Path(tempfile.mkdtemp(prefix=f"bench-verify-{K}-")) / "run"
        cfg = RunConfig(task="car", M=60, L=2, max_iterations=2, seed=1, certify_samples=K, local_workers=2,
                        run_id="bv-" + os.urandom(3).hex(), run_dir=str(run_dir), listen=(f"tcp/127.0.0.1:{free_port()}",))
        t0 = time.perf_counter()
        app.start(cfg)
        wall = time.perf_counter() - t0
        print(f"| {K} | {wall:.1f} s (training included) | | | | {os.getloadavg()[0]:.2f} | |")
        for n in args.ns:
            took, result = [], "ok"
            for _ in range(args.repeats):
                out = io.StringIO()
                t0 = time.perf_counter()
                code = verify.main(run_dir, n, out=out)
                took.append(time.perf_counter() - t0)
                if code != 0:
                    result = " ".join(out.getvalue().split())[:300]
            cold, rc = fresh(run_dir, n)
            print(f"| {K} | | {n} | {statistics.median(took):.2f} s [{min(took):.2f}, {max(took):.2f}] | {cold:.2f} s "
                  f"(exit {rc}) | {os.getloadavg()[0]:.2f} | {result} |", flush=True)


if __name__ == "__main__":
    main()
