"""A worker survives any responder (issue 13): forged coordinators on a real Zenoh bus, and fuzzed replies.

In the plain profile anyone can declare a run's queryables and publish on its policy key. A forged
coordinator here is a real client session on a loopback router (multicast scouting off) that holds
the run's coordinator token and answers its policy, lease and submit queries with hostile replies;
the worker under test is a real worker process (spawn). For each forgery the worker stays alive,
keeps asking (backing off), its peak resident memory stays bounded, and once the forger is gone
and a real coordinator serves the run, the worker serves it and the run finishes.

The worker's own checks (rollout_worker.worker: read, check_policy, check_lease, lease_cap,
wait_seconds, check_ack, and the Trust that hears pushes) are fuzzed with hypothesis on random and mutated wire
maps of every message a worker receives: they never raise, and what they let through stays inside
the caps.
"""
from __future__ import annotations

import copy
import threading
import time
import uuid
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from props.sampling import FixedGains, SamplingPlan, gains_from_draws, standard_draws
from protocol import Ack, Lease, Policy, ProtocolError, Reject, RunKeys, Submit, Wait, bus, decode
from protocol.codec import MAX_MESSAGE_BYTES, encode_array
from rollout_worker.tasks import TaskSpecError, default_task, make_task
from rollout_worker.trust import SPEC_REFUSAL_S, Act, Answer, Heard, Source, Trust
from rollout_worker.worker import (
    GAIN_LIMIT, MAX_PUSHED, MAX_WAIT_S, Worker, WorkerConfig, check_ack, check_lease, check_policy,
    lease_cap, read, same_policy, start_processes, wait_seconds,
)
from helpers import stop_all
from test_fuzz_bus import _wire_replies, mutated, packable, packed

pytestmark = pytest.mark.timeout(150)

RSS_LIMIT_MB = 600  # measured: a worker peaks near 120 MB, below 400 on its capped heaviest lease; the forged budget case took 2 GB here, 5.6 GB in the issue
LEASES = LeasePolicy(target_s=0.05, first_size=4, max_size=8, min_deadline_s=2.0)
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None)


# ---- the bus side -------------------------------------------------------------------------------------
@pytest.fixture
def router(endpoint):
    """A zenoh router on loopback that outlives forgers and coordinators: everyone joins it as a client."""
    session = bus.open_session(bus.make_config("router", listen=[endpoint]))
    yield endpoint
    session.close()


@pytest.fixture
def spawn():
    """Start one real worker process (spawn) for a config; every one is stopped at teardown, even
    after a failure or a timeout (a pinned worker waits for its coordinator for good)."""
    procs = []

    def start(config: WorkerConfig):
        [proc] = start_processes(config, 1)
        procs.append(proc)
        return proc

    yield start
    stop_all(procs, timeout=0.1)  # SIGTERM: a worker leaves cleanly, exit code 0


def worker_config(endpoint: str, run_id: str, **kw) -> WorkerConfig:
    return WorkerConfig(connect=(endpoint,), run=run_id, worker_id="target", link_lease_ms=1000, **kw)


class Forger:
    """A forged coordinator of `run`: its own session holding the run's coordinator token and
    answering the policy, lease and submit queryables with fixed bytes (submit: a function of the
    decoded submission); it counts what it is asked and keeps the submissions' ranges."""

    def __init__(self, endpoint: str, run: str, *, policy: bytes | None = None, lease: bytes | None = None, submit=None,
                 repeat: int = 1, token: bool = True):
        self.keys = RunKeys(run)
        self.repeat = repeat  # replies to each query (a forger may answer many times, and first)
        self.asked: Counter = Counter()
        self.ranges: list[tuple[int, int]] = []
        self.session = bus.open_session(bus.make_config("client", connect=[endpoint]))
        self.held = [self.session.liveliness().declare_token(self.keys.alive_coordinator)] if token else []
        for key, what, reply in ((self.keys.policy, "policy", policy), (self.keys.lease, "lease", lease), (self.keys.submit, "submit", submit)):
            if reply is not None:
                self.held.append(self.session.declare_queryable(key, self._handler(key, what, reply)))
        self.closed = False

    def _handler(self, key, what, reply):
        def handle(query):
            with query:
                self.asked[what] += 1
                payload = reply
                if what == "submit":
                    sub = decode(query.payload.to_bytes(), Submit)
                    self.ranges.append((sub.start, sub.stop))
                    payload = reply(sub)
                for _ in range(self.repeat):
                    query.reply(key, payload, encoding=bus.MSGPACK)
        return handle

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            for h in reversed(self.held):
                h.undeclare()
            self.session.close()


def peak_rss_mb(pid: int) -> float:
    """The process's peak resident set (VmHWM of /proc/<pid>/status), MB."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM in /proc/<pid>/status")


def wait_until(cond, timeout: float, alive=None) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        if alive is not None and not alive():
            return False
        time.sleep(0.02)
    return cond()


def genuine_config(tmp_path, endpoint: str, run_id: str, **kw) -> RunConfig:
    base = dict(task="quadratic", algorithm="props", M=8, L=2, max_iterations=3, bound_threshold=1e-9, certify_samples=0,
                run_id=run_id, run_dir=str(tmp_path / "run"), connect=(endpoint,), local_workers=0, lease=LEASES, link_lease_ms=1000)
    base.update(kw)
    return RunConfig(**base)


def spec_of(name: str, **params) -> dict:
    spec = default_task(name).spec
    spec["params"].update(params)
    return spec


def policy_bytes(run: str, spec: dict, *, M: int, mu=None, factor=None, it: int = 0) -> bytes:
    task = make_task(spec) if (mu is None or factor is None) else None
    mu0, sigma0 = task.default_policy() if task is not None else (None, None)
    mu = np.asarray(mu0 if mu is None else mu, dtype=np.float64)
    factor = np.asarray(sigma0 if factor is None else factor, dtype=np.float64)
    return Policy(run=run, it=it, job="train", task=spec, algorithm="props", M=M, seed=5, mu=mu, factor=factor, antithetic=False,
                  b=50.0).encode()


def lease_bytes(run: str, start: int, stop: int, it: int = 0) -> bytes:
    return Lease(run=run, it=it, lease=1, start=start, stop=stop, deadline_s=60.0, last=False).encode()


def refuse(code: str):
    return lambda sub: Reject(run=sub.run, it=sub.it, code=code, reason="forged").encode()


def absurd_ack(sub: Submit) -> bytes:
    return Ack(run=sub.run, it=sub.it, lease=sub.lease, accepted=10**12, duplicates=-5).encode()


QUADRATIC = spec_of("quadratic")
# The car's static obstacle set with a start region on an obstacle's centre: the task's own
# validation accepts it (a region inside its bounds), sampling a start then finds none clear.
CAR_COVERED_START = spec_of("car", obstacle_set="car-fig2", start_region=[4.6, 4.6, 0.1, 0.1])
# 1000 s at dt 0.01: 100 000 steps a rollout. Its force noise alone is 2.4 MB a sample: a lease of
# 400 took 1-2 GB before the caps (the issue's 5.6 GB at a larger lease).
QUADROTOR_LONG = spec_of("quadrotor", horizon=1000.0)

CASES = {
    # name: (forger's replies, what must hold of the submissions it saw)
    "wrong_gain_count": (lambda r: dict(policy=policy_bytes(r, QUADRATIC, M=8, mu=np.zeros(3), factor=np.ones(3)),
                                        lease=lease_bytes(r, 0, 4), submit=refuse("unknown_lease")), None),
    "huge_mu_and_sigma": (lambda r: dict(policy=policy_bytes(r, QUADRATIC, M=8, mu=np.full(4, 1e308), factor=np.full(4, 1e308)),
                                         lease=lease_bytes(r, 0, 4), submit=refuse("unknown_lease")), None),
    "simulation_raises": (lambda r: dict(policy=policy_bytes(r, CAR_COVERED_START, M=8), lease=lease_bytes(r, 0, 4),
                                         submit=refuse("unknown_lease")), None),
    "lease_beyond_M": (lambda r: dict(policy=policy_bytes(r, QUADRATIC, M=300), lease=lease_bytes(r, 0, 100_000),
                                      submit=refuse("unknown_lease")), lambda ranges: all(stop <= 300 for _, stop in ranges)),
    "lease_beyond_budget": (lambda r: dict(policy=policy_bytes(r, QUADROTOR_LONG, M=400), lease=lease_bytes(r, 0, 400), submit=absurd_ack),
                            lambda ranges: all(stop - start <= lease_cap(make_task(QUADROTOR_LONG), WorkerConfig()) for start, stop in ranges)),
    "wait_an_hour": (lambda r: dict(policy=policy_bytes(r, QUADRATIC, M=8),
                                    lease=Wait(run=r, it=0, retry_s=3600.0, reason="forged", finished=False).encode()), None),
    # A spec this worker cannot run, served by a forged queryable for less than SPEC_REFUSAL_S: no exit.
    "unrunnable_spec_briefly": (lambda r: dict(policy=policy_bytes(r, {**QUADRATIC, "version": 99}, M=8, mu=np.zeros(4), factor=np.ones(4)),
                                               lease=lease_bytes(r, 0, 4)), None),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_worker_survives_a_forged_coordinator_then_serves_the_real_one(case, router, tmp_path, run_in_thread, spawn):
    run_id = "wh-" + uuid.uuid4().hex[:6]
    replies, ranges_ok = CASES[case]
    forger = Forger(router, run_id, **replies(run_id))
    worker = spawn(worker_config(router, run_id))
    try:
        # The hostile phase: the worker takes the bad input, backs off and asks again (a wait: after
        # MAX_WAIT_S at most), three times at least; a spec it cannot run, less than SPEC_REFUSALS.
        rounds = 2 if case == "unrunnable_spec_briefly" else 3
        what = "policy" if case == "unrunnable_spec_briefly" else "lease"
        asked = wait_until(lambda: forger.asked[what] >= rounds, 60, alive=worker.is_alive)
        assert worker.is_alive(), f"the worker died on the forged input (exit code {worker.exitcode})"
        assert asked, f"the worker stopped asking: {dict(forger.asked)}"
        assert peak_rss_mb(worker.pid) < RSS_LIMIT_MB, f"peak RSS {peak_rss_mb(worker.pid):.0f} MB"
        forger.close()
        if ranges_ok is not None:
            assert ranges_ok(forger.ranges), f"the worker simulated outside the caps: {forger.ranges}"
        run = run_in_thread(genuine_config(tmp_path, router, run_id))
        final = run.join(90)
        assert final["stopped_by"]["max_iterations"] and [r["leases"]["accepted"] for r in run.records] == [8, 16, 24]
        assert worker.is_alive()
        peak = peak_rss_mb(worker.pid)
        assert peak < RSS_LIMIT_MB, f"peak RSS {peak:.0f} MB"
    finally:
        forger.close()
    stop_all([worker], timeout=0.1)  # pinned, it would wait for its coordinator: SIGTERM, a clean exit
    assert worker.exitcode == 0


def test_a_forged_finished_beside_the_coordinator_does_not_send_a_worker_away(router, tmp_path, run_in_thread, spawn):
    """Plain profile, a forger answering every lease request first (three times) with `wait
    finished`: a worker that leaves when its run is done (exit_when_done) must not take the forgery
    for the end while the coordinator answers with work. Alone on the run, an early leave would
    stall it (no other worker)."""
    run_id = "wh-" + uuid.uuid4().hex[:6]
    run = run_in_thread(genuine_config(tmp_path, router, run_id, max_iterations=20))
    # The coordinator answers (with only a forger on the bus, nobody can tell it from the run's end).
    assert wait_until(lambda: run.coordinator is not None and run.coordinator.phase == "collect", 30)
    forger = Forger(router, run_id, lease=Wait(run=run_id, it=0, retry_s=0.0, reason="forged", finished=True).encode(),
                    repeat=3, token=False)
    try:
        worker = spawn(worker_config(router, run_id, exit_when_done=True))
        final = run.join(90)
        assert final["stopped_by"]["max_iterations"] and run.records[-1]["leases"]["accepted"] == 8 * 20
        assert forger.asked["lease"] >= 20  # it heard the forgery all along
    finally:
        forger.close()
    worker.join(15)
    assert worker.exitcode == 0  # it left when the run really finished


@pytest.mark.timeout(300)  # 80 iterations of forged replies: 105-115 s in CI, past 120 on a loaded one
def test_a_forged_unrunnable_spec_beside_the_coordinator_does_not_make_a_worker_exit(router, tmp_path, run_in_thread, spawn):
    """Plain profile, for longer than SPEC_REFUSAL_S, a forger pushes the coordinator's current
    iteration with a spec no worker can run (so the worker asks the queryable) and answers every
    policy query first, three times, with the same: the coordinator's runnable policy is among the
    replies, so the worker serves it and never exits with EXIT_SPEC_REFUSED (before: the first
    reply was taken, refused three times over 5 s, and the worker left)."""
    run_id = "wh-" + uuid.uuid4().hex[:6]
    k = RunKeys(run_id)
    # The run goes on until its only worker has served it beyond twice SPEC_REFUSAL_S, however fast the
    # machine (a fixed 30 iterations lasted 9.99 s in one CI run, short of the 10 s it needs).
    run = run_in_thread(genuine_config(tmp_path, router, run_id, max_iterations=100_000, task_params={"work": 20000}))
    assert wait_until(lambda: run.coordinator is not None and run.coordinator.phase == "collect", 30)
    forger = bus.open_session(bus.make_config("client", connect=[router]))
    publisher = bus.publisher(forger, k.policy, bus.MSGPACK)
    asked, stop = Counter(), threading.Event()

    def bad_policy() -> bytes:
        genuine = run.coordinator.current.policy
        return Policy(**{**{f: getattr(genuine, f) for f in Policy.FIELDS}, "task": {**genuine.task, "version": 99}}).encode()

    def answer(query):
        with query:
            asked["policy"] += 1
            for _ in range(3):
                query.reply(k.policy, bad_policy(), encoding=bus.MSGPACK)

    def push():
        while not stop.is_set():
            publisher.put(bad_policy())
            stop.wait(0.02)

    queryable = forger.declare_queryable(k.policy, answer)
    pusher = threading.Thread(target=push, daemon=True)
    pusher.start()
    try:
        worker = spawn(worker_config(router, run_id))
        beyond = time.monotonic() + 2 * SPEC_REFUSAL_S
        wait_until(lambda: time.monotonic() > beyond, 3 * SPEC_REFUSAL_S)
        served = len(run.records)
        # Batches completed after the refusal period: the worker (the run's only one) still serves.
        assert wait_until(lambda: len(run.records) >= served + 3 or not worker.is_alive(), 240)
        assert worker.is_alive(), f"the worker exited (status {worker.exitcode})"
        run.stop.set()
        final = run.join(60)
        assert final["interrupted"] and asked["policy"] >= 3
    finally:
        stop.set()
        pusher.join(5)
        queryable.undeclare()
        publisher.undeclare()
        forger.close()


@pytest.mark.parametrize("forgery", ["gains", "spec"])
def test_a_forged_push_of_the_next_iterations_does_not_freeze_the_run(forgery, router, tmp_path, run_in_thread, spawn):
    """A forger publishes, all along, policies of the run's next iterations: other gains (every
    result drawn from them is refused forged_gains), or a spec no worker can run. Pushes are hints:
    contradicted, or refused at the submit, the policy is asked of the queryable, and the run ends
    (before: the forged push won, the genuine one of its iteration was ignored, the run froze)."""
    run_id = "wp-" + uuid.uuid4().hex[:6]
    # Slow rollouts (work): iteration 0 lasts long enough (~0.5 s) for the forged pushes to come first.
    cfg = genuine_config(tmp_path, router, run_id, task_params={"work": 20_000})
    run = run_in_thread(cfg)
    k = RunKeys(run_id)
    forger = bus.open_session(bus.make_config("client", connect=[router]))
    publisher = bus.publisher(forger, k.policy, bus.MSGPACK)
    stop = threading.Event()
    pusher = None
    try:
        assert wait_until(lambda: (bus.request(forger, k.policy, b"", 1.0) or (False,))[0], 30)
        genuine = decode(bus.request(forger, k.policy, b"", 5.0)[1], Policy)
        forged = []
        for it in range(1, cfg.max_iterations):
            fields = {f: getattr(genuine, f) for f in Policy.FIELDS}
            fields["it"] = it
            if forgery == "gains":
                fields["mu"] = genuine.mu + 0.5
            else:
                fields["task"] = {**genuine.task, "version": 99}
            forged.append(Policy(**fields).encode())

        def push():
            while not stop.is_set():
                for raw in forged:
                    publisher.put(raw)
                stop.wait(0.05)

        pusher = threading.Thread(target=push, daemon=True)
        pusher.start()
        worker = spawn(worker_config(router, run_id))
        final = run.join(45)
        assert final["stopped_by"]["max_iterations"] and [r["leases"]["accepted"] for r in run.records] == [8, 16, 24]
        assert worker.is_alive()
        assert peak_rss_mb(worker.pid) < RSS_LIMIT_MB
    finally:
        stop.set()
        if pusher is not None:
            pusher.join(5)
        publisher.undeclare()
        forger.close()
    stop_all([worker], timeout=0.1)
    assert worker.exitcode == 0


def test_a_lease_beyond_the_workers_caps_is_served_in_parts(router, tmp_path, run_in_thread, spawn):
    """A lease larger than the worker's caps is simulated up to them and submitted as a sub-range;
    the real coordinator takes it and leases the rest again: the run ends, no lease expired."""
    run_id = "wc-" + uuid.uuid4().hex[:6]
    cfg = genuine_config(tmp_path, router, run_id, M=40, lease=LeasePolicy(target_s=10.0, first_size=40, max_size=40, min_deadline_s=5.0))
    run = run_in_thread(cfg)
    worker = spawn(worker_config(router, run_id, max_lease_samples=6))
    final = run.join(60)
    assert final["stopped_by"]["max_iterations"] and [r["leases"]["accepted"] for r in run.records] == [40, 80, 120]
    leases = run.records[-1]["leases"]
    assert leases["issued"] >= 3 * 7 and leases["expired"] == 0, leases  # 40 samples in parts of 6 at most
    stop_all([worker], timeout=0.1)
    assert worker.exitcode == 0


def test_a_worker_warmed_up_on_the_runs_task_serves_it(router, tmp_path, run_in_thread):
    """Local workers warm up on the run's task (WorkerConfig.warm_up): the task built then carries
    its lease cap too, so the run's policy of that very spec is served, not refused as too costly."""
    run_id = "ww-" + uuid.uuid4().hex[:6]
    run = run_in_thread(genuine_config(tmp_path, router, run_id))
    worker = Worker(worker_config(router, run_id, warm_up="quadratic", exit_when_done=True))
    thread = threading.Thread(target=worker.run, daemon=True)
    thread.start()
    try:
        final = run.join(60)
        thread.join(20)
    finally:
        worker.stop.set()
    assert final["stopped_by"]["max_iterations"] and worker.stats["samples"] == 24 and worker.stats["distrusted"] == 0


# ---- the worker's checks, fuzzed -------------------------------------------------------------------------
RUN = "r"  # the run of _wire_replies
TASK = make_task(_wire_replies()["policy"]["task"])  # quadratic, n = 4
CONFIG = WorkerConfig()
TYPES = {"lease": (Lease, Wait, Reject), "wait": (Lease, Wait, Reject), "reject": (Lease, Wait, Reject), "ack": (Ack, Reject),
         "policy": (Policy,), "policy_full": (Policy,)}


HOSTILE_INTS = st.one_of(st.integers(-2, 10), st.integers(290, 310), st.integers(0, 200_000), st.sampled_from([99_999, 100_000, 100_001, 2**31, 2**63 - 1, 2**64 - 1]))
HOSTILE_FLOATS = st.one_of(st.floats(-10.0, 10.0), st.floats(0, 7200), st.sampled_from([1e308, -1e308, 3600.0, 3600.5, 5e-324, -0.0, GAIN_LIMIT]))
HOSTILE_GAINS = st.sampled_from([1e308, -1e308, GAIN_LIMIT, -GAIN_LIMIT, GAIN_LIMIT * 1.0001, 1e-300, 3.0, -0.5])


@st.composite
def hostile_maps(draw):
    """A worker-bound wire map: one of _wire_replies with plausible but hostile values of the right
    types (huge gains, another gain count, leases beyond M, waits of an hour, absurd counts),
    mutated like any input, or both."""
    name, base = draw(st.sampled_from(sorted(_wire_replies().items())))
    obj = copy.deepcopy(base)
    how = draw(st.sampled_from(["numbers", "numbers", "numbers", "mutated", "both"]))
    if how in ("numbers", "both"):
        for field in draw(st.lists(st.sampled_from(sorted(set(obj) - {"v", "type", "run", "task"})), min_size=1, max_size=3)):
            value = obj[field]
            if isinstance(value, dict) and value.get("dtype") == "<f8":
                a = np.frombuffer(value["data"], "<f8").reshape(value["shape"]).copy()
                a[...] = np.tril(np.full(a.shape, draw(HOSTILE_GAINS))) if a.ndim == 2 else draw(HOSTILE_GAINS)
                if a.ndim == 1 and draw(st.booleans()):
                    a = np.full(draw(st.integers(1, 9)), a[0])
                obj[field] = encode_array(a)
            elif isinstance(value, bool):
                obj[field] = draw(st.booleans())
            elif isinstance(value, int):
                obj[field] = draw(HOSTILE_INTS)
            elif isinstance(value, float):
                obj[field] = draw(HOSTILE_FLOATS)
    if name == "policy" and draw(st.integers(0, 3)) == 0:  # another gain count than the task's, consistently
        m = draw(st.integers(1, 9))
        obj["mu"], obj["factor"] = encode_array(np.full(m, draw(HOSTILE_GAINS))), encode_array(np.full(m, abs(draw(HOSTILE_GAINS))))
    if how in ("mutated", "both"):
        obj = draw(mutated(obj))
    return name, obj


def test_the_checks_refuse_each_forgery_of_the_issue():
    p = decode(packed(_wire_replies()["policy"]), Policy)
    fields = {f: getattr(p, f) for f in Policy.FIELDS}
    assert check_policy(p, TASK) is None
    assert "gains" in check_policy(Policy(**{**fields, "mu": np.zeros(3), "factor": np.ones(3)}), TASK)
    assert "|value|" in check_policy(Policy(**{**fields, "mu": np.full(4, 1e308), "factor": np.full(4, 1e308)}), TASK)
    assert check_lease(Lease(run=RUN, it=2, lease=1, start=0, stop=300, deadline_s=1.0), p) is None  # M = 300
    assert "inside the batch" in check_lease(Lease(run=RUN, it=2, lease=1, start=0, stop=100_000, deadline_s=1.0), p)
    assert check_lease(Lease(run=RUN, it=3, lease=1, start=0, stop=4, deadline_s=1.0), p) is not None
    assert wait_seconds(Wait(run=RUN, it=2, retry_s=3600.0, reason="", finished=False)) == MAX_WAIT_S
    heavy = make_task(QUADROTOR_LONG)
    assert lease_cap(heavy, CONFIG) == 40  # 4 M rollout steps (and 256 MiB at 64 bytes a step) at 100 000 steps a rollout
    assert lease_cap(heavy, WorkerConfig(max_lease_rollout_steps=99_999)) == 0  # not even one rollout: the spec is refused
    sub = Submit(run=RUN, it=2, lease=5, worker="w", start=0, stop=4, xi=np.zeros((4, 4)), costs=np.zeros(4), collided=np.zeros(4, bool), sim_s=0.0)
    assert check_ack(Ack(run=RUN, it=2, lease=5, accepted=3, duplicates=1), sub) is None
    assert check_ack(Ack(run=RUN, it=2, lease=5, accepted=10**12, duplicates=0), sub) is not None
    assert check_ack(Ack(run=RUN, it=2, lease=6, accepted=1, duplicates=0), sub) is not None


@FUZZ
@given(raw=st.binary(max_size=2000))
def test_read_refuses_random_bytes_with_protocol_error_only(raw):
    for types in set(TYPES.values()):
        try:
            read(raw, RUN, *types)
        except ProtocolError:
            pass


@settings(FUZZ, max_examples=1000)
@given(data=st.data())
def test_what_the_checks_let_through_stays_inside_the_caps(data):
    name, obj = data.draw(hostile_maps())
    assume(packable(obj))
    raw = packed(obj)
    if data.draw(st.integers(0, 9)) == 0:
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    try:
        msg = read(raw, RUN, *TYPES[name], limit=1 << 20)
    except ProtocolError as e:
        event(f"refused: {e.code}")
        return
    event(f"read: {msg.TYPE}")
    if isinstance(msg, Wait):
        assert 0.0 <= wait_seconds(msg) <= MAX_WAIT_S
    elif isinstance(msg, Lease):
        policy = decode(packed(_wire_replies()["policy"]), Policy)
        if check_lease(msg, policy) is None:
            event("lease let through")
            assert 0 <= msg.start < msg.stop <= policy.M and msg.it == policy.it
            stop = min(msg.stop, msg.start + lease_cap(TASK, CONFIG))
            assert 0 < stop - msg.start <= CONFIG.max_lease_samples
    elif isinstance(msg, Ack):
        sub = Submit(run=RUN, it=2, lease=5, worker="w", start=0, stop=40, xi=np.zeros((40, 4)), costs=np.zeros(40),
                     collided=np.zeros(40, bool), sim_s=0.0)
        if check_ack(msg, sub) is None:
            event("ack let through")
            assert 0 <= msg.accepted and 0 <= msg.duplicates and msg.accepted + msg.duplicates <= 40
    elif isinstance(msg, Policy):
        try:
            task = make_task(msg.task)
        except TaskSpecError:
            return
        why = check_policy(msg, task)
        event("policy let through" if why is None else f"policy refused: {why.split(' ')[0]} {why.split(' ')[1]}")
        if why is None:
            # What the worker then does with it (PolicyKeeper.install, RunServer._work): draw gains and simulate, without an exception.
            plan = FixedGains(msg.mu) if msg.job == "certify/gains" else SamplingPlan(msg.mu, msg.factor, msg.antithetic)
            idx = np.arange(min(4, msg.M))
            xi = gains_from_draws(plan, standard_draws(msg.seed, msg.it, idx, plan.n, plan.antithetic, msg.purpose))
            assert np.all(np.isfinite(xi)) and np.all(np.abs(xi) < 1e9)
            result = task.simulate(xi, np.arange(idx.size, dtype=np.uint64))
            assert np.all((0 <= result.costs) & (result.costs <= task.cost_bound))


@FUZZ
@given(n=st.integers(1, 64), steps=st.sampled_from([1, 500, 1500, 100_000]), work=st.integers(0, 10**7),
       samples=st.integers(1, 200_000), rollout_steps=st.integers(1, 10**9), memory=st.integers(1, 1 << 34))
def test_lease_cap_keeps_time_memory_and_the_submission_inside_the_budget(n, steps, work, samples, rollout_steps, memory):
    # The budget is what the task declares a rollout costs: the quadratic's busy loop (work) counts too.
    if steps == 1:
        task = make_task(spec_of("quadratic", n=n, work=work))
    else:
        task = make_task(spec_of("car", horizon=steps * 0.02))
    assume(task.n_steps == steps)
    config = WorkerConfig(max_lease_samples=samples, max_lease_rollout_steps=rollout_steps, max_lease_bytes=memory)
    cap = lease_cap(task, config)
    assert 0 <= cap <= samples
    assert cap * task.work_per_rollout <= rollout_steps and cap * task.bytes_per_rollout <= memory
    assert task.work_per_rollout >= steps + (work if steps == 1 else 0)
    assert cap * (8 * task.n + 9) + 4096 <= MAX_MESSAGE_BYTES  # its submission fits one message


def test_a_submission_of_a_full_capped_lease_fits_a_message():
    for n in (1, 4, 9, 64):
        task = make_task(spec_of("quadratic", n=n))
        cap = lease_cap(task, WorkerConfig(max_lease_samples=10**6))
        sub = Submit(run="x" * 64, it=2**63, lease=2**63, worker="w" * 64, start=99_000 - cap, stop=99_000, xi=np.zeros((cap, n)),
                     costs=np.zeros(cap), collided=np.zeros(cap, bool), sim_s=1e300)
        assert len(sub.encode()) <= MAX_MESSAGE_BYTES


def _plan(policy: Policy) -> SamplingPlan:
    return SamplingPlan(policy.mu, policy.factor, policy.antithetic)


@FUZZ
@given(data=st.data())
def test_pushed_policies_never_raise_and_stay_bounded(data):
    trust = Trust(RUN)
    base = _wire_replies()["policy"]
    for _ in range(data.draw(st.integers(1, 12))):
        kind = data.draw(st.sampled_from(["genuine", "other_it", "other_gains", "mutated", "bytes"]))
        obj = copy.deepcopy(base)
        if kind == "other_it":
            obj["it"] = data.draw(st.integers(0, 2**64 - 1))
        elif kind == "other_gains":
            obj["mu"] = {"dtype": "<f8", "shape": [4], "data": np.full(4, data.draw(st.floats(-1e308, 1e308))).tobytes()}
        elif kind == "mutated":
            obj = data.draw(mutated(obj))
        if kind == "bytes":
            raw = data.draw(st.binary(max_size=300))
        else:
            assume(packable(obj))
            raw = packed(obj)
        heard = trust.hear_push(raw)
        assert isinstance(heard.heard, Heard)
        assert len(trust.pending()) <= MAX_PUSHED
        assert trust.belief is None  # a push never installs a policy by itself


def test_a_push_contradicting_another_or_the_believed_policy_sends_the_worker_to_the_queryable():
    genuine = packed(_wire_replies()["policy"])
    forged_obj = _wire_replies()["policy"]
    forged_obj["mu"] = {"dtype": "<f8", "shape": [4], "data": (np.arange(4.0) + 0.5).tobytes()}
    forged = packed(forged_obj)
    # Forged first, genuine later (the issue's freeze): neither is trusted, the queryable decides.
    trust = Trust(RUN)
    assert trust.hear_push(forged).heard is Heard.NEW
    step = trust.next_step(2)
    assert step.act is Act.TAKE_PUSH and same_policy(step.push, decode(forged, Policy))
    assert trust.hear_push(genuine).heard is Heard.CONTRADICTS and trust.next_step(2).act is Act.ASK
    assert not trust.hear_push(genuine).heard.wakes and trust.next_step(2).act is Act.ASK  # it stays in doubt
    # A push that contradicts the believed policy of its iteration does not replace it: doubt, ask again.
    trust = Trust(RUN)
    assert trust.hear_push(genuine).heard.wakes and not trust.hear_push(genuine).heard.wakes  # the same push again is nothing new
    believed = decode(genuine, Policy)
    trust.believe(believed, _plan(believed), Source.PUSH)
    assert trust.next_step(2).act is Act.WORK
    assert trust.hear_push(forged).heard is Heard.CONTRADICTS
    step = trust.next_step(2)
    assert step.act is Act.ASK and same_policy(step.doubted, believed)
    assert trust.belief is not None and same_policy(trust.belief.policy, believed)
    # ... unless the queryable confirmed the believed one: then pushes of that iteration no longer count.
    assert trust.answered(step, decode(genuine, Policy)) is Answer.CONFIRMED and trust.belief.source is Source.CONFIRMED
    assert not trust.hear_push(forged).heard.wakes and trust.next_step(2).act is Act.WORK


def test_the_queryable_answering_two_policies_for_a_doubted_one_is_trusted_for_neither():
    genuine = decode(packed(_wire_replies()["policy"]), Policy)
    forged_obj = _wire_replies()["policy"]
    forged_obj["mu"] = {"dtype": "<f8", "shape": [4], "data": (np.arange(4.0) + 0.5).tobytes()}
    forged = packed(forged_obj)
    trust = Trust(RUN)
    trust.believe(genuine, _plan(genuine), Source.QUERY)
    assert trust.hear_push(forged).heard is Heard.CONTRADICTS
    step = trust.next_step(2)
    assert trust.answered(step, decode(forged, Policy)) is Answer.TWO_POLICIES
    trust.forget(2)  # what the worker then does: the queryable is asked afresh
    assert trust.belief is None and trust.next_step(2).act is Act.ASK
    assert trust.answered(trust.next_step(3), genuine) is Answer.OTHER_ITERATION


def test_a_spec_the_queryable_keeps_serving_is_refused_only_after_the_streak():
    trust = Trust(RUN)
    assert [trust.refused("spec", t).final for t in (0.0, 1.0, SPEC_REFUSAL_S - 0.1)] == [False, False, False]
    assert trust.refused("spec", SPEC_REFUSAL_S).final  # the fourth time, SPEC_REFUSAL_S after the first
    assert not trust.refused("another spec", SPEC_REFUSAL_S + 1).final  # another spec starts a new streak
    trust.ran()
    assert trust.refused("spec", 100.0).count == 1


def test_a_forged_push_of_many_iterations_keeps_the_nearest():
    trust = Trust(RUN)
    for it in range(100, 0, -1):
        obj = _wire_replies()["policy"]
        obj["it"] = it
        trust.hear_push(packed(obj))
    assert trust.pending() == list(range(1, MAX_PUSHED + 1))
    assert trust.hear_push(b"\x00" * (1 << 20)).heard is Heard.UNREADABLE  # oversized: refused before decoding


def test_standard_draws_stay_small_enough_for_the_gain_limit():
    # GAIN_LIMIT's reasoning: |z| < 8.7, so |xi| <= 1e6 (1 + 64 x 8.7) stays finite when squared and summed.
    z = standard_draws(1, 0, np.arange(200_000), 64)
    assert np.max(np.abs(z)) < 8.7
    xi = GAIN_LIMIT + np.einsum("ij,bj->bi", np.full((64, 64), GAIN_LIMIT), np.full((1, 64), 8.7))
    assert np.isfinite(np.sum(xi**2))
