"""Pipelined iterations (--pipeline-depth 1): the policy of batch k + 1 is PROPS's update on the
batches up to k - 1, computed while workers draw batch k. Runs stay deterministic whatever the
workers do, a stopped run resumes to the same result, and only PROPS may be pipelined."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from coordinator.api import run
from coordinator.config import ConfigError, RunConfig
from helpers import free_port, policies
from props.algorithms import make_algorithm
from props.replay import Batch, Replay
from props.sampling import context_seeds, draw_gains
from rollout_worker.tasks import default_task

pytestmark = pytest.mark.slow

COMMON = dict(M=40, L=20, max_iterations=7, bound_threshold=1e-9, certify_samples=0, seed=3)


def go(tmp_path, name, **kw):
    settings = {**COMMON, "local_workers": 1, "listen": f"tcp/127.0.0.1:{free_port()}", "run_dir": str(tmp_path / name), **kw}
    return run("quadratic", "props", **settings)


def test_pipelined_policies_are_the_update_on_the_window_without_the_last_batch(tmp_path):
    result = go(tmp_path, "d1", pipeline_depth=1)
    assert not result.interrupted and len(result.progress) == COMMON["max_iterations"]
    # Offline, from the run's own batches (L = 20 keeps them all): s_1 = s_0 (nothing to learn
    # from yet), s_{k+1} = tell(s_k, batches 0..k-1). Every published policy must be that one.
    task = default_task("quadratic")
    alg = make_algorithm("props", {"M": COMMON["M"], "L": COMMON["L"], "delta": 0.05})
    mu0, sigma0 = task.default_policy()
    states = [alg.init(mu0, sigma0)]
    batches = []
    for k, record in enumerate(result.progress):
        plan = alg.plan(states[k])
        np.testing.assert_array_equal(plan.mu, record["policy"]["mu"])
        xi = draw_gains(plan, COMMON["seed"], k, range(COMMON["M"]))
        sim = task.simulate(xi, context_seeds(COMMON["seed"], k, np.arange(COMMON["M"])))
        states.append(states[k] if k == 0 else alg.tell(states[k], Replay(COMMON["L"], tuple(batches)), lagged=True)[0])
        batches.append(Batch(plan=plan, xi=xi, costs=sim.costs, collided=sim.collided, b=task.cost_bound))
    assert result.progress[0]["policy"]["mu"] == result.progress[1]["policy"]["mu"]  # batch 1 from nu_0 too
    # Not the paper's loop: depth 0 gives other policies from iteration 1 on.
    paper = go(tmp_path, "d0", pipeline_depth=0)
    assert policies(paper.progress)[:1] == policies(result.progress)[:1]
    assert policies(paper.progress)[1] != policies(result.progress)[1]


def test_a_pipelined_run_is_the_same_whatever_the_workers_and_after_a_resume(tmp_path):
    one = go(tmp_path, "one", pipeline_depth=1, local_workers=1)
    two = go(tmp_path, "two", pipeline_depth=1, local_workers=2)
    assert policies(one.progress) == policies(two.progress)
    np.testing.assert_array_equal(one.mu, two.mu)
    stop = threading.Event()
    port = free_port()
    first = run("quadratic", "props", **{**COMMON, "pipeline_depth": 1, "local_workers": 1, "listen": f"tcp/127.0.0.1:{port}",
                                        "run_dir": str(tmp_path / "cut")},
                stop=stop, on_progress=lambda r: stop.set() if r["iteration"] >= 2 else None)
    assert first.interrupted
    resumed = run(resume=True, run_dir=str(tmp_path / "cut"), local_workers=1, listen=f"tcp/127.0.0.1:{port}")
    assert not resumed.interrupted
    np.testing.assert_array_equal(resumed.mu, one.mu)
    np.testing.assert_array_equal(resumed.factor, one.factor)


def test_only_props_is_pipelined_and_a_resume_keeps_the_depth(tmp_path):
    with pytest.raises(ConfigError, match=r"setting 'pipeline_depth': pipelining needs .*\(props\), not 'rwr'"):
        RunConfig(task="quadratic", algorithm="rwr", pipeline_depth=1)
    with pytest.raises(ConfigError, match=r"setting 'pipeline_depth': must be 0 or 1, got 2"):
        RunConfig(task="quadratic", pipeline_depth=2)
    saved = RunConfig(task="quadratic", pipeline_depth=1, run_dir=str(tmp_path / "r")).resolved().to_dict()
    with pytest.raises(ConfigError, match=r"--pipeline-depth 0 but the run has pipeline_depth = 1"):
        RunConfig.from_sources({"pipeline_depth": 0}, resumed=saved, resume_dir=tmp_path / "r")


def test_the_command_line_refuses_a_pipelined_baseline_before_anything_starts(tmp_path):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "coordinator.cli", "start", "--task", "quadratic", "--algorithm", "rwr",
                          "--pipeline-depth", "1", "--run-dir", str(tmp_path / "r"), "--no-display"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "pipeline_depth" in out.stderr and not (tmp_path / "r").exists()


def test_the_coordinators_thread_count_never_changes_a_result(tmp_path):
    """--coordinator-threads is a resource: J+ is summed over fixed blocks of samples in a fixed order
    (props/bound_kernel.py), so a window of several blocks (3 x 3000 > 8192) gives the same bits."""
    kw = dict(M=3000, L=3, max_iterations=4)
    one = go(tmp_path, "t1", coordinator_threads=1, **kw)
    two = go(tmp_path, "t2", coordinator_threads=2, **kw)
    assert policies(one.progress) == policies(two.progress)
    assert [r["bound"] for r in one.progress] == [r["bound"] for r in two.progress]
