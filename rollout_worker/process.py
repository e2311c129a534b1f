"""`python -m rollout_worker.process CONFIG_JSON`: one simulation process (lifecycle.WorkerProcess).

Started by props-worker --procs and by props-coord start's local workers; not a command for users.
Also what a new host runs once, `props-worker --warm-cache` (warm_cache): every task's compiled
kernels built into numba's cache ahead, so that no worker compiles at its first lease.

A simulation process imports what its task needs and nothing else: the worker loop (numpy, zenoh,
msgpack), then, once a policy names the task, that task's module (numba, fcl for the vehicles).
scipy, torch and matplotlib are never imported (tests/test_worker_start.py checks).
"""
from __future__ import annotations

import importlib.util
import sys
import time
import types


def import_numba_lean() -> None:
    """Import numba without importing scipy (240 ms and 14 MB of a worker's start, measured).

    numba imports scipy to check its version, and the first time its CPU target starts, its
    numba.np.arraymath imports scipy.linalg to know whether np.correlate and np.convolve may call
    BLAS. No kernel of this project uses BLAS, so both imports are made to fail here (scipy is
    hidden from the import system meanwhile), and numba's answer is then set to what it would have
    been: BLAS available when scipy is installed. A kernel that does use np.dot, np.linalg or BLAS
    imports scipy.linalg when it compiles, as it always did; nothing compiles differently."""
    if "numba" in sys.modules or "scipy" in sys.modules:
        return
    have_scipy = importlib.util.find_spec("scipy") is not None
    sys.modules["scipy"] = None  # type: ignore[assignment]  # `import scipy...` raises ImportError
    try:
        import numba  # noqa: F401
        from numba.np import linalg, arraymath  # noqa: F401  (what the CPU target's first refresh imports)
    finally:
        if sys.modules.get("scipy", 0) is None:
            del sys.modules["scipy"]
    if hasattr(arraymath, "_HAVE_BLAS"):
        arraymath._HAVE_BLAS = have_scipy


def warm_cache(names=None, say=print) -> int:
    """Compile (or load) the kernels of the registered tasks (or of `names`) into numba's cache by
    simulating a small batch of each task's defaults, as a worker would. A task this host cannot
    load (a plugin's missing dependency, gymnasium for cartpole) is skipped with its reason. Returns
    the number of tasks that loaded but failed to simulate (0: all warm). Where numba keeps its
    cache: NUMBA_CACHE_DIR, else __pycache__ beside the installed sources when writable, else the
    user's cache directory; so run it as the workers' user, with their environment."""
    import_numba_lean()
    import numpy as np

    from .tasks import TaskSpecError, default_task, registry

    failed = 0
    for name in names or sorted(registry()):
        t = time.perf_counter()
        try:
            task = default_task(name)
        except TaskSpecError as e:
            say(f"{name:<12} skipped: {e}")
            continue
        try:
            mu, _ = task.default_policy()
            gains, seeds = np.tile(mu, (4, 1)), np.arange(4, dtype=np.uint64)
            task.simulate(gains, seeds)
            task.simulate(gains, seeds, prepared=task.prepare(seeds))
            task.simulate(gains[:1], seeds[:1], trajectories=True)  # the coordinator's figures
        except Exception as e:  # a broken task breaks only itself; the exit status says so
            failed += 1
            say(f"{name:<12} FAILED: {type(e).__name__}: {e}")
            continue
        say(f"{name:<12} ready in {time.perf_counter() - t:5.1f} s{_cache_note(task)}")
    return failed


def _cache_note(task) -> str:
    """Where the task's numba kernels are cached, if it has any: the path a dispatcher of its module
    (or of a module it imports, such as car_model) reports."""
    module = sys.modules.get(type(task).__module__)
    modules = [module, *(v for v in vars(module).values() if isinstance(v, types.ModuleType))] if module else []
    for m in modules:
        for value in vars(m).values():
            path = getattr(getattr(value, "_cache", None), "_cache_path", None)
            if isinstance(path, str):
                return f" (numba cache: {path})"
    return ""


def compile_helper(name: str) -> None:
    """`python -m rollout_worker.process --compile NAME`: the parts of task NAME's kernels (its
    defaults) that no other process of this host compiles, compiled beside the worker that started
    this (batch.load_kernels), then the others loaded; then exit. Logs go to the worker's stderr. Like
    every worker process it leaves within 2 s of SIGINT, SIGTERM or its parent's death (a compile
    cut short leaves nothing half written: numba replaces a cache file whole)."""
    import logging
    import threading

    from rollout_worker.lifecycle import stop_on_signals, watch_parent

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s[%(process)d] %(levelname)s %(message)s")
    stop = threading.Event()
    stop_on_signals(stop)
    watch_parent(stop)
    from rollout_worker.batch import load_kernels
    from rollout_worker.tasks import default_task

    load_kernels(default_task(name))


if __name__ == "__main__":
    import_numba_lean()  # before anything imports numba: the task's module, once a policy names it
    from rollout_worker.lifecycle import config_from_json, exit_process, process_main

    if sys.argv[1:2] == ["--compile"]:
        compile_helper(sys.argv[2])
        exit_process(0)
    process_main(*config_from_json(sys.argv[1]))
