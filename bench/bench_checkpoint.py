"""Checkpoint write time per iteration: the old pickle format beside the plain-data one, with and
without its redundancy (two generations, a copy of each shared part) and its signature.

    python bench/bench_checkpoint.py [--iterations 30] [--dir DIR]

The coordinator checkpoints at most every checkpoint_seconds (1 s by default; 0: after every
iteration). Every variant is timed in steady state (the replay full: L = 20 batches of M samples
of the car's n = 4 gains, a PROPS state), on the same disk, side by side in one run, fsyncs
included:

- old (format 1, re-implemented here only for comparison): the whole state, replay included, as one
  pickle, written atomically (temp, fsync, rename, directory fsync) every iteration;
- one generation (format 2 as it was, PartStore(redundant=False)): the batch that joined the
  replay, once, the state's arrays and the manifest (each atomically, the manifest last), then the
  batch that left deleted;
- two generations (PartStore(), the default): the same, plus a copy of the new batch and the last
  good manifest kept as checkpoint.prev.json (a hard link), so that one bad file leaves a whole
  checkpoint;
- signed: two generations with a state key (HMAC-SHA-256 of the manifest);
- signed + rewind history (format 4, what a run writes): the same, each new batch with its rewind
  part, and the manifest listing the batches a rewind may return to and the windows before them
  (coordinator/rewind.py: at M = 300, 100 batches and 20 before them; at M = 30000, 20 and 20).

Reported per M: median and 90th percentile of the write time per iteration, the bytes written per
iteration and the bytes the checkpoint holds on disk (config.json aside); then the cost of the signature alone (signing
and checking one manifest). The directory (default: a fresh one under the system temp dir) decides
the disk.
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import machine  # noqa: E402  (bench/, the script's own folder)
from coordinator import checkpoint as ckpt  # noqa: E402
from coordinator import rewind  # noqa: E402
from props.algorithms import make_algorithm  # noqa: E402
from props.replay import Batch, Replay  # noqa: E402
from props.sampling import draw_gains  # noqa: E402

N, L, B = 4, 20, 50.0


def batches(M: int, count: int, alg, state) -> list[Batch]:
    plan = alg.plan(state)
    out = []
    for it in range(count):
        xi = draw_gains(plan, 1, it, range(M))
        costs = np.clip(np.sum(xi**2, axis=1), 0.0, B)
        out.append(Batch(plan, xi, costs, costs > 8.0, B))
    return out


def run_state(it: int) -> dict:
    return {"rejected": {"stale": it}, "lease_counts": {"issued": 10 * it, "accepted": 300 * it}, "predicted": 3.5,
            "alpha_hints": (0.01, 0.3), "elapsed_s": 1.5 * it}


def old_format(run_dir: Path, M: int, iterations: int, alg, state, pool: list[Batch]) -> tuple[list[float], int]:
    """Format 1: everything pickled into checkpoint.pkl every iteration."""
    replay = Replay(L, tuple(pool[:L]))
    times, size = [], 0
    for it in range(L, L + iterations):
        replay = replay.push(pool[it % len(pool)])
        t = time.perf_counter()
        data = pickle.dumps({"format": 1, "finished": False, "iteration": it, "alg_state": state, "replay": replay,
                             **run_state(it)}, protocol=5)
        ckpt.atomic_write(run_dir / ckpt.OLD_CHECKPOINT, data)
        times.append(time.perf_counter() - t)
        size = len(data)
    return times, size


def new_format(run_dir: Path, M: int, iterations: int, alg, state, pool: list[Batch], redundant: bool = False,
               key: ckpt.StateKey | None = None, rewinds: bool = False) -> tuple[list[float], int, int]:
    """Format 2/3: one batch file per iteration, the state's arrays, the manifest; the old batch deleted.
    redundant: and a copy of the batch, and the last good manifest kept. key: the manifest signed.
    rewinds (format 4): each new batch with its rewind part (who delivered each sample, the state
    that drew it), and the manifest listing the closed batches a rewind may return to
    (rewind.horizon(M, L) of them) with the windows before them, as a run keeps them.
    Returns the times, the bytes written per iteration, and the bytes of the checkpoint on disk."""
    store = ckpt.PartStore(redundant=redundant, key=key)
    ckpt.write_config(run_dir, store, {"config": {"M": M, "L": L}, "task_spec": {"name": "car"}})
    values, arrays = alg.state_to_data(state)
    kept = rewind.horizon(M, L) if rewinds else 0

    def checkpoint(it: int) -> ckpt.Checkpoint:
        window = {k: pool[k % len(pool)] for k in range(max(0, it - L), it)}
        closed = {it - 1: ckpt.ClosedPart(np.arange(M, dtype=np.int64) % 2, ("worker-a", "worker-b"), values, arrays, 3.5,
                                          (0.01, 0.3), 0.05)} if rewinds and it else {}
        return ckpt.Checkpoint(run="bench", algorithm="props", iteration=it, finished=False, L=L, window=window,
                               keep_history=False, state_values={**values, "iteration": it}, state_arrays=arrays,
                               run_state=run_state(it), closed=closed,
                               listed_from=max(0, it - kept - L) if rewinds else None)

    # The replay full (and, with rewinds, the kept batches too): steady state from here, the older
    # generation in place.
    for it in range(L if not rewinds else 1, L + 2 + kept):
        ckpt.save_checkpoint(run_dir, store, checkpoint(it))
    written = []
    real = ckpt.atomic_write

    def counting(path, data, sync_dir=True):
        written[-1] += len(data)
        return real(path, data, sync_dir)

    times = []
    ckpt.atomic_write = counting
    try:
        for it in range(L + 2 + kept, L + 2 + kept + iterations):
            written.append(0)
            t = time.perf_counter()
            ckpt.save_checkpoint(run_dir, store, checkpoint(it))
            times.append(time.perf_counter() - t)
    finally:
        ckpt.atomic_write = real
    on_disk = sum(p.stat().st_size for p in run_dir.rglob("*") if p.is_file() and p.name != ckpt.CONFIG
                  and p.name != Path(ckpt.CONFIG_COPY).name)
    return times, int(statistics.median(written)), on_disk


def signature_cost(run_dir: Path, key: ckpt.StateKey, repeats: int = 2000) -> tuple[float, float, int]:
    """Microseconds to sign one manifest (the HMAC of its canonical JSON, as save_checkpoint does) and
    to check it (as a reader does), and the manifest's size."""
    raw = (run_dir / ckpt.CHECKPOINT).read_bytes()
    body = json.loads(raw)
    unsigned = {**body, "signature": None}
    t = time.perf_counter()
    for _ in range(repeats):
        ckpt._signature(unsigned, key)
    sign = (time.perf_counter() - t) / repeats
    t = time.perf_counter()
    for _ in range(repeats):
        ckpt._check_signature(run_dir / ckpt.CHECKPOINT, body, key)
    check = (time.perf_counter() - t) / repeats
    return 1e6 * sign, 1e6 * check, len(raw)


VARIANTS = (  # name, redundant, signed, rewinds
    ("one generation (format 2)", False, False, False),
    ("two generations + copies", True, False, False),
    ("two generations, signed", True, True, False),
    ("signed + rewind history (4)", True, True, True),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--dir", type=Path, default=None, help="where to write (default: a fresh temp dir)")
    ap.add_argument("-M", type=int, nargs="+", default=[300, 30000])
    args = ap.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench-ckpt-", dir=args.dir))
    print(machine())
    print(f"directory: {root} (filesystem of {os.statvfs(root).f_bsize}-byte blocks); L = {L}, n = {N}, "
          f"{args.iterations} iterations each, fsync included")
    alg = make_algorithm("props", {"M": 300, "L": L})
    state = alg.init(np.zeros(N), 1.0)
    key = ckpt.create_state_key(root / ckpt.STATE_KEY)
    # The unit every format pays for: one atomic write (temp, fsync, rename, directory fsync) of 4 KB.
    unit = []
    for _ in range(3 * args.iterations):
        t = time.perf_counter()
        ckpt.atomic_write(root / "unit", b"\0" * 4096)
        unit.append(time.perf_counter() - t)
    print(f"one atomic 4 KB write: median {1e3 * statistics.median(unit):.2f} ms, "
          f"p90 {1e3 * statistics.quantiles(unit, n=10)[-1]:.2f} ms (old: 1 per iteration; one generation: 3 and one "
          f"more directory fsync; two generations: 4, a hard link and the same directory fsyncs)")
    print(f"{'M':>6} | {'format':<29} | {'median ms':>9} | {'p90 ms':>8} | {'bytes written / iteration':>25} | "
          f"{'bytes on disk':>13}")
    try:
        for M in args.M:
            pool = batches(M, L + 1, alg, state)
            # Interleaved rounds, so that a burst of load on the shared machine hits every variant.
            times = {name: [] for name in ("old: pickle of everything", *(v[0] for v in VARIANTS))}
            sizes = {}
            for rnd in range(3):
                d = root / f"old-{M}-{rnd}"
                d.mkdir()
                t, size = old_format(d, M, args.iterations, alg, state, pool)
                times["old: pickle of everything"] += t
                sizes["old: pickle of everything"] = (size, size)
                shutil.rmtree(d)
                for name, redundant, signed, rewinds in VARIANTS:
                    d = root / f"new-{M}-{rnd}-{redundant}-{signed}-{rewinds}"
                    d.mkdir()
                    t, written, on_disk = new_format(d, M, args.iterations, alg, state, pool, redundant,
                                                     key if signed else None, rewinds)
                    times[name] += t
                    sizes[name] = (written, on_disk)
                    if signed and not rewinds and rnd == 0 and M == args.M[0]:
                        cost = signature_cost(d, key)
                    shutil.rmtree(d)
            for name, t in times.items():
                q = statistics.quantiles(t, n=10)
                print(f"{M:>6} | {name:<29} | {1e3 * statistics.median(t):>9.2f} | {1e3 * q[-1]:>8.2f} | "
                      f"{sizes[name][0]:>25,} | {sizes[name][1]:>13,}")
        sign, check, size = cost
        print(f"signature: {sign:.1f} us to sign and {check:.1f} us to check one manifest of {size:,} bytes "
              f"(HMAC-SHA-256 of its canonical JSON, M = {args.M[0]}, L = {L})")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
