"""The parts of a rewind past a liar caught late (coordinator/rewind.py), each on its own: where the
run returns to, which progress records stand after it, how a worker takes the iteration's new
policy, how the dashboard and watch show it. The whole of it, on a real bus against the run
without the liar, is tests/test_hostile.py::test_a_liar_caught_late_leaves_no_trace...
"""
from __future__ import annotations

import numpy as np
import pytest

from coordinator import rewind
from coordinator.cli.observe import Shown
from coordinator.config import RunConfig
from coordinator.dashboard.model import RunView
from props.replay import Batch, Replay
from props.sampling import SamplingPlan, context_seeds, draw_gains
from protocol import Policy, records
from rollout_worker.tasks import make_task
from rollout_worker.trust import Act, Answer, Source, Trust

SEED, M = 3, 16


@pytest.fixture
def task():
    return make_task(RunConfig(task="quadratic").task_spec())


def closed(task, it: int, names: tuple[str, ...], lie_at: int | None = None) -> rewind.Closed:
    """Batch `it` simulated honestly, its samples delivered in halves by names[0] and names[1]; the
    sample lie_at (if any) with a lowered cost."""
    plan = SamplingPlan(mu=np.full(task.n, 0.3), factor=np.full(task.n, 0.2))
    xi = draw_gains(plan, SEED, it, np.arange(M))
    truth = task.simulate(xi, context_seeds(SEED, it, np.arange(M)))
    costs = truth.costs.copy()
    if lie_at is not None:
        costs[lie_at] *= 0.5
    batch = Batch(plan=plan, xi=xi, costs=costs, collided=truth.collided.copy(), b=float(task.cost_bound))
    source = np.repeat(np.arange(len(names)), M // len(names))
    return rewind.Closed(it, f"state {it}", None, (None, None), Replay(2), batch, source, names, 0.1)


def test_the_run_returns_to_the_first_batch_with_a_lie_not_to_the_liars_first_sample(task):
    h = rewind.History(horizon=10)
    for it, lie in ((0, None), (1, None), (2, 3), (3, 2)):  # "liar" holds samples [0, 8) of each
        h.add(closed(task, it, ("liar", "honest"), lie))
    first_seen = {"liar": 0, "honest": 0}
    assert h.point({"liar"}, first_seen, task, SEED) == 2  # batches 0 and 1 were honest: no redo of them
    assert h.point({"honest"}, first_seen, task, SEED) is None  # honest everywhere: nothing to undo
    back, redone = h.return_to(2, task, SEED, {"liar"})
    assert sorted(h.closed) == [0, 1, 2] and redone.changed == 1 and redone.samples == 8
    again = task.simulate(back.batch.xi, context_seeds(SEED, 2, np.arange(M)))
    np.testing.assert_array_equal(back.batch.costs, again.costs)  # the lie is gone, the rest as it was
    assert back.alg_state == "state 2" and list(back.source[:8]) == [-1] * 8  # those samples are the coordinator's now


def test_no_rewind_past_the_horizon_a_patched_window_or_a_resume(task):
    h = rewind.History(horizon=2)
    for it in range(4):
        h.add(closed(task, it, ("liar", "honest"), lie_at=None if it < 3 else 0))
    assert sorted(h.closed) == [2, 3]  # the newest `horizon` batches
    assert h.point({"liar"}, {"liar": 2}, task, SEED) == 3
    # It delivered in batch 0, no longer kept (or before a --resume: first_seen is checkpointed).
    assert h.beyond({"liar"}, {"liar": 0}) and h.point({"liar"}, {"liar": 0}, task, SEED) is None
    h.forget(now=4)  # the window was patched in place at iteration 4: no return before it
    assert h.beyond({"liar"}, {"liar": 2}) and h.point({"liar"}, {"liar": 2}, task, SEED) is None
    assert rewind.horizon(300, 20) == rewind.MAX_REWIND and rewind.horizon(30_000, 20) == 20
    assert rewind.horizon(30_000, 5) == rewind.REWIND_SAMPLES // 30_000


def test_the_runs_rewinds_decide_where_to_within_the_redo_budget_and_say_why_not(task):
    """coordinator.rewind.Rewinds, the room the run's shell asks: where to return, whether the redo
    budget allows it, why not, and what a checkpoint keeps of it."""
    r = rewind.Rewinds(M, L=2, rev=0, first_seen={}, redone=0)
    for it in range(4):
        r.closed(closed(task, it, ("liar", "honest"), lie_at=0 if it == 2 else None))
    assert r.first_seen == {"liar": 0, "honest": 0}  # each worker's first batch, and only its first
    assert r.ask({"honest"}, 4, task, SEED) == 0 and r.to is None  # no lie of its kept: nothing to return to
    assert r.ask({"liar"}, 4, task, SEED) == 0 and r.to == 2  # within the budget: 2 redone <= 4 made
    at, back, redone = r.go_back(4, task, SEED, {"liar"})
    assert (at, back.it, redone.changed, r.to) == (2, 2, 1, None)
    assert r.saved() == {"rev": 1, "first_seen": {"liar": 0, "honest": 0}, "redone": 2, "rewind_floor": 0}
    # Another liar caught at iteration 3 with a lie in batch 1: 2 + 2 redone > 3 made, so the window is patched.
    r.history.add(closed(task, 1, ("liar", "honest"), lie_at=1))
    over = r.ask({"liar"}, 3, task, SEED)
    assert over == 2 and r.to is None
    why = r.impossible({"liar"}, 3, over, patched_lag=False)
    assert why.startswith("the redo budget: 2 more iterations") and "2 already redone" in why
    assert r.history.start() is None  # patched in place at 3: no rewind returns before it
    assert r.impossible({"honest"}, 3, 0, patched_lag=False).startswith("the liar delivered samples before")
    assert r.impossible({"newcomer"}, 3, 0, patched_lag=False) is None  # all its samples patched: nothing left moved
    assert r.impossible({"newcomer"}, 3, 0, patched_lag=True) == "pipeline_depth 1"


def rec(it: int, rev: int | None = None, run: str = "r") -> dict:
    out = {"schema": records.PROGRESS, "run": run, "iteration": it, "time": float(it)}
    return out if rev is None else {**out, "rev": rev}


def test_a_record_of_a_later_rev_supersedes_those_of_its_iteration_and_after():
    # Drawn 0-5, rewound to 2 (rev 1) and on to 3, rewound again to 3 (rev 2) and on to 4.
    drawn = [rec(i, 0) for i in range(6)] + [rec(2, 1), rec(3, 1), rec(3, 2), rec(4, 2)]
    assert [(r["iteration"], r["rev"]) for r in records.standing(drawn)] == [(0, 0), (1, 0), (2, 1), (3, 2), (4, 2)]
    plain = [rec(i) for i in range(3)]
    assert records.standing(plain) == plain  # a run that never rewound (or wrote no rev)


def test_the_dashboard_and_watch_show_the_records_that_stand():
    view = RunView("r")
    for r in [rec(i, 0) for i in range(5)]:
        view.add_progress({**r, **body()})
    epoch = view.epoch
    assert view.add_progress({**rec(2, 1), **body()})
    assert sorted(view.rows) == [0, 1, 2] and view.records[2]["rev"] == 1 and view.epoch > epoch
    assert not view.add_progress({**rec(3, 0), **body()})  # a late copy of a superseded record
    assert sorted(view.rows) == [0, 1, 2]
    shown = Shown()
    out = [x for r in (rec(0, 0), rec(1, 0), rec(2, 0), rec(1, 1), rec(1, 0), rec(2, 1)) for x in shown.take(r)]
    assert [(r["iteration"], r["rev"]) for r in out] == [(0, 0), (1, 0), (2, 0), (1, 1), (2, 1)]


def body() -> dict:
    """What a progress record holds beyond its identity (what the dashboard's rows read)."""
    return {"bound": {"cost": 1.0, "collision": 0.1}, "cost": {"mean": 0.5}, "collision_rate": 0.0,
            "policy": {"mu": [0.0], "factor": [1.0]}}


def policy(it: int, rev: int, mu: float) -> Policy:
    spec = make_task(RunConfig(task="quadratic").task_spec()).spec
    return Policy(run="r", it=it, job="train", task=spec, algorithm="props", M=M, seed=SEED, mu=np.full(4, mu),
                  factor=np.full(4, 0.2), antithetic=False, b=50.0, rev=rev)


def test_a_worker_takes_the_new_policy_of_an_iteration_drawn_again_without_distrust():
    trust = Trust("r")
    old = policy(2, 0, mu=0.1)
    trust.believe(old, SamplingPlan(old.mu, old.factor), Source.QUERY)
    assert trust.next_step(2, 0).act is Act.WORK
    step = trust.next_step(2, 1)  # a lease of iteration 2 under rev 1: another policy
    assert step.act is Act.ASK
    assert trust.answered(step, policy(2, 0, mu=0.1)) is Answer.OTHER_ITERATION  # an old answer does not do
    assert trust.answered(step, policy(2, 1, mu=0.2)) is Answer.INSTALL
    # A push of the new policy first made the believed one doubtful: not "two policies", the new one.
    trust.hear_push(policy(2, 1, mu=0.2).encode())
    step = trust.next_step(2, 1)
    assert step.act is Act.ASK and step.doubted == old
    assert trust.answered(step, policy(2, 1, mu=0.2)) is Answer.INSTALL


@pytest.mark.parametrize("patched_at", [None, 5])
def test_a_resumed_run_keeps_the_batches_a_rewind_may_return_to_as_the_run_held_them(tmp_path, patched_at):
    """Checkpoint format 4 (RunDir.save, RunDir.load): after every save, the rewind history rebuilt
    from the run directory equals the one in memory, batch for batch: the same iterations, the
    state that drew each, the window before it and who delivered each sample. Also after the
    window was patched past a liar at iteration 5 (its batches revised, the floor raised there):
    the oldest kept batch's window had left the next window unwritten, and the resumed run lost
    that batch (found in review)."""
    from coordinator.rundir import RunDir
    from props.algorithms import make_algorithm

    L = 3
    cfg = RunConfig(task="quadratic", run_dir=str(tmp_path / "run"), M=M, L=L, seed=SEED, max_iterations=50).resolved()
    task = make_task(cfg.task_spec())
    alg = make_algorithm(cfg.algorithm, cfg.algorithm_hyperparameters())
    rd = RunDir(cfg, task, alg)
    rd.create()
    mu0, s0 = task.default_policy()
    state, replay, rw = alg.init(np.asarray(mu0, float), np.asarray(s0, float)), Replay(L), rewind.Rewinds(M, L)

    def run_state():
        return {"rejected": {}, "lease_counts": {}, "predicted": None, "alpha_hints": (None, None), "elapsed_s": 0.0,
                **rw.saved()}

    rd.save("r", 0, state, replay, run_state(), kept=rw.history.kept())
    for it in range(8):
        if it == patched_at:  # a liar caught here, beyond any rewind: the window patched, no return before it
            for j in range(it - len(replay), it):
                rd.revise(j)
            rw.history.forget(it)
        plan = alg.plan(state)
        xi = draw_gains(plan, SEED, it, np.arange(M))
        sim = task.simulate(xi, context_seeds(SEED, it, np.arange(M)))
        batch = Batch(plan=plan, xi=xi, costs=sim.costs, collided=sim.collided, b=float(task.cost_bound))
        rw.closed(rewind.Closed(it, state, None, (None, None), replay, batch, np.arange(M, dtype=np.int64) % 2,
                                ("a", "b"), 0.1))
        replay = replay.push(batch)
        state, _ = alg.tell(state, replay)
        rd.save("r", it + 1, state, replay, run_state(), kept=rw.history.kept())
        resumed = RunDir(cfg, task, alg).load("r")
        held = rw.history.kept()
        assert [c.it for c in resumed.kept] == sorted(held), it
        assert resumed.rewind_floor == rw.history.floor
        for c in resumed.kept:
            h = held[c.it]
            (cv, ca), (hv, ha) = alg.state_to_data(c.alg_state), alg.state_to_data(h.alg_state)
            assert cv == hv and sorted(ca) == sorted(ha) and all(np.array_equal(ca[k], ha[k]) for k in ca)
            assert [b.costs.tobytes() for b in c.before.batches] == [b.costs.tobytes() for b in h.before.batches]
            assert c.batch.costs.tobytes() == h.batch.costs.tobytes() and c.names == h.names
            np.testing.assert_array_equal(c.source, h.source)
    assert sorted(rw.history.kept()) == ([5, 6, 7] if patched_at else list(range(8)))
