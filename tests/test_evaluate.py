"""The paper's evaluation (coordinator.evaluation.evaluate) end to end on a real Zenoh bus, its statistics against
scipy recomputed here from the saved per-sample costs, and its resumability."""
from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from typer.testing import CliRunner

from coordinator import checkpoint as ckpt
from coordinator.evaluation import evaluate as ev
from coordinator.evaluation.campaign import BusConfig, run_state
from coordinator.cli import app
from coordinator.config import ConfigError
from coordinator.evaluation.stats import holm
from props.algorithms import make_algorithm
from props.sampling import draw_gains

pytestmark = pytest.mark.timeout(240)

ALGS = ("props", "rwr", "pgpe")


def test_holm_adjusts_known_pvalues_step_down():
    # sorted: .005*4 = .02, .01*3 = .03, .03*2 = .06, max(.06, .04*1) = .06
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02], abs=1e-15)
    assert holm([0.5, 0.9]) == pytest.approx([1.0, 1.0])  # capped at 1
    adj = holm([0.02, np.nan, 0.04])  # a degenerate test does not count in m
    assert adj[0] == pytest.approx(0.04) and np.isnan(adj[1]) and adj[2] == pytest.approx(0.04)


def test_table_ii_shows_the_two_way_cluster_robust_interval_and_says_why():
    """Ten policies on the same 400 contexts, some contexts hard for all: Table II's interval is each
    row's ci_two_way (wider than the pooled Clopper-Pearson one, which the table no longer shows)."""
    from coordinator.evaluation.stats import collision_table

    rng = np.random.default_rng(7)
    hard = rng.random(400) < 0.15  # shared: a hard context is hard for every policy
    flags = {name: rng.random((10, 400)) < np.where(hard, 0.7, 0.03)[None, :] * scale
             for name, scale in (("props", 1.0), ("cmaes", 1.3))}
    rows = collision_table(flags)
    md = ev.table2_markdown({"reference": "props", "table2": rows})
    lines = {line.split(" | ")[0]: line for line in md.splitlines() if line.startswith("| PROPS") or line.startswith("| CMAES")}
    for r in rows:
        line = lines[f"| {r['algorithm'].upper()}"]
        two, pooled = r["ci_two_way"], r["ci"]
        assert two[1] - two[0] > pooled[1] - pooled[0]  # the shared contexts widen it
        assert f"| [{100 * two[0]:.1f}%, {100 * two[1]:.1f}%] |" in line
        assert f"[{100 * pooled[0]:.1f}%, {100 * pooled[1]:.1f}%]" not in line
    assert "95% CI, two-way cluster-robust" in md.splitlines()[0] and "Clopper-Pearson |" not in md.splitlines()[0]
    assert "all policies of a task meet the same test contexts" in md


def test_fixed_algorithm_plans_its_policy_and_never_moves(tmp_path):
    from props.replay import Batch, Replay

    alg = make_algorithm("fixed", {"M": 6, "mu": [1.0, -2.0], "factor": [[0.5, 0.0], [0.1, 0.2]]})
    state = alg.init(np.zeros(2), np.ones(2))  # the task's initial policy: only its size counts
    plan = alg.plan(state)
    np.testing.assert_array_equal(plan.mu, [1.0, -2.0])
    xi = draw_gains(plan, 3, 0, range(6))
    replay = Replay(1).push(Batch(plan=plan, xi=xi, costs=np.ones(6), collided=np.zeros(6, bool), b=2.0))
    new, info = alg.tell(state, replay)
    assert info == {} and new.iteration == 1
    np.testing.assert_array_equal(alg.plan(new).factor, plan.factor)
    with pytest.raises(ValueError, match="n = 3"):
        alg.init(np.zeros(3), 1.0)
    with pytest.raises(ValueError, match="factor"):
        make_algorithm("fixed", {"mu": [0.0], "factor": [-1.0]})


def test_hyperparameter_file_task_tables_win_and_bad_keys_are_refused(tmp_path):
    p = tmp_path / "hp.toml"
    p.write_text("[rwr]\nh = 5.0\nunbiased = false\n[car.rwr]\nh = 7.0\n[quadrotor.reps]\neps = 0.3\n")
    assert ev.load_hyperparameters(p, "car") == {"rwr": {"h": 7.0, "unbiased": False}}
    assert ev.load_hyperparameters(p, "quadrotor") == {"reps": {"eps": 0.3}, "rwr": {"h": 5.0, "unbiased": False}}
    p.write_text("[rwr]\nhh = 5.0\n")
    with pytest.raises(ev.EvalError, match="hh"):
        ev.load_hyperparameters(p, "car")
    p.write_text("[car.pgpe]\nM = 10\n")
    with pytest.raises(ev.EvalError, match="evaluation's"):
        ev.load_hyperparameters(p, "car")
    # the shipped file is valid for every task
    for task in ("car", "quadrotor", "quadratic"):
        ev.load_hyperparameters(ev.DEFAULT_HYPERPARAMETERS, task)


def _final_files(eval_dir: Path) -> dict[str, float]:
    return {str(p.relative_to(eval_dir)): p.stat().st_mtime_ns for p in sorted((eval_dir / "runs").glob(f"*/{ckpt.FINAL}"))}


def test_reduced_evaluation_runs_on_the_bus_resumes_and_its_statistics_match_scipy(tmp_path, endpoint):
    eval_dir = tmp_path / "ev"
    ec = ev.prepare(eval_dir, {"task": "car", "trials": 2, "test_contexts": 50, "iterations": 3, "M": 20, "L": 3,
                               "seed": 7, "algorithms": ALGS, "hyperparameters": {"rwr": {"h": 5.0}}})
    bus_config = BusConfig(listen=(endpoint,), local_workers=2, link_lease_ms=1000)
    n_runs = len(ev.run_plan(ec))
    assert n_runs == 2 * 3 * 2

    # 1. Killed in the middle of a run: PGPE's training run of trial 0 (the fifth run in plan order,
    #    after PROPS and RWR were trained and tested) dies as it reports its second iteration.
    class Killed(Exception):
        pass

    victim = ev.training_config(ec, eval_dir, "pgpe", 0).run_id
    states: dict[str, str] = {}

    def on_progress(record):
        if record["run"] == victim and record["iteration"] == 1:
            raise Killed

    with pytest.raises(Killed):
        ev.evaluate(ec, eval_dir, bus_config, on_progress=on_progress)
    assert run_state(ev.train_dir(eval_dir, "pgpe", 0)) == "partial"
    assert [r["iteration"] for r in ckpt.read_progress(ev.train_dir(eval_dir, "pgpe", 0))] == [0, 1]
    assert json.loads((eval_dir / ev.EVALUATION).read_text())["sessions"][0]["complete"] is False
    before = _final_files(eval_dir)
    assert len(before) == 4  # props and rwr of trial 0, trained and tested

    # 2. Continued: done runs skipped (files untouched), the interrupted one resumed from its checkpoint.
    def on_run(done, total, label, state):
        states[label] = state

    out2 = ev.evaluate(ec, eval_dir, bus_config, on_run=on_run)
    assert out2["complete"] and out2["skipped"] == 4 and out2["computed"] == n_runs - 4
    assert states["pgpe trial 0 training"] == "partial"
    after = _final_files(eval_dir)
    assert all(after[k] == v for k, v in before.items())
    assert len(after) == n_runs
    res = out2["results"]

    # Report and figures.
    report = (eval_dir / "report.md").read_text()
    assert "Table I" in report and "Table II" in report and "PROPS minus" in report
    for row in res["table2"]:  # Table II shows the interval that counts the shared test contexts
        lo, hi = row["ci_two_way"]
        assert f"| {row['algorithm'].upper()} | {100 * row['rate']:.1f}% ({row['k']}/{row['n']}) | [{100 * lo:.1f}%, {100 * hi:.1f}%] |" in report
    # Table III: every training run's held-out certificate, as its certificate.json says.
    assert "Table III: held-out certificates" in report
    for alg in ec.algorithms:
        claims = res["algorithms"][alg]["certified"]["controller"]
        assert all(c is not None and c["target"] == "controller" for c in claims)
        saved = json.loads((ev.train_dir(eval_dir, alg, 0) / "certificate.json").read_text())["targets"][1]
        assert claims[0]["collision_bound"] == saved["collision_bound"] and f"| {alg.upper()} | controller |" in report
    for name in ("convergence", "bound", "test", "trajectories_first", "trajectories_last"):
        png = eval_dir / res["figures"][name]
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
        assert res["figures"][name] in report

    # Common random numbers: every policy's test batch saw the same contexts and normal draws.
    z = {}
    for alg in ALGS:
        for t in range(2):
            cfg = json.loads((ev.test_dir(eval_dir, alg, t) / ckpt.CONFIG).read_text())["config"]
            assert cfg["seed"] == ec.eval_seed and cfg["M"] == 50 and cfg["algorithm"] == "fixed"
            final = json.loads((ev.train_dir(eval_dir, alg, t) / ckpt.FINAL).read_text())
            with np.load(ev.test_dir(eval_dir, alg, t) / ckpt.FINAL_BATCH) as f:
                z[alg, t] = (f["xi"] - np.array(final["mu"])) / np.array(final["factor"])
    for key in z:
        np.testing.assert_allclose(z[key], z["props", 0], atol=1e-9)
    # ... and in training, trial t of every algorithm drew from the same seed root (same first batch).
    first = [ckpt.read_progress(ev.train_dir(eval_dir, a, 1))[0]["cost"]["mean"] for a in ("props", "rwr")]
    assert first[0] == first[1]

    # Statistics recomputed with scipy from the saved per-sample costs.
    costs, coll = {}, {}
    for alg in ALGS:
        cs, ks = [], []
        for t in range(2):
            with np.load(ev.test_dir(eval_dir, alg, t) / ckpt.FINAL_BATCH) as f:
                cs.append(f["costs"])
                ks.append(f["collided"])
        costs[alg], coll[alg] = np.stack(cs), np.stack(ks).astype(bool)
    pooled_p = []
    for row in res["table1"]:
        b = row["algorithm"]
        t_all = stats.ttest_rel(costs["props"].ravel(), costs[b].ravel())
        ci = t_all.confidence_interval(0.95)
        assert row["pooled"]["ci"] == pytest.approx([ci.low, ci.high], rel=1e-12)
        assert row["pooled"]["p"] == pytest.approx(t_all.pvalue, rel=1e-12)
        assert row["pooled"]["mean"] == pytest.approx(np.mean(costs["props"] - costs[b]), rel=1e-12)
        t_tr = stats.ttest_rel(costs["props"].mean(axis=1), costs[b].mean(axis=1))
        ci_tr = t_tr.confidence_interval(0.95)
        assert row["trials"]["ci"] == pytest.approx([ci_tr.low, ci_tr.high], rel=1e-12)
        pooled_p.append(t_all.pvalue)
    lo, hi = sorted(pooled_p)
    expect = {lo: min(1, 2 * lo), hi: min(1, max(2 * lo, hi))}
    assert [r["pooled"]["p_holm"] for r in res["table1"]] == pytest.approx([expect[p] for p in pooled_p], rel=1e-12)
    for row in res["table2"]:
        k, n = int(coll[row["algorithm"]].sum()), coll[row["algorithm"]].size
        cp = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
        assert (row["k"], row["n"]) == (k, n) and row["ci"] == pytest.approx([cp.low, cp.high], rel=1e-12)
    checked = exceeded = 0
    for t in range(2):
        for rec in ckpt.read_progress(ev.train_dir(eval_dir, "props", t)):
            if rec["predicted_bound"] is not None:
                checked += 1
                exceeded += rec["cost"]["mean"] > rec["predicted_bound"]
    e = res["algorithms"]["props"]["exceedance"]
    assert (e["checked"], e["exceeded"]) == (checked, exceeded) and checked == 2 * 2
    saved = np.load(eval_dir / "test_costs.npz")
    np.testing.assert_array_equal(saved["costs"][1], costs["rwr"])

    # 3. A run whose final files are lost is recomputed from scratch (the one that was interrupted and
    #    resumed): the same policy, the same statistics; nothing else is touched.
    resumed_final = (ev.train_dir(eval_dir, "pgpe", 0) / ckpt.FINAL).read_text()
    (ev.train_dir(eval_dir, "pgpe", 0) / ckpt.FINAL).unlink()
    (ev.train_dir(eval_dir, "pgpe", 0) / ckpt.FINAL_BATCH).unlink()
    untouched = {k: v for k, v in _final_files(eval_dir).items()}
    out3 = ev.evaluate(ec, eval_dir, bus_config)
    assert out3["complete"] and out3["computed"] == 1
    assert (ev.train_dir(eval_dir, "pgpe", 0) / ckpt.FINAL).read_text() == resumed_final
    assert all(_final_files(eval_dir)[k] == v for k, v in untouched.items())
    for key in ("table1", "table2"):
        assert out3["results"][key] == res[key]

    # The CLI: the report again without running anything, and a continuation with other settings refused.
    runner = CliRunner()
    r = runner.invoke(app, ["evaluate", "--report-only", "--eval-dir", str(eval_dir)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["evaluate", "--eval-dir", str(eval_dir), "--trials", "3"])
    assert r.exit_code == 2 and "other settings" in " ".join(r.output.split())


def test_evaluate_and_follow_commands_are_wired():
    runner = CliRunner()
    for cmd in ("evaluate", "follow"):
        r = runner.invoke(app, [cmd, "--help"])
        assert r.exit_code == 0, r.output
    assert "--test-contexts" in runner.invoke(app, ["evaluate", "--help"]).output
    r = runner.invoke(app, ["evaluate", "--task", "car", "--algorithms", "props,nope", "--eval-dir", "/nonexistent/x"])
    assert r.exit_code == 2 and "nope" in r.output


def worker_processes() -> dict[int, dict]:
    """{pid: the WorkerConfig fields it was started with} of this process's worker processes: a
    worker process gets its config as its command line (rollout_worker.process), read from /proc."""
    out = {}
    for d in Path("/proc").iterdir():
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError, IndexError):
            continue
        if ppid == os.getpid() and b"rollout_worker.process" in argv:
            out[int(d.name)] = json.loads(argv[argv.index(b"rollout_worker.process") + 1])["config"]
    return out


def test_evaluate_gives_its_local_workers_the_worker_profile(tmp_path, endpoint):
    """--worker-zenoh-config reaches the evaluation's local workers (it was dropped, and they got the
    coordinator's profile), which are started as every worker process is: observed on the worker
    processes themselves while a real evaluation runs, and the evaluation completes through them."""
    profile = str(Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "worker.json5")
    seen: dict[int, dict] = {}
    done = threading.Event()

    def watch():
        while not done.is_set():
            seen.update(worker_processes())
            time.sleep(0.02)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        r = CliRunner().invoke(app, ["evaluate", "--task", "quadratic", "--algorithms", "props", "--trials", "1",
                                     "--max-iterations", "2", "-M", "20", "-L", "2", "--test-contexts", "20",
                                     "--eval-dir", str(tmp_path / "ev"), "--listen", endpoint, "--local-workers", "2",
                                     "--worker-zenoh-config", profile])
    finally:
        done.set()
        watcher.join(5)
    assert r.exit_code == 0, r.output
    assert len(seen) == 2, seen
    assert all(c["zenoh_config"] == profile and c["prefix"] and c["run"] == "" and c["connect"] == [endpoint] for c in seen.values()), seen
    # A secure endpoint without the workers' own profile is refused, as for a run's local workers.
    with pytest.raises(ConfigError, match="--worker-zenoh-config"):
        BusConfig(listen=("tls/127.0.0.1:7447",)).worker_config("ev1", ["tls/127.0.0.1:7447"])


def test_eval_config_from_sources_takes_defaults_then_options_and_keeps_a_saved_evaluation(tmp_path):
    hp = tmp_path / "hp.toml"
    hp.write_text("[rwr]\nh = 5.0\n")
    ec = ev.EvalConfig.from_sources({"task": "quadratic", "algorithms": "props, rwr", "iterations": 7, "M": None},
                                    hyperparameters_file=hp)
    assert (ec.task, ec.algorithms, ec.max_iterations, ec.iterations, ec.M) == ("quadratic", ("props", "rwr"), 7, 7, 300)
    assert ec.hyperparameters == {"rwr": {"h": 5.0}} and ec.hyperparameters_source == str(hp)
    fresh = ev.EvalConfig.from_sources({"task": "quadratic"})  # the shipped tuned values
    assert fresh.hyperparameters_source == ev.DEFAULT_SOURCE and fresh.max_iterations == 100
    # Continued: the saved settings stand (the name they had before the rename included); another value is refused.
    saved = {**ec.to_dict(), "iterations": ec.max_iterations}
    del saved["max_iterations"]
    assert ev.EvalConfig.from_sources({"trials": None}, saved=saved, where=tmp_path) == ec
    assert ev.EvalConfig.from_sources({"max_iterations": 7}, hyperparameters_file=hp, saved=saved, where=tmp_path) == ec
    with pytest.raises(ev.EvalError, match="max_iterations=7"):
        ev.EvalConfig.from_sources({"max_iterations": 8}, saved=saved, where=tmp_path)
    with pytest.raises(ev.EvalError, match="unknown evaluation setting"):
        ev.EvalConfig.from_sources({"iterationz": 8})
