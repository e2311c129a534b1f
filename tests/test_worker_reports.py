"""What a worker says (issue 25), on a real Zenoh bus on loopback: a lease request its coordinator
held past the query's timeout is no answer (not an unreadable reply logged as an ERROR), and
without -v a worker says its first lease of a run and, every WorkerConfig.report_s, what it did."""
from __future__ import annotations

import logging
import re
import threading
import uuid

import pytest

from protocol import RunKeys, bus
from rollout_worker.report import REPORT_EVERY_S, Pulse
from rollout_worker.worker import Worker, WorkerConfig
from test_worker_hostile import genuine_config, wait_until

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def router(endpoint):
    """A zenoh router on loopback that every session joins as a client."""
    session = bus.open_session(bus.make_config("router", listen=[endpoint]))
    yield endpoint
    session.close()


def worker_lines(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name == "props.worker"]


def test_a_lease_request_held_past_its_timeout_is_no_answer_not_an_unreadable_reply(router, caplog):
    """A coordinator that holds lease requests (as one does at the end of a run) makes zenoh answer
    each with its own error reply, 'Timeout', which is no msgpack: before, every worker logged
    ERROR `unreadable lease reply (not a msgpack message: ExtraData ...)` and counted bad input."""
    k = RunKeys("held-" + uuid.uuid4().hex[:6])
    coordinator = bus.open_session(bus.make_config("client", connect=[router]))
    held: list = []  # the queries, never answered: zenoh answers each with 'Timeout' at the worker's timeout
    handles = [bus.token(coordinator, k.alive_coordinator),
               coordinator.declare_queryable(k.lease, held.append, complete=True)]
    worker = Worker(WorkerConfig(connect=(router,), run=k.run, worker_id="patient", request_timeout_s=0.3, link_lease_ms=1000))
    thread = threading.Thread(target=worker.run, daemon=True)
    try:
        with caplog.at_level(logging.DEBUG, logger="props.worker"):
            thread.start()
            # The third request comes after the first two were answered 'Timeout' and handled.
            assert wait_until(lambda: len(held) >= 3, 30), f"the worker asked {len(held)} times"
    finally:
        worker.stop.set()
        thread.join(10)
        held.clear()
        for h in reversed(handles):
            h.undeclare()
        coordinator.close()
    errors = [r.getMessage() for r in caplog.records if r.name == "props.worker" and r.levelno >= logging.WARNING]
    assert errors == [], errors
    assert worker.stats["bad_input"] == 0
    lines = worker_lines(caplog)
    assert f"coordinator of run {k.run} is not answering; asking again (every 2 s at most)" in lines
    assert any("taken as no answer" in line and "Timeout" in line for line in lines), lines


def test_a_worker_says_its_first_lease_and_what_it_did_each_period(router, tmp_path, run_in_thread, caplog):
    """Without -v (INFO): the first lease of the run, then a line every report_s (here 0.2 s, passed
    in by the config; REPORT_EVERY_S, a minute, by default) with the leases, rollouts and rollouts/s
    of the period and the run's totals."""
    run_id = "pulse-" + uuid.uuid4().hex[:6]
    # About 40 ms of work a lease, 10 iterations of 8 samples: a run of a few report periods.
    run = run_in_thread(genuine_config(tmp_path, router, run_id, max_iterations=10, task_params={"work": 20000}))
    worker = Worker(WorkerConfig(connect=(router,), run=run_id, worker_id="pulsing", exit_when_done=True, link_lease_ms=1000,
                                 report_s=0.2))
    thread = threading.Thread(target=worker.run, daemon=True)
    with caplog.at_level(logging.INFO, logger="props.worker"):
        thread.start()
        try:
            final = run.join(90)
            thread.join(20)
        finally:
            worker.stop.set()
    assert final["stopped_by"]["max_iterations"] and worker.stats["samples"] == 80
    lines = worker_lines(caplog)
    first = [line for line in lines if "first lease" in line]
    assert len(first) == 1 and re.fullmatch(rf"worker pulsing: first lease of run {run_id}: iteration 0, samples \[0, \d+\)", first[0]), lines
    pattern = (rf"worker pulsing, run {run_id}: (\d+) leases, (\d+) rollouts in the last ([\d.]+) s \(([\d.]+) rollouts/s\); "
               r"(\d+) leases, (\d+) rollouts in all")
    periodic = [m for m in (re.fullmatch(pattern, line) for line in lines) if m]
    assert len(periodic) >= 2, lines
    for m in periodic:
        leases, rollouts, seconds, rate, total_leases, total = (float(x) for x in m.groups())
        assert seconds >= 0.2 and rate == pytest.approx(rollouts / seconds, rel=0.02, abs=0.06)  # both printed rounded
        assert leases <= total_leases <= worker.stats["leases"] and rollouts <= total <= 80
    totals = [int(m.group(6)) for m in periodic]
    assert totals == sorted(totals) and sum(int(m.group(2)) for m in periodic) == totals[-1]
    busy = next(m.group(0) for m in periodic if int(m.group(1)) > 0)
    assert lines.index(first[0]) < lines.index(busy)


def test_the_periodic_line_comes_once_a_minute_by_default():
    """The period is REPORT_EVERY_S (60 s) unless the config says otherwise; counted on a clock the
    test moves, not by sleeping a minute."""
    assert WorkerConfig().report_s == REPORT_EVERY_S == 60.0
    now = [100.0]
    said: list[str] = []

    class Catch(logging.Handler):
        def emit(self, record):
            said.append(record.getMessage())

    handler, logger = Catch(), logging.getLogger("props.worker")
    logger.addHandler(handler)
    old, logger.level = logger.level, logging.INFO
    try:
        pulse = Pulse("w", WorkerConfig().report_s, clock=lambda: now[0])
        pulse.start("r")
        pulse.leased(0, 0, 4)
        pulse.leased(0, 4, 12)
        now[0] += 59.9
        pulse.tick()
        assert said == ["worker w: first lease of run r: iteration 0, samples [0, 4)"]
        now[0] += 0.1
        pulse.tick()
        assert said[1:] == ["worker w, run r: 2 leases, 12 rollouts in the last 60 s (0.2 rollouts/s); 2 leases, 12 rollouts in all"]
        now[0] += 60.0
        pulse.tick()  # a quiet minute is said too: the worker is alive, and waits
        assert said[2:] == ["worker w, run r: 0 leases, 0 rollouts in the last 60 s (0.0 rollouts/s); 2 leases, 12 rollouts in all"]
    finally:
        logger.removeHandler(handler)
        logger.level = old


def test_a_slow_first_load_of_a_tasks_kernels_says_what_it_does_and_how_long_it_took(caplog, monkeypatch):
    """A fresh host's first lease waits seconds on numba compiling the task's kernels: the worker
    says so while it happens and when it is done (the quadratic task's `work` stands in for the
    compile: a fixed busy loop per simulate call), and says nothing for a load that is quick."""
    from rollout_worker import batch
    from rollout_worker.tasks.quadratic import QuadraticParams, QuadraticTask

    monkeypatch.setattr(batch, "SLOW_LOAD_S", 0.02)
    caplog.set_level(logging.INFO, logger="props.worker")
    slow = QuadraticTask(QuadraticParams(work=200_000))  # one small numpy sum each: 0.3-1 s in all
    batch.load_kernels(slow)
    said = [r.getMessage() for r in caplog.records if r.name == "props.worker"]
    assert len(said) == 2 and said[0].startswith("loading the quadratic task's kernels"), said
    assert re.fullmatch(r"the quadratic task's kernels are ready \(\d+\.\d s\)", said[1]), said
    caplog.clear()
    monkeypatch.setattr(batch, "SLOW_LOAD_S", 60.0)
    batch.load_kernels(QuadraticTask())
    assert not [r for r in caplog.records if r.name == "props.worker"]


def test_a_worker_loads_a_vehicles_kernels_when_it_adopts_its_spec_not_in_its_first_lease():
    """TaskCache.use of a car spec from the bus loads the car's kernels from its defaults, by name
    (numba compiles by type, so they are the spec's too) and part by part (batch.load_kernels: on a
    fresh host a helper compiles beside a lone worker), before any lease: the spec's own parameters
    never run here. A single-part task (quadratic) is left to its first simulate, once per name."""
    from rollout_worker.batch import TaskCache
    from rollout_worker.tasks import car_model, default_task

    cache = TaskCache(WorkerConfig())
    spec = {**default_task("car").spec, "params": {**default_task("car").spec["params"], "horizon": 3.0}}
    task = cache.use(spec)
    assert task.params.horizon == 3.0 and cache.warmed == {"car"}
    assert car_model.run_rollouts.signatures, "the rollout kernel was not loaded"  # no simulate was called
    cache.use(default_task("quadratic").spec)
    assert cache.warmed == {"car", "quadratic"}
