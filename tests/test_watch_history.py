"""`props-coord watch` joining a run midway: the run's history first (iteration 0 on), then the live
records, each once, in order; through the coordinator's own router and through a router of its own."""
from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading

import pytest

from coordinator.cli.observe import Shown
from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from helpers import stop_all
from protocol import bus, records
from rollout_worker.worker import WorkerConfig, start_processes

pytestmark = pytest.mark.timeout(240)
ITERATIONS, BEFORE = 7, 3  # the run's iterations; those done before watch joins
WAIT_S = 120  # only a guard against a hang: nothing here is timed


def progress(run: str, it: int) -> dict:
    return {"schema": records.PROGRESS, "run": run, "iteration": it}


def event(run: str, it: int, kind: str, **detail) -> dict:
    return {"schema": records.EVENT, "run": run, "iteration": it, "event": kind, "detail": detail}


def test_each_record_is_shown_once_and_a_runs_end_after_its_last_progress_line():
    shown = Shown()
    out = []
    end, cert = event("r", 2, "run_finished", reasons={}), event("r", 2, "certified", certificate={"claim": 1})
    for rec in (progress("r", 0), end, cert, progress("r", 1), progress("r", 0), progress("q", 0), progress("r", 2),
                progress("r", 1), end, event("r", 2, "worker_left", worker="w")):
        out += shown.take(rec)
    # The history of the events key came before that of progress: the end waits for iteration 2's line.
    assert out == [progress("r", 0), progress("r", 1), progress("q", 0), progress("r", 2), end, cert]
    assert shown.progress == 4 and shown.release() == []
    # A later claim on the same iteration (props-coord certify) is a record of its own.
    assert shown.take(event("r", 2, "certified", certificate={"claim": 2})) == [event("r", 2, "certified", certificate={"claim": 2})]


def lines_of(p: subprocess.Popen) -> queue.SimpleQueue:
    lines: queue.SimpleQueue = queue.SimpleQueue()

    def read():
        for line in p.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=read, daemon=True).start()
    return lines


def next_record(lines: queue.SimpleQueue) -> dict | None:
    line = lines.get(timeout=WAIT_S)
    return None if line is None else json.loads(line)


class GatedRun:
    """coordinator.app.start in a thread whose on_progress holds the run after iteration `hold`'s
    record was published, until `go` is set: the run is paused, not raced."""

    def __init__(self, config: RunConfig, hold: int) -> None:
        from coordinator import app

        self.records: list[dict] = []
        self.held, self.go, self.stop = threading.Event(), threading.Event(), threading.Event()
        self.result = self.error = None

        def on_progress(rec: dict) -> None:
            self.records.append(rec)
            if rec["iteration"] == hold:
                self.held.set()
                self.go.wait()

        def target():
            try:
                self.result = app.start(config, on_progress=on_progress, stop=self.stop)
            except BaseException as e:  # surfaced by the test
                self.error = e
            finally:
                self.held.set()

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.go.set()
        self.thread.join(15)


@pytest.mark.parametrize("through", ["coordinator", "router"])
def test_watch_started_midway_prints_the_run_from_iteration_0_then_live_each_once(tmp_path, endpoint, through):
    # Through the coordinator's embedded router, or a router of its own that the coordinator joins
    # as a client (a client session stamps no timestamps: the history must not need them).
    router = bus.open_session(bus.make_config("router", listen=[endpoint])) if through == "router" else None
    here = {"connect": (endpoint,)} if router is not None else {"listen": (endpoint,)}
    cfg = RunConfig(task="quadratic", M=20, L=2, max_iterations=ITERATIONS, bound_threshold=1e-9, certify_samples=40,
                    run_id="wh-" + os.urandom(3).hex(), run_dir=str(tmp_path / "run"), local_workers=0, link_lease_ms=1000,
                    lease=LeasePolicy(min_deadline_s=3.0), **here)
    run, watcher, workers = GatedRun(cfg, hold=BEFORE - 1), None, []
    try:
        workers = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
        assert run.held.wait(WAIT_S) and run.error is None, run.error
        assert [r["iteration"] for r in run.records] == list(range(BEFORE))
        watcher = subprocess.Popen([sys.executable, "-m", "coordinator.cli", "watch", "--connect", endpoint, "--run", cfg.run_id,
                                    "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        lines = lines_of(watcher)
        got = [next_record(lines) for _ in range(BEFORE)]  # the history, while the run is held
        assert [(r["schema"], r["iteration"]) for r in got] == [(records.PROGRESS, i) for i in range(BEFORE)]
        run.go.set()
        run.thread.join(WAIT_S)
        assert not run.thread.is_alive() and run.error is None, run.error
        watcher.wait(WAIT_S)
        while (rec := next_record(lines)) is not None:
            got.append(rec)
    finally:
        run.close()
        stop_all(workers)
        if watcher is not None and watcher.poll() is None:
            watcher.kill()
        if router is not None:
            router.close()
    assert watcher.returncode == 0, watcher.stderr.read()[-2000:]
    shown = [(r["schema"], r["iteration"], r.get("event")) for r in got]
    assert shown == ([(records.PROGRESS, i, None) for i in range(ITERATIONS)]
                     + [(records.EVENT, ITERATIONS - 1, "certified"), (records.EVENT, ITERATIONS - 1, "run_finished")])
    assert [r["time"] for r in got[:ITERATIONS]] == [r["time"] for r in run.records]  # the records published, as published
