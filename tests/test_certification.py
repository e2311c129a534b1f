"""Held-out certification on a real bus: a certification is the next claim of the run's ledger, its
samples come from certification streams in seed blocks no earlier claim drew, after the policy is
fixed; its numbers follow from its samples file; it never changes the search; a later `props-coord
certify` is a new claim on fresh seeds that overwrites nothing; the certificate names what it
certifies and verifies offline; and a kill loses nothing."""
from __future__ import annotations

import io
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats
from typer.testing import CliRunner

from coordinator import certification, ledger, verify
from coordinator.cli import app
from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from props.certificate import betting_upper, lies_upper, prior_variance
from props.sampling import SamplingPlan, context_seeds, gains_from_draws, standard_draws
from rollout_worker.tasks import make_task
from rollout_worker.worker import WorkerConfig, start_processes

from helpers import stop_all

pytestmark = pytest.mark.timeout(240)
runner = CliRunner()
SAMPLE_FIELDS = certification.Samples.FIELDS


def load(run_dir) -> tuple[dict, dict, dict]:
    cert = json.loads((run_dir / "certificate.json").read_text())
    final = json.loads((run_dir / "final_policy.json").read_text())
    with np.load(run_dir / "certificate_batch.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return cert, final, arrays


def verified(path) -> tuple[int, str]:
    out = io.StringIO()
    code = verify.main(path, 30, out=out)
    return code, out.getvalue()


def samples_of(arrays, name, audit=None) -> certification.Samples:
    audited = audit[f"{name}_audited"] if audit is not None else np.zeros(arrays[f"{name}_costs"].shape, bool)
    return certification.Samples(*(arrays[f"{name}_{f}"] for f in certification.Samples.STORED), audited)


@pytest.mark.slow
def test_start_certifies_the_car_policy_and_its_mean_gains_on_held_out_samples(tmp_path, endpoint):
    r = subprocess.run(
        [sys.executable, "-m", "coordinator.cli", "start", "--task", "car", "-M", "60", "-L", "3", "--max-iterations", "3",
         "--seed", "4", "--certify-samples", "600", "--local-workers", "2", "--listen", endpoint, "--run-dir", str(tmp_path / "run"),
         "--no-display"], capture_output=True, text=True, timeout=200)
    assert r.returncode == 0, r.stderr[-3000:]
    cert, final, arrays = load(tmp_path / "run")
    with np.load(tmp_path / "run" / cert["samples"]["audit_file"], allow_pickle=False) as z:
        audit = {k: z[k] for k in z.files}
    assert cert["schema"] == "props.certificate/2" and cert["held_out"] is True
    assert [t["target"] for t in cert["targets"]] == ["policy", "controller"]
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    task = make_task(config["task_spec"])
    b, delta = task.cost_bound, 0.05
    # Claim 1 of the run, at delta_1 of its budget; the run's final iteration on top, the batch below.
    assert cert["claim"] == 1 and cert["iteration"] == final["iteration"] and cert["batch_iteration"] == final["iteration"] + 2
    delta_1 = delta * 6 / np.pi**2
    assert cert["delta"] == delta and cert["delta_claim"] == pytest.approx(delta_1)
    assert "hold jointly with probability >= 96.96%" in cert["joint"] and "claim 1" in cert["joint"]
    # What it certifies, named: the task with its distribution and version, the cost, the contexts, the seeds.
    assert cert["task"]["name"] == "car" and cert["task"]["version"] == task.version
    assert cert["task"]["distribution"]["name"] == "props-zenoh" and cert["project"]["name"] == "props-zenoh"
    assert cert["task"]["params"] == task.spec["params"] and "min(J, b)" in cert["cost_definition"]
    assert cert["context_distribution"]["parameters"]["n_obstacles"] == 10 and "car" in cert["context_distribution"]["words"]
    assert cert["seeds"]["root"] == 4 and cert["seeds"]["purpose"] == "certify" and cert["seeds"]["first_iteration"] == final["iteration"] + 2
    # Each method a target names is described in the file, and so is what each target's gains are.
    assert {m for t in cert["targets"] for m in (t["cost_method"], t["collision_method"], t["audit"]["lies_method"])} == {
        "betting", "clopper-pearson", "negative-binomial"} <= set(cert["methods"])
    assert "Waudby-Smith & Ramdas" in cert["methods"]["betting"] and "Clopper-Pearson" in cert["methods"]["clopper-pearson"]
    assert [t["certified"] for t in cert["targets"]] == [
        "each rollout's gains drawn from the Gaussian N(mu, F F^T), F = diag(factor): factor is sigma, one per gain",
        "one fixed gain vector, `gains` (by name: gain_names), in every rollout"]
    for t in cert["targets"]:
        name, K, it = t["target"], t["K"], t["iteration"]
        s = samples_of(arrays, name, audit)
        assert K == 600 and s.gains.shape == (600, 4) and it == final["iteration"] + 2 + (name == "controller")
        # Drawn from the certification streams of (seed, it), which no training batch uses.
        idx = np.arange(K)
        assert np.array_equal(s.seeds, context_seeds(4, it, idx, "certify"))
        assert not np.array_equal(s.seeds, context_seeds(4, it, idx, "train"))
        plan = certification.plan_of(t)
        expected = (np.repeat(plan.mu[None], K, 0) if name == "controller"
                    else gains_from_draws(plan, standard_draws(4, it, idx, 4, False, "certify")))
        np.testing.assert_allclose(s.gains, expected, rtol=1e-12, atol=1e-12)
        assert np.array_equal(plan.mu, final["mu"]) if name == "controller" else t["factor"] == final["factor"]
        # The costs are the task's for these gains and contexts (a few re-simulated here).
        again = task.simulate(s.gains[:25], s.seeds[:25])
        np.testing.assert_array_equal(again.costs, s.costs[:25])
        np.testing.assert_array_equal(again.collided, s.collided[:25])
        # The numbers follow from the samples at the target's share of delta_1 (half each: policy,
        # controller), LIES_SHARE of it for the lies the audit may have missed, the rest halved.
        d_t = delta_1 / 2
        d_each = d_t * (1 - certification.LIES_SHARE) / 2
        assert t["delta"] == pytest.approx(d_t) and t["deltas"]["cost"] == pytest.approx(d_each)
        assert t["audit"]["probability"] == 0.25 and t["audit"]["detected"] == 0
        lies = lies_upper(0, 0.25, d_t * certification.LIES_SHARE)
        assert t["audit"]["lies_bound"] == lies and 15 <= lies <= 30
        k = int(s.collided.sum())
        unverified = ~s.recomputed
        assert 0.15 * K < s.audited.sum() < 0.35 * K and not s.recomputed.any()  # the coins, p = 0.25; no lie
        hidden = min(lies, int((unverified & ~s.collided).sum()))
        # The bets are fixed from the last training batch, before any certification sample.
        with np.load(tmp_path / "run" / "final_batch.npz") as z:
            assert t["bets"]["variance_cost"] == pytest.approx(prior_variance(z["costs"] / b), rel=1e-12)
        assert t["collisions"] == k and t["collision_rate"] == k / K
        assert t["collision_bound"] == pytest.approx(stats.beta.ppf(1 - d_each, k + hidden + 1, K - k - hidden), rel=1e-12)
        assert t["cost_mean"] == pytest.approx(s.costs.mean(), rel=1e-12)
        v = t["bets"]["variance_cost"]
        assert t["cost_bound"] == pytest.approx(betting_upper(s.costs, b, d_each, unverified=unverified, lies=lies, variance=v),
                                                rel=1e-12)
        # Widened by the lies that could have escaped: above the bound with none.
        assert t["cost_bound"] > betting_upper(s.costs, b, d_each, variance=v) and s.costs.mean() <= t["cost_bound"] <= b
        assert t["text"] in r.stderr and t["text"].startswith("claim 1, held-out, 600 rollouts")
    assert cert["joint"] in r.stderr.replace("\n", " ") or "claim 1" in r.stderr
    assert final["certificate"] == {k: v for k, v in cert.items() if k != "time"}
    # The in-run bound is not what is printed as the claim: the held-out certificate comes first.
    code, out = verified(tmp_path / "run")
    assert code == 0, out


def quick(tmp, endpoint, **kw) -> RunConfig:
    base = dict(task="quadratic", M=20, L=2, seed=11, max_iterations=4, bound_threshold=1e-9, run_id="c-" + os.urandom(3).hex(),
                run_dir=str(tmp), listen=(endpoint,), local_workers=1, lease=LeasePolicy(min_deadline_s=3.0), link_lease_ms=1000)
    base.update(kw)
    return RunConfig(**base)


@pytest.mark.slow
def test_certify_later_is_a_new_claim_on_fresh_seeds_that_overwrites_nothing_and_never_changes_the_search(tmp_path, endpoint,
                                                                                                         run_in_thread):
    with_cert = run_in_thread(quick(tmp_path / "a", endpoint, certify_samples=300)).join(120)
    without = run_in_thread(quick(tmp_path / "b", endpoint, certify_samples=0)).join(120)
    for key in ("mu", "factor", "iteration", "bound", "cost_mean"):
        assert with_cert[key] == without[key], key
    assert "certificate" in with_cert and "certificate" not in without
    assert not (tmp_path / "b" / "certificate.json").exists() and not (tmp_path / "b" / "certificates").exists()
    run = tmp_path / "a"
    first, final, arrays = load(run)
    one = (run / "certificates" / "0001.json").read_bytes(), (run / "certificates" / "0001.npz").read_bytes()
    # Later, on the same bus and with a fresh worker, the same K and gains: the same request, already
    # claimed: its certificate back, nothing drawn, nothing spent.
    r = runner.invoke(app, ["certify", str(run), "--listen", endpoint, "--local-workers", "1"])
    assert r.exit_code == 0, r.output
    again, _, _ = load(run)
    assert {k: v for k, v in again.items() if k != "time"} == {k: v for k, v in first.items() if k != "time"}
    assert [e.number for e in ledger.read(run).entries] == [1]
    # Another K: claim 2, on seeds no claim drew.
    r = runner.invoke(app, ["certify", str(run), "--samples", "200", "--listen", endpoint, "--local-workers", "1"])
    assert r.exit_code == 0, r.output
    second, _, arrays2 = load(run)
    assert second["claim"] == 2 and [t["iteration"] for t in second["targets"]] == [final["iteration"] + 4, final["iteration"] + 5]
    assert "claims 1, 2 of this run hold jointly with probability >= " in second["joint"]
    level = 1 - ledger.spent([1, 2], 0.05)
    assert second["ledger"]["joint_level_so_far"] == pytest.approx(level) and f"{100 * level:.4g}%" in second["joint"]
    for t in second["targets"]:
        assert t["K"] == 200 and t["text"] in r.output.replace("\n", "")
    # Explicit gains certify that controller: claim 3, fresh seeds again.
    r = runner.invoke(app, ["certify", str(run), "--samples", "100", "--gains", "x0=1,x1=1,x2=1,x3=1.5",
                            "--listen", endpoint, "--local-workers", "1"])
    assert r.exit_code == 0, r.output
    third, _, arrays3 = load(run)
    assert third["claim"] == 3 and third["targets"][1]["gains"] == [1.0, 1.0, 1.0, 1.5] and third["targets"][1]["K"] == 100
    assert np.all(arrays3["controller_gains"] == [1.0, 1.0, 1.0, 1.5])
    # Never a seed twice over the three claims, and none overwritten: claim 1 is byte for byte as it was,
    # final_policy.json keeps the run's own claim, and the ledger lists all three with their levels.
    seeds = np.concatenate([a[f"{t}_seeds"] for a in (arrays, arrays2, arrays3) for t in ("policy", "controller")])
    assert np.unique(seeds).size == seeds.size
    assert ((run / "certificates" / "0001.json").read_bytes(), (run / "certificates" / "0001.npz").read_bytes()) == one
    assert json.loads((run / "final_policy.json").read_text())["certificate"]["claim"] == 1
    led = ledger.read(run)
    assert [e.number for e in led.claimed] == [1, 2, 3] and led.next_block == 6
    assert led.joint_level() == pytest.approx(1 - ledger.spent([1, 2, 3], 0.05))
    assert json.loads((run / ledger.LATEST).read_text())["claim"] == 3
    assert json.loads((run / "certificate.json").read_text()) == json.loads((run / "certificates" / "0003.json").read_text())
    code, out = verified(run)
    assert code == 0 and out.count("ok: ") == 3, out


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


def assert_same_claim(got_dir, ref_dir) -> None:
    """The same claim of the same run settings, byte for byte but the run id: the same samples and
    the same certificate, whatever the audit's coins picked (with no lie caught the claim does not
    depend on them: docs/algorithms.md, "Lies that escaped the audit")."""
    got, _, a = load(got_dir)
    ref, _, b = load(ref_dir)
    assert got["claim"] == ref["claim"] == 1
    for key in certification.Samples.STORED:
        for t in ("policy", "controller"):
            np.testing.assert_array_equal(a[f"{t}_{key}"], b[f"{t}_{key}"])
    assert got["targets"] == ref["targets"]


@pytest.mark.slow
def test_a_coordinator_stopped_during_certification_resumes_to_the_same_certificate(tmp_path, endpoint, run_in_thread):
    import time

    ref = quick(tmp_path / "ref", endpoint, certify_samples=400, local_workers=0)
    run = run_in_thread(ref)
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=ref.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    run.join(120)
    stop_all(procs)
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
    assert_same_claim(tmp_path / "cut", tmp_path / "ref")
    got, _, _ = load(tmp_path / "cut")
    assert resumed["certificate"]["targets"] == got["targets"]
    # The reservation made before the stop was taken up: still claim 1, on its blocks.
    led = ledger.read(tmp_path / "cut")
    assert [(e.number, e.status, e.blocks) for e in led.entries] == [(1, ledger.CLAIMED, (0, 2))]


@pytest.mark.slow
def test_a_worker_killed_during_certification_loses_nothing(tmp_path, endpoint, run_in_thread):
    import signal
    import time

    ref = quick(tmp_path / "ref", endpoint, certify_samples=400, local_workers=1)
    run_in_thread(ref).join(120)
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
    assert_same_claim(tmp_path / "kill", tmp_path / "ref")
    got, _, _ = load(tmp_path / "kill")
    assert result["certificate"]["targets"] == got["targets"]
