"""A batch on the bus: published (a new LeaseBook, its expected gains, the policy put on the bus),
then waited for while leases past their deadline are expired and samples refused as outside the
cost contract are simulated here. What a batch is for (training, certification, sizing) and what is
done with it is the run's (run.py); the answers to the workers meanwhile are serving.py's.
"""
from __future__ import annotations

import threading
import time

from props.sampling import FixedGains, SamplingPlan
from protocol import Policy

from . import audit
from .events import EventLog
from .leases import LeaseBook, LeasePolicy
from .serving import Serving
from .state import ExpectedDraws, IterationState, Phase, RunState

DRAWS_STEP = 4096  # rows of the next batch's draws computed at a time (~1.6 ms holding the interpreter lock)


class Batches:
    """Publish a batch and wait for it, on the run's state. `endpoint` is the bus while the run is on it."""

    def __init__(self, run: str, seed: int, algorithm: str, lease: LeasePolicy, task, spec: dict, state: RunState,
                 events: EventLog, serving: Serving) -> None:
        self.run, self.seed, self.algorithm, self.lease = run, seed, algorithm, lease
        self.task, self.spec = task, spec  # spec: the task as published, with the distribution a worker lacking it must install
        self.state, self.events, self.serving = state, events, serving
        self.endpoint = None
        self.ahead: ExpectedDraws | None = None  # the next training batch's draws, computed while this one is collected

    # publish: a new lease book and the policy of iteration `it`
    def publish(self, it: int, plan: SamplingPlan | FixedGains, M: int, rev: int, job: str = "train",
                whole: bool = True) -> None:
        """A batch of M samples of `plan` under the run's revision `rev`; job "train", or a
        certification job (protocol.messages.JOBS) whose samples come from the certification
        streams. whole: the expected gains of every index now (False: as submissions arrive, for
        the sizing batch of MAX_SAMPLES, most of which is never leased)."""
        policy = Policy(
            run=self.run, it=it, job=job, task=self.spec, algorithm=self.algorithm,
            M=M, seed=self.seed, mu=plan.mu, factor=plan.factor, antithetic=plan.antithetic,
            b=float(self.task.cost_bound), rev=rev,
        )
        draws = ExpectedDraws(self.seed, it, M, plan.n, plan.antithetic, policy.purpose)
        if self.ahead is not None and self.ahead.key == draws.key:
            draws = self.ahead
        self.ahead = None
        if whole:
            draws.publish(plan)
        s = self.state
        with s.lock:
            # Workers are offered their previous range again: they prepared its seed-only work.
            book = LeaseBook(M, self.task.n, self.lease, s.current.book.first_ranges())
            s.current = IterationState(it, plan, policy, book, time.monotonic(), draws)
            s.workers.new_batch()
            s.phase = Phase.COLLECT
        self.endpoint.publish_policy(policy.encode())
        self.serving.answer_parked()

    def draw_ahead(self, cur: IterationState, M: int) -> bool:
        """For a training batch, start the next one's draws (M samples), computed in steps while this
        one is collected (off the critical path; a batch published with other parameters, after a
        certification or a resize, computes its own). Whether there are draws to compute."""
        if cur.job != "train" or cur.plan is None:
            return False
        self.ahead = ExpectedDraws(self.seed, cur.it + 1, M, cur.plan.n, cur.plan.antithetic)
        return True

    def drawing(self) -> bool:
        """The next batch's draws are not all computed yet."""
        return self.ahead is not None and not self.ahead.ready.all()

    # wait: until every sample index is in, expiring leases meanwhile
    def wait(self, cur: IterationState, stop: threading.Event, drawing: bool = False) -> bool:
        """Until every sample index of `cur` is in, expiring leases and flushing events meanwhile,
        and computing the next batch's draws while `drawing`; False when stopped."""
        while not cur.done.wait(0.0 if drawing else 0.05):
            if drawing:
                drawing = not self.ahead.advance(DRAWS_STEP)
            self.events.flush()
            if stop.is_set():
                return False
            self.expire(cur)
            self.check_contract()  # a task that breaks [0, b] stops the run, in certification too
        return True

    def job(self, stop: threading.Event, it: int, plan, job: str, M: int, rev: int) -> LeaseBook | None:
        """A certification batch published and waited for: its complete LeaseBook, None when stopped."""
        self.publish(it, plan, M, rev, job=job)
        cur = self.state.current
        if not self.wait(cur, stop):
            return None
        self.events.flush()
        return None if stop.is_set() else cur.book

    def check_contract(self) -> None:
        """Samples refused as outside the cost contract, simulated here: if the task itself breaks it,
        no worker can deliver the batch, and the run stops (TaskContractError) instead of waiting."""
        with self.state.lock:
            suspects, self.state.suspects = self.state.suspects, []
        for it, j, xi, purpose in suspects:
            why = audit.contract_breach(self.task, self.seed, it, j, xi, purpose)
            if why is not None:
                raise audit.TaskContractError(why)

    def expire(self, cur: IterationState) -> None:
        """Leases past their deadline closed: their indices are free again, their holders struck."""
        with self.state.lock:
            expired = cur.book.expire(time.monotonic())
        for rec in expired:
            self.state.workers.strikes[rec.worker] += 1
            self.events.emit("lease_expired", lease=rec.lease, worker=rec.worker, start=rec.start, stop=rec.stop, why="deadline")

    def linger(self, stop: threading.Event, grace_s: float = 5.0) -> None:
        """Keep answering "finished" for a moment so workers learn the run ended and leave cleanly."""
        end = time.monotonic() + grace_s
        while time.monotonic() < end and not stop.is_set():
            with self.state.lock:
                if not self.state.workers.tokens:
                    return
            self.events.flush()
            time.sleep(0.05)
