"""The command lines: help, config files, refusals that name the setting, status/watch/plot on a live run."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from coordinator.cli import app
from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from rollout_worker.worker import EXIT_SPEC_REFUSED, Worker, WorkerConfig, start_processes

pytestmark = pytest.mark.timeout(180)
runner = CliRunner()


def test_help_explains_every_command():
    out = runner.invoke(app, ["--help"]).output
    for cmd in ("start", "status", "watch", "plot"):
        assert cmd in out
    start = runner.invoke(app, ["start", "--help"], env={"COLUMNS": "200"}).output
    for opt in ("--task", "--algorithm", "-M", "-L", "--delta", "--seed", "--bound-threshold", "--max-iterations",
                "--listen", "--connect", "--local-workers", "--config", "--resume", "--run-dir"):
        assert opt in start, opt


def test_unknown_setting_in_config_file_is_refused_by_name(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text('task = "quadratic"\ndetla = 0.01\n')
    r = runner.invoke(app, ["start", "--config", str(cfg), "--no-display"])
    assert r.exit_code == 2 and "detla" in r.output and "delta" in r.output


@pytest.mark.parametrize(
    "args, needle",
    [
        (["-M", "1"], "'M'"),
        (["--delta", "1.5"], "'delta'"),
        (["--task", "boat"], "unknown task 'boat'"),
        (["--run-id", "a/b"], "run id"),
        (["--bound-threshold", "-1"], "bound_threshold"),
    ],
)
def test_bad_options_are_refused_with_the_setting_named(args, needle, tmp_path):
    r = runner.invoke(app, ["start", "--no-display", "--run-dir", str(tmp_path / "r"), *args], env={"COLUMNS": "200"})
    assert r.exit_code == 2 and needle in r.output, r.output


def test_bad_task_params_and_algorithm_config_are_refused(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text('task = "quadratic"\nlocal_workers = 0\n[task_params]\nnoise = "loud"\n')
    r = runner.invoke(app, ["start", "--config", str(cfg), "--no-display", "--run-dir", str(tmp_path / "r")], env={"COLUMNS": "200"})
    assert r.exit_code == 2 and "noise" in r.output, r.output
    cfg.write_text('task = "quadratic"\nlocal_workers = 0\n[algorithm_config]\nlearning_rate = 3\n')
    r = runner.invoke(app, ["start", "--config", str(cfg), "--no-display", "--run-dir", str(tmp_path / "r2")], env={"COLUMNS": "200"})
    assert r.exit_code == 2 and "learning_rate" in r.output, r.output


def test_resume_refuses_settings_that_would_change_the_result(tmp_path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "config.json").write_text(json.dumps({"config": RunConfig(task="quadratic").to_dict()}))
    r = runner.invoke(app, ["start", "--resume", str(tmp_path / "r"), "--seed", "3"])
    assert r.exit_code == 2 and "--seed" in r.output


def test_start_from_a_config_file_runs_to_completion_then_plot(tmp_path):
    from helpers import free_port

    port = free_port()
    cfg = tmp_path / "run.toml"
    cfg.write_text(
        f'task = "car"\nalgorithm = "props"\nM = 20\nL = 2\nmax_iterations = 3\nlocal_workers = 2\n'
        f'listen = ["tcp/127.0.0.1:{port}"]\nrun_dir = "{tmp_path / "run"}"\n[task_params]\nhorizon = 6.0\n'
    )
    p = subprocess.run([sys.executable, "-m", "coordinator.cli", "start", "--config", str(cfg), "--no-display"],
                       capture_output=True, text=True, timeout=150)
    assert p.returncode == 0, p.stderr[-2000:]
    lines = [json.loads(x) for x in p.stdout.splitlines() if x.startswith("{")]
    assert [r["iteration"] for r in lines] == [0, 1, 2] and len(lines[0]["policy"]["mu"]) == 4
    assert "done after iteration 2" in p.stderr  # people read stderr; stdout is the JSON lines alone
    r = runner.invoke(app, ["plot", str(tmp_path / "run"), "--rollouts", "10"])
    assert r.exit_code == 0, r.output
    for name in ("convergence.png", "trajectories_first.png", "trajectories_last.png"):
        assert (tmp_path / "run" / name).stat().st_size > 10_000


def test_the_console_entry_keeps_exit_codes_and_messages_through_its_fast_exit(tmp_path):
    for module, args, code, text in (("coordinator.cli", ["start", "--task", "nope", "--no-display"], 2, "unknown task 'nope'"),
                                      ("coordinator.cli", ["--help"], 0, "start"),
                                      ("rollout_worker.cli", ["--help"], 0, "--procs")):
        p = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=60,
                           env={**os.environ, "COLUMNS": "200"})
        assert p.returncode == code and text in p.stdout + p.stderr, (module, args, p.returncode, p.stdout[-500:], p.stderr[-500:])


def test_status_and_watch_read_a_live_run(tmp_path, endpoint, run_in_thread):
    cfg = RunConfig(task="quadratic", M=20, L=2, max_iterations=4, run_id="cli-" + os.urandom(3).hex(),
                    run_dir=str(tmp_path / "run"), listen=(endpoint,), local_workers=0, link_lease_ms=1000,
                    lease=LeasePolicy(min_deadline_s=3.0))
    run = run_in_thread(cfg)
    while run.coordinator is None or not run.coordinator.published:
        time.sleep(0.05)
    status = runner.invoke(app, ["status", "--connect", endpoint, "--json"])
    assert status.exit_code == 0, status.output
    rec = json.loads(status.output.splitlines()[0])
    assert rec["schema"] == "props.status/1" and rec["run"] == cfg.run_id and rec["state"] == "collect"
    watched = {}

    def watch():
        watched["r"] = runner.invoke(app, ["watch", "--connect", endpoint, "--run", cfg.run_id, "--json", "--count", "2"])

    t = threading.Thread(target=watch)
    t.start()
    time.sleep(1.0)
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    run.join(120)
    t.join(30)
    for p in procs:
        p.join(15)
    got = [json.loads(x) for x in watched["r"].output.splitlines() if x.startswith("{")]
    assert len(got) == 2 and all(g["schema"] == "props.progress/1" for g in got)


def test_status_says_when_no_coordinator_answers(endpoint):
    from protocol import bus

    with bus.open_session(bus.make_config("router", listen=[endpoint])):
        r = runner.invoke(app, ["status", "--connect", endpoint, "--timeout", "0.5"])
    assert r.exit_code == 1 and "no coordinator answered" in r.output


def test_worker_refuses_a_task_spec_it_cannot_run(tmp_path, endpoint, run_in_thread, caplog):
    cfg = RunConfig(task="quadratic", M=20, L=2, max_iterations=2, run_id="spec-" + os.urandom(3).hex(),
                    run_dir=str(tmp_path / "run"), listen=(endpoint,), local_workers=0)
    run = run_in_thread(cfg)
    while run.coordinator is None or not run.coordinator.published:
        time.sleep(0.05)
    # A coordinator of a newer release: its task spec has a version this worker does not know.
    run.coordinator.current.policy.task["version"] = 99
    stop = threading.Event()
    with caplog.at_level("ERROR"):
        code = Worker(WorkerConfig(connect=(endpoint,), run=cfg.run_id), stop).run()
    assert code == EXIT_SPEC_REFUSED
    assert "cannot run its task spec" in caplog.text and "version 99" in caplog.text
    run.stop.set()


# ---- fast answers: --help, status and a refusal load none of the heavy modules ----------------------

HEAVY = ("numba", "scipy", "matplotlib", "torch", "fcl", "cma")
PROBE = """
import json, sys
sys.argv = ["props-coord", *json.loads(sys.argv[1])]
from coordinator.cli import app
try:
    app()
except SystemExit as e:
    code = e.code
print(json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


@pytest.mark.parametrize("args, code", [
    (["--help"], 0),
    (["start", "-M", "0", "--no-display"], 2),
    (["start", "--task", "car", "--delta", "2", "--no-display"], 2),
    (["start", "--listen", "garbage", "--no-display"], 2),
    (["status", "--connect", "tcp/127.0.0.1:{port}", "--timeout", "0.2"], 1),
], ids=["help", "M 0", "delta 2", "listen garbage", "status without a run"])
def test_help_status_and_refusals_import_no_numba_scipy_matplotlib_or_task_kernels(args, code):
    from helpers import free_port

    args = [a.format(port=free_port()) for a in args]
    p = subprocess.run([sys.executable, "-c", PROBE, json.dumps(args)], capture_output=True, text=True, timeout=60)
    out = json.loads(p.stdout.splitlines()[-1])
    assert out["code"] == code, p.stderr[-2000:]
    heavy = [m for m in out["modules"] if m.split(".")[0] in HEAVY]
    kernels = [m for m in out["modules"] if m.startswith("rollout_worker.tasks.") and m != "rollout_worker.tasks.base"]
    assert not heavy and not kernels, (heavy[:10], kernels)


# ---- errors a user can act on: one line naming the cause and the fix, no traceback, no Rust path ----


def one_line_error(r) -> str:
    lines = [x for x in r.output.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    assert "Traceback" not in r.output and ".rs:" not in r.output and "/.cargo/" not in r.output, r.output
    return lines[0]


def test_listen_garbage_is_refused_saying_how_an_endpoint_is_written(tmp_path):
    r = runner.invoke(app, ["start", "--task", "quadratic", "--listen", "garbage", "--local-workers", "0", "--no-display",
                            "--run-dir", str(tmp_path / "r")], env={"COLUMNS": "80"})
    line = one_line_error(r)
    assert r.exit_code == 2 and "--listen 'garbage' is not a Zenoh endpoint" in line and "tcp/127.0.0.1:7447" in line
    r = runner.invoke(app, ["start", "--task", "quadratic", "--connect", "tcp/nowhere", "--local-workers", "0", "--no-display"])
    assert r.exit_code == 2 and "--connect tcp/nowhere: a tcp endpoint needs a host and a port" in one_line_error(r)
    assert not (tmp_path / "r").exists()


def test_a_port_in_use_says_choose_another_or_connect_to_the_router_there(tmp_path, endpoint):
    from protocol import bus

    with bus.open_session(bus.make_config("router", listen=[endpoint])):  # a real router holds the port
        r = runner.invoke(app, ["start", "--task", "quadratic", "--listen", endpoint, "--local-workers", "0", "--no-display",
                                "--run-dir", str(tmp_path / "r")], env={"COLUMNS": "80"})
    line = one_line_error(r)
    port = endpoint.rsplit(":", 1)[1]
    assert r.exit_code == 2 and f"{endpoint} is already in use" in line and port not in line.split("--listen", 1)[1].split(",")[0]
    assert "--listen tcp/127.0.0.1:PORT" in line and f"--connect {endpoint}" in line
    assert not (tmp_path / "r").exists()


def test_plot_of_a_directory_that_is_not_a_run_says_so_and_which_are(tmp_path):
    (tmp_path / "notes").mkdir()
    r = runner.invoke(app, ["plot", str(tmp_path / "notes")], env={"COLUMNS": "80"})
    line = one_line_error(r)
    assert r.exit_code == 2 and "is not a run directory (no config.json)" in line and "props-coord ls" in line
    assert "no progress" not in line
    r = runner.invoke(app, ["plot", str(tmp_path / "nowhere")])
    assert r.exit_code == 2 and "no such directory" in one_line_error(r) and not (tmp_path / "nowhere").exists()


def test_an_unknown_task_parameter_is_refused_as_the_users_setting_not_the_workers(tmp_path):
    cfg = tmp_path / "run.toml"
    cfg.write_text('task = "quadratic"\nlocal_workers = 0\n[task_params]\nnoize = 0.1\n')
    r = runner.invoke(app, ["start", "--config", str(cfg), "--no-display", "--run-dir", str(tmp_path / "r")], env={"COLUMNS": "80"})
    line = one_line_error(r)
    assert r.exit_code == 2 and "this worker" not in line
    assert "unknown parameter(s) ['noize'] of task 'quadratic'; its parameters are [" in line and "'noise'" in line


# ---- consistent names: the renamed spellings still work, hidden, with a note ------------------------


def test_renamed_options_are_hidden_and_still_accepted_with_a_note(tmp_path):
    for cmd, old, new in (("certify", "--samples", "--certify-samples"), ("evaluate", "--iterations", "--max-iterations"),
                          ("evaluate", "--algorithm-config", "--hyperparameters"), ("dashboard", "--listen", "--http")):
        shown = runner.invoke(app, [cmd, "--help"], env={"COLUMNS": "200"}).output
        assert new in shown and f"{old} " not in shown, (cmd, old)
    r = runner.invoke(app, ["certify", str(tmp_path / "nowhere"), "--samples", "5", "--local-workers", "0"])
    assert r.exit_code == 2 and "--samples is now --certify-samples" in r.output and "no such directory" in r.output
    r = runner.invoke(app, ["certify", str(tmp_path / "nowhere"), "-K", "5"])
    assert r.exit_code == 2 and "No such option" in r.output  # -K is evaluate's test contexts, only


# ---- props-coord ls: the runs on disk, read from real run directories --------------------------------


def test_ls_lists_finished_resumable_and_damaged_runs_with_their_best_bound_and_certificate(tmp_path, endpoint, run_in_thread):
    import shutil

    from coordinator import checkpoint as ckpt

    runs = tmp_path / "runs"
    common = dict(task="quadratic", M=20, L=2, bound_threshold=1e-9, listen=(endpoint,), local_workers=1, link_lease_ms=1000)
    done = run_in_thread(RunConfig(**common, max_iterations=3, run_id="ls-done", run_dir=str(runs / "ls-done")))
    done.join(120)
    part = run_in_thread(RunConfig(**common, max_iterations=500, certify_samples=0, run_id="ls-part", run_dir=str(runs / "ls-part")))
    deadline = time.monotonic() + 120
    while len(part.records) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    part.stop.set()
    part.join(60)
    shutil.copytree(runs / "ls-done", runs / "ls-bad")
    manifest = runs / "ls-bad" / ckpt.CHECKPOINT
    manifest.write_bytes(manifest.read_bytes()[:40])  # a checkpoint cut short
    (runs / "notes").mkdir()  # not a run: left out

    r = runner.invoke(app, ["ls", str(runs), "--json"])
    assert r.exit_code == 0, r.output
    rows = {Path(row["dir"]).name: row for row in map(json.loads, r.output.splitlines())}
    assert sorted(rows) == ["ls-bad", "ls-done", "ls-part"]
    best = min(rec["bound"]["cost"] for rec in ckpt.read_progress(runs / "ls-done") if rec["bound"]["cost"] is not None)
    assert {k: rows["ls-done"][k] for k in ("run", "task", "algorithm", "iterations", "status", "certificate")} == \
        {"run": "ls-done", "task": "quadratic", "algorithm": "props", "iterations": 3, "status": "finished", "certificate": True}
    assert rows["ls-done"]["best_bound"] == best
    part_manifest = ckpt.read_manifest(runs / "ls-part")
    assert rows["ls-part"]["status"] == "resumable" and not rows["ls-part"]["certificate"]
    assert rows["ls-part"]["iterations"] == part_manifest["iteration"] >= 1
    assert rows["ls-bad"]["status"] == "damaged" and ckpt.CHECKPOINT in rows["ls-bad"]["why"]

    table = runner.invoke(app, ["ls", str(runs)], env={"COLUMNS": "200"})
    assert table.exit_code == 0, table.output
    lines = table.output.splitlines()
    assert lines[0].split() == ["run", "task", "algorithm", "iterations", "status", "best", "bound", "certificate"]
    assert lines[2].split()[:5] == ["ls-done", "quadratic", "props", "3", "finished"] and lines[2].split()[-1] == "yes"
    assert lines[3].split()[:5] == ["ls-part", "quadratic", "props", str(part_manifest["iteration"]), "resumable"]
    assert lines[1].split()[:5] == ["ls-done", "quadratic", "props", "3", "damaged"]  # the copy keeps its run id
    assert any(x.startswith(f"{runs / 'ls-bad'}: damaged:") and "checkpoint.json" in x for x in lines)
    assert runner.invoke(app, ["ls", str(tmp_path / "nowhere")]).exit_code == 2
