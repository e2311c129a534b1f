"""Hostile input on a real bus: a client that submits for another worker's lease (under its own id
or the holder's, without the lease's key), or reports a collision below b, is refused with a named
reason, counted, and changes nothing; liars are caught by audits, hoarders and ghosts cannot stall."""
from __future__ import annotations

import dataclasses
import json
import os
import threading
import time

import numpy as np
import pytest

from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from props.sampling import SamplingPlan, context_seeds, draw_gains
from rollout_worker.tasks import make_task
from protocol import Ack, Lease, LeaseRequest, Policy, ProtocolError, Reject, RunKeys, Submit, bus, decode

pytestmark = pytest.mark.timeout(120)


def test_a_lease_thief_and_a_collision_below_b_are_refused(tmp_path, endpoint, run_in_thread, client):
    cfg = RunConfig(task="quadratic", M=8, L=2, max_iterations=1, bound_threshold=1e-9, certify_samples=0,
                    run_id="h-" + os.urandom(3).hex(), run_dir=str(tmp_path / "run"), listen=(endpoint,), local_workers=0,
                    lease=LeasePolicy(first_size=8, max_size=8, min_deadline_s=3.0), link_lease_ms=1000)
    run = run_in_thread(cfg)
    session, keys = client(), RunKeys(cfg.run_id)
    token = session.liveliness().declare_token(keys.alive_worker("honest"))  # noqa: F841 (work goes only to ids on the bus)

    def ask(key, payload):
        got = bus.request(session, key, payload, 10.0)
        assert got is not None, "no answer"
        return got

    lease = None
    deadline = time.monotonic() + 30
    while not isinstance(lease, Lease) and time.monotonic() < deadline:
        if bus.request(session, keys.policy, b"", 2.0):
            lease = decode(ask(keys.lease, LeaseRequest(run=cfg.run_id, it=0, worker="honest", rate=1e6).encode())[1])
    assert isinstance(lease, Lease) and (lease.start, lease.stop) == (0, 8)
    policy = decode(ask(keys.policy, b"")[1], Policy)
    xi = draw_gains(SamplingPlan(policy.mu, policy.factor), policy.seed, 0, range(8))
    truth = make_task(policy.task).simulate(xi, context_seeds(policy.seed, 0, range(8)))  # what an honest worker sends
    assert truth.collided.any()

    def submit(worker, costs, key=lease.key):
        return ask(keys.submit, Submit(run=cfg.run_id, it=0, lease=lease.lease, worker=worker, start=0, stop=8, xi=xi, key=key,
                                       costs=costs, collided=truth.collided, sim_s=0.01).encode())

    ok, raw = submit("thief", truth.costs)  # another id, even with the key
    assert not ok and decode(raw, Reject).code == "not_holder"
    # The holder's id is public (its liveliness token, the events): without the lease's key, which
    # only the reply to its request carried, results in its name are refused too.
    for forged in ("", "0" * 32, lease.key[::-1]):
        ok, raw = submit("honest", truth.costs, key=forged)
        assert not ok and decode(raw, Reject).code == "not_holder"
    lowered = np.where(truth.collided, 1.0, truth.costs)  # a collision that costs 1 < b
    ok, raw = submit("honest", lowered)
    assert not ok and decode(raw, Reject).code == "collision_below_b"
    assert run.coordinator.current.book.n_filled == 0  # neither changed the batch
    ok, raw = submit("honest", truth.costs)
    assert ok and decode(raw, Ack).accepted == 8
    result = run.join(60)  # the audit re-simulated some of it and found it honest
    assert result["iteration"] == 0 and result["collision_rate"] == truth.collided.mean()
    progress = run.records[-1]
    assert progress["rejected"]["not_holder"] == 4 and progress["rejected"]["collision_below_b"] == 1


def quick(tmp_path, endpoint, **kw) -> RunConfig:
    base = dict(task="quadratic", M=24, L=2, max_iterations=3, bound_threshold=1e-9, certify_samples=0,
                run_id="h-" + os.urandom(3).hex(), run_dir=str(tmp_path / "run"), listen=(endpoint,), local_workers=0,
                lease=LeasePolicy(first_size=4, max_size=8), link_lease_ms=1000)
    base.update(kw)
    return RunConfig(**base)


@pytest.mark.slow
def test_a_hoarder_claiming_a_tiny_rate_cannot_stall_an_iteration(tmp_path, endpoint, run_in_thread, client):
    """A client that asks for leases at 0.001 samples/s and never submits: before, nothing backed its
    leases up for 1.5 x 4 / 0.001 s and they expired after an hour (measured: no iteration in 180 s).
    Now a lease is a straggler after PEER_SLACK x a measured peer's time, and at most MAX_OPEN a worker."""
    from coordinator.leases import LeaseBook
    from helpers import stop_all
    from rollout_worker.worker import WorkerConfig, start_processes

    cfg = quick(tmp_path, endpoint)
    run = run_in_thread(cfg)
    session, keys = client(), RunKeys(cfg.run_id)
    token = session.liveliness().declare_token(keys.alive_worker("hoarder"))  # noqa: F841
    stop = threading.Event()
    held = []

    def hoard():
        while not stop.is_set():
            got = bus.request(session, keys.lease, LeaseRequest(run=cfg.run_id, it=0, worker="hoarder", rate=0.001).encode(), 2.0)
            if got is not None and got[0]:
                msg = decode(got[1])
                if isinstance(msg, Lease):
                    held.append(msg)
            time.sleep(0.01)

    thread = threading.Thread(target=hoard, daemon=True)
    thread.start()
    while not held:
        time.sleep(0.01)  # the hoarder holds leases before any honest rate is known
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    try:
        result = run.join(60)
    finally:
        stop.set()
        thread.join(5)
        stop_all(procs)
    assert result["iteration"] == 2 and len(run.records) == 3
    # Bounded: well under the 10 s minimum deadline the hoarded leases still hold (first JIT included).
    assert max(r["batch_wall_s"] for r in run.records) < 10.0, [r["batch_wall_s"] for r in run.records]
    open_at_once = {}
    for lease in held:
        open_at_once[lease.it] = open_at_once.get(lease.it, 0) + 1
    assert held and all(n <= LeaseBook.MAX_OPEN + 2 for n in open_at_once.values()), open_at_once


@pytest.mark.slow
def test_ghost_tokens_do_not_shrink_leases(tmp_path, endpoint, run_in_thread, client):
    """500 liveliness tokens of one client: before, every lease shrank to ceil(M / 501 / 2) = 1 sample."""
    from helpers import stop_all
    from rollout_worker.worker import WorkerConfig, start_processes

    cfg = quick(tmp_path, endpoint, M=64, lease=LeasePolicy(max_size=64))
    run = run_in_thread(cfg)
    session, keys = client(), RunKeys(cfg.run_id)
    tokens = [session.liveliness().declare_token(keys.alive_worker(f"ghost-{i}")) for i in range(500)]
    deadline = time.monotonic() + 20
    while (run.coordinator is None or len(run.coordinator.workers) < 500) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert len(run.coordinator.workers) >= 500
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    try:
        run.join(60)
    finally:
        stop_all(procs)
        for t in tokens:
            t.undeclare()
    issued = [r["leases"]["issued"] for r in run.records]
    per_batch = [b - a for a, b in zip([0] + issued, issued)]
    # One worker: a 4-sample probe, then leases of its whole measured share (a few per batch), not 64 of 1.
    assert all(n <= 8 for n in per_batch), per_batch
    assert all(r["workers"] == 1 and r["tokens"] >= 501 for r in run.records[1:]), [(r["workers"], r["tokens"]) for r in run.records]


@pytest.mark.slow
def test_a_lying_worker_is_caught_by_the_audit_quarantined_and_its_samples_recomputed(tmp_path, endpoint, run_in_thread, client):
    """A worker that leases normally, sends the right gains and halves its costs (claiming no
    collision): measured before, ~6200 of 9000 such samples were acked and the bound fell from 5.24
    to 2.35. Now the audit of its first batch catches it, and every cost the run kept is the truth."""
    from helpers import stop_all
    from rollout_worker.worker import WorkerConfig, start_processes

    cfg = quick(tmp_path, endpoint, task_params={"target": 0.0}, certify_samples=200, max_iterations=3)
    run = run_in_thread(cfg)
    session, keys = client(), RunKeys(cfg.run_id)
    token = session.liveliness().declare_token(keys.alive_worker("liar"))  # noqa: F841
    lease = None
    deadline = time.monotonic() + 30
    while not isinstance(lease, Lease) and time.monotonic() < deadline:
        if bus.request(session, keys.policy, b"", 2.0):
            lease = decode(bus.request(session, keys.lease, LeaseRequest(run=cfg.run_id, it=0, worker="liar", rate=1.0).encode(), 5.0)[1])
    assert isinstance(lease, Lease)
    policy = decode(bus.request(session, keys.policy, b"", 5.0)[1], Policy)
    idx = np.arange(lease.start, lease.stop)
    xi = draw_gains(SamplingPlan(policy.mu, policy.factor), policy.seed, 0, idx)
    truth = make_task(policy.task).simulate(xi, context_seeds(policy.seed, 0, idx))
    lie = Submit(run=cfg.run_id, it=0, lease=lease.lease, worker="liar", start=lease.start, stop=lease.stop, xi=xi, key=lease.key,
                 costs=truth.costs * 0.5, collided=np.zeros(idx.size, bool), sim_s=0.01)
    ok, raw = bus.request(session, keys.submit, lie.encode(), 5.0)
    assert ok and decode(raw, Ack).accepted == idx.size  # nothing in the lie itself is refusable
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    try:
        result = run.join(90)
    finally:
        stop_all(procs)
    c = run.coordinator
    assert c.state.workers.quarantined == {"liar"} and run.records[-1]["quarantined"] == ["liar"]
    events = [json.loads(x) for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    caught = [e for e in events if e["event"] == "worker_quarantined"]
    assert len(caught) == 1 and caught[0]["detail"]["worker"] == "liar" and caught[0]["detail"]["discarded"] == idx.size
    # Every cost the run kept, and every certificate sample, equals its re-simulation.
    task = make_task(policy.task)
    for it, batch in zip(range(result["iteration"] - len(c.replay) + 1, result["iteration"] + 1), c.replay.batches):
        again = task.simulate(batch.xi, context_seeds(cfg.seed, it, np.arange(cfg.M)))
        np.testing.assert_array_equal(again.costs, batch.costs)
        np.testing.assert_array_equal(again.collided, batch.collided)
    with np.load(tmp_path / "run" / "certificate_batch.npz") as z:
        again = task.simulate(z["policy_gains"], z["policy_seeds"])
        np.testing.assert_array_equal(again.costs, z["policy_costs"])


class HandWorker:
    """Workers played by hand on the test's session: each takes a lease of an iteration when that
    iteration's policy is out, and submits the truth, or what `lie` makes of it."""

    def __init__(self, session, cfg) -> None:
        self.session, self.cfg, self.keys = session, cfg, RunKeys(cfg.run_id)

    def take(self, worker: str, it: int) -> tuple[Lease, Policy]:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            got = bus.request(self.session, self.keys.policy, b"", 2.0)
            policy = decode(got[1], Policy) if got and got[0] else None
            if policy is not None and policy.it == it:
                request = LeaseRequest(run=self.cfg.run_id, it=it, worker=worker, rate=1e6).encode()
                reply = decode(bus.request(self.session, self.keys.lease, request, 5.0)[1])
                if isinstance(reply, Lease):
                    return reply, policy
            time.sleep(0.02)
        raise AssertionError(f"no lease of iteration {it} for {worker}")

    def send(self, worker: str, lease: Lease, policy: Policy, lie=lambda costs, collided: costs) -> None:
        idx = np.arange(lease.start, lease.stop)
        xi = draw_gains(SamplingPlan(policy.mu, policy.factor), policy.seed, policy.it, idx, policy.purpose)
        truth = make_task(policy.task).simulate(xi, context_seeds(policy.seed, policy.it, idx, policy.purpose))
        costs = lie(truth.costs.copy(), truth.collided)
        ok, raw = bus.request(self.session, self.keys.submit, Submit(
            run=self.cfg.run_id, it=policy.it, lease=lease.lease, worker=worker, key=lease.key, start=lease.start,
            stop=lease.stop, xi=xi, costs=costs, collided=truth.collided, sim_s=0.01).encode(), 5.0)
        assert ok and decode(raw, Ack).accepted == idx.size

    def certify(self, worker: str, lie) -> None:
        """Serve the first certification lease this worker gets (the policy target's), lying with `lie`."""
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            got = bus.request(self.session, self.keys.policy, b"", 2.0)
            policy = decode(got[1], Policy) if got and got[0] else None
            if policy is not None and policy.job == "certify/policy":
                request = LeaseRequest(run=self.cfg.run_id, it=policy.it, worker=worker, rate=1e6).encode()
                reply = decode(bus.request(self.session, self.keys.lease, request, 5.0)[1])
                if isinstance(reply, Lease):
                    self.send(worker, reply, policy, lie)
                    return
            time.sleep(0.02)
        raise AssertionError(f"no certification lease for {worker}")

    def serve(self, worker: str, it: int, lie=lambda costs, collided: costs) -> Policy:
        lease, policy = self.take(worker, it)
        self.send(worker, lease, policy, lie)
        return policy


def one_lie(costs, collided):
    costs[np.argmax(~collided)] *= 0.5  # one sample that did not collide (a collision must cost b)
    return costs


def all_lie(costs, collided):
    # Each sample that did not collide off by 1 (halving missed a cost of 0, which the noise clips to).
    return np.where(collided, costs, np.where(costs < 25.0, costs + 1.0, costs - 1.0))


def late_liar_config(tmp_path, endpoint, pipeline_depth: int = 0) -> RunConfig:
    # Collisions are rare here (|xi| > 5 for xi ~ N(0, I)): a collided sample cannot lie (it must cost b).
    return quick(tmp_path, endpoint, M=2000, L=3, max_iterations=4, audit_fraction=1e-6, certify_samples=2000,
                 task_params={"target": 0.0, "collision_radius": 5.0}, pipeline_depth=pipeline_depth,
                 lease=LeasePolicy(first_size=1000, max_size=1000, min_deadline_s=30.0))


def finish_with_a_worker(run, cfg, endpoint) -> dict:
    from helpers import stop_all
    from rollout_worker.worker import WorkerConfig, start_processes

    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    try:
        return run.join(90)
    finally:
        stop_all(procs)


def assert_ends_as_the_honest_run(tmp_path, cfg, result, task, honest_result, honest_dir, revs) -> None:
    """The run in tmp_path/run ended as the honest one in honest_dir: final policy and file, its
    certificate and held-out samples, each iteration's standing progress numbers, and a checkpointed
    window equal to its re-simulation."""
    from coordinator import checkpoint as ckpt

    assert (result["mu"], result["factor"], result["bound"]) == (honest_result["mu"], honest_result["factor"], honest_result["bound"])
    # final_policy.json with its certificate, and every held-out sample, as the honest run's but for
    # the run id (which the samples file holds too, so its SHA-256 differs by that alone).
    final = json.loads((tmp_path / "run" / ckpt.FINAL).read_text())
    honest_final = json.loads((honest_dir / ckpt.FINAL).read_text().replace(f'"{cfg.run_id}-ref"', f'"{cfg.run_id}"'))
    for f in (final, honest_final):
        assert f["certificate"]["samples"].pop("sha256")
    assert final == honest_final
    with np.load(tmp_path / "run" / "certificate_batch.npz") as got, np.load(honest_dir / "certificate_batch.npz") as want:
        assert sorted(got.files) == sorted(want.files)
        for name in got.files:
            if not name.endswith("_run"):
                np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    # Each iteration's last record (a record of a later rev supersedes) is the honest run's.
    same = ("cost", "collision_rate", "bound", "predicted_bound", "policy")
    last = {r["iteration"]: r for r in ckpt.read_progress(tmp_path / "run")}
    honest = {r["iteration"]: r for r in ckpt.read_progress(honest_dir)}
    assert sorted(last) == sorted(honest) == list(range(len(revs)))
    assert [last[i]["rev"] for i in range(len(revs))] == revs
    assert all({k: last[i][k] for k in same} == {k: honest[i][k] for k in same} for i in range(len(revs)))
    lied = [r for r in ckpt.read_jsonl(tmp_path / "run" / ckpt.PROGRESS) if r["iteration"] == 1 and r["rev"] == 0]
    assert lied and lied[0]["cost"] != honest[1]["cost"]  # the lie was told, and superseded
    # Every cost the run kept in its checkpointed window equals its re-simulation.
    loaded = ckpt.read_checkpoint(tmp_path / "run", run=cfg.run_id, algorithm=cfg.algorithm, L=cfg.L, M=cfg.M, n=task.n,
                                  b=float(task.cost_bound))
    assert len(loaded.window) == 3
    for it, batch in enumerate(loaded.window, start=1):
        again = task.simulate(batch.xi, context_seeds(cfg.seed, it, np.arange(cfg.M)))
        np.testing.assert_array_equal(again.costs, batch.costs)
    assert result["iteration"] == 3


@pytest.fixture
def honest_late_liar_run(tmp_path, endpoint, run_in_thread):
    """honest(cfg): the late-liar tests' run `cfg` with one honest worker only: (its result, its directory)."""
    def honest(cfg):
        ref = dataclasses.replace(cfg, run_id=cfg.run_id + "-ref", run_dir=str(tmp_path / "ref"))
        return finish_with_a_worker(run_in_thread(ref), ref, endpoint), tmp_path / "ref"
    return honest


def events_of(run_dir) -> list[dict]:
    return [json.loads(x) for x in (run_dir / "events.jsonl").read_text().splitlines()]


def lie_late(cfg, run_in_thread, client):
    """The late liar's run up to its one lie: both workers new and on probation in iteration 0 (all
    new ids together hold at most max(first lease, a quarter of the batch) under lease, and every
    sample they deliver is audited), honest there and proven; then the liar's lease of iteration 1
    (1000 samples, one audited: its one lie escapes with probability 0.999) and the honest one's.
    Returns (the run, the hand workers, their tokens, the policy of iteration 1)."""
    run = run_in_thread(cfg)
    session, keys = client(), RunKeys(cfg.run_id)
    tokens = [session.liveliness().declare_token(keys.alive_worker(w)) for w in ("liar", "honest")]
    hand = HandWorker(session, cfg)
    for worker in ("liar", "honest"):
        hand.serve(worker, 0)
    lease, policy = hand.take("liar", 1)
    assert lease.stop - lease.start == 1000  # proven: no budget any more
    hand.send("liar", lease, policy, one_lie)
    hand.serve("honest", 1)
    return run, hand, tokens, policy


@pytest.mark.parametrize("depth", [0, 1])
def test_a_liar_caught_late_leaves_no_trace_the_run_rewinds_and_ends_as_the_honest_run(tmp_path, endpoint, run_in_thread, client,
                                                                                        honest_late_liar_run, depth):
    """A worker that passes its probation honestly (iteration 0: every sample of a new id is audited),
    slips one lie into iteration 1 (1000 samples, one audited: it escapes with probability 0.999) and
    is caught in iteration 2. Policy 2 was computed with the lie in the window: the run rewinds to
    batch 1 (the first with a lie; its honest batch 0 needs no redo), simulates the liar's samples of
    batch 1 here, and draws iterations 2 and 3 again under rev 1. The final policy, its certificate,
    each iteration's last progress record and the checkpoint equal those of a run without the liar. With the update
    beside the collection (pipeline_depth 1) too: the next policy after the rewind is the update of
    batch 1's state on the window before it, as the honest run computes it (before, depth 1 only
    patched the window: rewind_impossible, and the lie's policies stayed)."""
    from coordinator import checkpoint as ckpt

    cfg = late_liar_config(tmp_path, endpoint, pipeline_depth=depth)
    run, hand, tokens, policy = lie_late(cfg, run_in_thread, client)
    hand.serve("liar", 2, all_lie)  # now every sample lies: the audit cannot miss it
    result = finish_with_a_worker(run, cfg, endpoint)
    c = run.coordinator
    assert c.state.workers.quarantined == {"liar"}
    events = events_of(tmp_path / "run")
    caught = [e for e in events if e["event"] == "worker_quarantined"]
    assert [e["iteration"] for e in caught] == [2], "the one lie of iteration 1 escaped its audit (probability 0.999)"
    rewound = [(e["iteration"], e["detail"]) for e in events if e["event"] == "rewound"]
    assert rewound == [(1, {"abandoned": 2, "rev": 1, "redone": 1, "workers": ["liar"], "samples": 1000, "changed": 1})], rewound
    assert not [e for e in events if e["event"] in ("window_recomputed", "rewind_impossible")]
    assert_ends_as_the_honest_run(tmp_path, cfg, result, make_task(policy.task), *honest_late_liar_run(cfg), revs=[0, 1, 1, 1])
    manifest = json.loads((tmp_path / "run" / ckpt.CHECKPOINT).read_text())
    window = [e["file"] for e in manifest["batches"] if e["iteration"] >= manifest["replay"]["from"]]
    assert window[0] == ckpt.batch_file(1, 1)  # the window is iterations 1-3 now, batch 1 in its new revision
    assert len(c.replay.batches) == 3


def test_a_liar_caught_is_checkpointed_at_once_whatever_the_checkpoint_cadence(tmp_path, endpoint, run_in_thread, client):
    """Checkpoints come at most every checkpoint_seconds (here an hour: none mid-run but this one),
    and yet the iteration whose audit caught a liar is saved as soon as it ends: its quarantine, the
    rewind and the batch drawn again are on disk before the run waits for the next batch. A kill
    then resumes past the catch: it cannot forget the liar, nor redo what the lie had moved."""
    from coordinator import checkpoint as ckpt

    cfg = dataclasses.replace(late_liar_config(tmp_path, endpoint), checkpoint_seconds=3600.0)
    run, hand, tokens, _ = lie_late(cfg, run_in_thread, client)  # noqa: F841 (the tokens live as long as the test)
    assert ckpt.read_manifest(tmp_path / "run")["iteration"] == 0  # the first checkpoint alone: none since
    hand.serve("liar", 2, all_lie)
    hand.serve("honest", 2)  # batch 2 whole: the liar is caught, back to batch 1, 2 drawn again under rev 1
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and ckpt.read_manifest(tmp_path / "run")["iteration"] == 0:
        time.sleep(0.1)
    manifest = ckpt.read_manifest(tmp_path / "run")
    # The run now waits for iteration 2's workers (the hand ones serve only when told): no stop, no end.
    assert run.thread.is_alive() and (manifest["iteration"], manifest["run_state"]["rev"]) == (2, 1), manifest["iteration"]
    run.stop.set()
    run.join(30)


def test_a_liar_whose_training_lie_escaped_and_who_is_caught_in_certification_is_said_to_have_moved_the_policy(
        tmp_path, endpoint, run_in_thread, client):
    """The late liar's one lie in iteration 1 escapes the training audits, and it lies again in the
    certification, where every sample is on its own coin (here all are audited): caught there, after
    training. Its training lie moved the final policy; training is over, so the run says so
    (rewind_impossible, naming the batch), and certifies the policy it has, on honest samples."""
    cfg = dataclasses.replace(late_liar_config(tmp_path, endpoint), certify_audit_fraction=1.0)
    run, hand, tokens, _ = lie_late(cfg, run_in_thread, client)  # noqa: F841 (the tokens live as long as the test)
    for it in (2, 3):  # the honest one alone: two leases of 1000 a batch
        hand.serve("honest", it)
        hand.serve("honest", it)
    hand.certify("liar", all_lie)  # half of the policy's block: audited and caught once the block is in
    result = finish_with_a_worker(run, cfg, endpoint)
    events = events_of(tmp_path / "run")
    caught = [e for e in events if e["event"] == "worker_quarantined"]
    assert [(e["detail"]["worker"], e["detail"]["audited"]) for e in caught] == [("liar", None)], caught  # in certification
    said = [e for e in events if e["event"] == "rewind_impossible"]
    assert len(said) == 1 and said[0]["detail"]["workers"] == ["liar"] and said[0]["iteration"] == 3, said
    assert said[0]["detail"]["why"].startswith("caught during certification, after training: its lies from training batch 1 on")
    policy_claim = result["certificate"]["targets"][0]
    assert policy_claim["audit"]["detected"] > 0 and policy_claim["audit"]["caught"] == ["liar"]


def test_a_liar_who_lied_before_a_resume_and_is_caught_after_it_is_rewound_past(tmp_path, endpoint, run_in_thread, client,
                                                                                  honest_late_liar_run):
    """The same late liar, with the coordinator stopped between its lie (iteration 1) and its catch
    (iteration 2) and resumed: the checkpoint keeps the closed batches with who delivered each sample
    and the state that drew each (format 4), so the resumed run rewinds to batch 1 as the first run
    would have, and ends as the honest run. Before, a resumed run knew nothing of who delivered what
    before it: rewind_impossible, the window patched, the final policy moved by the lie."""
    from coordinator import checkpoint as ckpt

    cfg = late_liar_config(tmp_path, endpoint)
    first, hand, tokens, policy = lie_late(cfg, run_in_thread, client)
    hand.take("honest", 2)  # iteration 2 is out: batch 1 closed; its checkpoint is written before the stop lands
    first.stop.set()
    assert first.join(30)["interrupted"]
    manifest = ckpt.read_manifest(tmp_path / "run")
    assert manifest["iteration"] == 2 and manifest["version"] == 4
    assert not [e for e in events_of(tmp_path / "run") if e["event"] == "worker_quarantined"]

    resumed = run_in_thread(dataclasses.replace(cfg), resume=True)
    # A resumed run puts every id on probation again: every sample the liar sends now is audited.
    hand.serve("liar", 2, all_lie)
    result = finish_with_a_worker(resumed, cfg, endpoint)
    events = events_of(tmp_path / "run")
    assert [e["iteration"] for e in events if e["event"] == "worker_quarantined"] == [2]
    rewound = [(e["iteration"], e["detail"]["abandoned"], e["detail"]["changed"]) for e in events if e["event"] == "rewound"]
    assert rewound == [(1, 2, 1)], [e for e in events if e["event"] in ("rewound", "rewind_impossible")]
    assert not [e for e in events if e["event"] in ("window_recomputed", "rewind_impossible")]
    assert_ends_as_the_honest_run(tmp_path, cfg, result, make_task(policy.task), *honest_late_liar_run(cfg), revs=[0, 1, 1, 1])


def test_rewinds_draw_again_at_most_as_many_iterations_as_the_run_has_made(tmp_path, endpoint, run_in_thread, client):
    """Ids are free, and every caught liar costs a rewind the iterations since its first lie: liars
    that pass probation and lie once could make the run redo its work forever. Two of them slip a lie
    into iteration 1 and are caught one after the other. The first catch (iteration 3) rewinds to
    batch 1: 2 iterations drawn again, within the budget (redone <= the iteration reached). The second
    (iteration 4, its lie still in batch 1) would draw 3 more: 2 + 3 > 4, so the window is patched
    instead, the run goes on, and rewind_impossible names the budget. Before, it rewound again."""
    from coordinator import checkpoint as ckpt

    cfg = quick(tmp_path, endpoint, M=2000, L=3, max_iterations=5, audit_fraction=1e-6, certify_samples=0,
                task_params={"target": 0.0, "collision_radius": 5.0},
                lease=LeasePolicy(first_size=1000, max_size=1000, min_deadline_s=30.0))
    run = run_in_thread(cfg)
    session, keys = client(), RunKeys(cfg.run_id)
    tokens = [session.liveliness().declare_token(keys.alive_worker(w)) for w in "ABH"]  # noqa: F841

    def honest(costs, collided):
        return costs

    def one_lie(costs, collided):  # one sample that did not collide, off by 1 (a collision must cost b)
        costs[np.argmax(~collided)] += 1.0
        return costs

    def all_lie(costs, collided):
        return np.where(collided, costs, np.where(costs < 25.0, costs + 1.0, costs - 1.0))

    # Who takes each lease of an iteration (and rev), in order; the others go to whichever id not
    # quarantined gets one (a lease may be kept for the id that held the same range last), honestly.
    plan = {(0, 0): [("A", honest), ("B", honest)], (1, 0): [("A", one_lie), ("B", one_lie)],
            (2, 0): [("A", honest), ("B", honest)], (3, 0): [("A", all_lie)],
            (2, 1): [("B", honest)], (3, 1): [("B", honest)], (4, 1): [("B", all_lie)]}
    deadline = time.monotonic() + 45  # the run takes a few seconds
    policies: dict[tuple[int, int], Policy] = {}

    def current() -> Policy | None:
        got = bus.request(session, keys.policy, b"", 2.0)
        p = decode(got[1], Policy) if got and got[0] else None
        if p is not None:
            policies[(p.it, p.rev)] = p
        return p

    while run.thread.is_alive() and time.monotonic() < deadline:
        policy = current()
        if policy is None:
            time.sleep(0.02)
            continue
        todo = plan.get((policy.it, policy.rev), [])
        for worker in [w for w, _ in todo[:1]] or [w for w in "HBA" if w not in run.coordinator.state.workers.quarantined]:
            got = bus.request(session, keys.lease, LeaseRequest(run=cfg.run_id, it=policy.it, worker=worker, rate=1e6).encode(), 5.0)
            reply = decode(got[1]) if got and got[0] else None  # (no answer: the run may have just ended)
            if isinstance(reply, Lease):
                break
        else:
            time.sleep(0.02)
            continue
        # The lease is of the iteration being drawn, which may have moved on since the policy was read.
        while (reply.it, reply.rev) not in policies and time.monotonic() < deadline:
            current()
        policy, todo = policies[(reply.it, reply.rev)], plan.get((reply.it, reply.rev), [])
        lie = todo.pop(0)[1] if todo and todo[0][0] == worker else honest
        idx = np.arange(reply.start, reply.stop)
        xi = draw_gains(SamplingPlan(policy.mu, policy.factor), policy.seed, policy.it, idx)
        truth = make_task(policy.task).simulate(xi, context_seeds(policy.seed, policy.it, idx))
        bus.request(session, keys.submit, Submit(run=cfg.run_id, it=policy.it, lease=reply.lease, worker=worker, key=reply.key,
                    start=reply.start, stop=reply.stop, xi=xi, costs=lie(truth.costs.copy(), truth.collided),
                    collided=truth.collided, sim_s=0.01).encode(), 5.0)
    result = run.join(20)
    assert result["iteration"] == 4
    c = run.coordinator
    assert c.state.workers.quarantined == {"A", "B"}
    events = [json.loads(x) for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    assert [(e["iteration"], e["detail"]["worker"]) for e in events if e["event"] == "worker_quarantined"] == [(3, "A"), (4, "B")], \
        "a lie of iteration 1 escaped its audit (probability 0.999 each)"
    rewound = [(e["iteration"], e["detail"]["abandoned"], e["detail"]["redone"]) for e in events if e["event"] == "rewound"]
    assert rewound == [(1, 3, 2)], rewound  # the second catch did not rewind
    refused = [e for e in events if e["event"] == "rewind_impossible"]
    assert [(e["iteration"], e["detail"]["workers"]) for e in refused] == [(4, ["B"])], refused
    assert refused[0]["detail"]["why"].startswith("the redo budget: 3 more iterations"), refused[0]["detail"]["why"]
    # The lies are gone from the window all the same, and the budget spent is kept for a --resume.
    task = c.task
    for it, batch in zip(range(2, 5), c.replay.batches):
        np.testing.assert_array_equal(task.simulate(batch.xi, context_seeds(cfg.seed, it, np.arange(cfg.M))).costs, batch.costs)
    assert json.loads((tmp_path / "run" / ckpt.CHECKPOINT).read_text())["run_state"]["redone"] == 2


@pytest.mark.slow
def test_a_liar_returning_made_up_costs_fast_cannot_size_the_batch(tmp_path, endpoint, run_in_thread, client):
    """--batch-seconds: a client that claims a huge rate and sends the right gains with made-up costs
    as fast as it can would, counted, raise M towards 100000 for the whole run. Its deliveries are
    audited before they count: it is quarantined and M comes from the honest worker alone."""
    from helpers import stop_all
    from rollout_worker.worker import WorkerConfig, start_processes

    cfg = quick(tmp_path, endpoint, task="car", M=20, batch_seconds=0.05, max_iterations=2, lease=LeasePolicy(max_size=1024))
    run = run_in_thread(cfg)
    session, keys = client(), RunKeys(cfg.run_id)
    token = session.liveliness().declare_token(keys.alive_worker("liar"))  # noqa: F841
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    sent, stop = [], threading.Event()

    def lie():
        while not stop.is_set():
            try:
                lie_once()
            except (ProtocolError, TypeError):  # refused (an error reply) or unanswered: it keeps trying anyway
                time.sleep(0.01)

    def lie_once():
        got = bus.request(session, keys.lease, LeaseRequest(run=cfg.run_id, it=0, worker="liar", rate=1e6).encode(), 2.0)
        msg = decode(got[1]) if got else None
        if not isinstance(msg, Lease) or msg.it != 0:
            time.sleep(0.01)
            return
        policy = decode(bus.request(session, keys.policy, b"", 2.0)[1], Policy)
        idx = np.arange(msg.start, msg.stop)
        xi = draw_gains(SamplingPlan(policy.mu, policy.factor), policy.seed, 0, idx)
        sub = Submit(run=cfg.run_id, it=0, lease=msg.lease, worker="liar", start=msg.start, stop=msg.stop, xi=xi, key=msg.key,
                     costs=np.zeros(idx.size), collided=np.zeros(idx.size, bool), sim_s=1e-4)
        ok, raw = bus.request(session, keys.submit, sub.encode(), 2.0)
        if ok and isinstance(decode(raw), Ack):
            sent.append(idx.size)

    token = session.liveliness().declare_token(keys.alive_worker("liar"))  # a live worker, as far as anyone can tell
    deadline = time.monotonic() + 60
    while not (run.coordinator is not None and run.coordinator.state.workers.working) and time.monotonic() < deadline:
        time.sleep(0.005)  # the honest worker's first result opens the measuring window; the liar joins it
    thread = threading.Thread(target=lie, daemon=True)
    thread.start()
    try:
        run.join(120)
    finally:
        stop.set()
        thread.join(5)
        token.undeclare()
        stop_all(procs)
    events = [json.loads(x) for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    kinds = [e["event"] for e in events]
    sized = next(e["detail"] for e in events if e["event"] == "batch_sized")
    # The attack was real: at least a whole lease of lies at a claimed 1e6 rollouts/s (counted, it would
    # have sized M). It now sends less than the honest measurement: a new id's results wait for their
    # audit, and its first wrong one quarantines it (before, it went on until the batch's close).
    assert sum(sent) >= 1024 and sized["samples_measured"] > 0, (sum(sent), sized)
    assert "liar" in run.coordinator.state.workers.quarantined and "liar" not in sized["workers"] and len(sized["workers"]) == 1
    assert kinds.index("worker_quarantined") < kinds.index("batch_sized")
    assert all(r["M"] == sized["M"] for r in run.records)


@pytest.mark.slow
def test_token_churn_writes_a_bounded_number_of_event_bytes(tmp_path, endpoint, run_in_thread, client):
    """A client declaring and dropping worker tokens as fast as it can (identities are free): before,
    14,000 tokens in 62 s wrote 28,001 events, 58 KB/s. Now the joins and leaves beyond a few per
    second are summarized: events.jsonl grows by a few KB/s, and the summaries account for them."""
    from coordinator.events import PER_WINDOW, REJECTION_WINDOW_S

    cfg = quick(tmp_path, endpoint, max_iterations=1000)  # no worker: the run waits at iteration 0 meanwhile
    run = run_in_thread(cfg)
    session, keys = client(), RunKeys(cfg.run_id)
    events = tmp_path / "run" / "events.jsonl"
    deadline = time.monotonic() + 20
    while not (events.exists() and events.stat().st_size) and time.monotonic() < deadline:
        time.sleep(0.05)
    before, t0, n = events.stat().st_size, time.monotonic(), 0
    while time.monotonic() - t0 < 6.0:
        tokens = [session.liveliness().declare_token(keys.alive_worker(f"churn-{n + i}")) for i in range(200)]
        for t in tokens:
            t.undeclare()
        n += len(tokens)
    time.sleep(2 * REJECTION_WINDOW_S)  # the last window's summary is written
    elapsed = time.monotonic() - t0
    lines = [json.loads(line) for line in events.read_text().splitlines()]
    grown = events.stat().st_size - before
    run.stop.set()
    joined = sum(1 for e in lines if e["event"] == "worker_joined")
    summarized = [e["detail"] for e in lines if e["event"] == "events_summarized"]
    joined += sum(d["counts"].get("worker_joined", 0) for d in summarized)
    assert n >= 2000, n  # the churn was real
    assert summarized and 0.5 * n <= joined <= n, (joined, n)  # the summaries account for what was not written
    assert sum(1 for e in lines if e["event"] == "worker_joined") <= PER_WINDOW * (elapsed / REJECTION_WINDOW_S + 2)
    assert grown / elapsed < 5000, (grown, elapsed)  # bytes per second of events.jsonl under the churn


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_hoarder_taking_a_new_id_for_every_lease_keeps_the_honest_rate_above_half(tmp_path, endpoint, run_in_thread):
    """Identities are free: before, a hoarder taking a new id per lease request (3742 ids) held a run
    to 2 iterations in 190 s (one per ~6 s honest). Now all new ids together hold at most a quarter
    of a batch, and the honest worker backs up what they hoard: the iteration rate under the attack,
    measured in this same run, stays above half the rate before it. The hoarder is a process of its
    own (tests/attackers.py), as an attacker is: a thread here would take the coordinator's
    interpreter lock, and its Python work would be counted against the defence."""
    import statistics
    import subprocess
    import sys
    from pathlib import Path

    from helpers import stop_all
    from rollout_worker.worker import WorkerConfig, start_processes

    # The car, whose simulation costs by the rollout as a vehicle's does: the honest worker backs up
    # the quarter the hoarder holds with one more lease a batch, a round trip's cost. (The quadratic
    # task's `work` is a cost per simulate call: there any second lease doubles a batch's time, the
    # hoarder or not.) M = 1024, a batch of 0.25 s here: at M = 256 (64 ms) the backup's round trip
    # on a loaded CI machine was itself half a batch (ratio 0.499 once, 0.8 quiet).
    cfg = quick(tmp_path, endpoint, task="car", M=1024, L=2, max_iterations=10_000, lease=LeasePolicy(first_size=4, max_size=1024))
    run = run_in_thread(cfg)
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)

    def walls(after: int, count: int, timeout: float = 120) -> list[float]:
        deadline = time.monotonic() + timeout
        while len(run.records) < after + count and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(run.records) >= after + count, f"{len(run.records)} iterations, not {after + count}"
        return [r["batch_wall_s"] for r in run.records[after: after + count]]

    attacker = None
    try:
        honest = statistics.median(walls(3, 6))  # after the first batches (probation, compiles)
        start = len(run.records)
        attacker = subprocess.Popen([sys.executable, str(Path(__file__).with_name("attackers.py")), "hoard", endpoint, cfg.run_id],
                                    stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        # Measured from the batch after the hoarder's first lease (its start-up is not the attack).
        assert "first_lease" in json.loads(attacker.stdout.readline())
        attacked = statistics.median(walls(len(run.records) + 1, 6))
    finally:
        if attacker is not None:
            out, _ = attacker.communicate("", timeout=30)  # stdin closes: the hoarder reports and leaves
        run.stop.set()
        stop_all(procs)
    report = json.loads(out.strip().splitlines()[-1])
    assert len(report["iterations"]) >= 3 and report["iterations"][0] >= start - 1, report  # the attack was real, in these batches
    print(f"hoarder: honest batch {honest:.3f} s, attacked {attacked:.3f} s, ratio {honest / attacked:.2f}, {report}")
    assert honest / attacked > 0.5, (honest, attacked, report)
