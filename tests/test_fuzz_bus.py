"""Hostile input against a live coordinator on a real Zenoh bus, and the decoders a worker relies on.

A hostile client (a plain client session: no project code on its side but the encoder) sends
malformed, truncated, oversized, non-finite, wrong-version, wrong-type, wrong-run, wrong-iteration
and forged messages (gains that do not match their seed, costs above b, lease ids never issued) to
every queryable the coordinator declares (lease, submit, policy, status), churns liveliness tokens
under the workers' key, and floods the bus while a real worker serves the run. For every message:

- exactly one reply comes back; a refusal is a query *error* reply whose payload is a Reject with the
  code the input deserves (the oracle: the reference decoder of protocol/, then the semantic checks of
  docs/protocol.md in their documented order);
- the refusal is counted (coordinator.state.rejected, the progress `rejected`, the status `rejected`) and
  published as an `input_rejected` event (on the bus and in events.jsonl);
- the coordinator's state does not move (lease book, filled samples, counters);
- the run ends exactly where the undisturbed run with the same seed ends.

The worker side is fuzzed without a fake responder: any bytes or mutated messages given to the
decoders the worker calls either raise ProtocolError or yield a message the worker can use as is.
"""
from __future__ import annotations

import copy
import json
import random
import threading
import time
import uuid
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from props.sampling import SamplingPlan, draw_gains
from protocol import Ack, Lease, LeaseRequest, Policy, ProtocolError, Reject, RunKeys, Submit, Wait, bus, decode
from protocol.codec import MAX_MESSAGE_BYTES, MAX_STR, SCHEMA_VERSION, encode_array
from protocol.records import decode_record
from rollout_worker.worker import WorkerConfig, start_processes
from helpers import RunInThread, free_port, policies, stop_all

pytestmark = pytest.mark.timeout(180)

SEED, M, L, ITERATIONS = 31, 24, 3, 4
LEASES = LeasePolicy(target_s=0.05, first_size=4, max_size=8, min_deadline_s=2.0)
BUS = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large], database=None)
LOCAL = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None)


def run_config(tmp: Path, endpoint: str, run_id: str, **kw) -> RunConfig:
    base = dict(task="quadratic", algorithm="props", M=M, L=L, seed=SEED, max_iterations=ITERATIONS, bound_threshold=1e-9,
                run_id=run_id, run_dir=str(tmp / "run"), listen=(endpoint,), local_workers=0, lease=LEASES, link_lease_ms=1000)
    base.update(kw)
    return RunConfig(**base)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = run_config(tmp_path_factory.mktemp("reference"), ep, "z-" + uuid.uuid4().hex[:6])
    run = RunInThread(cfg)
    procs = start_processes(WorkerConfig(connect=(ep,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    final = run.join(90)
    stop_all(procs)
    return {"policies": policies(run.records), "mu": final["mu"], "factor": final["factor"]}


# ---- the hostile side --------------------------------------------------------------------------------
def ask(session, key: str, payload, timeout: float = 5.0, attachment=None) -> list[tuple[bool, bytes]]:
    """Every reply to one query (target ALL, consolidation NONE): (ok, payload) each."""
    kw = {} if attachment is None else {"attachment": attachment}
    if payload is not None:
        kw["payload"] = payload
    out = []
    for reply in session.get(key, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout,
                             congestion_control=zenoh.CongestionControl.BLOCK, **kw):
        if reply.ok is not None:
            out.append((True, reply.ok.payload.to_bytes()))
        else:
            out.append((False, reply.err.payload.to_bytes()))
    return out


class Live:
    """A run under attack: its coordinator (inspectable), a hostile session and what it has sent."""

    def __init__(self, tmp: Path):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.run_id = "z-" + uuid.uuid4().hex[:6]
        self.keys = RunKeys(self.run_id)
        self.cfg = run_config(tmp, self.endpoint, self.run_id, task_params={"work": 20_000})  # slower rollouts: a longer flood
        self.run = RunInThread(self.cfg)
        self.session = bus.open_session(bus.make_config("client", connect=[self.endpoint]))
        self.refused: Counter = Counter()  # refusals the hostile side caused and saw, by code
        self.stale = 0
        self.events: list[dict] = []
        self._sub = self.session.declare_subscriber(self.keys.events, lambda s: self.events.append(json.loads(s.payload.to_bytes())))
        deadline = time.monotonic() + 30
        self.policy = None
        while self.policy is None and time.monotonic() < deadline:
            got = ask(self.session, self.keys.policy, None, timeout=1.0)
            if got and got[0][0]:
                self.policy = decode(got[0][1], Policy)
            else:
                time.sleep(0.05)
        assert self.policy is not None and self.policy.it == 0
        self.plan = SamplingPlan(self.policy.mu, self.policy.factor, self.policy.antithetic)
        self.b = self.policy.b
        # Two genuine leases, held by the hostile side and never honestly submitted: forgeries need them.
        self.leases: dict[int, Lease] = {}
        self.holders: dict[int, str] = {}  # a lease is accepted from its holder only
        # Work goes only to ids with a liveliness token on the bus: the hostile side declares theirs.
        self.tokens = [self.session.liveliness().declare_token(self.keys.alive_worker(w)) for w in ("hostile-a", "hostile-b")]
        while not {"hostile-a", "hostile-b"} <= self.coordinator.workers and time.monotonic() < deadline:
            time.sleep(0.01)
        for who in ("hostile-a", "hostile-b"):
            got = ask(self.session, self.keys.lease, LeaseRequest(run=self.run_id, it=0, worker=who, rate=0.0).encode())
            lease = decode(got[0][1], Lease)
            self.leases[lease.lease] = lease
            self.holders[lease.lease] = who

    @property
    def coordinator(self):
        return self.run.coordinator

    def close(self):
        self._sub.undeclare()
        self.session.close()

    # the coordinator's state, as far as input could touch it (lease expiry may move `expired`)
    def snapshot(self):
        c = self.coordinator
        with c.lock:
            cur = c.current
            b = cur.book
            counts = {k: v for k, v in b.counts.items() if k != "expired"}
            return (c.phase, cur.it, b.next_id, b.filled.tobytes(), b.costs.tobytes(), b.xi.tobytes(), b.collided.tobytes(),
                    tuple(sorted(counts.items())), tuple(sorted(c.workers)), id(c.alg_state), len(c.replay))

    def genuine_submit(self, lease_id: int | None = None, **override) -> dict:
        """The wire map of an honest-looking submission for a hostile lease: true gains, costs from `override`."""
        lease = self.leases[lease_id or min(self.leases)]
        idx = np.arange(lease.start, lease.stop)
        xi = draw_gains(self.plan, SEED, lease.it, idx)
        fields = dict(run=self.run_id, it=lease.it, lease=lease.lease, worker=self.holders[lease.lease], start=lease.start,
                      stop=lease.stop, xi=xi, costs=np.full(idx.size, self.b + 1.0), collided=np.zeros(idx.size, bool), sim_s=0.01,
                      key=lease.key)
        fields.update(override)
        return Submit(**fields).to_wire()

    def expected_submit(self, raw: bytes) -> str:
        """What the coordinator must answer to a submission in iteration 0 with no honest worker around."""
        try:
            msg = decode(raw, Submit)
        except ProtocolError as e:
            return e.code
        if msg.run != self.run_id:
            return "wrong_run"
        if msg.it > 0:
            return "wrong_iteration"
        lease = self.leases.get(msg.lease)
        if lease is None or not (lease.start <= msg.start and msg.stop <= lease.stop):
            return "unknown_lease"
        if msg.worker != self.holders[msg.lease] or msg.key != lease.key:
            return "not_holder"
        if msg.xi.shape[1] != self.plan.n:
            return "bad_shape"
        if not np.allclose(msg.xi, draw_gains(self.plan, SEED, msg.it, np.arange(msg.start, msg.stop)), rtol=1e-9, atol=1e-12):
            return "forged_gains"
        if np.any(msg.costs < 0) or np.any(msg.costs > self.b):
            return "cost_out_of_bound"
        if np.any(msg.costs[msg.collided] != self.b):
            return "collision_below_b"
        return "accepted"

    def expected_lease(self, raw: bytes) -> str:
        try:
            msg = decode(raw, LeaseRequest)
        except ProtocolError as e:
            return e.code
        return "wrong_run" if msg.run != self.run_id else "granted"

    def refuse(self, key: str, raw, code: str, attachment=None) -> Reject:
        """Send `raw` to `key`; assert one error reply carrying Reject(code), counted, state unchanged."""
        c = self.coordinator
        before_state, before = self.snapshot(), c.state.rejected[code]
        replies = ask(self.session, key, raw, attachment=attachment)
        assert len(replies) == 1, f"{len(replies)} replies to one query on {key}"
        ok, payload = replies[0]
        assert not ok, f"expected a refusal ({code}), got a normal reply"
        assert len(payload) < 8192, f"a Reject of {len(payload)} bytes"
        reject = decode(payload, Reject)
        assert reject.code == code, (reject.code, code, reject.reason)
        assert reject.run == self.run_id and len(reject.reason.encode()) <= MAX_STR
        assert c.state.rejected[code] == before + 1
        assert self.snapshot() == before_state
        self.refused[code] += 1
        return reject


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    live = Live(tmp_path_factory.mktemp("live"))
    yield live
    live.run.stop.set()
    live.run.thread.join(15)
    live.close()


# ---- strategies ----------------------------------------------------------------------------------------
scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12), st.binary(max_size=32),
)
values = st.recursive(scalars, lambda c: st.one_of(st.lists(c, max_size=4), st.dictionaries(st.text(max_size=6), c, max_size=3)), max_leaves=6)
array_dtypes = st.sampled_from(["<f8", "<i8", "<u8", "|u1", ">f8", "<f4", "f8", "", "<f8\x00"])


@st.composite
def mutated(draw, base: dict) -> dict:
    """1-3 edits of a wire map: a field replaced, dropped or added, or an array's dtype/shape/data bent."""
    obj = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        arrays = [k for k, v in obj.items() if isinstance(v, dict) and set(v) == {"dtype", "shape", "data"}]
        kind = draw(st.sampled_from(["replace", "delete", "add", "array"] if arrays else ["replace", "delete", "add"]))
        if kind == "replace" and obj:
            obj[draw(st.sampled_from(sorted(obj)))] = draw(values)
        elif kind == "delete" and obj:
            obj.pop(draw(st.sampled_from(sorted(obj))))
        elif kind == "add":
            obj[draw(st.text(min_size=1, max_size=8))] = draw(values)
        elif kind == "array":
            a = obj[draw(st.sampled_from(arrays))]
            part = draw(st.sampled_from(["dtype", "shape", "data", "nan"]))
            if part == "dtype":
                a["dtype"] = draw(array_dtypes)
            elif part == "shape":
                a["shape"] = draw(st.lists(st.integers(-2, 2**21), max_size=3))
            elif part == "data":
                data = a["data"]
                a["data"] = draw(st.sampled_from([data[:-1], data + b"\0", data[: len(data) // 2], b"", data * 2]))
            elif a["dtype"] == "<f8" and isinstance(a["data"], bytes) and a["data"] and len(a["data"]) % 8 == 0:
                vals = np.frombuffer(a["data"], "<f8").copy()
                vals[draw(st.integers(0, vals.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
                a["data"] = vals.tobytes()
    return obj


def packed(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def packable(obj) -> bool:
    try:
        packed(obj)
        return True
    except (OverflowError, ValueError, TypeError):
        return False


# ---- the submit queryable -------------------------------------------------------------------------------
@BUS
@given(raw=st.binary(max_size=3000))
def test_submit_refuses_random_bytes(live, raw):
    code = live.expected_submit(raw)
    live.refuse(live.keys.submit, raw, code)


@BUS
@given(data=st.data())
def test_submit_refuses_truncated_messages(live, data):
    raw = packed(live.genuine_submit())
    raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    live.refuse(live.keys.submit, raw, live.expected_submit(raw))


@BUS
@given(data=st.data())
def test_submit_refuses_mutated_messages(live, data):
    base = live.genuine_submit(data.draw(st.sampled_from(sorted(live.leases))))
    obj = data.draw(mutated(base))
    assume(packable(obj))
    raw = packed(obj)
    code = live.expected_submit(raw)
    assume(code != "accepted")  # an honest-looking result with plausible costs is not hostile input
    live.refuse(live.keys.submit, raw, code)


@BUS
@given(data=st.data())
def test_submit_refuses_forgeries_with_the_matching_code(live, data):
    lid = data.draw(st.sampled_from(sorted(live.leases)))
    lease = live.leases[lid]
    k, n = lease.stop - lease.start, live.plan.n
    true_xi = draw_gains(live.plan, SEED, 0, np.arange(lease.start, lease.stop))
    good_costs = np.full(k, live.b / 2)
    kind = data.draw(st.sampled_from(["version", "run", "iteration", "lease", "range", "gains", "cost", "nonfinite", "columns", "type"]))
    if kind == "version":
        obj = live.genuine_submit(lid)
        obj["v"] = data.draw(st.one_of(st.integers(-5, 2**63).filter(lambda v: v != SCHEMA_VERSION), st.text(max_size=5), st.none(),
                                       st.floats().filter(lambda v: v != SCHEMA_VERSION)))
        code = "wrong_version"
    elif kind == "run":
        other = data.draw(st.from_regex(r"\A[A-Za-z0-9_-]{1,64}\Z").filter(lambda r: r != live.run_id))
        obj, code = live.genuine_submit(lid, run=other, costs=good_costs), "wrong_run"
    elif kind == "iteration":
        obj, code = live.genuine_submit(lid, it=data.draw(st.integers(1, 2**64 - 1)), costs=good_costs), "wrong_iteration"
    elif kind == "lease":
        never = data.draw(st.integers(-(2**63), 2**64 - 1).filter(lambda i: i not in live.leases))
        obj, code = live.genuine_submit(lid, lease=never, costs=good_costs), "unknown_lease"
    elif kind == "range":  # a genuine lease id with indices it does not cover
        shift = data.draw(st.integers(1, M))
        s0 = lease.start + shift
        xi = draw_gains(live.plan, SEED, 0, np.arange(s0, s0 + k))
        obj, code = live.genuine_submit(lid, start=s0, stop=s0 + k, xi=xi, costs=good_costs), "unknown_lease"
    elif kind == "gains":  # gains that are not the draws of (seed, iteration, index)
        xi = true_xi.copy()
        r, col = data.draw(st.integers(0, k - 1)), data.draw(st.integers(0, n - 1))
        delta = data.draw(st.floats(1e-6, 1e6)) * data.draw(st.sampled_from([-1, 1]))
        xi[r, col] += delta * (1 + abs(xi[r, col]))
        obj, code = live.genuine_submit(lid, xi=xi, costs=good_costs), "forged_gains"
    elif kind == "cost":  # true gains, a cost outside [0, b]
        costs = good_costs.copy()
        costs[data.draw(st.integers(0, k - 1))] = data.draw(
            st.one_of(st.floats(live.b, 1e300, exclude_min=True), st.floats(-1e300, 0.0, exclude_max=True)))
        obj, code = live.genuine_submit(lid, costs=costs), "cost_out_of_bound"
    elif kind == "nonfinite":
        obj = live.genuine_submit(lid, costs=good_costs)
        field = data.draw(st.sampled_from(["xi", "costs"]))
        vals = np.frombuffer(obj[field]["data"], "<f8").copy()
        vals[data.draw(st.integers(0, vals.size - 1))] = data.draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        obj[field]["data"], code = vals.tobytes(), "non_finite"
    elif kind == "columns":  # the right number of rows, the wrong number of gains
        n2 = data.draw(st.integers(1, 8).filter(lambda m: m != n))
        obj, code = live.genuine_submit(lid, xi=np.zeros((k, n2)), costs=good_costs), "bad_shape"
    else:  # another message type on the submit key
        obj = data.draw(st.sampled_from([
            LeaseRequest(run=live.run_id, it=0, worker="w", rate=1.0),
            Ack(run=live.run_id, it=0, lease=lid, accepted=k, duplicates=0),
            Lease(run=live.run_id, it=0, lease=lid, start=0, stop=4, deadline_s=1.0),
        ])).to_wire()
        code = "wrong_type"
    raw = packed(obj)
    assert live.expected_submit(raw) == code  # the oracle agrees with the intent of the forgery
    live.refuse(live.keys.submit, raw, code)


def test_submit_refuses_oversized_and_empty_payloads(live):
    live.refuse(live.keys.submit, b"\x00" * (MAX_MESSAGE_BYTES + 1), "oversized")
    big = live.genuine_submit()
    big["sim_s"] = b"\x01" * (MAX_MESSAGE_BYTES // 2)  # a huge field in a message under the size cap
    live.refuse(live.keys.submit, packed(big), "bad_field")
    over = {"dtype": "<f8", "shape": [1 << 20, 2], "data": b""}  # more elements than any array may hold
    live.refuse(live.keys.submit, packed({**live.genuine_submit(), "costs": over}), "oversized")
    live.refuse(live.keys.submit, b"", "empty")
    live.refuse(live.keys.submit, None, "empty")


def test_refusal_of_a_huge_field_is_still_a_small_readable_reject(live):
    # Regression: the reason used to quote the offending value whole; a 3 MiB field made a Reject
    # over the message cap, the callback raised and the query got no reply at all.
    for value in (b"\x01" * (3 << 20), "x" * 4096, [1] * 100_000, {"k" * 8: [b"x" * 1000] * 1000}):
        obj = live.genuine_submit()
        obj["start"] = value
        reject = live.refuse(live.keys.submit, packed(obj), "bad_field")
        assert "submit.start" in reject.reason
    obj = live.genuine_submit()
    obj["v"] = b"x" * 100_000
    live.refuse(live.keys.submit, packed(obj), "wrong_version")


# ---- the lease queryable --------------------------------------------------------------------------------
@BUS
@given(raw=st.binary(max_size=2000))
def test_lease_refuses_random_bytes(live, raw):
    code = live.expected_lease(raw)
    assume(code != "granted")
    live.refuse(live.keys.lease, raw, code)


@BUS
@given(data=st.data())
def test_lease_refuses_mutated_and_forged_requests(live, data):
    base = LeaseRequest(run=live.run_id, it=0, worker="hostile-c", rate=1.0).to_wire()
    kind = data.draw(st.sampled_from(["mutate", "truncate", "worker", "rate", "run", "version"]))
    if kind == "mutate":
        obj = data.draw(mutated(base))
        assume(packable(obj))
        raw = packed(obj)
    elif kind == "truncate":
        raw = packed(base)
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    else:
        obj = dict(base)
        if kind == "worker":
            obj["worker"] = data.draw(st.one_of(st.text(max_size=80), st.integers(-(2**63), 2**64 - 1), st.none()).filter(
                lambda w: not (isinstance(w, str) and 1 <= len(w) <= 64 and all(ch.isascii() and (ch.isalnum() or ch in "-_") for ch in w))))
        elif kind == "rate":
            obj["rate"] = data.draw(st.one_of(st.floats(max_value=0.0, exclude_max=True), st.sampled_from([np.nan, np.inf, -np.inf]), st.text(max_size=3)))
        elif kind == "run":
            obj["run"] = data.draw(st.from_regex(r"\A[A-Za-z0-9_-]{1,64}\Z").filter(lambda r: r != live.run_id))
        else:
            obj["v"] = data.draw(st.integers(-5, 100).filter(lambda v: v != SCHEMA_VERSION))
        raw = packed(obj)
    code = live.expected_lease(raw)
    assume(code != "granted")  # a well-formed request is not hostile: it would get a lease
    live.refuse(live.keys.lease, raw, code)


# ---- the policy and status queryables: anything asked, the same true answer, nothing counted -------------
@BUS
@given(payload=st.one_of(st.none(), st.binary(max_size=500)), attachment=st.one_of(st.none(), st.binary(max_size=64)),
       params=st.sampled_from(["", "?x=1", "?;;", "?" + "a" * 200 + "=b"]))
def test_policy_and_status_answer_any_query_truthfully(live, payload, attachment, params):
    c = live.coordinator
    before, state = dict(c.state.rejected), live.snapshot()
    got = ask(live.session, live.keys.policy + params, payload, attachment=attachment)
    assert len(got) == 1 and got[0][0]
    policy = decode(got[0][1], Policy)
    assert policy.it == 0 and np.array_equal(policy.mu, live.policy.mu) and np.array_equal(policy.factor, live.policy.factor)
    got = ask(live.session, live.keys.status + params, payload, attachment=attachment)
    assert len(got) == 1 and got[0][0]
    rec = decode_record(got[0][1], "props.status/1")
    assert rec["run"] == live.run_id and rec["state"] == "collect" and rec["collected"] == 0
    assert rec["rejected"] == {k: v for k, v in c.state.rejected.items()}  # refusals are visible in status
    assert dict(c.state.rejected) == before and live.snapshot() == state


def test_wildcard_query_reaches_every_queryable_and_each_answers(live):
    for key in (f"props/{live.run_id}/**", "props/**", f"props/{live.run_id}/*"):
        before = live.coordinator.state.rejected["malformed"]
        got = ask(live.session, key, b"\xc1garbage")
        oks = [decode_record(p) if p[:1] == b"{" else decode(p, Policy) for ok, p in got if ok]
        errs = [decode(p, Reject) for ok, p in got if not ok]
        # Lease, submit and stop refuse it (and the per-worker lease and submit keys, under **).
        assert len(errs) >= 3 and {e.code for e in errs} == {"malformed"}, [e.code for e in errs]
        assert len(oks) == 2  # policy and status answer
        assert live.coordinator.state.rejected["malformed"] == before + len(errs)
        live.refused["malformed"] += len(errs)


def test_liveliness_churn_under_the_worker_key_changes_nothing_but_the_roster(live):
    state = live.snapshot()
    tokens = [live.session.liveliness().declare_token(live.keys.alive_worker(f"ghost-{i}")) for i in range(20)]
    stray = live.session.liveliness().declare_token(f"props/{live.run_id}/alive/worker/a/b")  # not a worker key
    deadline = time.monotonic() + 10
    while len([w for w in live.coordinator.workers if w.startswith("ghost-")]) < 20 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert sum(w.startswith("ghost-") for w in live.coordinator.workers) == 20
    assert "a/b" not in live.coordinator.workers and "a" not in live.coordinator.workers
    for t in tokens + [stray]:
        t.undeclare()
    deadline = time.monotonic() + 10
    while any(w.startswith("ghost-") for w in live.coordinator.workers) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not any(w.startswith("ghost-") for w in live.coordinator.workers)
    assert live.snapshot() == state


# ---- a real worker against the real coordinator while the hostile client floods the bus -----------------
class Flood:
    """A hostile thread: a random mix of the refusals above, sent as fast as the coordinator answers,
    adapted to the run's moving iteration (forgeries use genuine leases of the current one)."""

    def __init__(self, live: Live, rng: random.Random):
        self.live, self.rng = live, rng
        self.refused: Counter = Counter()
        self.stale = 0
        self.sent = 0
        self.errors: list[str] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.lease: Lease | None = None
        self.plan: SamplingPlan | None = None
        self.tokens: dict = {}

    def _current(self):
        got = ask(self.live.session, self.live.keys.policy, None, timeout=2.0)
        if not got or not got[0][0]:
            return None
        policy = decode(got[0][1], Policy)
        if self.lease is None or self.lease.it != policy.it:
            if f"flood-{policy.it}" not in self.tokens:  # a new id per iteration, on the bus like any worker
                self.tokens[f"flood-{policy.it}"] = self.live.session.liveliness().declare_token(
                    self.live.keys.alive_worker(f"flood-{policy.it}"))
            got = ask(self.live.session, self.live.keys.lease,
                      LeaseRequest(run=self.live.run_id, it=policy.it, worker=f"flood-{policy.it}", rate=0.0).encode(), timeout=2.0)
            msg = decode(got[0][1], Lease, Wait)
            if isinstance(msg, Lease):
                self.lease, self.plan = msg, SamplingPlan(policy.mu, policy.factor, policy.antithetic)
        return policy

    def _one(self):
        live, rng = self.live, self.rng
        kind = rng.choice(["bytes", "truncated", "version", "run", "ahead", "unknown", "forged", "cost", "nonfinite", "lease_bad"])
        lease = self.lease
        if kind == "bytes":
            key, raw = rng.choice([(live.keys.submit, Submit), (live.keys.lease, LeaseRequest)]), rng.randbytes(rng.randint(0, 300))
            key, want = key
            try:
                decode(raw, want)
                return  # random bytes that make a valid message: not what this flood is about
            except ProtocolError as e:
                allowed = {e.code}
        elif kind == "lease_bad":
            obj = LeaseRequest(run=live.run_id, it=0, worker="hostile-f", rate=1.0).to_wire()
            field, allowed = rng.choice([("rate", {"bad_field"}), ("worker", {"bad_field"}), ("v", {"wrong_version"})])
            obj[field] = rng.choice({"rate": [-1.0, "x", None, float("nan")], "worker": ["a/b", None, 7, "", "*"],
                                     "v": [0, SCHEMA_VERSION + 1, str(SCHEMA_VERSION), None]}[field])
            key, raw = live.keys.lease, packed(obj)
        else:
            if lease is None:
                return
            idx = np.arange(lease.start, lease.stop)
            xi = draw_gains(self.plan, SEED, lease.it, idx)
            fields = dict(run=live.run_id, it=lease.it, lease=lease.lease, worker=f"flood-{lease.it}", start=lease.start,
                          stop=lease.stop, xi=xi, costs=np.full(idx.size, live.b / 2), collided=np.zeros(idx.size, bool), sim_s=0.0,
                          key=lease.key)
            later = {"stale"}  # the run may have moved past this lease's iteration: then a stale ack
            if kind == "truncated":
                raw = Submit(**fields).encode()
                raw, allowed = raw[: rng.randint(0, len(raw) - 1)], {"malformed", "empty"}
            else:
                if kind == "version":
                    obj = Submit(**fields).to_wire()
                    obj["v"] = rng.choice([0, SCHEMA_VERSION + 1, 99, str(SCHEMA_VERSION)])
                    raw, allowed = packed(obj), {"wrong_version"}
                elif kind == "run":
                    raw, allowed = Submit(**{**fields, "run": "someone-else"}).encode(), {"wrong_run"}
                elif kind == "ahead":
                    raw, allowed = Submit(**{**fields, "it": lease.it + 10**6}).encode(), {"wrong_iteration"}
                elif kind == "unknown":
                    raw, allowed = Submit(**{**fields, "lease": 10**12 + rng.randint(0, 10**6)}).encode(), {"unknown_lease"} | later
                elif kind == "forged":
                    xi2 = xi.copy()
                    xi2[rng.randrange(idx.size), rng.randrange(xi.shape[1])] += rng.choice([-1, 1]) * rng.uniform(1e-3, 10)
                    raw, allowed = Submit(**{**fields, "xi": xi2}).encode(), {"forged_gains"} | later
                elif kind == "cost":
                    costs = fields["costs"].copy()
                    costs[rng.randrange(idx.size)] = rng.choice([live.b * 1.5, 1e300, -1e-9])
                    raw, allowed = Submit(**{**fields, "costs": costs}).encode(), {"cost_out_of_bound"} | later
                else:
                    obj = Submit(**fields).to_wire()
                    f = rng.choice(["xi", "costs"])
                    vals = np.frombuffer(obj[f]["data"], "<f8").copy()
                    vals[rng.randrange(vals.size)] = rng.choice([np.nan, np.inf])
                    obj[f]["data"] = vals.tobytes()
                    raw, allowed = packed(obj), {"non_finite"}
            key = live.keys.submit
        got = ask(live.session, key, raw, timeout=5.0)
        self.sent += 1
        if len(got) != 1:
            self.errors.append(f"{kind}: {len(got)} replies")
            return
        ok, payload = got[0]
        if ok:
            msg = decode(payload, Ack, Lease, Wait)
            if isinstance(msg, Ack) and msg.accepted == 0 and "stale" in (allowed or set()):
                self.stale += 1
            else:
                self.errors.append(f"{kind}: accepted as {msg}")
            return
        code = decode(payload, Reject).code
        if allowed is not None and code not in allowed:
            self.errors.append(f"{kind}: {code} not in {allowed}")
        self.refused[code] += 1

    def _loop(self):
        try:
            while not self.stop.is_set():
                if (self.lease is None or self.sent % 25 == 0) and self._current() is None:
                    time.sleep(0.01)
                    continue
                self._one()
        except Exception as e:  # surfaced by the test
            self.errors.append(f"flood crashed: {type(e).__name__}: {e}")


def test_real_worker_under_a_flood_reaches_the_reference_result(live, reference):
    before = Counter(live.refused)
    flood = Flood(live, random.Random(99))
    churn_stop = threading.Event()

    def churn():  # worker tokens appearing and vanishing all along
        i = 0
        while not churn_stop.is_set():
            t = live.session.liveliness().declare_token(live.keys.alive_worker(f"phantom-{i % 7}"))
            churn_stop.wait(0.05)
            t.undeclare()
            i += 1

    churner = threading.Thread(target=churn, daemon=True)
    flood.thread.start()
    churner.start()
    worker = start_processes(WorkerConfig(connect=(live.endpoint,), run=live.run_id, exit_when_done=True, link_lease_ms=1000,
                                          worker_id="honest"), 1)
    try:
        # Flood until the last batch is being collected, so every hostile query meets a live coordinator.
        deadline = time.monotonic() + 120
        while len(live.run.records) < ITERATIONS - 1 and live.run.thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        flood.stop.set()
        churn_stop.set()
        flood.thread.join(15)
        churner.join(5)
        final = live.run.join(90)
    finally:
        flood.stop.set()
        churn_stop.set()
        stop_all(worker)
    assert not flood.errors, flood.errors[:10]
    # The flood was real. Fewer than its 1000+ before the Tarpit: its id is on probation, and its lease
    # requests that get "wait" are answered after their retry_s now (coordinator/serving.py).
    assert flood.sent >= 300 and sum(flood.refused.values()) >= 200, (flood.sent, flood.refused, flood.stale)
    assert len(flood.refused) >= 8  # most kinds of refusal met the moving run
    # The run's result is the undisturbed one, every sample taken once.
    records = live.run.records
    assert policies(records) == reference["policies"]
    assert final["mu"] == reference["mu"] and final["factor"] == reference["factor"]
    assert [r["leases"]["accepted"] for r in records] == [M * (i + 1) for i in range(ITERATIONS)]
    assert all(b.costs.shape == (M,) for b in live.coordinator.replay)
    # Every refusal of the whole module was counted, published and written, by code.
    total = before + flood.refused
    c = live.coordinator
    assert Counter({k: v for k, v in c.state.rejected.items() if k != "stale" and v}) == total
    assert c.state.rejected["stale"] >= flood.stale
    written = refusals(json.loads(x) for x in (Path(live.cfg.run_dir) / "events.jsonl").read_text().splitlines())
    assert written == total
    deadline = time.monotonic() + 5
    while refusals(live.events) != total and time.monotonic() < deadline:
        time.sleep(0.05)
    assert refusals(live.events) == total
    # Progress shows them too: iteration 0 closed after everything the tests above sent.
    first = Counter({k: v for k, v in records[0]["rejected"].items() if k != "stale"})
    assert all(first[k] >= before[k] for k in before), (first, before)
    seen = [Counter({k: v for k, v in r["rejected"].items() if k != "stale"}) for r in records]
    assert all(a <= b for a, b in zip(seen, seen[1:])) and seen[-1] <= total
    assert sum(seen[-1].values()) > sum(before.values())  # the flood's refusals reached progress too


def refusals(events) -> Counter:
    """Refusals by code in (aggregated) input_rejected events."""
    out: Counter = Counter()
    for e in events:
        if e["event"] == "input_rejected":
            out.update(e["detail"]["counts"])
    return out


def test_a_garbage_flood_does_not_stall_the_run(tmp_path, endpoint):
    # Regression: the main loop drained its event queue "until empty" with one fsync per event; a
    # single client sending garbage refilled it faster, the complete batch was never reported and
    # the run stalled for good.
    cfg = run_config(tmp_path, endpoint, "z-" + uuid.uuid4().hex[:6], max_iterations=3)
    run = RunInThread(cfg)
    session = bus.open_session(bus.make_config("client", connect=[endpoint]))
    stop, sent = threading.Event(), Counter()

    def flood():
        while not stop.is_set():
            for ok, payload in ask(session, RunKeys(cfg.run_id).submit, b"\xc1", timeout=2.0):
                if not ok and payload == b"Timeout":
                    continue  # zenoh's own error reply: a query in flight when the run ended and its session closed
                try:
                    sent[decode(payload, Reject).code] += 1
                except ProtocolError:
                    sent[f"not a Reject: {ok} {payload[:80]!r}"] += 1

    threads = [threading.Thread(target=flood, daemon=True) for _ in range(2)]
    for t in threads:
        t.start()
    worker = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    try:
        final = run.join(60)
    finally:
        stop.set()
        for t in threads:
            t.join(10)
        stop_all(worker)
        session.close()
    assert final["stopped_by"]["max_iterations"]
    refused = run.coordinator.state.rejected["malformed"]
    assert refused == sent["malformed"] >= 300 and set(sent) == {"malformed"}, (refused, sent)
    events = [json.loads(x) for x in (Path(cfg.run_dir) / "events.jsonl").read_text().splitlines()]
    assert sum(refusals(events).values()) == refused  # every refusal still counted, none lost by the snapshot flushes
    # ... and aggregated: at most one input_rejected event per second of flood (measured before this:
    # one event per refusal, 1.2 MB/s of events.jsonl), each of bounded size.
    rejected = [e for e in events if e["event"] == "input_rejected"]
    flood_s = rejected[-1]["detail"]["until"] - rejected[0]["detail"]["since"]
    assert len(rejected) <= flood_s / 1.0 + 2, (len(rejected), flood_s)
    assert all(len(json.dumps(e)) < 4096 for e in rejected)
    assert (Path(cfg.run_dir) / "events.jsonl").stat().st_size < 4096 * (flood_s + 2) + 64 * 1024


def test_a_lease_request_claiming_a_tiny_rate_gets_a_finite_deadline(tmp_path, endpoint):
    # Regression: rate = 1e-310 made the deadline k / rate infinite: a lease that never expires (a
    # client without a liveliness token could pin every index, and every backup, for good) and a
    # Lease reply that no worker can decode (deadline_s must be finite).
    cfg = run_config(tmp_path, endpoint, "z-" + uuid.uuid4().hex[:6])
    run = RunInThread(cfg)
    session = bus.open_session(bus.make_config("client", connect=[endpoint]))
    try:
        keys, got = RunKeys(cfg.run_id), None
        token = session.liveliness().declare_token(keys.alive_worker("slowpoke"))  # noqa: F841
        deadline = time.monotonic() + 30
        while got is None and time.monotonic() < deadline:
            replies = ask(session, keys.lease, LeaseRequest(run=cfg.run_id, it=0, worker="slowpoke", rate=1e-310).encode(), timeout=1.0)
            msg = decode(replies[0][1], Lease, Wait) if replies else None  # decodes: deadline_s is finite
            got = msg if isinstance(msg, Lease) else None
        assert got is not None and got.deadline_s <= LEASES.max_deadline_s + 1e-6
        rec = run.coordinator.current.book.known(got.lease)
        assert np.isfinite(rec.deadline) and rec.deadline - rec.issued <= LEASES.max_deadline_s + 1e-6
    finally:
        run.stop.set()
        run.thread.join(15)
        session.close()


# ---- the decoders a worker relies on ---------------------------------------------------------------------
def _wire_replies():
    task = {"name": "quadratic", "version": 2, "params": {"n": 4, "target": 1.0, "noise": 0.1, "bound": 50.0,
                                                           "collision_radius": 1.5, "work": 0}}
    return {
        "lease": Lease(run="r", it=2, lease=5, start=0, stop=40, deadline_s=10.0).to_wire(),
        "wait": Wait(run="r", it=2, retry_s=0.1, reason="batch fully leased", finished=False).to_wire(),
        "reject": Reject(run="r", it=2, code="unknown_lease", reason="x").to_wire(),
        "ack": Ack(run="r", it=2, lease=5, accepted=3, duplicates=1).to_wire(),
        "policy": Policy(run="r", it=2, job="train", task=task, algorithm="props", M=300, seed=7, mu=np.arange(4.0),
                         factor=np.full(4, 0.5), antithetic=False, b=50.0).to_wire(),
        "policy_full": Policy(run="r", it=2, job="train", task=task, algorithm="cmaes", M=300, seed=7, mu=np.arange(4.0),
                              factor=np.tril(np.ones((4, 4))), antithetic=True, b=50.0).to_wire(),
    }


WORKER_DECODES = [(Lease, Wait, Reject), (Policy,), (Ack, Reject)]  # rollout_worker/worker.py: lease, policy, submit replies


def _usable(msg) -> None:
    """What the worker does with a decoded reply must not raise."""
    for name in msg.FIELDS:
        v = getattr(msg, name)
        if isinstance(v, float):
            assert np.isfinite(v)
        if isinstance(v, np.ndarray) and v.dtype.kind == "f":
            assert np.all(np.isfinite(v))
    if isinstance(msg, Policy):
        plan = SamplingPlan(msg.mu, msg.factor, msg.antithetic)  # the worker builds this from every policy
        draw_gains(plan, msg.seed, msg.it, np.arange(2))
    if isinstance(msg, Wait):
        assert 0.0 <= msg.retry_s <= 3600.0  # the worker sleeps that long: Event.wait overflows on 1e300
    if isinstance(msg, Lease):
        assert 0 <= msg.start < msg.stop
    back = decode(msg.encode(), type(msg))
    assert back.encode() == msg.encode()


@LOCAL
@given(raw=st.binary(max_size=1500))
def test_worker_decoders_refuse_random_bytes_with_protocol_error(raw):
    for types in WORKER_DECODES:
        try:
            _usable(decode(raw, *types))
        except ProtocolError:
            pass


@LOCAL
@given(data=st.data())
def test_worker_decoders_yield_only_usable_messages(data):
    base = data.draw(st.sampled_from(sorted(_wire_replies().items())))[1]
    obj = data.draw(mutated(base))
    kind = data.draw(st.sampled_from(["as is", "truncated"]))
    assume(packable(obj))
    raw = packed(obj)
    if kind == "truncated":
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    for types in WORKER_DECODES:
        try:
            msg = decode(raw, *types)
        except ProtocolError:
            continue
        _usable(msg)


@pytest.mark.parametrize("field, value", [
    ("factor", np.array([0.5, 0.0, 0.5, 0.5])),      # a zero sigma
    ("factor", np.array([0.5, -1.0, 0.5, 0.5])),     # a negative sigma
    ("factor", np.ones((4, 4))),                      # a full factor that is not lower-triangular
    ("factor", np.tril(np.ones((4, 4))) - np.eye(4)),  # a zero diagonal
])
def test_policy_decoder_refuses_a_factor_no_worker_can_sample(field, value):
    # Regression: these decoded fine, then SamplingPlan raised ValueError inside the worker's loop
    # (not a ProtocolError), and the worker process died.
    obj = _wire_replies()["policy"]
    obj[field] = encode_array(value)
    with pytest.raises(ProtocolError) as e:
        decode(packed(obj), Policy)
    assert e.value.code == "bad_field"


@pytest.mark.parametrize("retry_s", [-1.0, 1e300, 1e9])
def test_wait_decoder_refuses_a_retry_no_worker_can_sleep(retry_s):
    # Regression: Wait(retry_s=1e300) decoded fine and threading.Event.wait raised OverflowError in
    # the worker's loop; a negative retry made it spin.
    obj = _wire_replies()["wait"]
    obj["retry_s"] = retry_s
    with pytest.raises(ProtocolError) as e:
        decode(packed(obj), Wait)
    assert e.value.code == "bad_field"
