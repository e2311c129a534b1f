"""The first hour: a run that says what it waits for while a fresh host compiles its kernels, and a
resume that forgets nothing (a run started with --tensorboard DIR and continued with the hint it
prints, `props-coord start --resume RUN_DIR` and nothing else, goes on writing TensorBoard events
for its later iterations and its certificate; before, iterations after the resume never arrived)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import free_port

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]
ITERATIONS = 12


def test_a_resumed_run_keeps_writing_tensorboard_with_only_the_printed_hint(tmp_path):
    pytest.importorskip("tensorboard", reason="the extra: pip install 'props-zenoh[tensorboard]'")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir, board = tmp_path / "run", tmp_path / "tb"
    start = [sys.executable, "-m", "coordinator.cli", "start", "--task", "quadratic", "-M", "16", "-L", "2",
             "--max-iterations", str(ITERATIONS), "--bound-threshold", "1e-9", "--certify-samples", "32",
             "--local-workers", "1", "--listen", f"tcp/127.0.0.1:{free_port()}", "--run-id", "tbresume",
             "--run-dir", str(run_dir), "--no-display", "--tensorboard", str(board), "--tensorboard-figures-every", "0"]
    first = subprocess.Popen(start, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        for _ in range(3):
            json.loads(first.stdout.readline())  # three iterations in: interrupt it
        first.send_signal(signal.SIGINT)
        _, err = first.communicate(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
    assert first.returncode == 130, err[-2000:]
    hint = err[err.index("continue with: ") + len("continue with: "):].split()
    assert hint == ["props-coord", "start", "--resume", str(run_dir)], hint  # nothing else to remember
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()  # resumed from another folder: the board's path was kept absolute
    second = subprocess.run([sys.executable, "-m", "coordinator.cli", *hint[1:], "--listen", f"tcp/127.0.0.1:{free_port()}",
                             "--no-display"], capture_output=True, text=True, timeout=180, cwd=elsewhere,
                            env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert second.returncode == 0, second.stderr[-3000:]
    events = EventAccumulator(str(board / "tbresume"))
    events.Reload()
    steps = sorted({e.step for e in events.Scalars("cost/mean")})
    assert steps == list(range(ITERATIONS)), steps  # every iteration, those after the resume included
    assert any(tag.startswith("certificate/") for tag in events.Tags()["scalars"])


@pytest.mark.parametrize("display", ["--no-display", "live view into a log"])
def test_a_first_run_says_what_it_waits_for_before_any_result(tmp_path, display):
    """A fresh host (empty numba cache): the terminal is not blank while the workers compile; the
    first line says it is starting, what it waits for, and that a first run compiles its kernels.
    Also with the live view where stdout is a pipe or a file (`props-coord start > log`), which
    draws nothing until the end: there the same notices go to stderr."""
    p = subprocess.Popen([sys.executable, "-m", "coordinator.cli", "start", "--task", "car", "-M", "30", "--max-iterations", "2",
                          "--certify-samples", "0", "--local-workers", "1", "--listen", f"tcp/127.0.0.1:{free_port()}",
                          "--run-dir", str(tmp_path / "run"), *([display] if display.startswith("--") else [])],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "empty-cache")})
    progress = tmp_path / "run" / "progress.jsonl"
    try:
        line = p.stderr.readline()
        # Read as the line arrives: a result may land while the run stops (CI saw one), not before it.
        results_before = progress.read_text() if progress.exists() else ""
    finally:
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=60)
    assert line.startswith("starting, ") and "waiting for the first results" in line and "compiles its kernels" in line, line
    assert not results_before, results_before


def test_a_fresh_host_compiles_each_kernel_once(tmp_path):
    """On an empty numba cache, a run of the car with two local workers and a certificate writes each
    compiled kernel into the cache once: one version per kernel (a read-only array is another type,
    and a broadcast view of a one-sample batch was one, so the car's kernel compiled twice in every
    worker and the bound's kernels two or three times), and one process compiling it while the others
    wait and load it (both workers compiled it side by side on shared cores before). First progress
    line on a quiet 2-core host: 15.5 s before, 7.5 s after (bench/bench_first_run.py)."""
    cache = tmp_path / "empty-cache"
    out = subprocess.run([sys.executable, "-m", "coordinator.cli", "start", "--task", "car", "-M", "40", "--max-iterations", "2",
                          "--certify-samples", "200", "--local-workers", "2", "--listen", f"tcp/127.0.0.1:{free_port()}",
                          "--run-dir", str(tmp_path / "run"), "--no-display"],
                         capture_output=True, text=True, timeout=200,
                         env={**os.environ, "NUMBA_CACHE_DIR": str(cache), "NUMBA_DEBUG_CACHE": "1"})
    assert out.returncode == 0, out.stderr[-3000:]
    # numba's cache debug lines: "[cache] data saved to '<dir>/<module>.<kernel>-<line>.py311.<k>.nbc'"
    saved = [line.rsplit("/", 1)[-1].strip("'") for line in out.stdout.splitlines() if "data saved to" in line]
    kernels = {name.rsplit(".", 2)[0] for name in saved}
    assert any("car_model.run_rollouts" in k for k in kernels) and any("bound_kernel" in k for k in kernels), saved
    assert len(saved) == len(set(saved)), sorted(n for n in set(saved) if saved.count(n) > 1)  # each compiled once
    versions = sorted(n for n in set(saved) if not n.endswith(".1.nbc"))
    assert not versions, versions  # one version of each kernel


def test_the_processes_of_a_fresh_host_compile_different_parts_of_a_tasks_kernels_side_by_side(tmp_path, monkeypatch):
    """Task.compile_parts: the car's rollout kernel and its contexts' kernels compile apart. A
    worker's warm-up (batch.load_kernels) first compiles every part no other process of the host is
    compiling, then waits to load the others: here this test holds the rollout part as another
    process would while it compiles it, and the worker compiles the contexts' kernels meanwhile,
    waits, then loads the rest. Before, a process held the whole task: two local workers compiled
    one after the other (5 s of car kernels), never side by side."""
    from rollout_worker import lifecycle

    cache = tmp_path / "cache"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(cache))  # the locks are per cache directory
    warm = ("import logging; logging.basicConfig(level=logging.INFO, format='%(message)s'); "
            "from rollout_worker.batch import load_kernels; from rollout_worker.tasks import default_task; "
            "load_kernels(default_task('car')); print('ready', flush=True)")

    def cached(kernel: str) -> bool:
        return any(p.name.startswith(kernel) for p in cache.rglob("*.nbi"))

    with lifecycle.compiling("car", "rollouts") as held:
        assert held
        worker = subprocess.Popen([sys.executable, "-c", warm], cwd=ROOT, env=dict(os.environ), stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
        said = []
        for line in worker.stderr:  # until it waits for the part this test holds (or ends)
            said.append(line.strip())
            if "waiting to load them" in line:
                break
        assert said and said[-1] == "another process of this host is compiling the car task's rollouts kernels; waiting to load them", said
        assert cached("contexts._obstacle_rows") and not cached("car_model.run_rollouts"), sorted(p.name for p in cache.rglob("*.nbi"))
    out, err = worker.communicate(timeout=180)
    assert worker.returncode == 0 and out.strip() == "ready", err[-2000:]
    assert cached("car_model.run_rollouts")
    assert "the car task's kernels are ready" in err


def test_a_lone_worker_compiles_the_parts_nobody_else_compiles_in_a_helper_process(tmp_path):
    """A lone worker on a fresh host of several cores: its warm-up (batch.load_kernels), slow, starts a
    helper process (`python -m rollout_worker.process --compile car`) that compiles the parts no
    process is compiling, side by side with it, then loads the rest; each kernel is still compiled
    once (numba's cache debug lines: one save each). Measured: 5.7 s -> 4.5 s for the car's kernels
    alone, 8 -> 5.6 s for the quadrotor's (bench/bench_worker_start.py has a worker's first result)."""
    import re

    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one core: a helper would only share it")
    cache = tmp_path / "cache"
    warm = ("import logging; logging.basicConfig(level=logging.INFO, format='%(message)s'); "
            "import rollout_worker.batch as batch; batch.SLOW_LOAD_S = 0.0; from rollout_worker.tasks import default_task; "
            "batch.load_kernels(default_task('car')); print('ready', flush=True)")
    out = subprocess.run([sys.executable, "-c", warm], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "NUMBA_CACHE_DIR": str(cache), "NUMBA_DEBUG_CACHE": "1"})
    assert out.returncode == 0 and out.stdout.splitlines()[-1] == "ready", out.stderr[-3000:]
    assert re.search(r"^compiling the parts no process of this host is compiling in a helper process \(pid \d+\), side by side$",
                     out.stderr, re.M), out.stderr[-3000:]
    saved = [line.rsplit("/", 1)[-1].strip("'") for line in out.stdout.splitlines() if "data saved to" in line]
    assert any("car_model.run_rollouts" in n for n in saved) and any("contexts._obstacle_rows" in n for n in saved), saved
    assert len(saved) == len(set(saved)), sorted(n for n in set(saved) if saved.count(n) > 1)  # each compiled once


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_compile_helper_told_to_stop_while_it_compiles_leaves_cleanly(tmp_path, sig):
    """A compile helper is a worker process like the others: SIGTERM or Ctrl-C while it compiles
    (an empty cache: seconds of work left) ends it with status 0 and no traceback, within its 1.5 s
    grace (measured 1.57 s after the signal, both signals), not by the signal's default death or a
    KeyboardInterrupt inside numba."""
    import time

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PROPS_COMPILE_HELPER": "1"}
    helper = subprocess.Popen([sys.executable, "-m", "rollout_worker.process", "--compile", "car"], cwd=ROOT, env=env,
                              stderr=subprocess.PIPE, text=True)
    for line in helper.stderr:  # compiling now
        if "loading the car task's kernels" in line:
            break
    time.sleep(0.2)
    helper.send_signal(sig)
    _, err = helper.communicate(timeout=60)
    assert helper.returncode == 0 and "Traceback" not in err, err[-2000:]
