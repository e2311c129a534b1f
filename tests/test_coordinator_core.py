"""The coordinator's rooms without a bus: the state and the decisions serving.py takes on it, the
audit's verdicts, the batch sizing and the event log's aggregation, each on real parts (the real
quadratic task, LeaseBook, protocol messages, files), like check_submit and LeaseBook."""
from __future__ import annotations

import json
import time
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coordinator import audit
from coordinator.events import EventLog
from coordinator.leases import LeaseBook, LeasePolicy
from coordinator.serving import MAX_STRIKES, Serving
from coordinator.sizing import Sizer, delivered
from coordinator.state import ExpectedDraws, IterationState, Phase, RunState
from props.sampling import SamplingPlan, context_seeds, draw_gains
from protocol import Ack, Lease, LeaseRequest, Policy, Reject, Submit, Wait
from coordinator.config import RunConfig
from rollout_worker.tasks import make_task

RUN, SEED, M = "core", 11, 12


@pytest.fixture
def task():
    return make_task(RunConfig(task="quadratic").task_spec())


def publish(state: RunState, task, it: int = 0) -> IterationState:
    """What Coordinator.publish does to the state: a new batch, and the phase to collect."""
    plan = SamplingPlan(mu=np.full(task.n, 0.5), factor=np.full(task.n, 0.2))
    policy = Policy(run=RUN, it=it, job="train", task=task.spec, algorithm="props", M=M, seed=SEED, mu=plan.mu,
                    factor=plan.factor, antithetic=False, b=float(task.cost_bound))
    book = LeaseBook(M, task.n, LeasePolicy(first_size=4, max_size=4))
    state.current = IterationState(it, plan, policy, book, time.monotonic(), ExpectedDraws(SEED, it, M, task.n, False))
    state.workers.new_batch()
    state.phase = Phase.COLLECT
    return state.current


def results(task, cur: IterationState, lease: Lease, worker: str, lie: bool = False) -> Submit:
    idx = np.arange(lease.start, lease.stop)
    xi = draw_gains(cur.plan, SEED, cur.it, idx)
    sim = task.simulate(xi, context_seeds(SEED, cur.it, idx))
    costs = sim.costs * (0.5 if lie else 1.0)
    return Submit(run=RUN, it=cur.it, lease=lease.lease, worker=worker, start=lease.start, stop=lease.stop, xi=xi,
                  costs=costs, collided=sim.collided, sim_s=0.01, key=lease.key)


@pytest.fixture
def room(tmp_path, task):
    state = RunState(IterationState.nothing(0, task.n))
    events = EventLog(RUN, tmp_path / "events.jsonl", lambda: state.current.it)
    return state, events, Serving(state, RUN, float(task.cost_bound), events, lambda: {"config": {}, "task_spec": task.spec})


def test_a_run_that_published_nothing_serves_no_work_and_names_no_batch(room):
    state, _, serving = room
    assert state.phase == Phase.STARTING and state.current.book.M == 0 and state.current.policy is None
    wait = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="w", rate=0.0), time.monotonic())
    assert isinstance(wait, Wait) and wait.it == 0 and wait.reason == "coordinator is in starting"
    sub = Submit(run=RUN, it=0, lease=1, worker="w", start=0, stop=1, xi=np.zeros((1, 2)), costs=np.zeros(1),
                 collided=np.zeros(1, bool), sim_s=0.0)
    reply, completed = serving.submission(sub)
    assert isinstance(reply, Reject) and reply.code == "not_ready" and completed is None
    assert state.rejected == {"not_ready": 1}


def test_honest_results_fill_the_batch_once_and_the_last_one_completes_it(room, task):
    state, _, serving = room
    cur = publish(state, task)
    serving.worker_seen("w", True)
    completed = None
    while not cur.book.complete:
        lease = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="w", rate=100.0), time.monotonic())
        assert isinstance(lease, Lease)
        sub = results(task, cur, lease, "w")
        ack, completed = serving.submission(sub)
        assert isinstance(ack, Ack) and ack.accepted == lease.stop - lease.start and ack.duplicates == 0
        again, _ = serving.submission(sub)  # a retry of the same submission counts nothing twice
        assert isinstance(again, Ack) and again.accepted == 0 and again.duplicates == lease.stop - lease.start
    assert completed is cur and cur.book.n_filled == M
    assert state.workers.working == {"w"} and "w" in state.workers.measured
    # The batch is in and the update runs: a late submission is acknowledged as all duplicates.
    state.phase = Phase.UPDATE
    late, _ = serving.submission(sub)
    assert isinstance(late, Ack) and late.accepted == 0 and state.rejected["stale"] == 1
    assert state.between_batches()


def test_refusals_are_counted_queued_and_written_as_one_aggregated_event(room, task, tmp_path):
    state, events, serving = room
    cur = publish(state, task)
    serving.worker_seen("w", True)
    lease = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="w", rate=0.0), time.monotonic())
    forged = results(task, cur, lease, "w")
    forged = Submit(**{**forged.__dict__, "xi": forged.xi + 1.0})
    for _ in range(50):
        reply, _ = serving.submission(forged)
        assert isinstance(reply, Reject) and reply.code == "forged_gains"
    assert serving.read(b"\x00garbage", Submit).code == "malformed"
    assert state.rejected == {"forged_gains": 50, "malformed": 1} and cur.book.n_filled == 0
    events.flush(force=True)
    lines = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    joined = [e for e in lines if e["event"] == "worker_joined"]
    rejected = [e for e in lines if e["event"] == "input_rejected"]
    assert len(joined) == 1 and len(rejected) == 1  # 51 refusals, one event
    assert rejected[0]["detail"]["counts"] == {"forged_gains": 50, "malformed": 1}


def test_a_worker_whose_leases_keep_expiring_gets_no_more_and_a_quarantined_one_none(room, task):
    state, _, serving = room
    publish(state, task)
    serving.worker_seen("slow", True)
    state.workers.strikes["slow"] = MAX_STRIKES
    wait = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="slow", rate=1.0), time.monotonic())
    assert isinstance(wait, Wait) and "expired" in wait.reason
    state.workers.quarantined.add("liar")
    wait = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="liar", rate=1.0), time.monotonic())
    assert isinstance(wait, Wait) and wait.reason.startswith("quarantined")
    state.phase = Phase.FINISHED
    wait = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="slow", rate=1.0), time.monotonic())
    assert isinstance(wait, Wait) and wait.finished


def test_a_worker_that_leaves_frees_its_leases(room, task):
    state, events, serving = room
    cur = publish(state, task)
    serving.worker_seen("w", True)
    serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="w", rate=0.0), time.monotonic())
    assert cur.book.outstanding() > 0
    serving.worker_seen("w", False)
    assert "w" not in state.workers.tokens and not any(r.open for r in cur.book.leases.values())
    kinds = []
    while not events.outbox.empty():
        kinds.append(events.outbox.get_nowait()[0])
    assert kinds == ["worker_joined", "worker_left", "lease_expired"]


def audited(room, task, fraction: float) -> Serving:
    """The room's Serving with a real Auditor of `fraction`, wired as the run wires them."""
    state, events, _ = room
    auditor = audit.Auditor(task, SEED, fraction, lambda *checked: serving.on_checked(*checked))
    serving = Serving(state, RUN, float(task.cost_bound), events, lambda: {"config": {}, "task_spec": task.spec},
                      auditor=auditor)
    return serving


def test_the_audit_names_the_liar_and_recompute_restores_the_truth(room, task):
    """Audited as results arrive; the verdict waits for every queued audit, so a lie in the batch's
    last result is caught before the update uses it."""
    state, _, _ = room
    serving = audited(room, task, 1.0)
    cur = publish(state, task)
    for w in ("honest", "liar"):
        serving.worker_seen(w, True)
        state.workers.verified[w] = state.workers.PROBATION  # proven: their results count as they come
    while not cur.book.complete:
        for w in ("honest", "liar"):
            lease = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker=w, rate=0.0), time.monotonic())
            if isinstance(lease, Lease):
                serving.submission(results(task, cur, lease, w, lie=(w == "liar" and lease.stop == M)))
    book = cur.book
    names = list(book.sources)
    assert names[book.source[-1]] == "liar"  # the lie is in the batch's last lease
    verdict = serving.auditor.verdict(0)
    assert verdict.liars == ("liar",) and verdict.audited == M and 0 < verdict.mismatches["liar"] <= verdict.checked["liar"]
    source = book.source.copy()
    costs, collided, r = audit.recompute(task, SEED, 0, "train", book.xi, book.costs, book.collided, source, names, {"liar"})
    truth = task.simulate(book.xi, context_seeds(SEED, 0, np.arange(M)))
    np.testing.assert_array_equal(costs, truth.costs)
    assert r.samples == int(np.count_nonzero(book.source == names.index("liar"))) and 0 < r.changed <= r.samples
    assert np.all(source[book.source == names.index("liar")] == -1)  # recomputed: nobody's anymore
    assert serving.auditor.verdict(0) == audit.NOTHING  # the tally starts again


def test_the_sizer_measures_from_the_first_result_and_ignores_the_quarantined(room, task):
    state, _, serving = room
    cur = publish(state, task)
    sizer = Sizer(2.0)
    assert not sizer.observe(10.0, 0, False, lambda: {})  # nothing in yet: the clock has not started
    assert not sizer.observe(11.0, 4, False, lambda: {"a": 4})
    assert not sizer.observe(11.5, 8, False, lambda: pytest.fail("read once, at the first result"))
    assert sizer.observe(13.0, 40, False, lambda: {})  # the window (2 s) has passed
    sized = sizer.size(13.0, {"a": 404, "liar": 10_000}, {"liar"}, floor=10, even=False)
    assert sized.rollouts_per_s == pytest.approx(200.0) and sized.M == 400 and sized.workers == ["a"]
    assert delivered(cur.book) == {}


def test_joins_and_leaves_beyond_a_few_per_window_are_summarized_not_written_one_by_one(tmp_path):
    """14,000 tokens coming and going in 62 s (the churn measured before: 28,001 events, 58 KB/s):
    a few events of each kind per window, then one summary per window that counts the rest."""
    from coordinator.events import PER_WINDOW

    now = [1000.0]
    log = EventLog(RUN, tmp_path / "events.jsonl", lambda: 0, clock=lambda: now[0])
    for i in range(14_000):
        log.queue("worker_joined", {"worker": f"ghost-{i}"})
        log.queue("worker_left", {"worker": f"ghost-{i}"})
        if i % 11 == 0:  # about 50 ms apart: the main loop's flush
            now[0] += 62.0 / 14_000 * 11
            log.flush()
    log.flush(force=True)
    lines = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text().splitlines()]
    single = Counter(e["event"] for e in lines if e["event"] in ("worker_joined", "worker_left"))
    summaries = [e["detail"] for e in lines if e["event"] == "events_summarized"]
    for kind in ("worker_joined", "worker_left"):
        assert single[kind] <= PER_WINDOW * 64  # 62 windows of 1 s, and the last partial one
        assert single[kind] + sum(d["counts"].get(kind, 0) for d in summaries) == 14_000  # nothing unaccounted
    assert all(len(d["examples"]["worker_joined"]) <= 8 for d in summaries if "worker_joined" in d["examples"])
    assert (tmp_path / "events.jsonl").stat().st_size / 62 < 4000  # bytes per second


def test_work_goes_only_to_ids_on_the_bus_and_new_ids_share_one_budget(room, task):
    """Identities are free: an id with no liveliness token gets no lease, and all ids on probation
    together hold at most a quarter of the batch (a flood of new ids cannot take it) until each has
    had PROBATION samples audited right."""
    state, _, serving = room
    cur = publish(state, task)
    now = time.monotonic()
    wait = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="ghost", rate=1e6), now)
    assert isinstance(wait, Wait) and "liveliness token" in wait.reason and cur.book.outstanding() == 0
    for w in ("new-1", "new-2", "old"):
        serving.worker_seen(w, True)
    budget = state.workers.unproven_budget(cur.book, cur.book.policy.first_size)
    assert budget == 4  # max(first_size, M / 4) with M = 12
    first = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="new-1", rate=1e6), now)
    assert isinstance(first, Lease) and first.stop - first.start == 4
    wait = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="new-2", rate=1e6), now)
    assert isinstance(wait, Wait) and "unproven" in wait.reason  # the budget is held by new-1
    state.workers.verified["old"] = state.workers.PROBATION
    assert isinstance(serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="old", rate=1e6), now), Lease)


def test_every_sample_of_an_id_on_probation_is_audited_and_counts_toward_its_proof(room, task):
    """An id on probation has every sample it delivers re-simulated, a proven one one per result
    (max(1, ceil(fraction x n)), per submission: a small lease is checked no less than a large
    one), and the samples found right count toward the proof at once."""
    state, _, _ = room
    serving = audited(room, task, 1e-9)
    cur = publish(state, task)
    for w in ("new", "old"):
        serving.worker_seen(w, True)
    state.workers.verified["old"] = state.workers.PROBATION
    sent = Counter()
    while not cur.book.complete:
        for w in ("new", "old"):
            lease = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker=w, rate=0.0), time.monotonic())
            if isinstance(lease, Lease):
                ack, _ = serving.submission(results(task, cur, lease, w))
                sent[w] += ack.accepted > 0
    book = cur.book
    mine = {w: int(np.count_nonzero(book.source == list(book.sources).index(w))) for w in book.sources}
    verdict = serving.auditor.verdict(0)
    assert verdict.liars == () and verdict.right == {"new": mine["new"], "old": sent["old"]}  # all of new's, one a result of old's
    assert state.workers.verified["new"] == mine["new"] and state.workers.verified["old"] == state.workers.PROBATION + sent["old"]


def test_ids_on_probation_do_not_shrink_a_proven_workers_lease_beyond_their_budget(room, task):
    """A hoarder's free ids were counted as workers: the proven worker's lease was half the batch, and
    with the hoarded quarter backed up its batch took three leases where one would do (the honest
    rate halved). Now a proven worker leaves the ids on probation their budget, no more: what they
    hold already, or the budget still free when none holds any yet."""
    state, _, serving = room
    cur = publish(state, task)
    cur.book = LeaseBook(M, task.n, LeasePolicy(first_size=4, max_size=M))
    for w in ("new", "old"):
        serving.worker_seen(w, True)
    state.workers.verified["old"] = state.workers.PROBATION
    now = time.monotonic()
    hoarded = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="new", rate=1e6), now)
    assert isinstance(hoarded, Lease) and hoarded.stop - hoarded.start == 4  # the whole budget: M / 4
    own = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="old", rate=1e6), now)
    assert isinstance(own, Lease) and own.stop - own.start == M - 4  # all the rest, in one lease

    cur = publish(state, task, it=1)  # the next batch: the proven worker asks first
    cur.book = LeaseBook(M, task.n, LeasePolicy(first_size=4, max_size=M))
    state.workers.asked("new")  # waiting for work, with none yet
    own = serving.lease_reply(LeaseRequest(run=RUN, it=1, worker="old", rate=1e6), now)
    assert isinstance(own, Lease) and own.stop - own.start == M - 4  # the budget is left for the newcomer
    late = serving.lease_reply(LeaseRequest(run=RUN, it=1, worker="new", rate=1e6), now)
    assert isinstance(late, Lease) and late.stop - late.start == 4


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**63 - 1), it=st.integers(0, 10_000), M=st.integers(1, 700), n=st.integers(1, 7),
       antithetic=st.booleans(), full=st.booleans(), step=st.integers(1, 300), data=st.data())
def test_the_precomputed_expected_gains_equal_the_seed_stream_recomputation_of_every_index(seed, it, M, n, antithetic,
                                                                                            full, step, data):
    """A submission is checked against gains computed once per batch (the draws while the batch before
    is collected, in steps; the gains at publication): bit for bit what the seed streams give for
    those indices alone, as a worker computes them, whatever range a lease has."""
    rng = np.random.default_rng(seed % 2**32)
    factor = np.tril(rng.uniform(0.1, 1.0, (n, n))) if full else rng.uniform(0.1, 1.0, n)
    plan = SamplingPlan(mu=rng.normal(size=n), factor=factor, antithetic=antithetic)
    draws = ExpectedDraws(seed, it, M, n, antithetic)
    while not draws.advance(step):
        pass
    draws.publish(plan)
    start = data.draw(st.integers(0, M - 1))
    stop = data.draw(st.integers(start + 1, M))
    np.testing.assert_array_equal(draws.gains(plan, start, stop), draw_gains(plan, seed, it, np.arange(start, stop)))
    lazy = ExpectedDraws(seed, it, M, n, antithetic)  # the sizing batch's: rows as submissions arrive
    np.testing.assert_array_equal(lazy.gains(plan, start, stop), draws.gains(plan, start, stop))


def test_a_new_ids_lie_never_counts_its_results_wait_for_their_audit(room, task):
    """An id on probation has its results held pending (not filled, not leased again) until the
    auditor has re-simulated them: right, they count; wrong, the id is quarantined at once and the
    indices go to others, so the batch completes without a lie ever having been in it."""
    state, _, _ = room
    serving = audited(room, task, 0.02)
    cur = publish(state, task)
    for w in ("new-liar", "new-honest", "old"):
        serving.worker_seen(w, True)
    state.workers.verified["old"] = state.workers.PROBATION
    lease = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="new-liar", rate=0.0), time.monotonic())
    ack, completed = serving.submission(results(task, cur, lease, "new-liar", lie=True))
    assert ack.accepted == lease.stop - lease.start and completed is None
    assert serving.auditor.verdict(0).liars == ("new-liar",)  # checked (the verdict waits for it) ...
    assert "new-liar" in state.workers.quarantined and not cur.book.filled.any()  # ... and it never counted
    assert not cur.book.pending.any() and state.workers.verified["new-liar"] == 0
    honest = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="new-honest", rate=0.0), time.monotonic())
    assert honest.start == lease.start  # the liar's indices are free again
    serving.submission(results(task, cur, honest, "new-honest"))
    serving.auditor.verdict(0)
    assert cur.book.filled[honest.start:honest.stop].all() and state.workers.verified["new-honest"] == honest.stop - honest.start
    while not cur.book.complete:
        rest = serving.lease_reply(LeaseRequest(run=RUN, it=0, worker="old", rate=0.0), time.monotonic())
        _, completed = serving.submission(results(task, cur, rest, "old"))
    assert completed is cur and not np.any(cur.book.source == cur.book.sources.index("new-liar"))  # none of its results


def delivered_book(task, plan, it: int, workers: tuple[str, ...], lie: str | None = None) -> LeaseBook:
    """A complete LeaseBook of batch `it`, its samples delivered by `workers` in turn (the real grant
    and accept), those of `lie` with halved costs."""
    book, turn = LeaseBook(M, task.n, LeasePolicy(first_size=4, max_size=4)), 0
    while not book.complete:
        worker, turn = workers[turn % len(workers)], turn + 1
        rec = book.grant(worker, rate=0.0, workers=len(workers), now=0.0)
        idx = np.arange(rec.start, rec.stop)
        xi = draw_gains(plan, SEED, it, idx)
        sim = task.simulate(xi, context_seeds(SEED, it, idx))
        book.accept(rec, rec.start, xi, sim.costs * (0.5 if worker == lie else 1.0), sim.collided)
    return book


def test_the_search_closes_tells_and_rewinds_without_a_bus_and_a_rewound_search_retraces_the_honest_one(task):
    """coordinator.search.Search, the iteration's algorithm side: batches close into the window, the
    next policy is told, the in-run bound taken; a liar caught in batch 1 at batch 3 sends the search
    back to the state that drew batch 1, whose next steps are those of a search that never met it."""
    from coordinator import rewind
    from coordinator.search import Search
    from props.algorithms import make_algorithm
    from props.replay import Replay

    cfg = RunConfig(task="quadratic", M=M, L=2, seed=SEED, max_iterations=100).resolved()

    def search() -> Search:
        alg = make_algorithm(cfg.algorithm, cfg.algorithm_hyperparameters())
        mu0, sigma0 = task.default_policy()
        return Search(alg, cfg, task, 0, alg.init(np.asarray(mu0, float), np.asarray(sigma0, float)), Replay(cfg.L),
                      rewind.Rewinds(cfg.M, cfg.L))

    def step(s: Search, lie: str | None) -> tuple:
        plan = s.alg.plan(s.alg_state)
        s.close(s.iteration, "train", plan, delivered_book(task, plan, s.iteration, ("a", "b"), lie), wall=0.1)
        bounds = s.inrun_bound()
        s.advance(s.tell(s.tell_beside()))
        return plan.mu.tobytes(), bounds[0].value

    honest, lied = search(), search()
    path = [step(honest, None) for _ in range(4)]
    assert [step(lied, lie) for lie in (None, "b", None)] != path[:3]  # the lie moved the policies after it
    assert lied.rewinds.ask({"b"}, lied.iteration, task, SEED) == 0 and lied.rewinds.to == 1
    back = lied.go_back({"b"})
    assert (back.at, back.was, lied.iteration, lied.rewinds.rev) == (1, 3, 1, 1) and back.redone.changed > 0
    # Batch 1 is in the window as an honest run has it (the liar's samples simulated here): its report
    # (run.py takes the in-run bound of the rewound batch, from the hints its first report started
    # from) is the honest one's, and the search told from it retraces the honest one, policy for
    # policy and bound for bound. Without that report the next bound's alpha search would start from
    # another hint: the same optimum to within an ulp, not the same bits.
    assert lied.inrun_bound()[0].value == path[1][1]
    lied.advance(lied.tell(lied.tell_beside()))
    assert [step(lied, None) for _ in range(2)] == path[2:4]
