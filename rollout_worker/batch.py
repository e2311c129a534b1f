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
from .lifecycle import compiling, start_compile_helper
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
        self.warmed: set[str] = set()  # task names whose kernels warm() loaded

    def use(self, spec) -> Task:
        """The task of `spec`, built unless it is the cached one's. TaskSpecError for a spec this
        worker cannot run; whatever a task's constructor raises for one its validation let through."""
        spec_json = spec_key(spec)
        if spec_json != self.spec_json:
            # Not load_kernels of this task: its rollout would run before the lease's time and memory
            # budget checks, on a spec from the bus (a forged one can make a rollout take forever).
            # Those of the task's defaults, by name (numba compiles by type, not value): once per name.
            self.warm(spec.get("name") if isinstance(spec, dict) else None)
            self.keep(make_task(spec), spec_json)
        return self.task

    def warm(self, name) -> None:
        """Load (or compile, part by part: load_kernels) the kernels of registered task `name`, from
        its defaults, before the first lease of it: a fresh host then compiles its parts side by
        side (a helper process beside a lone worker) instead of inside one lease's simulate. Only
        for tasks of several parts (the vehicles): the others compile in their first simulate, as
        fast. Once per name; whatever fails here is left to the lease's simulation to report."""
        if not isinstance(name, str) or name in self.warmed:
            return
        self.warmed.add(name)
        from .tasks import default_task, registry

        if name not in registry():
            return
        try:
            task = default_task(name)
            if len(task.compile_parts()) < 2:
                return
        except Exception:  # noqa: BLE001 - the spec's own build reports it
            return
        load_kernels(task)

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
    """Compile or load the task's kernels (the worker's warm-up of a task it was told to expect,
    built here, never from a spec off the bus), part by part (Task.compile_parts), each part one
    process of this host at a time (lifecycle.compiling): first every part no other process is
    compiling, then the others, waiting to load what those processes compiled. So the local workers
    of a fresh host compile different parts side by side, and none compiles what another just did.
    A failure is left to the lease's own simulation, which reports it. Slower than SLOW_LOAD_S, it
    says what it does and, done, how long each part took: a fresh host's first minute is not silent."""
    t0 = time.monotonic()
    parts = task.compile_parts()
    helpers = []

    def slow() -> None:  # the first part takes longer than a load from the cache: it is being compiled
        log.info("loading the %s task's kernels, %d part(s): %s (a host's first run compiles them into numba's cache, "
                 "once; props-worker --warm-cache does it ahead)", task.name, len(parts), ", ".join(name for name, _ in parts))
        if _helper_helps(task, parts) and (helper := start_compile_helper(task.name)) is not None:
            helpers.append(helper)
            log.info("compiling the parts no process of this host is compiling in a helper process (pid %d), side by side", helper.pid)

    said = threading.Timer(SLOW_LOAD_S, slow)
    said.daemon = True
    said.start()
    left = []
    for k, (name, fn) in enumerate(parts):
        with compiling(task.name, name, wait=False) as held:
            if held:
                _load_part(task, k, len(parts), name, fn)
            else:
                left.append((k, name, fn))
    for k, name, fn in left:  # another process compiles these: wait, then load what it compiled
        with compiling(task.name, name):
            _load_part(task, k, len(parts), name, fn)
    said.cancel()
    said.join()  # a helper it started meanwhile is in `helpers` now
    for helper in helpers:  # it loads what this process compiled, then exits: reaped once done, never waited for
        threading.Thread(target=helper.wait, daemon=True).start()
    if time.monotonic() - t0 >= SLOW_LOAD_S:
        log.info("the %s task's kernels are ready (%.1f s)", task.name, time.monotonic() - t0)


def _helper_helps(task: Task, parts) -> bool:
    """A compile helper is worth starting: a part of the task's kernels that no process of this host
    is compiling (the local workers of `props-coord start` split the parts between them already), a
    second core for it, a registered task a helper can build by name (its defaults compile the same
    kernels: numba compiles by type, not value), and this process no helper itself."""
    import os

    from .lifecycle import HELPER_ENV, part_free
    from .tasks import registry

    if len(parts) < 2 or os.environ.get(HELPER_ENV) or task.name not in registry():
        return False
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return cores > 1 and any(part_free(task.name, name) for name, _ in parts[1:])


def _load_part(task: Task, k: int, of: int, name: str, fn) -> None:
    t = time.monotonic()
    try:
        fn()
    except Exception:  # noqa: BLE001 - the lease's simulate raises it where it is reported
        return
    if of > 1 and time.monotonic() - t >= SLOW_LOAD_S:
        log.info("the %s task's %s kernels are ready (part %d of %d, %.1f s)", task.name, name, k + 1, of, time.monotonic() - t)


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
