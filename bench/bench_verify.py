"""Benchmark: the time of offline verification (`props-coord verify`, coordinator/verify.py) of a car
certificate of K = 3000 and 30000 held-out rollouts per target, re-simulating N = 100 and 1000 of
them. Run by hand:

    python bench/bench_verify.py [--ks 3000 30000] [--ns 0 100 1000]

Each K: a short car run (M = 60, 2 iterations) certified with K samples per target on a real bus
with 2 local workers (its wall time is printed too), then verify on the run directory, which checks
the ledger, the samples file's hash, every seed and gain against the certification streams, no
training seed, every bound recomputed, and N random samples of each target re-simulated here.
"""
from __future__ import annotations

import argparse
import io
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import free_port, machine  # noqa: E402
from coordinator import app, verify  # noqa: E402
from coordinator.config import RunConfig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ks", type=int, nargs="+", default=[3000, 30000])
    ap.add_argument("--ns", type=int, nargs="+", default=[0, 100, 1000])
    args = ap.parse_args()
    print(machine())
    print("| K per target | certification wall (2 local workers) | N re-simulated per target | verify wall | result |")
    print("|---|---|---|---|---|")
    for K in args.ks:
        run_dir = Path(tempfile.mkdtemp(prefix=f"bench-verify-{K}-")) / "run"
        cfg = RunConfig(task="car", M=60, L=2, max_iterations=2, seed=1, certify_samples=K, local_workers=2,
                        run_id="bv-" + os.urandom(3).hex(), run_dir=str(run_dir), listen=(f"tcp/127.0.0.1:{free_port()}",))
        t0 = time.perf_counter()
        app.start(cfg)
        wall = time.perf_counter() - t0
        for n in args.ns:
            out = io.StringIO()
            t0 = time.perf_counter()
            code = verify.main(run_dir, n, out=out)
            took = time.perf_counter() - t0
            print(f"| {K} | {wall:.1f} s (training included) | {n} | {took:.2f} s | {'ok' if code == 0 else out.getvalue()} |")


if __name__ == "__main__":
    main()
