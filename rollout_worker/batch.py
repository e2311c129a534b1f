"""A lease's work, apart from the bus: the task built from the policy's spec (TaskCache, with this
worker's measured rate), and the seed-only work of the lease expected next, done while the worker
would otherwise wait (Lookahead)."""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from props.sampling import FixedGains, SamplingPlan, context_seeds, standard_draws
from protocol import Lease, Policy

from .checks import lease_cap, spec_key
from .config import WorkerConfig
from .lifecycle import first_compile
from .tasks import Task, make_task

log = logging.getLogger("props.worker")
SLOW_LOAD_S = 1.0  # a task's kernels not loaded by then are being compiled: say so


class TaskCache:
    """The task built from the last spec served (built again only when the spec changes), its
    lease_cap, and the samples/s a lease request reports."""

    def __init__(self, config: WorkerConfig) -> None:
        self.config = config
        self.task: Task | None = None
        self.spec_json = ""
        self.cap = 0  # lease_cap of the task
        self.rate = 0.0  # samples/s: the median over the last three leases (0: unknown)
        self._rates: list[float] = []  # samples/s of the last leases (or of the warm-up batch)
        self._runnable: set[str] = set()  # the last queried spec this worker could build (runnable)

    def use(self, spec) -> Task:
        """The task of `spec`, built unless it is the cached one's. TaskSpecError for a spec this
        worker cannot run; whatever a task's constructor raises for one its validation let through."""
        spec_json = spec_key(spec)
        if spec_json != self.spec_json:
            # Not load_kernels: its rollout would run before the lease's time and memory budget
            # checks, on a spec from the bus (a forged one can make a rollout take forever).
            self.keep(make_task(spec), spec_json)
        return self.task

    def keep(self, task: Task, spec_json: str) -> None:
        self.task, self.spec_json, self.cap = task, spec_json, lease_cap(task, self.config)

    def runnable(self, spec) -> bool:
        """Whether this worker can build the task of `spec` (a queried policy it cannot run is only a
        fallback: another responder's may be the coordinator's). Built once per spec."""
        try:
            spec_json = spec_key(spec)
        except Exception:
            return False
        if spec_json == self.spec_json or spec_json in self._runnable:
            return True
        try:
            make_task(spec)
        except Exception:
            return False
        self._runnable = {spec_json}  # the latest only: a forger must not grow it
        return True

    def record_rate(self, rate: float) -> None:
        """The rate a lease request reports: the median of the last three leases, so that one lease
        slowed by a stall (or sped up by a cache) does not move this worker's share of the batch."""
        self._rates = (self._rates + [rate])[-3:]
        self.rate = float(np.median(self._rates))


def load_kernels(task: Task) -> None:
    """Simulate one rollout of the task's default policy (the worker's warm-up of a task it was told
    to expect, built here, never from a spec off the bus), one process of this host at a time
    (lifecycle.first_compile): on a fresh host the first process compiles the kernels into numba's
    cache and the others load them, instead of each compiling the same code on shared cores. A
    failure is left to the lease's own simulation, which reports it. Slower than SLOW_LOAD_S, it
    says what it does and, done, how long it took: a fresh host's first minute is not silent."""
    t0 = time.monotonic()
    said = threading.Timer(SLOW_LOAD_S, lambda: log.info(
        "loading the %s task's kernels (a host's first run compiles them into numba's cache, once; "
        "props-worker --warm-cache does it ahead)", task.name))
    said.daemon = True
    said.start()
    with first_compile(task.name):
        try:
            mu, _ = task.default_policy()
            task.simulate(np.asarray(mu, dtype=np.float64)[None, :], np.zeros(1, dtype=np.uint64))
        except Exception:  # noqa: BLE001 - the lease's simulate raises it where it is reported
            pass
    said.cancel()
    if time.monotonic() - t0 >= SLOW_LOAD_S:
        log.info("the %s task's kernels are ready (%.1f s)", task.name, time.monotonic() - t0)


class PreparedKey(NamedTuple):
    """What prepared work is for: exactly one lease's seeds and indices of one task."""

    run: str
    job: str
    spec_json: str
    seed: int
    n: int
    antithetic: bool
    it: int
    start: int
    stop: int

    @classmethod
    def of(cls, policy: Policy, plan: SamplingPlan | FixedGains, spec_json: str, it: int, start: int, stop: int) -> PreparedKey:
        return cls(policy.run, policy.job, spec_json, policy.seed, plan.n, plan.antithetic, it, start, stop)


@dataclass
class Prepared:
    """The seed-only work of a lease: standard draws, context seeds, the task's prepared part, and
    the seconds that took (counted in the measured rate)."""

    key: PreparedKey
    z: np.ndarray
    seeds: np.ndarray
    prepared: object
    seconds: float


class FirstLease(NamedTuple):
    """An iteration's first lease (stop within the cap): the guess for the next iteration's."""

    run: str
    it: int
    start: int
    stop: int


class PrepareFailed(RuntimeError):
    pass


class Lookahead:
    """The seed-only work of the lease expected next. The coordinator offers a worker the range of
    its first lease of the previous iteration when that range is free (coordinator/leases.py), so
    that is the guess; a wrong guess costs only idle time."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.first: FirstLease | None = None
        self.ready: Prepared | None = None

    def leased(self, lease: Lease, stop: int) -> None:
        """A lease of [lease.start, stop) to work on: the iteration's first is the next guess."""
        if self.first is None or (self.first.run, self.first.it) != (lease.run, lease.it):
            self.first = FirstLease(lease.run, lease.it, lease.start, stop)

    def prepare(self, it: int, policy: Policy | None, plan, task: Task | None, spec_json: str) -> bool:
        """Do the seed-only work of the lease expected in iteration it + 1 (iteration `it` is leased
        out or its last results are sent). True when it prepared something new; PrepareFailed when
        the task's seed-only work raised (a spec that cannot run: the lease will say so)."""
        first = self.first
        if first is None or policy is None or task is None or (first.run, first.it) != (policy.run, it):
            return False
        key = PreparedKey.of(policy, plan, spec_json, it + 1, first.start, first.stop)
        if self.ready is not None and self.ready.key == key:
            return False
        self.ready = None
        t = time.perf_counter()
        try:
            idx = np.arange(first.start, first.stop)
            seeds = context_seeds(policy.seed, it + 1, idx, policy.purpose)
            z = standard_draws(policy.seed, it + 1, idx, plan.n, plan.antithetic, policy.purpose)
            self.ready = Prepared(key, z, seeds, task.prepare(seeds), time.perf_counter() - t)
        except Exception as e:
            raise PrepareFailed(f"preparing [{first.start}, {first.stop}) of iteration {it + 1} failed: {type(e).__name__}: {e}") from None
        return True

    def take(self, lease: Lease, stop: int, policy: Policy, plan, spec_json: str) -> Prepared | None:
        """The prepared work if it is exactly this lease's [start, stop) (same run, task, seeds and
        indices), else None. Work prepared for a later iteration is kept (a backup lease of this one
        may come first)."""
        p = self.ready
        if p is None:
            return None
        if p.key == PreparedKey.of(policy, plan, spec_json, lease.it, lease.start, stop):
            self.ready = None
            return p
        if p.key.run != lease.run or p.key.it <= lease.it:
            self.ready = None  # a guess that did not come true
        return None
