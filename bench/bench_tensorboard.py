"""What --tensorboard costs the coordinator: the time of one call of the log (the coordinator's
thread: a queue put), and the log's own thread's time per record (scalars, texts, histograms).

    python bench/bench_tensorboard.py [--records 500] [--M 300]

A synthetic run (the car's 4 gains, props.progress/1 records as the coordinator makes them) is
logged record by record into a fresh temp dir, its run directory holding a checkpoint of its last
L = 20 batches (M costs each) for the cost histograms. Reported: median, 90th percentile and maximum
of a call (what tests/test_tensorboard_export.py no longer times: a test must not fail on a busy
machine), and the log thread's busy time per record once everything is written.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import machine  # noqa: E402

from coordinator import checkpoint as ckpt  # noqa: E402
from coordinator.config import RunConfig  # noqa: E402
from coordinator.tensorboard import TensorBoardLog  # noqa: E402
from props.algorithms import make_algorithm  # noqa: E402
from props.replay import Batch  # noqa: E402
from props.sampling import draw_gains  # noqa: E402


def record(it: int, M: int) -> dict:
    return {"schema": "props.progress/1", "run": "bench", "iteration": it, "time": 1000.0 + it, "algorithm": "props",
            "task": "car", "M": M, "L": 20, "delta": 0.05, "b": 20.0,
            "cost": {"mean": 10.0, "std": 1.0, "min": 5.0, "max": 20.0}, "collision_rate": 0.3,
            "bound": {"cost": 12.0, "cost_alpha": 0.5, "collision": 0.6, "collision_alpha": 0.5, "undefined_reason": None},
            "predicted_bound": 11.0, "policy": {"mu": [1.0, 2.0, 3.0, 4.0], "factor": [0.5, 0.25, 0.1, 0.1],
                                                "gain_names": ["k1", "k2", "ko", "kd"]},
            "workers": 2, "tokens": 2, "audited": 3, "quarantined": [], "rollouts_per_s": 1000.0, "batch_wall_s": 0.3,
            "elapsed_s": float(it), "rejected": {}, "leases": {"issued": 3, "accepted": 3}}


def run_directory(run_dir: Path, M: int, L: int = 20) -> None:
    """config.json and a checkpoint of L batches of M samples, as the coordinator writes them."""
    alg = make_algorithm("props", {"M": M, "L": L})
    state = alg.init(np.zeros(4), 1.0)
    window = {}
    for it in range(L):
        xi = draw_gains(alg.plan(state), 1, it, range(M))
        costs = np.clip(np.sum(xi**2, axis=1), 0, 20.0)
        window[it] = Batch(alg.plan(state), xi, costs, costs >= 20.0, 20.0)
    store = ckpt.PartStore()
    ckpt.write_config(run_dir, store, {"config": RunConfig(task="car", M=M, L=L, run_id="bench").to_dict(), "task_spec": {}})
    values, arrays = alg.state_to_data(state)
    ckpt.save_checkpoint(run_dir, store, ckpt.Checkpoint(
        run="bench", algorithm="props", iteration=L, finished=False, L=L, window=window, keep_history=False,
        state_values=values, state_arrays=arrays,
        run_state={"rejected": {}, "lease_counts": {}, "predicted": None, "alpha_hints": (None, None), "elapsed_s": 1.0}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--records", type=int, default=500)
    ap.add_argument("--M", type=int, default=300)
    args = ap.parse_args()
    print(machine())
    with tempfile.TemporaryDirectory(prefix="bench-tb-") as tmp:
        run_dir = Path(tmp) / "run"
        run_directory(run_dir, args.M)
        log = TensorBoardLog(Path(tmp) / "tb", run_dir_of=lambda run: run_dir, figures_every=0)
        calls = []
        for it in range(args.records):
            rec = record(it, args.M)
            t0 = time.perf_counter()
            log(rec)
            calls.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        log.close()
        drained = time.perf_counter() - t0
    calls_us = np.array(calls) * 1e6
    print(f"{args.records} records, M = {args.M}: a call median {statistics.median(calls_us):.1f} us, "
          f"p90 {np.percentile(calls_us, 90):.1f} us, max {calls_us.max():.0f} us")
    print(f"the log's thread: {1e3 * log.busy_s / args.records:.2f} ms a record (busy {log.busy_s:.2f} s); "
          f"close() waited {drained:.2f} s; failed: {log.failed}")


if __name__ == "__main__":
    main()
