"""What the commands print: help with defaults, JSON alone on stdout, bounds read as a person should
(vacuous, undefined and why), one line per iteration in `watch`, the right resume hint, and a SIGTERM
handler that does not outlive the command."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from rich.console import Console
from typer.testing import CliRunner

from coordinator.cli import app, closing_text
from coordinator.config import RunConfig, read_saved_config
from coordinator.display import bound_text, progress_line, progress_table
from coordinator.leases import LeasePolicy
from rollout_worker.worker import WorkerConfig, start_processes

pytestmark = pytest.mark.timeout(180)
runner = CliRunner()
QUICK = ["--task", "quadratic", "-M", "20", "-L", "2", "--bound-threshold", "1e-9"]


def record(cost=3.0, collision=0.1, reason=None, b=20.0, it=4) -> dict:
    return {"run": "r1", "iteration": it, "b": b, "cost": {"mean": 2.5}, "collision_rate": 0.05, "workers": 2, "rollouts_per_s": 900.0,
            "predicted_bound": None, "bound": {"cost": cost, "collision": collision, "undefined_reason": reason}}


def test_start_help_shows_every_default_and_no_type_placeholders():
    out = runner.invoke(app, ["start", "--help"], env={"COLUMNS": "100"}).output
    for option, default in (("-M N", "300"), ("-L N", "20"), ("--max-iterations N", "200"), ("--delta P", "0.05"), ("--seed N", "0")):
        line = out[out.index(option):].split("\n\n")[0]
        assert f"[default: {default}]" in " ".join(line.split()), (option, line)
    assert "car 4.5" in out  # --bound-threshold's default is the task's, and says so
    assert "<bool>" not in out and "<int>" not in out and "╭" not in out


def test_a_bound_beyond_the_trivial_one_is_vacuous_and_an_undefined_one_gives_its_reason():
    assert bound_text(36000.0, 20.0) == "vacuous (>= 20)" and bound_text(1815.0, 1.0) == "vacuous (>= 1)"
    assert bound_text(4.4931, 20.0) == "4.493"
    assert bound_text(None, 20.0, "sigma left the Renyi domain") == "undefined (sigma left the Renyi domain)"
    spike = record(cost=36000.0, collision=1815.0)
    text = closing_text({**spike, "stopped_by": {"max_iterations": True}, "delta": 0.05, "cost_mean": 2.5, "run_dir": "runs/x"})
    assert "vacuous" in text and "36000" not in text and "1815" not in text
    text = closing_text({**record(None, None, "sigma left the Renyi domain"), "stopped_by": {"max_iterations": True}, "delta": 0.05,
                         "cost_mean": 2.5, "run_dir": "runs/x"})
    assert "undefined (sigma left the Renyi domain)" in text
    console = Console(record=True, width=200)
    console.print(progress_table([spike, record(None, None, "sigma left the Renyi domain", it=5)]))
    shown = console.export_text()
    assert "36000" not in shown and "1815" not in shown and "vacuous" in shown and "sigma left the Renyi domain" in shown
    line = progress_line(spike)
    assert "\n" not in line and "36000" not in line and line.startswith("r1 it 4:")


def test_the_in_run_bound_is_named_with_what_it_is_not_wherever_it_is_printed():
    """Closing text, live table and watch line: the paper's eq. 5 on the data that chose the policy,
    no probability attached, and not robust to lies (training samples are not audited one by one)."""
    text = closing_text({**record(), "stopped_by": {"max_iterations": True}, "delta": 0.05, "cost_mean": 2.5, "run_dir": "runs/x"})
    done = text[text.index("done"):]
    assert ("in-run bound (the paper's eq. 5 on the data that chose the policy: not a guarantee, and not robust to lies, as "
            "training samples may hold lies no audit caught): cost <= 3, P(collision) <= 0.1") in done
    assert "probability" not in done
    console = Console(record=True, width=200)
    console.print(progress_table([record()]))
    shown = " ".join(console.export_text().split())
    assert "in-run bound: the paper's eq. 5 on the data that chose the policy: not a guarantee, and not robust to lies" in shown
    assert "in-run bound (not a guarantee, not robust to lies): cost <= 3," in progress_line(record())


def test_no_display_puts_json_alone_on_stdout_and_restores_the_sigterm_handler(tmp_path, endpoint):
    before, before_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    r = subprocess.run(
        [sys.executable, "-m", "coordinator.cli", "start", *QUICK, "--max-iterations", "3", "--local-workers", "1",
         "--listen", endpoint, "--run-dir", str(tmp_path / "run"), "--no-display"],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.splitlines()
    assert [json.loads(x)["iteration"] for x in lines] == [0, 1, 2]  # every stdout line is JSON
    # Each record, and final_policy.json, says what its bound is not: a guarantee, or robust to lies.
    final = json.loads((tmp_path / "run" / "final_policy.json").read_text())
    for bound in [json.loads(x)["bound"] for x in lines] + [final["bound"]]:
        assert bound["kind"] == "inrun" and "is not a guarantee" in bound["note"] and "nor robust to lies" in bound["note"]
        assert "the claim is the held-out certificate" in bound["note"]
    closing = r.stderr[r.stderr.index("done after iteration 2"):]
    assert str(tmp_path / "run" / "final_policy.json") in closing  # one unbroken line a person can copy from
    # In-process (as a test runner or a host program runs it), the command leaves SIGTERM as it found it.
    res = runner.invoke(app, ["start", *QUICK, "--max-iterations", "2", "--local-workers", "1", "--listen", endpoint,
                              "--run-dir", str(tmp_path / "run2"), "--no-display"])
    assert res.exit_code == 0, res.output
    assert signal.getsignal(signal.SIGTERM) is before and signal.getsignal(signal.SIGINT) is before_int


def test_interrupted_run_names_the_directory_it_wrote(tmp_path, endpoint):
    p = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "start", *QUICK, "--local-workers", "1", "--listen", endpoint, "--no-display"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    try:
        first = json.loads(p.stdout.readline())
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=20)
    finally:
        p.kill()
    assert p.returncode == 130, err[-2000:]
    hint = err[err.index("--resume ") + len("--resume "):].split()[0]
    assert hint == os.path.join("runs", first["run"]), err
    assert read_saved_config(tmp_path / hint)["run_id"] == first["run"]


def test_a_first_ctrl_c_stops_at_an_iteration_boundary_with_the_run_checkpointed(tmp_path, endpoint):
    """Checkpoints come at most every --checkpoint-seconds (here an hour: none after the first). The
    first Ctrl-C stops the run at its next iteration boundary and saves it there, so --resume redoes
    nothing; before, Ctrl-C raised KeyboardInterrupt mid-batch and every iteration since the last
    checkpoint was lost."""
    from coordinator import checkpoint as ckpt

    run_dir = tmp_path / "run"
    p = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "start", *QUICK, "--max-iterations", "100000",
         "--checkpoint-seconds", "3600", "--local-workers", "1", "--listen", endpoint, "--run-dir", str(run_dir), "--no-display"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": os.getcwd()},
    )
    try:
        while json.loads(p.stdout.readline())["iteration"] < 5:
            pass
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        p.kill()
    assert p.returncode == 130, err[-2000:]
    assert "Ctrl-C again to stop at once" in err
    last = ckpt.read_progress(run_dir)[-1]["iteration"]
    assert ckpt.read_manifest(run_dir)["iteration"] == last + 1 >= 6  # nothing done is left to redo


def test_watch_prints_one_line_per_iteration_and_leaves_when_the_run_finishes(tmp_path, endpoint, run_in_thread):
    cfg = RunConfig(task="quadratic", M=20, L=2, max_iterations=3, bound_threshold=1e-9, run_id="w-" + os.urandom(3).hex(),
                    run_dir=str(tmp_path / "run"), listen=(endpoint,), local_workers=0, link_lease_ms=1000,
                    lease=LeasePolicy(min_deadline_s=3.0))
    run = run_in_thread(cfg)
    while run.coordinator is None or not run.coordinator.published:
        time.sleep(0.05)
    out = {}
    t = threading.Thread(target=lambda: out.setdefault("r", runner.invoke(app, ["watch", "--connect", endpoint, "--run", cfg.run_id],
                                                                           env={"COLUMNS": "80"})))
    t.start()
    time.sleep(1.0)
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    run.join(120)
    t.join(30)
    for p in procs:
        p.join(15)
    assert not t.is_alive(), "watch --run did not leave when its run finished"
    lines = out["r"].output.splitlines()
    assert out["r"].exit_code == 0 and len(lines) == 6, lines
    assert [x.split(":")[0] for x in lines[:3]] == [f"{cfg.run_id} it {i}" for i in range(3)]
    assert [x.split(":")[0] for x in lines[3:5]] == [f"{cfg.run_id} certificate (policy)", f"{cfg.run_id} certificate (controller)"]
    assert lines[5].startswith(f"{cfg.run_id} finished after iteration 2")


def test_props_coord_and_props_worker_print_help_in_the_same_plain_layout():
    from rollout_worker.cli import app as worker_app

    for command, args in ((app, ["start", "--help"]), (app, ["status", "--help"]), (worker_app, ["--help"])):
        out = runner.invoke(command, args, env={"COLUMNS": "100"}).output
        assert out.startswith("Usage: ") and "\nOptions:\n" in out, out[:300]
        assert "--connect EP" in out and "--zenoh-config FILE" in out
        for boxed in ("╭", "│", "<bool>", "<str>", "<int", "<list"):
            assert boxed not in out, (args, boxed)
