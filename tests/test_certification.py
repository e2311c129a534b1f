"""Held-out certification on a real bus: the certificate's samples come from the certification
streams after the policy is fixed, its numbers follow from certificate_batch.npz, it never changes
the search, `props-coord certify` gives the same certificate later, and a kill loses nothing."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats
from typer.testing import CliRunner

from coordinator.cli import app
from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from props.certificate import cost_upper
from props.sampling import SamplingPlan, context_seeds, gains_from_draws, standard_draws
from rollout_worker.tasks import make_task
from rollout_worker.worker import WorkerConfig, start_processes

from helpers import stop_all

pytestmark = pytest.mark.timeout(240)
runner = CliRunner()


def load(run_dir) -> tuple[dict, dict, dict]:
    cert = json.loads((run_dir / "certificate.json").read_text())
    final = json.loads((run_dir / "final_policy.json").read_text())
    with np.load(run_dir / "certificate_batch.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return cert, final, arrays


@pytest.mark.slow
def test_start_certifies_the_car_policy_and_its_mean_gains_on_held_out_samples(tmp_path, endpoint):
    r = subprocess.run(
        [sys.executable, "-m", "coordinator.cli", "start", "--task", "car", "-M", "60", "-L", "3", "--max-iterations", "3",
         "--seed", "4", "--certify-samples", "600", "--local-workers", "2", "--listen", endpoint, "--run-dir", str(tmp_path / "run"),
         "--no-display"], capture_output=True, text=True, timeout=200)
    assert r.returncode == 0, r.stderr[-3000:]
    cert, final, arrays = load(tmp_path / "run")
    assert cert["schema"] == "props.certificate/1" and cert["held_out"] is True
    assert [t["target"] for t in cert["targets"]] == ["policy", "controller"]
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    task = make_task(config["task_spec"])
    b, delta = task.cost_bound, 0.05
    plan = SamplingPlan(np.array(final["mu"]), np.array(final["factor"]))
    for t in cert["targets"]:
        name, K, it = t["target"], t["K"], t["iteration"]
        gains, seeds, costs, collided = (arrays[f"{name}_{k}"] for k in ("gains", "seeds", "costs", "collided"))
        assert K == 600 and gains.shape == (600, 4) and it == final["iteration"] + 2 + (name == "controller")
        # Drawn from the certification streams of (seed, it), which no training batch uses.
        idx = np.arange(K)
        assert np.array_equal(seeds, context_seeds(4, it, idx, "certify"))
        assert not np.array_equal(seeds, context_seeds(4, it, idx, "train"))
        expected = (np.repeat(plan.mu[None], K, 0) if name == "controller"
                    else gains_from_draws(plan, standard_draws(4, it, idx, 4, False, "certify")))
        np.testing.assert_allclose(gains, expected, rtol=1e-12, atol=1e-12)
        # The costs are the task's for these gains and contexts (a few re-simulated here).
        again = task.simulate(gains[:25], seeds[:25])
        np.testing.assert_array_equal(again.costs, costs[:25])
        np.testing.assert_array_equal(again.collided, collided[:25])
        # The numbers follow from the samples: Clopper-Pearson with scipy, the cost bound at delta/2.
        k = int(collided.sum())
        assert t["collisions"] == k and t["collision_rate"] == k / K
        assert t["collision_bound"] == pytest.approx(stats.beta.ppf(1 - delta / 2, k + 1, K - k), rel=1e-12)
        assert t["cost_mean"] == pytest.approx(costs.mean(), rel=1e-12)
        assert t["cost_bound"] == pytest.approx(cost_upper(costs, b, delta / 2), rel=1e-12)
        assert costs.mean() <= t["cost_bound"] <= b and k / K <= t["collision_bound"] <= 1
        assert t["text"] in r.stderr
    assert final["certificate"] == {k: v for k, v in cert.items() if k != "time"}


def quick(tmp, endpoint, **kw) -> RunConfig:
    base = dict(task="quadratic", M=20, L=2, seed=11, max_iterations=4, bound_threshold=1e-9, run_id="c-" + os.urandom(3).hex(),
                run_dir=str(tmp), listen=(endpoint,), local_workers=1, lease=LeasePolicy(min_deadline_s=3.0), link_lease_ms=1000)
    base.update(kw)
    return RunConfig(**base)


@pytest.mark.slow
def test_certification_never_changes_the_search_and_certify_later_gives_the_same_certificate(tmp_path, endpoint, run_in_thread):
    with_cert = run_in_thread(quick(tmp_path / "a", endpoint, certify_samples=300)).join(120)
    without = run_in_thread(quick(tmp_path / "b", endpoint, certify_samples=0)).join(120)
    for key in ("mu", "factor", "iteration", "bound", "cost_mean"):
        assert with_cert[key] == without[key], key
    assert "certificate" in with_cert and "certificate" not in without
    assert not (tmp_path / "b" / "certificate.json").exists()
    first, _, arrays = load(tmp_path / "a")
    # Later, on the same bus and with a fresh worker: the same K and gains give the same certificate.
    r = runner.invoke(app, ["certify", str(tmp_path / "a"), "--listen", endpoint, "--local-workers", "1"])
    assert r.exit_code == 0, r.output
    again, _, arrays_again = load(tmp_path / "a")
    assert again["targets"] == first["targets"]
    for key in arrays:
        np.testing.assert_array_equal(arrays[key], arrays_again[key])
    # Explicit gains certify that controller; the policy's claim is unchanged.
    r = runner.invoke(app, ["certify", str(tmp_path / "a"), "--samples", "100", "--gains", "x0=1,x1=1,x2=1,x3=1.5",
                            "--listen", endpoint, "--local-workers", "1"])
    assert r.exit_code == 0, r.output
    explicit, _, arrays = load(tmp_path / "a")
    assert explicit["targets"][1]["gains"] == [1.0, 1.0, 1.0, 1.5] and explicit["targets"][1]["K"] == 100
    assert np.all(arrays["controller_gains"] == [1.0, 1.0, 1.0, 1.5])


@pytest.mark.parametrize("gains, needle", [
    ("x0=1,x1=1,x2=1", "missing gain(s) ['x3']"),
    ("x0=1,x1=1,x2=1,x3=1,y=2", "unknown gain 'y'"),
    ("x0=1,x1=1,x2=nan,x3=1", "gain 'x2' = 'nan' must be finite"),
    ("x0=1,x1=1,x2=inf,x3=1", "gain 'x2' = 'inf' must be finite"),
    ("x0=1,x0=2,x2=1,x3=1", "gain 'x0' given twice"),
    ("1,2,3,4", "is not NAME=VALUE"),
])
def test_bad_gains_are_refused_naming_the_gain(tmp_path, gains, needle):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"config": RunConfig(task="quadratic", run_dir=str(run)).to_dict()}))
    (run / "final_policy.json").write_text(json.dumps({"iteration": 3, "mu": [1.0] * 4, "factor": [0.1] * 4,
                                                       "gain_names": ["x0", "x1", "x2", "x3"]}))
    r = runner.invoke(app, ["certify", str(run), "--gains", gains, "--local-workers", "0"])
    assert r.exit_code == 2 and needle in r.output, r.output


def test_certify_of_an_unfinished_run_says_how_to_continue_it(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"config": RunConfig(task="quadratic", run_dir=str(run)).to_dict()}))
    r = runner.invoke(app, ["certify", str(run), "--local-workers", "0"])
    assert r.exit_code == 2 and "has not finished" in r.output and "--resume" in r.output


@pytest.mark.slow
def test_a_coordinator_stopped_during_certification_resumes_to_the_same_certificate(tmp_path, endpoint, run_in_thread):
    import time

    ref = quick(tmp_path / "ref", endpoint, certify_samples=400, local_workers=0)
    run = run_in_thread(ref)
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=ref.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    run.join(120)
    stop_all(procs)
    expected, _, _ = load(tmp_path / "ref")
    # The same run (another id: the samples depend on the seed alone), stopped once its
    # certification has samples in, then resumed from its checkpoint.
    cfg = quick(tmp_path / "cut", endpoint, certify_samples=400, local_workers=0, lease=LeasePolicy(min_deadline_s=3.0, max_size=8))
    run = run_in_thread(cfg)
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, link_lease_ms=1000), 1)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        cur = run.coordinator.current if run.coordinator and run.coordinator.published else None
        if cur is not None and cur.policy.job.startswith("certify") and cur.book.n_filled > 0:
            break
        time.sleep(0.002)
    else:
        pytest.fail("certification never started")
    run.stop.set()
    assert run.join(30).get("interrupted")
    assert not (tmp_path / "cut" / "certificate.json").exists()
    resumed = run_in_thread(cfg, resume=True).join(120)
    stop_all(procs)
    got, _, _ = load(tmp_path / "cut")
    assert got["targets"] == expected["targets"] and resumed["certificate"]["targets"] == got["targets"]


@pytest.mark.slow
def test_a_worker_killed_during_certification_loses_nothing(tmp_path, endpoint, run_in_thread):
    import signal
    import time

    ref = quick(tmp_path / "ref", endpoint, certify_samples=400, local_workers=1)
    run_in_thread(ref).join(120)
    expected, _, _ = load(tmp_path / "ref")
    cfg = quick(tmp_path / "kill", endpoint, certify_samples=400, local_workers=0, lease=LeasePolicy(min_deadline_s=3.0, max_size=8))
    run = run_in_thread(cfg)
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 2)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        cur = run.coordinator.current if run.coordinator and run.coordinator.published else None
        if cur is not None and cur.policy.job.startswith("certify") and any(r.open for r in list(cur.book.leases.values())):
            break
        time.sleep(0.002)
    else:
        pytest.fail("certification never started")
    os.kill(procs[0].pid, signal.SIGKILL)  # mid-certification: its leases are reissued
    result = run.join(120)
    stop_all(procs)
    got, _, _ = load(tmp_path / "kill")
    assert got["targets"] == expected["targets"] and result["certificate"]["targets"] == got["targets"]
