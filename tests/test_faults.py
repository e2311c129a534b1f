"""Faults survived: each disturbed run must end exactly where the undisturbed run with the same seed
ends (the policy of every iteration and the final policy), with every sample index taken once.

- workers SIGKILLed at random moments throughout a run while new ones join;
- the coordinator SIGKILLed mid-iteration and restarted with --resume while workers keep running;
- a worker host cut off (network namespace, link down) for longer than its lease, then healed:
  its late results are acknowledged as duplicates and change nothing;
- a slow worker (SIGSTOPped while it holds a lease): a backup lease finishes the batch.

"Nothing lost, nothing counted twice" is checked on the coordinator's own ledger: the progress
`leases.accepted` is exactly M per iteration (a sample is counted when it first fills its index,
so a double count would push it above M * iterations and a loss would leave a batch unfinished),
and every batch of the replay is complete.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from coordinator.checkpoint import read_progress
from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from protocol import keys
from protocol.records import decode_record
from rollout_worker.worker import WorkerConfig, start_processes
from helpers import RunInThread, _ip, free_port, policies, stop_all, wait_for_lease

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parents[1]
SEED, M, L, ITERATIONS = 23, 24, 3, 5
FAST = LeasePolicy(target_s=0.05, first_size=4, max_size=8, min_deadline_s=3.0)
SLOW_WORK = 30_000  # busy-loop iterations per simulate call: ~0.1 s per lease, so leases are in flight
KILLS = 6


def run_config(tmp: Path, endpoint: str, **kw) -> RunConfig:
    base = dict(task="quadratic", algorithm="props", M=M, L=L, seed=SEED, max_iterations=ITERATIONS, bound_threshold=1e-9,
                run_id="f-" + uuid.uuid4().hex[:6], run_dir=str(tmp / "run"), listen=(endpoint,), local_workers=0,
                lease=FAST, link_lease_ms=1000, certify_samples=0)  # certification under faults: test_certification.py
    base.update(kw)
    return RunConfig(**base)


@pytest.fixture(autouse=True)
def no_stray_workers():
    """Whatever a failing test leaves behind is killed: a stray worker would keep pytest from exiting."""
    yield
    for p in mp.active_children():
        p.kill()
        p.join(5)


def assert_each_sample_once(records, replay=None) -> None:
    assert [r["iteration"] for r in records] == list(range(ITERATIONS))
    for r in records:
        assert r["leases"]["accepted"] == M * (r["iteration"] + 1), r["leases"]
    if replay is not None:
        assert len(replay) == L and all(b.costs.shape == (M,) and b.xi.shape[0] == M for b in replay)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The undisturbed run: two workers, no faults, the same seed."""
    tmp = tmp_path_factory.mktemp("reference")
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = run_config(tmp, ep)
    run = RunInThread(cfg)
    procs = start_processes(WorkerConfig(connect=(ep,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 2)
    final = run.join(90)
    stop_all(procs)
    assert_each_sample_once(run.records, run.coordinator.replay)
    return {"policies": policies(run.records), "mu": final["mu"], "factor": final["factor"]}


# ---- workers killed at random moments ---------------------------------------------------------------
def test_workers_sigkilled_at_random_moments_and_replaced(tmp_path, endpoint, reference):
    cfg = run_config(tmp_path, endpoint, task_params={"work": SLOW_WORK})
    run = RunInThread(cfg)
    rng = random.Random(1234)
    wcfg = WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000)
    serial = iter(range(10_000))
    pool: dict[str, object] = {}

    def spawn():
        wid = f"chaos-{next(serial)}"
        pool[wid] = start_processes(WorkerConfig(**{**wcfg.__dict__, "worker_id": wid}), 1)[0]

    for _ in range(3):
        spawn()
    dead, kills = [], []
    try:
        deadline = time.monotonic() + 80
        while run.thread.is_alive() and len(kills) < KILLS and time.monotonic() < deadline:
            time.sleep(rng.uniform(0.1, 0.8))  # a random moment...
            c = run.coordinator
            cur = c.current if c and c.published else None
            if cur is None or kills.count(cur.it) >= 2:  # spread the kills over the run
                continue
            # ... and a victim that holds work right now, so that the kill loses a lease in flight.
            holders = sorted({r.worker for r in list(cur.book.leases.values()) if r.open} & set(pool))
            if not holders:
                continue
            wid = rng.choice(holders)
            proc = pool.pop(wid)
            os.kill(proc.pid, signal.SIGKILL)
            proc.join(5)
            dead.append(proc)
            kills.append(cur.it)
            spawn()  # a newcomer joins at once
        final = run.join(60)
    finally:
        stop_all(list(pool.values()), 20)
    assert len(kills) == KILLS, f"only {len(kills)} kills happened"
    assert len(set(kills)) >= 3, f"kills not spread over the run: {kills}"
    assert all(p.exitcode == -signal.SIGKILL for p in dead)
    assert policies(run.records) == reference["policies"]
    assert final["mu"] == reference["mu"] and final["factor"] == reference["factor"]
    assert_each_sample_once(run.records, run.coordinator.replay)
    assert run.records[-1]["leases"]["expired"] >= 1  # killed workers' leases were reissued


# ---- the coordinator killed mid-iteration and resumed -------------------------------------------------
def write_toml(path: Path, **values) -> Path:
    lines = [f"{k} = {json.dumps(v)}" for k, v in values.items() if not isinstance(v, dict)]
    for k, v in values.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{kk} = {json.dumps(vv)}" for kk, vv in v.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def coordinator_cli(*args, netns: str | None = None) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "coordinator.cli", "start", *args, "--no-display"]
    if netns:
        cmd = ["ip", "netns", "exec", netns, *cmd]
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def cli_toml(tmp: Path, run_id: str, endpoint: str, **extra) -> Path:
    return write_toml(
        tmp / "run.toml", task="quadratic", algorithm="props", M=M, L=L, seed=SEED, max_iterations=ITERATIONS,
        bound_threshold=1e-9, run_id=run_id, listen=[endpoint], local_workers=0, link_lease_ms=1000,
        task_params={"work": SLOW_WORK}, lease={"target_s": FAST.target_s, "first_size": FAST.first_size,
                                                 "max_size": FAST.max_size, "min_deadline_s": FAST.min_deadline_s},
        **extra,
    )


def status(session, run_id: str) -> dict | None:
    got = None
    for reply in session.get(keys.RunKeys(run_id).status, timeout=1.0):
        if reply.ok is not None:
            got = decode_record(reply.ok.payload.to_bytes())
    return got


def finish(proc: subprocess.Popen, timeout: float) -> tuple[str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"coordinator did not finish in {timeout}s: {err[-3000:]}")
    return out, err


def test_coordinator_sigkilled_mid_iteration_resumes_to_the_same_result(tmp_path, endpoint, client, reference):
    run_id, run_dir = "f-" + uuid.uuid4().hex[:6], tmp_path / "run"
    toml = cli_toml(tmp_path, run_id, endpoint)
    coord = coordinator_cli("--config", str(toml), "--run-dir", str(run_dir))
    # Long-lived workers (not throw-away ones, which leave when their coordinator is gone).
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=run_id, exit_when_done=False, link_lease_ms=1000), 2)
    observer = client()
    try:
        kills = []
        for kill_at in (1, 3):  # two kills, each in the middle of collecting a batch
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                st = status(observer, run_id)
                if st and st["state"] == "collect" and st["iteration"] >= kill_at and 0 < st["collected"] < M:
                    break
                assert coord.poll() is None, coord.communicate()[1][-3000:]
                time.sleep(0.02)
            else:
                raise AssertionError("the run never reached the moment to kill it")
            coord.send_signal(signal.SIGKILL)
            coord.communicate(timeout=10)
            kills.append((st["iteration"], st["collected"]))
            assert all(p.is_alive() for p in procs), "workers must survive the coordinator's death"
            time.sleep(0.5)  # workers find nobody answering and back off
            coord = coordinator_cli("--resume", str(run_dir))
        out, err = finish(coord, 90)
        assert coord.returncode == 0, err[-3000:]
        assert all(p.is_alive() for p in procs), "the same workers served the resumed run to its end"
        for p in procs:
            p.terminate()  # SIGTERM: a worker leaves cleanly
        stop_all(procs, 20)
        assert all(p.exitcode == 0 for p in procs)
    finally:
        if coord.poll() is None:
            coord.kill()
        stop_all(procs, 1)
    records = read_progress(run_dir)
    assert policies(records) == reference["policies"]
    final = json.loads((run_dir / "final_policy.json").read_text())
    assert final["mu"] == reference["mu"] and final["factor"] == reference["factor"]
    assert_each_sample_once(records)
    events = [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()]
    starts = [e["detail"]["resumed_at"] for e in events if e["event"] == "run_started"]
    # The checkpoint of iteration i is written after the policy of i is out (off the critical path):
    # a kill while i is collected resumes from i, or from i - 1 if that write had not landed yet.
    assert starts[0] == 0 and len(starts) == 1 + len(kills), (starts, kills)
    assert all(it - 1 <= start <= it for start, (it, _) in zip(starts[1:], kills)), (starts, kills)


# ---- a worker host cut off from the network, then healed ---------------------------------------------
# A worker of the test: the real Worker on an endpoint with two hooks. It announces its n-th computed
# lease and waits for a line on stdin before submitting it (n = argv[4]; so a result is in hand when
# the test acts), and it prints every answer to a submission (or that none came).
GATED_WORKER = textwrap.dedent(
    """
    import json, sys
    from protocol import Ack, decode
    from protocol.endpoints.worker import RunLink, WorkerEndpoint
    from rollout_worker.worker import Worker, WorkerConfig

    class GatedLink(RunLink):
        submits, last = 0, None
        def ask_submit(self, payload):
            if payload is not self.last:  # a new submission, not a retry of the last one
                self.last, self.submits = payload, self.submits + 1
                if self.submits == int(sys.argv[4]):
                    print(json.dumps({"computed": True}), flush=True)
                    sys.stdin.readline()
            return self.told(super().ask_submit(payload))
        def told(self, replies):
            answered = False
            for ok, raw in replies:
                if ok and not answered:
                    answered = True
                    a = decode(raw, Ack)
                    print(json.dumps({"ack": {"it": a.it, "lease": a.lease, "accepted": a.accepted, "duplicates": a.duplicates}}), flush=True)
                yield ok, raw
            if not answered:
                print(json.dumps({"unanswered": True}), flush=True)

    class Gated(WorkerEndpoint):
        def join(self, run, worker_id, on_policy):
            return GatedLink(self, run, worker_id, on_policy)

    cfg = WorkerConfig(connect=(sys.argv[1],), run=sys.argv[2], worker_id=sys.argv[3], exit_when_done=True,
                       link_lease_ms=1000, request_timeout_s=1.0)
    raise SystemExit(Worker(cfg, endpoint=Gated(connect=cfg.connect, link_lease_ms=cfg.link_lease_ms,
                                                timeout_s=cfg.request_timeout_s)).run())
    """
)


def gated_worker(netns, endpoint, run_id, worker_id, gate_at):
    return subprocess.Popen(["ip", "netns", "exec", netns, sys.executable, "-c", GATED_WORKER, endpoint, run_id, worker_id, str(gate_at)],
                            cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def next_line(proc, key, timeout=30.0):
    """The next JSON line of `proc` that has `key`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            raise AssertionError(f"process ended: {proc.stderr.read()[-3000:]}")
        if line.startswith("{") and key in (obj := json.loads(line)):
            return obj[key]
    raise AssertionError(f"timed out waiting for {key!r}")


def release(proc):
    proc.stdin.write("go\n")
    proc.stdin.flush()


def events(run_dir):
    path = Path(run_dir) / "events.jsonl"
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def test_worker_host_cut_off_longer_than_its_lease_then_healed(tmp_path, two_hosts, reference):
    ns_c, ns_w, addr_c, veth_w = two_hosts
    ep = f"tcp/{addr_c}:7447"
    run_id, run_dir = "f-" + uuid.uuid4().hex[:6], tmp_path / "run"
    # One-sample first leases, so which worker holds which index is known: the lowest free index goes first.
    toml = cli_toml(tmp_path, run_id, ep)
    toml.write_text(toml.read_text().replace("first_size = 4", "first_size = 1").replace("min_deadline_s = 3.0", "min_deadline_s = 2.0"))
    coord = coordinator_cli("--config", str(toml), "--run-dir", str(run_dir), netns=ns_c)
    cut = gated_worker(ns_w, ep, run_id, "cut", 1)  # the far host: holds its first result
    good = None
    try:
        assert next_line(cut, "computed") is True  # it leased index 0 and computed it
        _ip("-n", ns_w, "link", "set", veth_w, "down")  # the host drops off the network, result in hand
        t_cut = time.monotonic()
        lost, deadline = None, time.monotonic() + 30
        while lost is None and time.monotonic() < deadline:
            time.sleep(0.05)
            lost = next((e for e in events(run_dir) if e["event"] == "lease_expired" and e["detail"]["worker"] == "cut"), None)
        assert lost is not None, "the coordinator never gave up the cut worker's lease"
        assert (lost["detail"]["start"], lost["detail"]["stop"]) == (0, 1)
        # A worker near the coordinator takes the freed index (the lowest free one), then pauses before
        # its second submission, so that the batch stays open.
        good = gated_worker(ns_c, ep, run_id, "good", 2)
        first = next_line(good, "ack")
        assert first["accepted"] == 1 and first["it"] == 0
        assert next_line(good, "computed") is True
        release(cut)  # the far host tries to submit, still cut off
        assert next_line(cut, "unanswered") is True
        time.sleep(max(0.0, 3.0 - (time.monotonic() - t_cut)))  # cut longer than its lease (deadline 2 s, link lease 1 s)
        _ip("-n", ns_w, "link", "set", veth_w, "up")  # healed
        late = next_line(cut, "ack")
        assert late == {"it": 0, "lease": lost["detail"]["lease"], "accepted": 0, "duplicates": 1}
        release(good)
        out, err = finish(coord, 90)
        assert coord.returncode == 0, err[-3000:]
        for p in (cut, good):
            p.communicate(timeout=30)
            assert p.returncode == 0
    finally:
        for p in (coord, cut, good):
            if p is not None and p.poll() is None:
                p.kill()
                p.communicate()
    records = read_progress(run_dir)
    assert policies(records) == reference["policies"]
    final = json.loads((run_dir / "final_policy.json").read_text())
    assert final["mu"] == reference["mu"] and final["factor"] == reference["factor"]
    assert_each_sample_once(records)
    assert records[0]["leases"]["duplicates"] >= 1  # the late result, refused as a duplicate in its own batch
    # After healing, the far host came back (a second worker_joined) and served the rest of the run.
    joined = [e for e in events(run_dir) if e["event"] in ("worker_joined", "worker_left") and e["detail"]["worker"] == "cut"]
    assert [e["event"] for e in joined][:3] == ["worker_joined", "worker_left", "worker_joined"], joined


# ---- a slow worker: a backup lease finishes the batch ------------------------------------------------
def test_stalled_worker_backup_lease_finishes_the_batch(tmp_path, endpoint, reference):
    # Leases never expire during the test and the stalled worker's link lease outlives the stall, so
    # only a backup lease can finish its samples.
    cfg = run_config(tmp_path, endpoint, task_params={"work": SLOW_WORK},
                     lease=LeasePolicy(target_s=0.05, first_size=4, max_size=8, min_deadline_s=600.0))
    run = RunInThread(cfg)
    base = WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True)
    slow = start_processes(WorkerConfig(**{**base.__dict__, "worker_id": "slow", "link_lease_ms": 120_000}), 1)[0]
    fast = []
    try:
        cur = wait_for_lease(run, "slow")
        if cur is None:
            raise AssertionError("the slow worker never held a lease")
        os.kill(slow.pid, signal.SIGSTOP)  # it holds a lease and will not move
        stalled_it = cur.it
        fast = start_processes(WorkerConfig(**{**base.__dict__, "worker_id": "fast", "link_lease_ms": 1000}), 1)
        deadline = time.monotonic() + 60
        while len(run.records) <= stalled_it and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(run.records) > stalled_it, "the batch never completed around the stalled worker"
        os.kill(slow.pid, signal.SIGCONT)  # it wakes up, submits late, and goes on serving
        final = run.join(90)
    finally:
        for p in [slow, *fast]:
            if p.is_alive():
                os.kill(p.pid, signal.SIGCONT)
        stop_all([slow, *fast], 20)
    rec = run.records[stalled_it]
    assert rec["leases"]["backup"] >= 1 and rec["leases"]["expired"] == 0, rec["leases"]
    assert policies(run.records) == reference["policies"]
    assert final["mu"] == reference["mu"] and final["factor"] == reference["factor"]
    assert_each_sample_once(run.records, run.coordinator.replay)
    assert slow.exitcode == 0  # the late submission was acknowledged, then the worker finished with the run
