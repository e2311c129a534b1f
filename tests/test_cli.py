"""The command lines: help, config files, refusals that name the setting, status/watch/plot on a live run."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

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
