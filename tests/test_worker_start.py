"""What a worker loads and compiles before its first result: only its task's modules, and nothing at all
once `props-worker --warm-cache` has run on the host (bench/bench_worker_start.py times it)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from rollout_worker.worker import WorkerConfig, start_processes
from helpers import stop_all

pytestmark = pytest.mark.timeout(300)

HEAVY = ("scipy", "torch", "matplotlib")
ROOT = Path(__file__).resolve().parents[1]


def mapped_packages(pid: int) -> set[str]:
    """Packages with a file mapped into the process: their compiled modules were imported."""
    maps = Path(f"/proc/{pid}/maps").read_text()
    return {p for p in HEAVY if f"/{p}/" in maps or f"/{p}.libs/" in maps}


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="reads /proc/<pid>/maps")
def test_a_simulation_process_serving_the_car_imports_neither_scipy_nor_torch_nor_matplotlib(tmp_path, endpoint, run_in_thread):
    cfg = RunConfig(task="car", algorithm="props", M=24, L=2, seed=3, max_iterations=2, bound_threshold=1e-9, certify_samples=0,
                    run_id="start-" + os.urandom(3).hex(), run_dir=str(tmp_path / "run"), listen=(endpoint,), local_workers=0,
                    lease=LeasePolicy(target_s=0.05, first_size=4, max_size=64, min_deadline_s=10.0), link_lease_ms=1000)
    run = run_in_thread(cfg)
    # Pinned and not told to exit: it stays after the run, with everything it loaded to serve it.
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, link_lease_ms=1000), 1)
    try:
        final = run.join(240)
        assert final["iteration"] == 1 and procs[0].is_alive()
        assert mapped_packages(procs[0].pid) == set()
    finally:
        for p in procs:
            p.terminate()
        stop_all(procs)


def test_numba_imported_lean_still_compiles_blas_kernels_as_before():
    code = """
import json, sys
from rollout_worker.process import import_numba_lean
import_numba_lean()
import numpy as np
from numba import njit
from numba.np import arraymath
from rollout_worker.tasks import default_task
task = default_task("car")
task.simulate(np.tile(task.default_policy()[0], (3, 1)), np.arange(3, dtype=np.uint64))
before = sorted(m for m in ("scipy", "scipy.linalg") if m in sys.modules)
dot = njit(lambda a, b: np.dot(a, b))
a = np.arange(6.0).reshape(2, 3)
print(json.dumps({"before": before, "blas": arraymath._HAVE_BLAS, "dot": dot(a, a.T).tolist(), "ref": (a @ a.T).tolist(),
                  "after": "scipy.linalg" in sys.modules}))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["before"] == [] and got["blas"] is True  # numba's view of BLAS is what it would have found
    assert got["dot"] == got["ref"] and got["after"] is True  # a kernel that needs BLAS imports it when it compiles


CHECK_NOTHING_COMPILED = """
import json, sys
from rollout_worker.process import import_numba_lean
import_numba_lean()
import numpy as np
from rollout_worker.tasks import default_task
from rollout_worker.tasks import car_model, contexts, quadrotor_model, streams
for name in ("car", "quadrotor"):
    task = default_task(name)
    seeds = np.arange(5, dtype=np.uint64)
    task.simulate(np.tile(task.default_policy()[0], (5, 1)), seeds, prepared=task.prepare(seeds))
hits = misses = 0
for module in (car_model, contexts, quadrotor_model, streams):
    for value in vars(module).values():
        stats = getattr(value, "stats", None)
        if hasattr(stats, "cache_misses"):
            hits += sum(stats.cache_hits.values())
            misses += sum(stats.cache_misses.values())
print(json.dumps({"hits": hits, "misses": misses}))
"""


@pytest.mark.slow
def test_warm_cache_compiles_every_task_once_and_a_worker_then_compiles_nothing(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    warm = subprocess.run([sys.executable, "-m", "rollout_worker.cli", "--warm-cache"], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=280)
    assert warm.returncode == 0, warm.stdout + warm.stderr
    lines = {line.split()[0]: line for line in warm.stdout.splitlines() if line.strip()}
    assert "ready" in lines["car"] and "ready" in lines["quadrotor"] and str(tmp_path / "numba") in lines["car"]
    assert list((tmp_path / "numba").rglob("*.nbi"))
    out = subprocess.run([sys.executable, "-c", CHECK_NOTHING_COMPILED], env=env, cwd=tmp_path, capture_output=True,
                         text=True, check=True, timeout=120)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["misses"] == 0 and got["hits"] >= 6  # contexts, noise, rollouts: all loaded from the cache
