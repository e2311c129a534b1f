"""The stateless rollout worker: ask for a lease, simulate it as one batch, submit until acknowledged.

Everything a worker needs is in the policy and the lease, so workers may join, die or be restarted
at any moment. With --procs P the worker runs P such loops in processes started as fresh
interpreters (zenoh does not survive fork), each with its own session and liveliness token, each
leaving within 2 s of a signal or of its parent's death, whatever killed it (lifecycle.py).

Nobody on the bus is trusted (anyone can declare a run's queryables or publish on its policy key
in the plain profile): every reply and push is checked against the run's task spec and this
worker's caps before any work (checks.py), the policy it works on is what its Trust believes
(trust.py), bad input is logged (rate-limited) and answered by backing off, and no message makes a
worker exit but a task spec the coordinator keeps serving that this worker cannot run
(SPEC_REFUSALS). The rooms: Worker (this file: sessions and runs), RunServer (serve.py: one run's
lease loop), PolicyKeeper (policy.py), TaskCache and Lookahead (batch.py), Pulse (report.py); the
bus is protocol.endpoints.worker's WorkerEndpoint, and nothing here touches a zenoh object.
"""
from __future__ import annotations

import gc
import logging
import threading
import time

import numpy as np

from protocol import keys
from protocol.endpoints.worker import WorkerEndpoint

from .batch import Lookahead, TaskCache, load_kernels
from .checks import (  # noqa: F401  (the worker's checks, importable from here as before)
    GAIN_LIMIT, MAX_POLICY_BYTES, MAX_REPLY_BYTES, MAX_WAIT_S, SUBMIT_OVERHEAD, check_ack, check_lease, check_policy, lease_cap,
    read, same_policy, spec_key, wait_seconds,
)
from .config import WorkerConfig, default_worker_id
from .lifecycle import (  # noqa: F401  (process handling, importable from here as before)
    PARENT_FD_ENV, STOP_GRACE_S, WorkerProcess, config_from_json, exit_process, leave_soon, process_main, run_then_exit,
    start_processes, stop_on_signals, watch_parent,
)
from .report import BACKOFF_S, COMPLAIN_EVERY_S, REPORT_EVERY_S, Backoff, Complaints, Pulse  # noqa: F401
from .serve import MAX_REPLIES, RunServer  # noqa: F401
from .tasks import TaskSpecError
from .trust import MAX_PUSHED, SPEC_REFUSAL_S, SPEC_REFUSALS, SpecRefused, Trust  # noqa: F401

log = logging.getLogger("props.worker")

EXIT_SPEC_REFUSED = 3


class Worker:
    """A worker: its session, the runs it serves one after another, and what it keeps between them
    (the task built last and its measured rate, the log's rate limits, stats)."""

    def __init__(self, config: WorkerConfig, stop: threading.Event | None = None, *, own_process: bool = False,
                 endpoint: WorkerEndpoint | None = None) -> None:
        """own_process: this worker is the process's only job (a spawned simulation process), so it
        may tune the process (the garbage collector); False in a host program's thread. endpoint: the
        bus, not yet open (default: a WorkerEndpoint of the config's routers, zenoh config and timeouts)."""
        self.config = config
        self.own_process = own_process
        self.worker_id = keys.check_id(config.worker_id or default_worker_id(config.zenoh_config), "worker id")
        self.stop = stop or threading.Event()
        self.endpoint = endpoint
        self.trust = Trust()  # the policy believed in the run being served (reset for each run)
        self.tasks = TaskCache(config)
        self.ahead = Lookahead()
        self.complaints = Complaints(self.worker_id)
        self.backoff = Backoff()
        self.pulse = Pulse(self.worker_id, config.report_s)
        self.wake = threading.Event()  # set on a push that taught something: a waiting worker asks at once
        self.stats = {"leases": 0, "samples": 0, "submits": 0, "retries": 0, "rejected": 0, "prepared_used": 0,
                      "prepared_after_submit": 0, "bad_input": 0, "distrusted": 0}

    def run(self) -> int:
        """Serve until stopped (or the run finishes, with exit_when_done). Returns an exit code.

        Pinned (config.run), the worker waits for its coordinator whatever happens (it may be
        resumed). Unpinned, it serves the first run it finds (of config.prefix), leaves it when it
        finishes or its coordinator's token is gone, and looks for the next, never again one it saw
        finish or whose task spec it refused (pinned, that refusal exits EXIT_SPEC_REFUSED)."""
        if self.config.warm_up:
            self._warm_up(self.config.warm_up)
        if not self._connect():
            return 0  # stopped while waiting for a router
        if self.own_process:
            # Everything loaded so far (numba, zenoh, the task's kernels) lives as long as the
            # process: out of the collector's sight, a full collection costs 0.3 ms, not 35
            # (measured: it stalled a car lease every ~75 batches).
            gc.freeze()
        with self.endpoint:
            finished: set[str] = set()
            while not self.stop.is_set():
                run = self.config.run or self._find_run(finished)
                if run is None:
                    return 0
                try:
                    outcome = RunServer(self, run).serve()
                except SpecRefused as e:
                    log.error("%s", e)
                    if self.config.run or self.config.exit_when_done:
                        return EXIT_SPEC_REFUSED
                    outcome = "finished"  # unpinned: skip it for good, another run may be ours
                if outcome == "finished":
                    finished.add(run)
                if self.config.exit_when_done or self.config.run:
                    return 0
                if outcome in ("finished", "gone"):
                    log.info("run %s %s; looking for the next run", run, "finished" if outcome == "finished" else "lost its coordinator")
            return 0

    def _connect(self) -> bool:
        """Open the worker's session; False when stopped while waiting for a router (the wait is
        logged: a wrong address or a refused certificate looks exactly like a router that is not up yet)."""
        c = self.config
        if self.endpoint is None:
            self.endpoint = WorkerEndpoint(connect=c.connect, config_file=c.zenoh_config, link_lease_ms=c.link_lease_ms,
                                           timeout_s=c.request_timeout_s)
        log.info("worker %s connecting to %s", self.worker_id, ", ".join(self.endpoint.routers))
        return self.endpoint.open(self.stop, on_wait=lambda message: log.warning("worker %s %s", self.worker_id, message))

    def alive_runs(self, run: str = "") -> list[str]:
        """Runs whose coordinator is on the bus (those of the config's prefix; only `run` if given)."""
        return self.endpoint.alive_runs(min(2.0, self.config.request_timeout_s), prefix=self.config.prefix, run=run)

    def _find_run(self, finished: set[str]) -> str | None:
        """The first run on the bus this worker has not seen finish; None once stopped."""
        said = False
        while not self.stop.is_set():
            todo = [r for r in self.alive_runs() if r not in finished]
            if todo:
                return todo[0]
            if not said:
                log.info("no coordinator on the bus%s; waiting", " but of finished runs" if finished else " yet")
                said = True
            self.stop.wait(self.config.discover_s)
        return None

    def _warm_up(self, name: str, batch: int = 16) -> None:
        """Load the expected task's compiled kernels now, while the coordinator starts, and time a
        small batch, so that the first lease request carries a measured rate (a full-size lease at
        once instead of a 4-sample probe). A task of another spec is simply built again later."""
        from .tasks import default_task

        try:
            task = default_task(name)
        except TaskSpecError as e:  # the coordinator's spec decides; its refusal says what to install
            log.debug("no warm-up: %s", e)
            return
        mu, _ = task.default_policy()
        gains, seeds = np.tile(mu, (batch, 1)), np.arange(batch, dtype=np.uint64)
        load_kernels(task)
        self.tasks.warmed.add(name)
        t = time.perf_counter()
        task.simulate(gains, seeds)
        self.tasks.keep(task, spec_key(task.spec))
        self.tasks.record_rate(batch / max(time.perf_counter() - t, 1e-6))
