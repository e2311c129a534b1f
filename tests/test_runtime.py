"""The distributed runtime end to end on a real Zenoh bus (loopback, scouting off)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from coordinator import checkpoint as ckpt
from coordinator.checkpoint import read_progress
from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from rollout_worker.worker import WorkerConfig, start_processes
from helpers import policies, stop_all, wait_for_lease

pytestmark = pytest.mark.timeout(240)

FAST_LEASES = LeasePolicy(target_s=0.05, first_size=4, max_size=64, min_deadline_s=3.0)


def quadratic(tmp_path, endpoint, **kw):
    base = dict(task="quadratic", algorithm="props", M=24, L=3, seed=11, max_iterations=4, bound_threshold=1e-9,
                run_id="t-" + os.urandom(3).hex(), run_dir=str(tmp_path / "run"), listen=(endpoint,), local_workers=0,
                lease=FAST_LEASES, link_lease_ms=1000)
    base.update(kw)
    return RunConfig(**base)


def workers(endpoint, run_id, n, **kw):
    return start_processes(WorkerConfig(connect=(endpoint,), run=run_id, exit_when_done=True, link_lease_ms=1000, **kw), n)


def test_run_with_two_workers_stops_on_its_rule_and_writes_its_run_directory(tmp_path, endpoint, run_in_thread):
    cfg = quadratic(tmp_path, endpoint)
    run = run_in_thread(cfg)
    procs = workers(endpoint, cfg.run_id, 2)
    final = run.join(180)
    stop_all(procs)
    assert final["stopped_by"]["max_iterations"] and not final["stopped_by"]["bound_threshold"]
    assert final["iteration"] == cfg.max_iterations - 1
    lines = read_progress(tmp_path / "run")
    assert [r["iteration"] for r in lines] == list(range(cfg.max_iterations))
    assert all(r["schema"] == "props.progress/1" for r in lines)
    assert all(r["leases"]["accepted"] == cfg.M * (r["iteration"] + 1) for r in lines)
    saved = json.loads((tmp_path / "run" / "final_policy.json").read_text())
    assert saved["mu"] == final["mu"] and len(saved["mu"]) == 4
    assert (tmp_path / "run" / ckpt.CHECKPOINT).is_file() and (tmp_path / "run" / "config.json").is_file()
    assert all(p.exitcode == 0 for p in procs)  # workers left when told the run finished


def test_same_seed_gives_identical_policies_with_one_and_three_workers(tmp_path, endpoint, run_in_thread):
    from helpers import free_port

    results = []
    for n_workers in (1, 3):
        ep = f"tcp/127.0.0.1:{free_port()}"
        cfg = quadratic(tmp_path / str(n_workers), ep, max_iterations=3)
        run = run_in_thread(cfg)
        procs = workers(ep, cfg.run_id, n_workers)
        run.join(180)
        stop_all(procs)
        results.append(policies(run.records))
    assert results[0] == results[1]
    assert len(results[0]) == 3 and results[0][0][1] != results[0][2][1]  # the policy did move


def test_progress_is_readable_by_a_plain_zenoh_subscriber(tmp_path, endpoint, run_in_thread):
    # A reader that imports nothing of this project: only zenoh and json.
    reader = textwrap.dedent(
        f"""
        import json, sys, zenoh
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", '["{endpoint}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(conf) as s:
            sub = s.declare_subscriber("props/*/progress")
            print("ready", flush=True)
            got = 0
            for sample in sub:
                assert str(sample.encoding).startswith("application/json"), sample.encoding
                rec = json.loads(sample.payload.to_bytes())
                print(json.dumps({{"it": rec["iteration"], "bound": rec["bound"]["cost"], "schema": rec["schema"]}}), flush=True)
                got += 1
                if got == 3:
                    break
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.Popen([sys.executable, "-I", "-c", reader], stdout=subprocess.PIPE, text=True, env=env, cwd="/")
    cfg = quadratic(tmp_path, endpoint, max_iterations=3)
    run = run_in_thread(cfg)
    # The reader connects to the coordinator's embedded router once it listens.
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(0.5)
    procs = workers(endpoint, cfg.run_id, 2)
    run.join(180)
    out, _ = proc.communicate(timeout=30)
    stop_all(procs)
    seen = [json.loads(line) for line in out.splitlines()]
    assert [s["it"] for s in seen] == [0, 1, 2]
    assert all(s["schema"] == "props.progress/1" for s in seen)
    assert [s["bound"] for s in seen] == [r["bound"]["cost"] for r in run.records]


def test_worker_killed_mid_lease_its_samples_are_reissued_and_counted_once(tmp_path, endpoint, run_in_thread):
    from helpers import free_port

    # The reference: an undisturbed run with the same seed.
    ep0 = f"tcp/127.0.0.1:{free_port()}"
    ref_cfg = quadratic(tmp_path / "ref", ep0, max_iterations=3, task_params={"work": 0})
    ref = run_in_thread(ref_cfg)
    procs = workers(ep0, ref_cfg.run_id, 1)
    ref.join(180)
    stop_all(procs)

    # Slow rollouts so that leases are held long enough to be killed in flight.
    cfg = quadratic(tmp_path / "kill", endpoint, max_iterations=3, task_params={"work": 30000},
                    lease=LeasePolicy(target_s=0.05, first_size=12, max_size=12, min_deadline_s=30.0))
    run = run_in_thread(cfg)
    victim = workers(endpoint, cfg.run_id, 1, worker_id="victim")[0]
    wait_for_lease(run, "victim")
    os.kill(victim.pid, signal.SIGKILL)
    victim.join(5)
    survivors = workers(endpoint, cfg.run_id, 1)
    run.join(180)
    stop_all(survivors)
    assert policies(run.records) == policies(ref.records)
    replay = run.coordinator.replay
    assert len(replay) == 3 and all(b.costs.shape == (cfg.M,) for b in replay)
    assert run.records[-1]["leases"]["accepted"] == 3 * cfg.M  # every index exactly once
    assert run.records[-1]["leases"]["expired"] >= 1  # the victim's lease was reissued


def test_worker_leaves_cleanly_on_sigterm_and_its_token_goes(tmp_path, endpoint, run_in_thread):
    cfg = quadratic(tmp_path, endpoint, max_iterations=50, task_params={"work": 20000})
    run = run_in_thread(cfg)
    (proc,) = workers(endpoint, cfg.run_id, 1, worker_id="polite")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (run.records and "polite" in run.coordinator.workers):
        time.sleep(0.05)
    assert "polite" in run.coordinator.workers
    os.kill(proc.pid, signal.SIGTERM)
    proc.join(15)
    assert proc.exitcode == 0
    deadline = time.monotonic() + 5  # a graceful undeclare is immediate, far below the link lease
    while time.monotonic() < deadline and "polite" in run.coordinator.workers:
        time.sleep(0.05)
    assert "polite" not in run.coordinator.workers

    def left():  # the event is written by the main loop's next flush (every 50 ms)
        events = [json.loads(x) for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
        return any(e["event"] == "worker_left" and e["detail"]["worker"] == "polite" for e in events)

    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and not left():
        time.sleep(0.05)
    assert left()
    run.stop.set()


def test_a_worker_started_before_its_coordinator_waits_for_it(tmp_path, endpoint, run_in_thread):
    cfg = quadratic(tmp_path, endpoint, max_iterations=2)
    procs = workers(endpoint, cfg.run_id, 1)  # nothing listens on the endpoint yet
    time.sleep(2.0)
    assert procs[0].is_alive()
    run = run_in_thread(cfg)
    final = run.join(120)
    stop_all(procs)
    assert final["stopped_by"]["max_iterations"] and procs[0].exitcode == 0


def test_workers_prepare_their_next_lease_and_the_run_is_unchanged(tmp_path, endpoint, run_in_thread):
    """Having sent the batch's last lease (or told to wait), a worker prepares the seed-only work of
    the range it expects next; the coordinator's affinity gives it that range, and the result is the
    same as without preparing."""
    import threading

    from rollout_worker.worker import Worker
    from helpers import free_port

    outcome = {}
    for ahead in (True, False):
        ep = f"tcp/127.0.0.1:{free_port()}"
        cfg = quadratic(tmp_path / str(ahead), ep, task="car", M=120, L=3, max_iterations=8,
                        lease=LeasePolicy(target_s=0.25, first_size=4, max_size=1024, min_deadline_s=3.0))
        run = run_in_thread(cfg)
        # One worker, in this process so that its counters can be read: its lease is the whole batch.
        ws = [Worker(WorkerConfig(connect=(ep,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000, prepare_ahead=ahead))]
        threads = [threading.Thread(target=w.run, daemon=True) for w in ws]
        for t in threads:
            t.start()
        run.join(180)
        for w, t in zip(ws, threads):
            t.join(30)
            w.stop.set()
        outcome[ahead] = (policies(run.records), [r["cost"]["mean"] for r in run.records], ws[0].stats["prepared_used"],
                          run.records[-1]["leases"]["affine"], ws[0].stats["prepared_after_submit"])
    assert outcome[True][:2] == outcome[False][:2]
    # Prepared leases were used, and only when asked for. The worker's lease is the batch's last
    # (Lease.last), so it prepares right after sending its results, every iteration: from the third
    # on (iteration 0 starts with a 4-sample probe) each lease is its range again, prepared.
    assert outcome[True][2] >= 5 and outcome[False][2] == 0
    assert outcome[True][4] >= 6 and outcome[False][4] == 0
    assert outcome[True][3] >= 5  # the coordinator gave the worker its range again


def test_a_lease_request_after_the_batch_is_in_is_held_and_answered_with_the_next_lease(tmp_path, endpoint, run_in_thread, client):
    """A worker asking while the policy is updated is not told to wait: the coordinator holds its
    query and answers with a lease of the next iteration as soon as the policy is out (here a raw
    client plays the only worker, so the request certainly comes after the batch is complete)."""
    from props.sampling import SamplingPlan, draw_gains
    from protocol import Ack, Lease, LeaseRequest, Policy, RunKeys, Submit, Wait, bus, decode

    # No certification: the held request after the last batch must learn that the run finished.
    # No audit either: this raw client reports made-up costs (an audit would rightly quarantine it).
    cfg = quadratic(tmp_path, endpoint, M=8, max_iterations=2, lease=LeasePolicy(first_size=8, max_size=8, min_deadline_s=3.0),
                    certify_samples=0, audit_fraction=0.0)
    run = run_in_thread(cfg)
    session, keys = client(), RunKeys(cfg.run_id)
    token = session.liveliness().declare_token(keys.alive_worker("raw"))  # noqa: F841 (work goes only to ids on the bus)

    def ask(key, payload):
        got = bus.request(session, key, payload, 10.0)
        assert got is not None and got[0], got
        return got[1]

    def lease_request():
        return decode(ask(keys.lease, LeaseRequest(run=cfg.run_id, it=0, worker="raw", rate=1e6).encode()), Lease, Wait)

    lease = None
    deadline = time.monotonic() + 30
    while not isinstance(lease, Lease) and time.monotonic() < deadline:
        lease = lease_request() if bus.request(session, keys.policy, b"", 2.0) else None
    assert isinstance(lease, Lease) and (lease.it, lease.start, lease.stop, lease.last) == (0, 0, 8, True)
    for it in range(2):
        policy = decode(ask(keys.policy, b""), Policy)
        assert policy.it == it
        xi = draw_gains(SamplingPlan(policy.mu, policy.factor, policy.antithetic), policy.seed, it, range(8))
        sub = Submit(run=cfg.run_id, it=it, lease=lease.lease, worker="raw", start=0, stop=8, xi=xi, costs=np.full(8, 1.0), key=lease.key,
                     collided=np.zeros(8, bool), sim_s=0.01)
        assert decode(ask(keys.submit, sub.encode()), Ack).accepted == 8
        lease = lease_request()  # the batch is complete: held through the update
        if it == 0:
            assert isinstance(lease, Lease) and (lease.it, lease.start, lease.stop) == (1, 0, 8)
    # After the last batch there is no next policy: the held request learns that the run finished.
    assert isinstance(lease, Wait) and lease.finished
    assert run.join(30)["iteration"] == 1


@pytest.mark.slow
def test_a_worker_that_joins_a_running_batch_loop_gets_a_share_of_every_batch(tmp_path, endpoint, run_in_thread):
    """Measured before: the worker whose lease request was held during the update asked first in every
    batch and was sized as if alone, so a second worker got "batch fully leased" for 20 to 40 batches
    (W = 2 no faster than W = 1 on the car)."""
    cfg = quadratic(tmp_path, endpoint, task="car", M=120, L=20, max_iterations=2000, certify_samples=0,
                    lease=LeasePolicy(max_size=1024))
    run = run_in_thread(cfg)
    first = workers(endpoint, cfg.run_id, 1)

    def wait(cond, timeout=60):
        deadline = time.monotonic() + timeout
        while not cond() and time.monotonic() < deadline:
            time.sleep(0.01)
        assert cond()

    wait(lambda: len(run.records) >= 3)
    second = workers(endpoint, cfg.run_id, 1, worker_id="late")
    try:
        # Counted from its first lease request, not from its token: it asks once it has adopted the
        # spec and loaded the car's kernels (0.7 s on a warm host), and a fast machine collects 25
        # batches of M = 120 in less than that (the worker was never served in CI once so).
        state = run.coordinator.state
        wait(lambda: "late" in state.workers.asking or "late" in state.workers.asking_before, timeout=120)
        joined = len(run.records)
        wait(lambda: len(run.records) >= joined + 25)
        run.stop.set()
        run.thread.join(30)
    finally:
        stop_all(first + second)
    kept = run.coordinator.search.rewinds.history.sources()  # who delivered the samples of the batches kept (rewind.py)
    sources = {it: v for it, v in kept.items() if it > max(kept) - cfg.L}  # the last L batches
    def delivered(it):  # a name in the list is not enough: a worker whose results were all duplicates is listed too
        source, names = sources[it]
        return "late" in names and bool((source == names.index("late")).any())

    served = [it for it in sorted(sources) if delivered(it)]
    assert served, "the late worker never had a result accepted"
    missed = [it for it in sorted(sources) if it > served[0] and not delivered(it)]
    assert len(missed) <= 2, (served[0], missed)
