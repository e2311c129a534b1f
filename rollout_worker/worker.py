"""The stateless rollout worker: ask for a lease, simulate it as one batch, submit until acknowledged.

Everything a worker needs is in the policy and the lease, so workers may join, die or be restarted
at any moment. With --procs P the worker runs P such loops in processes started with `spawn`
(zenoh does not survive fork), each with its own session and liveliness token, each leaving
within 2 s of a signal or of its parent's death (whatever killed it).

Nobody on the bus is trusted (anyone can declare a run's queryables or publish on its policy key
in the plain profile): every reply and push is checked against the run's task spec and this
worker's caps before any work (check_policy, check_lease, lease_cap, wait_seconds, check_ack),
bad input is logged (rate-limited) and answered by backing off, and no message makes a worker
exit but a task spec the coordinator keeps serving that this worker cannot run (SPEC_REFUSALS).
"""
from __future__ import annotations

import gc
import json
import logging
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass

import numpy as np

from props.sampling import FixedGains, SamplingPlan, context_seeds, gains_from_draws, standard_draws
from protocol import Ack, Lease, LeaseRequest, Policy, ProtocolError, Reject, RunKeys, Submit, Wait, bus, decode, keys
from protocol.codec import MAX_MESSAGE_BYTES
from protocol.messages import MAX_SAMPLES, Message

from .tasks import Task, TaskSpecError, make_task

log = logging.getLogger("props.worker")

EXIT_SPEC_REFUSED = 3


@dataclass(frozen=True)
class WorkerConfig:
    connect: tuple[str, ...] = ()  # routers (or the coordinator's embedded one); () : the zenoh config's, else tcp/127.0.0.1:7447
    run: str = ""  # run id to serve; '' : the runs found on the bus, one after another (see Worker.run)
    worker_id: str = ""  # '' : host-pid-random (must be unique on the bus)
    zenoh_config: str = ""  # a zenoh config file (TLS credentials, see deploy/)
    exit_when_done: bool = False  # exit when the run finishes (local workers) instead of waiting for the next
    request_timeout_s: float = 5.0
    link_lease_ms: int = 3000
    prepare_ahead: bool = True  # told to wait, prepare the seed-only work of the lease expected next
    warm_up: str = ""  # a task name: load its kernels and measure a rate before the first lease (local workers)
    prefix: str = ""  # unpinned: serve only runs whose id starts with this (an evaluation's id)
    discover_s: float = 0.5  # unpinned: seconds between two looks for a run on the bus
    # Caps on what one lease may cost, whatever a responder claims (see lease_cap). A lease larger
    # than they allow is simulated up to them and submitted as such: the coordinator takes a
    # submission of a lease's first part and leases the rest again.
    max_lease_samples: int = 16_384  # samples simulated per lease (16 x the coordinator's default max lease)
    max_lease_rollout_steps: int = 4_000_000  # task.work_per_rollout x samples per lease: its time (a quadrotor lease of 1024 is 1.5 M)
    max_lease_bytes: int = 256 << 20  # task.bytes_per_rollout x samples per lease: its memory


def default_worker_id() -> str:
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:24] or "host"
    return f"{host}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


class SpecRefused(RuntimeError):
    pass


# ---- what a worker accepts from the bus ------------------------------------------------------------
# |mu| and |factor| at most this: the car's controller saturates every input beyond gains of 1e6
# (CarTask.GAIN_MAX), no trained policy comes near it, and it keeps every drawn gain finite and
# small enough to square in any task: a standard draw is below 8.7 in size (Box-Muller on 53-bit
# uniforms), so |xi| <= 1e6 (1 + 64 x 8.7) < 6e8 and |xi|^2 summed over 64 gains < 3e19.
# mu = sigma = 1e308 decoded fine (finite) and made every gain infinite inside the task.
GAIN_LIMIT = 1e6
# A worker never sleeps longer than this on a `wait`, whatever retry_s says (3600 is a valid
# wait): the coordinator's policy pushes wake it sooner anyway, and a forged wait cost an hour.
MAX_WAIT_S = 2.0
BACKOFF_S = (0.1, MAX_WAIT_S)  # after bad input: sleep from 0.1 s, doubling to 2 s, reset by an acknowledged submission
MAX_REPLY_BYTES = 64 * 1024  # a lease, wait, ack or reject is under 5 KiB (a reason is at most 4096 bytes)
MAX_POLICY_BYTES = 256 * 1024  # a policy: mu (n <= 64), factor (n, n) at most 32 KiB, a task spec of a few KiB
# Replies read per query, past those a worker refuses: a forger may answer first, and many times
# (each reply is size-capped before decoding, MAX_REPLY_BYTES / MAX_POLICY_BYTES).
MAX_REPLIES = 64
MAX_PUSHED = 4  # pushed policies kept ahead of the cached one (a forger may push many iterations)
# A task spec this worker cannot run (unknown task or version, a parameter it does not know) makes
# it exit (EXIT_SPEC_REFUSED) only when the coordinator's queryable serves it this many times in a
# row over at least this many seconds: one forged push or reply must not kill a worker.
SPEC_REFUSALS = 3
SPEC_REFUSAL_S = 5.0
COMPLAIN_EVERY_S = 10.0  # bad input of one kind is logged at most this often (with a count of the rest)
SUBMIT_OVERHEAD = 4096  # bytes of a submit beyond its arrays (fields, msgpack framing)


def read(raw, run: str, *types: type[Message], limit: int = MAX_REPLY_BYTES) -> Message:
    """A reply or push -> its message, or ProtocolError: too large (before decoding anything), not
    one of `types`, malformed, or of another run."""
    if raw is not None and len(raw) > limit:
        raise ProtocolError("oversized", f"{len(raw)} bytes exceed the {limit} a worker reads for {'/'.join(t.TYPE for t in types)}")
    msg = decode(raw, *types)
    if msg.run != run:
        raise ProtocolError("wrong_run", f"{msg.TYPE} of run {msg.run!r}, not {run!r}")
    return msg


def check_policy(policy: Policy, task: Task) -> str | None:
    """Why this worker will not sample from `policy` for the task built from its spec, or None."""
    n = task.n
    if policy.mu.shape != (n,):
        return f"the policy has {policy.mu.shape[0] if policy.mu.ndim == 1 else policy.mu.shape} gains, its task {task.name} has {n}"
    for name in ("mu", "factor"):
        a = getattr(policy, name)
        if not np.all(np.isfinite(a)) or np.max(np.abs(a), initial=0.0) > GAIN_LIMIT:
            return f"policy.{name} must be finite with |value| <= {GAIN_LIMIT:g}"
    return None


def check_lease(lease: Lease, policy: Policy) -> str | None:
    """Why this worker will not simulate `lease` of `policy` (its batch is [0, M)), or None."""
    if lease.run != policy.run or lease.it != policy.it:
        return f"lease of run {lease.run!r} iteration {lease.it}, policy of {policy.run!r} iteration {policy.it}"
    if not 0 <= lease.start < lease.stop <= policy.M:
        return f"lease [{lease.start}, {lease.stop}) is not inside the batch [0, {policy.M})"
    return None


def lease_cap(task: Task, config: WorkerConfig) -> int:
    """The most samples of one lease this worker simulates for `task`: config.max_lease_samples,
    the time and memory budgets (what the task declares one rollout costs: work_per_rollout steps,
    bytes_per_rollout bytes), and a submission that fits a message (xi (k, n), costs, collided).
    0: not even one sample."""
    steps, nbytes = int(task.work_per_rollout), int(task.bytes_per_rollout)
    if steps < 1 or nbytes < 1:
        return 0
    by_message = (MAX_MESSAGE_BYTES - SUBMIT_OVERHEAD) // (8 * task.n + 9)
    return max(0, min(config.max_lease_samples, MAX_SAMPLES, by_message, config.max_lease_rollout_steps // steps,
                      config.max_lease_bytes // nbytes))


def wait_seconds(wait: Wait) -> float:
    """How long a worker sleeps on a `wait`: retry_s, at most MAX_WAIT_S."""
    return min(max(float(wait.retry_s), 0.0), MAX_WAIT_S)


def check_ack(ack: Ack, sub: Submit) -> str | None:
    """Why `ack` is no acknowledgement of `sub`, or None: its iteration and lease, and counts that
    add up to at most the samples sent."""
    k = sub.stop - sub.start
    if (ack.run, ack.it, ack.lease) != (sub.run, sub.it, sub.lease):
        return f"ack for run {ack.run!r} iteration {ack.it} lease {ack.lease}, not {sub.run!r} {sub.it} {sub.lease}"
    if not (0 <= ack.accepted and 0 <= ack.duplicates and ack.accepted + ack.duplicates <= k):
        return f"ack counts accepted {ack.accepted} + duplicates {ack.duplicates} for {k} samples sent"
    return None


def same_policy(a: Policy, b: Policy) -> bool:
    """Two policies that draw the same samples (and name the same run, iteration and task)."""
    return (
        (a.run, a.it, a.job, a.algorithm, a.M, a.seed, a.antithetic, a.b) == (b.run, b.it, b.job, b.algorithm, b.M, b.seed, b.antithetic, b.b)
        and a.mu.shape == b.mu.shape and a.factor.shape == b.factor.shape
        and np.array_equal(a.mu, b.mu) and np.array_equal(a.factor, b.factor)
        and _same_spec(a.task, b.task)
    )


def _spec_key_or_repr(spec) -> str:
    try:
        return _spec_key(spec)
    except TaskSpecError:
        return repr(spec)


def _same_spec(a, b) -> bool:
    try:
        return _spec_key(a) == _spec_key(b)
    except TaskSpecError:
        return False


def _spec_key(spec) -> str:
    """A task spec as canonical JSON (what the cached task was built from); TaskSpecError when it is
    no JSON data (msgpack may carry bytes or non-string keys)."""
    try:
        return json.dumps(spec, sort_keys=True, allow_nan=True)
    except (TypeError, ValueError, RecursionError) as e:
        raise TaskSpecError(f"a task spec must be JSON data: {type(e).__name__}: {e}") from None


@dataclass
class _Cache:
    """Per-worker caches: the policy of the current iteration and the task built from its spec."""

    policy: Policy | None = None
    plan: SamplingPlan | FixedGains | None = None
    source: str = ""  # where the policy came from: "push" or "query" (the coordinator's queryable)
    task: Task | None = None
    spec_json: str = ""
    cap: int = 0  # lease_cap of the task
    rate: float = 0.0  # samples/s: the median over the last three leases (0: unknown)


@dataclass
class _Prepared:
    """The seed-only work of a lease expected next: `key` says for what (run, job, task spec, seed
    root, gain count, antithetic, iteration, start, stop); standard draws, context seeds, the task's
    prepared part, and the seconds that took (counted in the measured rate)."""

    key: tuple
    z: np.ndarray
    seeds: np.ndarray
    prepared: object
    seconds: float


@dataclass
class _Refusals:
    """The task spec the coordinator's queryable served and this worker could not run, how often in
    a row and since when (SPEC_REFUSALS)."""

    spec_json: str
    count: int
    since: float


class Worker:
    def __init__(self, config: WorkerConfig, stop: threading.Event | None = None, *, own_process: bool = False) -> None:
        """own_process: this worker is the process's only job (a spawned simulation process), so it
        may tune the process (the garbage collector); False in a host program's thread."""
        self.config = config
        self.own_process = own_process
        self.worker_id = keys.check_id(config.worker_id or default_worker_id(), "worker id")
        self.stop = stop or threading.Event()
        self.cache = _Cache()
        self.run_id = ""  # the run being served (pushes of another run are ignored)
        # Pushed policies by iteration, at most MAX_PUSHED, None where two pushes (or a push and the
        # cached policy) disagreed: that iteration's policy is then asked of the queryable. Shared
        # with zenoh's thread under _lock.
        self._pushed: dict[int, Policy | None] = {}
        self._doubt: int | None = None  # iteration whose cached policy a push contradicted: ask the queryable again
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._first_lease: tuple | None = None  # (run, it, start, stop) of this iteration's first lease (stop within the cap)
        self._prepared: _Prepared | None = None
        self._rates: list[float] = []  # samples/s of the last leases (or of the warm-up batch)
        self._refusals: _Refusals | None = None
        self._runnable_specs: set[str] = set()  # the last queried spec this worker could build (_runnable)
        self._backoff_s = BACKOFF_S[0]
        self._complaints: dict[str, list] = {}  # kind -> [last logged (monotonic), suppressed since]; kinds are literals
        self.stats = {"leases": 0, "samples": 0, "submits": 0, "retries": 0, "rejected": 0, "prepared_used": 0,
                      "prepared_after_submit": 0, "bad_input": 0, "distrusted": 0}

    # ---- bus -------------------------------------------------------------------------------------
    def _session(self):
        """The worker's session, or None when stopped while waiting for a router (the wait is logged:
        a wrong address or a refused certificate looks exactly like a router that is not up yet)."""
        conf = bus.make_config(
            "client", connect=list(self.config.connect), config_file=self.config.zenoh_config or None,
            link_lease_ms=self.config.link_lease_ms,
        )
        log.info("worker %s connecting to %s", self.worker_id, ", ".join(bus.endpoints(conf, "connect")))
        return bus.open_session(conf, stop=self.stop, on_wait=lambda message: log.warning("worker %s %s", self.worker_id, message))

    def _alive(self, session, run: str = "") -> list[str]:
        """Runs whose coordinator is on the bus (those of the config's prefix; only `run` if given)."""
        return bus.alive_runs(session, min(2.0, self.config.request_timeout_s), prefix=self.config.prefix, run=run)

    def _find_run(self, session, finished: set[str]) -> str | None:
        """The first run on the bus this worker has not seen finish; None once stopped."""
        said = False
        while not self.stop.is_set():
            todo = [r for r in self._alive(session) if r not in finished]
            if todo:
                return todo[0]
            if not said:
                log.info("no coordinator on the bus%s; waiting", " but of finished runs" if finished else " yet")
                said = True
            self.stop.wait(self.config.discover_s)
        return None

    def _ask(self, session, key: str, payload: bytes, meanwhile=None, accept=None):
        """A query: (ok, payload) of a reply, or None when nobody answered (coordinator away).
        `meanwhile` runs between sending the query and reading its answer.

        Every responder of the key answers (protocol.bus: target ALL), so a forged one cannot hide
        the coordinator. `accept(payload)` (a reader that raises on what it refuses) returns True
        for a reply to act on at once (work), False for one only to fall back on (a reply that would
        make this worker leave or give up: `finished`, a refusal, a spec it cannot run): then the
        rest of the replies are read, up to MAX_REPLIES, and the first one to act on wins. A forged
        `finished` or unrunnable spec alone can therefore make a worker leave only where no genuine
        coordinator answers at all. When it takes none, the first reply is returned (the caller reads
        it again and says why)."""
        replies = bus.send_query(session, key, payload, self.config.request_timeout_s)
        if meanwhile is not None:
            meanwhile()
        first = got = bus.first_reply(replies)
        if accept is None:
            return first
        fallback = None
        for _ in range(MAX_REPLIES):
            if got is None:
                break
            try:
                act = accept(got[1])
            except Exception:  # refused: read the next reply, if any
                act = None
            if act:
                return got
            if act is False and fallback is None:
                fallback = got
            got = bus.first_reply(replies)
        return fallback or first

    # ---- bad input --------------------------------------------------------------------------------
    def _complain(self, kind: str, message: str, level: int = logging.WARNING) -> None:
        """Log bad input, at most once per COMPLAIN_EVERY_S per kind (a literal), with a count of the
        rest: a responder flooding the worker must not flood its log too."""
        now = time.monotonic()
        last = self._complaints.setdefault(kind, [-float("inf"), 0])
        if now - last[0] < COMPLAIN_EVERY_S:
            last[1] += 1
            return
        more = f" ({last[1]} more like it in the last {COMPLAIN_EVERY_S:g} s)" if last[1] else ""
        last[0], last[1] = now, 0
        log.log(level, "worker %s: %s%s", self.worker_id, message[:400], more)

    def _bad(self, kind: str, message: str, level: int = logging.WARNING) -> None:
        """Bad input: say so (rate-limited) and back off (BACKOFF_S), so that a responder answering
        garbage at bus speed gets no more than a few queries a second."""
        self.stats["bad_input"] += 1
        self._complain(kind, message, level)
        self.stop.wait(self._backoff_s)
        self._backoff_s = min(BACKOFF_S[1], self._backoff_s * 2)

    def _forget_policy(self, it: int | None = None) -> None:
        """Drop the cached policy (of iteration `it`, if given) and trust no push for that iteration:
        its policy is asked of the queryable next."""
        with self._lock:
            cached = self.cache.policy
            if cached is not None and (it is None or cached.it == it):
                self._pushed[cached.it] = None
                self.cache.policy, self.cache.plan, self.cache.source = None, None, ""
            if it is not None and it in self._pushed:
                self._pushed[it] = None
            while len(self._pushed) > MAX_PUSHED:
                del self._pushed[max(self._pushed)]
            self._doubt = None

    def _distrust(self, kind: str, message: str, it: int | None = None, level: int = logging.WARNING) -> None:
        """A policy (or a lease of it) this worker will not work on: forget it, say so, back off."""
        self.stats["distrusted"] += 1
        self._forget_policy(it)
        self._bad(kind, message, level)

    # ---- a run -------------------------------------------------------------------------------------
    def _warm_up(self, name: str, batch: int = 16) -> None:
        """Load the expected task's compiled kernels now, while the coordinator starts, and time a
        small batch, so that the first lease request carries a measured rate (a full-size lease at
        once instead of a 4-sample probe). A task of another spec is simply built again later."""
        from .tasks import default_task

        try:
            task = default_task(name)
        except TaskSpecError as e:  # the coordinator's spec decides; its refusal says what to install
            log.debug("no warm-up: %s", e)
            return
        mu, _ = task.default_policy()
        gains, seeds = np.tile(mu, (batch, 1)), np.arange(batch, dtype=np.uint64)
        task.simulate(gains[:1], seeds[:1])
        t = time.perf_counter()
        task.simulate(gains, seeds)
        self.cache.task, self.cache.spec_json, self.cache.cap = task, _spec_key(task.spec), lease_cap(task, self.config)
        self._record_rate(batch / max(time.perf_counter() - t, 1e-6))

    def run(self) -> int:
        """Serve until stopped (or the run finishes, with exit_when_done). Returns an exit code.

        Pinned (config.run), the worker waits for its coordinator whatever happens (it may be
        resumed). Unpinned, it serves the first run it finds (of config.prefix), leaves it when it
        finishes or its coordinator's token is gone, and looks for the next, never again one it saw
        finish or whose task spec it refused (pinned, that refusal exits EXIT_SPEC_REFUSED)."""
        if self.config.warm_up:
            self._warm_up(self.config.warm_up)
        opened = self._session()
        if opened is None:
            return 0  # stopped while waiting for a router
        if self.own_process:
            # Everything loaded so far (numba, zenoh, the task's kernels) lives as long as the
            # process: out of the collector's sight, a full collection costs 0.3 ms, not 35
            # (measured: it stalled a car lease every ~75 batches).
            gc.freeze()
        with opened as session:
            finished: set[str] = set()
            while not self.stop.is_set():
                run = self.config.run or self._find_run(session, finished)
                if run is None:
                    return 0
                try:
                    outcome = self._serve_run(session, RunKeys(run))
                except SpecRefused as e:
                    log.error("%s", e)
                    if self.config.run or self.config.exit_when_done:
                        return EXIT_SPEC_REFUSED
                    outcome = "finished"  # unpinned: skip it for good, another run may be ours
                if outcome == "finished":
                    finished.add(run)
                if self.config.exit_when_done or self.config.run:
                    return 0
                if outcome in ("finished", "gone"):
                    log.info("run %s %s; looking for the next run", run, "finished" if outcome == "finished" else "lost its coordinator")
            return 0

    def _serve_run(self, session, k: RunKeys) -> str:
        """Hold a token and serve one run: 'finished', 'gone' (its coordinator) or 'stopped'."""
        # A new run: nothing of the last one may be taken for this one's (iteration numbers repeat).
        with self._lock:
            self.cache.policy, self.cache.plan, self.cache.source = None, None, ""
            self._pushed, self._doubt, self.run_id = {}, None, k.run
        self._first_lease, self._prepared, self._refusals = None, None, None
        token = session.liveliness().declare_token(k.alive_worker(self.worker_id))
        # Policies are pushed too: a worker told to wait wakes as soon as the next one is out.
        pushed = session.declare_subscriber(k.policy, self._on_policy_push)
        try:
            return self._serve(session, k)
        finally:
            pushed.undeclare()
            token.undeclare()

    def _on_policy_push(self, sample) -> None:
        """Zenoh thread: note the pushed policy and wake the loop (no bus calls here, nothing raised)."""
        try:
            self._take_push(sample.payload.to_bytes())
        except Exception as e:  # never into zenoh's thread; take_push raises nothing it knows of
            self._complain("push", f"ignoring a pushed policy: {type(e).__name__}: {e}")

    def _forget_pushed_before(self, it: int) -> None:
        """Told to wait in iteration `it`: pushes of earlier iterations are history. A worker that
        only waits installs no policy, so without this its MAX_PUSHED slots stayed full of the
        iterations just after its last lease, every later push was "farther" and dropped, nothing
        woke it, and it asked only every retry_s: a worker that joined a run of fast batches got a
        lease once in 6 batches (measured)."""
        with self._lock:
            for old in [k for k in self._pushed if k < it]:
                del self._pushed[old]

    def _take_push(self, raw: bytes) -> bool:
        """A pushed policy is a hint, not an order: it is kept for its iteration (at most MAX_PUSHED
        of them), unless another push or the cached policy says otherwise for that iteration; then
        that iteration's policy is asked of the coordinator's queryable (a forged push of the next
        iteration froze a run when the highest iteration won and later pushes of it were ignored).
        Wakes the loop when it learnt something; True then."""
        try:
            policy = read(raw, self.run_id, Policy, limit=MAX_POLICY_BYTES)
        except ProtocolError as e:
            self._complain("push", f"ignoring an unreadable pushed policy: {e}")
            return False
        with self._lock:
            cached, it = self.cache.policy, policy.it
            if cached is not None and it < cached.it:
                return False  # an old one
            if cached is not None and it == cached.it:
                # Neither replaced nor ignored: a push that contradicts the cached policy has the
                # queryable asked again (once: what it confirmed stands for this iteration).
                new = conflict = not same_policy(cached, policy) and self.cache.source != "confirmed" and self._doubt != it
                if conflict:
                    self._doubt = it
            elif it in self._pushed:
                prev = self._pushed[it]
                new = conflict = prev is not None and not same_policy(prev, policy)
                if conflict:
                    self._pushed[it] = None  # two policies for one iteration: ask the queryable
            else:
                self._pushed[it], conflict = policy, False
                while len(self._pushed) > MAX_PUSHED:  # keep the nearest iterations: the next one is the one needed
                    del self._pushed[max(self._pushed)]
                new = it in self._pushed
        if conflict:
            self._complain("push_disagrees", f"pushed policies of iteration {it} disagree; asking the queryable", logging.INFO)
        if new:
            self._wake.set()
        return new

    def _serve(self, session, k: RunKeys) -> str:
        """The lease loop of one run: 'finished', 'gone' or 'stopped' (see _serve_run)."""
        backoff, served, silent = 0.05, False, 0
        # A pinned worker stays, whatever it hears: its coordinator may come back with --resume.
        # An unpinned one leaves a run that finished or lost its coordinator (another may be on the
        # bus), and so does a throw-away worker (exit_when_done) once it has served its run.
        may_leave = not self.config.run or self.config.exit_when_done
        reader = lambda raw: read(raw, k.run, Lease, Wait, Reject)  # noqa: E731

        def work(raw) -> bool:  # a lease or a wait is acted on; "finished" or a refusal only if nobody says otherwise
            msg = reader(raw)
            return isinstance(msg, Lease) or (isinstance(msg, Wait) and not msg.finished)

        while not self.stop.is_set():
            req = LeaseRequest(run=k.run, it=self.cache.policy.it if self.cache.policy else 0, worker=self.worker_id, rate=self.cache.rate)
            got = self._ask(session, k.lease, req.encode(), None, work)
            if got is None and may_leave and (served or not self.config.run) and not self._alive(session, k.run):
                log.info("the coordinator of run %s is gone; leaving it", k.run)
                return "gone"
            if got is None:
                if silent % 15 == 0:  # said once, then about every 30 s: a pinned worker may wait for hours
                    log.info("coordinator of run %s is not answering; asking again (every 2 s at most)", k.run)
                silent += 1
                self.stop.wait(backoff)
                backoff = min(2.0, backoff * 2)
                continue
            backoff, served, silent = 0.05, True, 0
            try:
                msg = reader(got[1])
            except ProtocolError as e:
                self._bad("lease_reply", f"unreadable lease reply ({e}); is the coordinator a compatible version?", logging.ERROR)
                continue
            if isinstance(msg, Reject):
                self._bad("lease_refused", f"lease request refused: {msg.reason} ({msg.code})", logging.ERROR)
                continue
            if isinstance(msg, Wait):
                if msg.finished and may_leave:
                    return "finished"
                if not msg.finished:
                    self._forget_pushed_before(msg.it)
                if not msg.finished and self.config.prepare_ahead:
                    self._prepare_next(msg.it)
                self._wake.wait(wait_seconds(msg))
                self._wake.clear()
                continue
            self._work(session, k, msg)
        return "stopped"

    def _policy_for(self, session, k: RunKeys, it: int) -> bool:
        """Make the cached policy iteration `it`'s, checked against its task and this worker's caps:
        the cached one, a push of that iteration nobody contradicted, else the queryable's. False
        when there is none to work on (the caller asks for a new lease)."""
        with self._lock:
            cached, doubt = self.cache.policy, self._doubt is not None and self._doubt == it
            if cached is not None and cached.it == it and cached.run == k.run and not doubt:
                return True
            pushed = None if doubt else self._pushed.get(it)
        if pushed is not None and pushed.run == k.run:
            return self._install(k, pushed, "push")
        policy = self._query_policy(session, k)  # a late joiner, a push not arrived yet, or one in doubt
        if policy is None:
            return False
        if policy.it != it:
            # The coordinator moved on meanwhile (rare: leases are of its current policy), or the
            # lease is not its own: ask for a new lease, after a pause.
            self._bad("lease_iteration", f"a lease of iteration {it} while the policy is iteration {policy.it}", logging.INFO)
            return False
        if doubt and cached is not None and cached.it == it:
            with self._lock:
                self._doubt = None
                confirmed = same_policy(cached, policy)
                if confirmed:
                    self.cache.source = "confirmed"  # the queryable's: pushes of this iteration no longer count
            if confirmed:
                return True
            if self.cache.source != "push":
                # The queryable said one thing, then another: trust neither, start afresh.
                self._distrust("policy_disagrees", f"run {k.run} iteration {it}: the policy queryable answers two policies", it)
                return False
        return self._install(k, policy, "query")

    def _query_policy(self, session, k: RunKeys) -> Policy | None:
        reader = lambda raw: read(raw, k.run, Policy, limit=MAX_POLICY_BYTES)  # noqa: E731
        got = self._ask(session, k.policy, b"", None, lambda raw: self._runnable(reader(raw)))
        if got is None:
            return None
        try:
            return reader(got[1])
        except ProtocolError as e:
            self._bad("policy_reply", f"no usable policy in the reply ({e})", logging.ERROR)
            return None

    def _install(self, k: RunKeys, policy: Policy, source: str) -> bool:
        """Build (or reuse) the task of `policy`'s spec, check the policy against it, and cache both.
        False, the policy distrusted, on anything this worker will not run; SpecRefused when the
        queryable keeps serving a spec this worker cannot run (SPEC_REFUSALS)."""
        where = f"policy of run {k.run} iteration {policy.it} ({'pushed' if source == 'push' else 'from the queryable'})"
        try:
            spec_json = _spec_key(policy.task)
            if spec_json != self.cache.spec_json:
                task = make_task(policy.task)
                self.cache.task, self.cache.spec_json, self.cache.cap = task, spec_json, lease_cap(task, self.config)
        except TaskSpecError as e:
            if source == "push":  # anyone may push: only the queryable's refusal counts
                self._distrust("spec", f"{where}: this worker cannot run its task spec: {e}", policy.it)
            else:
                self._refuse_spec(k, _spec_key_or_repr(policy.task), e, policy.it)
            return False
        except Exception as e:  # a spec the task's validation let through, and its constructor did not
            self._distrust("task", f"{where}: building its task failed: {type(e).__name__}: {e}", policy.it)
            return False
        self._refusals = None  # a spec this worker runs: any streak of refusals is over
        task = self.cache.task
        why = check_policy(policy, task)
        if why is None and self.cache.cap < 1:
            why = (f"one rollout of its task ({task.work_per_rollout} steps, {task.bytes_per_rollout} bytes) exceeds this "
                   f"worker's budget: max_lease_rollout_steps {self.config.max_lease_rollout_steps}, max_lease_bytes "
                   f"{self.config.max_lease_bytes}")
        try:
            # A certification of one gain vector runs mu on every sample (factor zeros, protocol.JOBS).
            plan = None if why else (FixedGains(policy.mu) if policy.job == "certify/gains" else SamplingPlan(policy.mu, policy.factor, policy.antithetic))
        except ValueError as e:
            why = str(e)
        if why is not None:
            self._distrust("policy", f"{where}: {why}", policy.it)
            return False
        with self._lock:
            self.cache.policy, self.cache.plan, self.cache.source = policy, plan, source
            self._pushed = {i: p for i, p in self._pushed.items() if i > policy.it}
            if self._doubt is not None and self._doubt <= policy.it:
                self._doubt = None
        return True

    def _runnable(self, policy: Policy) -> bool:
        """Whether this worker can build the policy's task (a queried policy it cannot run is only a
        fallback: another responder's may be the coordinator's). Built once per spec."""
        try:
            spec_json = _spec_key(policy.task)
        except Exception:
            return False
        if spec_json == self.cache.spec_json or spec_json in self._runnable_specs:
            return True
        try:
            make_task(policy.task)
        except Exception:
            return False
        self._runnable_specs = {spec_json}  # the latest only: a forger must not grow it
        return True

    def _refuse_spec(self, k: RunKeys, spec_json: str, error: TaskSpecError, it: int) -> None:
        """The queryable served a spec this worker cannot run: SpecRefused once it did so
        SPEC_REFUSALS times in a row over SPEC_REFUSAL_S seconds or more, else back off and ask again."""
        now, r = time.monotonic(), self._refusals
        if r is None or r.spec_json != spec_json:
            r = self._refusals = _Refusals(spec_json, 0, now)
        r.count += 1
        message = f"refusing run {k.run}: this worker cannot run its task spec: {error}"
        if r.count >= SPEC_REFUSALS and now - r.since >= SPEC_REFUSAL_S:
            raise SpecRefused(message)
        self._distrust("spec", f"{message} (asking again: refused {r.count} time(s) in {now - r.since:.1f} s)", it)

    def _prepare_next(self, it: int) -> bool:
        """Told to wait in iteration `it` (its batch is leased out, or the policy is being updated), or
        having sent the results of the batch's last lease: do now the seed-only work of the lease
        expected in iteration it + 1. The coordinator offers a worker the range of its first lease of
        the previous iteration when that range is free (coordinator/leases.py), so that is the
        guess; a wrong guess costs only this idle time. True when it prepared something new."""
        first, policy, plan, task = self._first_lease, self.cache.policy, self.cache.plan, self.cache.task
        if first is None or policy is None or task is None or first[:2] != (policy.run, it):
            return False
        start, stop = first[2], first[3]
        key = self._prepared_key(policy, plan, it + 1, start, stop)
        if self._prepared is not None and self._prepared.key == key:
            return False
        self._prepared = None
        t = time.perf_counter()
        try:
            idx = np.arange(start, stop)
            seeds = context_seeds(policy.seed, it + 1, idx, policy.purpose)
            z = standard_draws(policy.seed, it + 1, idx, plan.n, plan.antithetic, policy.purpose)
            self._prepared = _Prepared(key, z, seeds, task.prepare(seeds), time.perf_counter() - t)
        except Exception as e:  # the task's seed-only work of a spec that cannot run: the lease will say so
            self._complain("prepare", f"preparing [{start}, {stop}) of iteration {it + 1} failed: {type(e).__name__}: {e}")
            return False
        return True

    def _prepared_key(self, policy: Policy, plan: SamplingPlan, it: int, start: int, stop: int) -> tuple:
        return (policy.run, policy.job, self.cache.spec_json, policy.seed, plan.n, plan.antithetic, it, start, stop)

    def _take_prepared(self, lease: Lease, stop: int, policy: Policy, plan: SamplingPlan) -> _Prepared | None:
        """The prepared work if it is exactly this lease's [start, stop) (same run, task, seeds and
        indices), else None. Work prepared for a later iteration is kept (a backup lease of this one
        may come first)."""
        p = self._prepared
        if p is None:
            return None
        if p.key == self._prepared_key(policy, plan, lease.it, lease.start, stop):
            self._prepared = None
            return p
        prepared_run, prepared_it = p.key[0], p.key[6]  # see _prepared_key
        if prepared_run != lease.run or prepared_it <= lease.it:
            self._prepared = None  # a guess that did not come true
        return None

    def _work(self, session, k: RunKeys, lease: Lease) -> None:
        if not self._policy_for(session, k, lease.it):
            return
        policy, plan, task = self.cache.policy, self.cache.plan, self.cache.task
        why = check_lease(lease, policy)
        if why is not None:
            # The lease or the policy is not the coordinator's: ask for both again.
            self._distrust("lease", f"refusing a lease: {why}", lease.it)
            return
        # At most cap samples: a larger lease is done in part, the rest leased again by the coordinator.
        stop = min(lease.stop, lease.start + self.cache.cap)
        if stop < lease.stop:
            self._complain("lease_cut", f"lease [{lease.start}, {lease.stop}) exceeds this worker's caps (lease_cap {self.cache.cap}); "
                                        f"simulating [{lease.start}, {stop})", logging.INFO)
        if self._first_lease is None or self._first_lease[:2] != (lease.run, lease.it):
            self._first_lease = (lease.run, lease.it, lease.start, stop)
        t = time.perf_counter()
        try:
            idx = np.arange(lease.start, stop)
            ready = self._take_prepared(lease, stop, policy, plan)
            if ready is not None:
                xi = gains_from_draws(plan, ready.z)
                result = task.simulate(xi, ready.seeds, prepared=ready.prepared)
                self.stats["prepared_used"] += 1
            else:
                xi = gains_from_draws(plan, standard_draws(policy.seed, lease.it, idx, plan.n, plan.antithetic, policy.purpose))
                result = task.simulate(xi, context_seeds(policy.seed, lease.it, idx, policy.purpose))
            # The rate counts the preparation too: leases are sized and timed by the whole work they take.
            sim_s = time.perf_counter() - t + (ready.seconds if ready is not None else 0.0)
            costs, collided = np.asarray(result.costs, dtype=np.float64), np.asarray(result.collided, dtype=bool)
            if costs.shape != (idx.size,) or collided.shape != (idx.size,):
                raise ValueError(f"the task returned costs {costs.shape} and collided {collided.shape} for {idx.size} samples")
            sub = Submit(run=k.run, it=lease.it, lease=lease.lease, worker=self.worker_id, start=lease.start, stop=stop,
                         xi=xi, costs=costs, collided=collided, sim_s=sim_s, key=lease.key)
            payload = sub.encode()
        except Exception as e:  # a spec its validation let through and its simulation refuses, or a broken task
            self._prepared = None
            self._distrust("simulate", f"simulating [{lease.start}, {stop}) of run {k.run} iteration {lease.it} failed: "
                                       f"{type(e).__name__}: {e}", lease.it)
            return
        self._record_rate(len(idx) / max(sim_s, 1e-6))
        self.stats["leases"] += 1
        # The batch's last lease: the coordinator updates the policy as soon as these results are in,
        # so prepare the next iteration's seed-only work while the acknowledgement and the update
        # run, instead of after a lease request answered "wait" (measured: 5-7 ms a batch idle).
        meanwhile = (lambda: self._prepare_after_last(lease.it)) if lease.last and stop == lease.stop and self.config.prepare_ahead else None
        self._submit(session, k, payload, meanwhile, sub)

    def _prepare_after_last(self, it: int) -> None:
        if self._prepare_next(it):
            self.stats["prepared_after_submit"] += 1

    def _record_rate(self, rate: float) -> None:
        """The rate a lease request reports: the median of the last three leases, so that one lease
        slowed by a stall (or sped up by a cache) does not move this worker's share of the batch."""
        self._rates = (self._rates + [rate])[-3:]
        self.cache.rate = float(np.median(self._rates))

    def _submit(self, session, k: RunKeys, payload: bytes, meanwhile=None, sub: Submit | None = None) -> None:
        """Retry until acknowledged (or refused): a result is never silently lost. `meanwhile` runs
        once, while the first try is on its way. A reply that is no answer to `sub` (another run,
        iteration or lease, counts beyond the samples sent) drops the submission (its lease is
        reissued); a refusal drops the policy too (forged_gains: it is not the coordinator's)."""
        delay = 0.05

        def reader(raw):
            msg = read(raw, k.run, Ack, Reject)
            why = check_ack(msg, sub) if isinstance(msg, Ack) and sub is not None else None
            if why is not None:
                raise ProtocolError("bad_field", why)
            return msg

        while True:
            got, meanwhile = self._ask(session, k.submit, payload, meanwhile, reader), None
            if got is not None:
                try:
                    msg = reader(got[1])
                except ProtocolError as e:
                    self._bad("submit_reply", f"unusable submit reply ({e}); dropping this submission", logging.ERROR)
                    return
                self.stats["submits"] += 1
                if isinstance(msg, Ack):
                    self.stats["samples"] += msg.accepted
                    self._backoff_s = BACKOFF_S[0]  # served: whatever went wrong before is over
                else:
                    # Refused (forged_gains above all: our gains are not the coordinator's): the policy
                    # we drew them from may not be its own, so it is asked of the queryable again.
                    self.stats["rejected"] += 1
                    self._distrust("submit_refused", f"submission refused: {msg.reason} ({msg.code}); asking for the policy again",
                                   sub.it if sub is not None else None, logging.ERROR)
                return
            if self.stop.is_set():
                log.warning("stopping with an unacknowledged submission; its lease will be reissued")
                return
            self.stats["retries"] += 1
            self.stop.wait(delay)
            delay = min(2.0, delay * 2)


def exit_process(code) -> None:
    """Leave the process now, its work done and its session closed: flush the output and skip the
    interpreter's teardown, which took 0.15-0.3 s with numba, scipy and zenoh loaded (a local
    worker's exit is waited for at the end of every props-coord start)."""
    if code is None:
        code = 0
    elif not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # a closed pipe: nothing more to say
            pass
    os._exit(code)


def run_then_exit(main) -> None:
    """A console script's entry: run `main` (a typer app), then exit_process with its exit code."""
    try:
        main()
        code = 0
    except SystemExit as e:
        code = e.code
    exit_process(code)


STOP_GRACE_S = 1.5  # a stopped process that has not left by then (a query out, a lease half done) exits anyway


def leave_soon(stop: threading.Event, grace_s: float = STOP_GRACE_S, code: int = 0) -> None:
    """Set `stop`, and exit the process after grace_s if its work has not returned by then: a
    signal or a dead parent must end a process within 2 s, whatever it was waiting for."""
    stop.set()

    def deadline():
        time.sleep(grace_s)
        log.warning("still busy %.1fs after being told to stop; exiting now", grace_s)
        exit_process(code)

    threading.Thread(target=deadline, name="props-leave", daemon=True).start()


def stop_on_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM stop this process cleanly (leave_soon): for a process that is all worker."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: leave_soon(stop))


PARENT_FD_ENV = "PROPS_PARENT_FD"  # a started simulation process: the read end of a pipe its parent holds


def watch_parent(stop: threading.Event, poll_s: float = 0.5) -> None:
    """In a started process: leave (leave_soon) when the parent dies, whatever killed it, SIGKILL
    included, so that no simulation process outlives the command that started it. The parent holds
    the write end of a pipe whose read end this process got (PARENT_FD_ENV): the kernel closes it
    when the parent dies, and the read returns. A process of multiprocessing (the evaluation's
    followers) watches its parent's sentinel instead; a changed parent pid backs both up.
    PR_SET_PDEATHSIG would be Linux-only and fire when the spawning thread, not the process, ends."""
    ppid = os.getppid()
    fd = os.environ.pop(PARENT_FD_ENV, "")
    parent = mp.parent_process()
    sentinels = [int(fd)] if fd.isdigit() else ([parent.sentinel] if parent is not None and parent.sentinel is not None else [])

    def gone() -> bool:
        from multiprocessing.connection import wait

        if sentinels:
            if wait(sentinels, timeout=poll_s):
                return True
        else:
            time.sleep(poll_s)
        return os.getppid() != ppid

    def watch():
        while not gone():
            pass
        log.warning("parent process %d is gone; leaving", ppid)
        leave_soon(stop, code=1)

    threading.Thread(target=watch, name="props-parent-watch", daemon=True).start()


def process_main(config: WorkerConfig, log_level: int) -> None:
    """Entry of a started simulation process: its own session, token and signal handling."""
    logging.basicConfig(level=log_level, format="%(asctime)s %(name)s[%(process)d] %(levelname)s %(message)s")
    stop = threading.Event()
    stop_on_signals(stop)
    watch_parent(stop)
    exit_process(Worker(config, stop, own_process=True).run())


class WorkerProcess:
    """A simulation process started as `python -m rollout_worker.process`, not by multiprocessing:
    a fresh interpreter that never imports the caller's __main__, so a script without an
    `if __name__ == "__main__":` guard, `python -c`, stdin and notebooks start workers alike (with
    spawn, the re-imported script started workers of its own and they all died: the run hung).
    Zenoh does not survive fork(), and this is no fork. The multiprocessing.Process methods the
    callers use: pid, is_alive, join, terminate, kill, exitcode."""

    def __init__(self, config: WorkerConfig, log_level: int) -> None:
        read_end, self._parent_end = os.pipe()  # held open until this object is gone: see watch_parent
        env = {**os.environ, PARENT_FD_ENV: str(read_end)}
        args = json.dumps({"config": {k: list(v) if isinstance(v, tuple) else v for k, v in config.__dict__.items()},
                           "log_level": log_level})
        try:
            self._popen = subprocess.Popen([sys.executable, "-m", "rollout_worker.process", args], env=env,
                                           pass_fds=(read_end,), stdin=subprocess.DEVNULL)
        finally:
            os.close(read_end)
        self.pid = self._popen.pid

    @property
    def exitcode(self) -> int | None:
        return self._popen.poll()

    def is_alive(self) -> bool:
        return self._popen.poll() is None

    def join(self, timeout: float | None = None) -> None:
        try:
            self._popen.wait(timeout)
        except subprocess.TimeoutExpired:
            pass

    def terminate(self) -> None:
        if self.is_alive():
            self._popen.terminate()

    def kill(self) -> None:
        if self.is_alive():
            self._popen.kill()

    def __del__(self) -> None:
        try:
            os.close(self._parent_end)
        except (OSError, AttributeError):
            pass


def config_from_json(text: str) -> tuple[WorkerConfig, int]:
    data = json.loads(text)
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in data["config"].items()}
    return WorkerConfig(**values), int(data["log_level"])


def start_processes(config: WorkerConfig, procs: int, log_level: int = logging.INFO) -> list[WorkerProcess]:
    """Start `procs` worker processes (WorkerProcess); ids get a -p<k> suffix to stay unique."""
    base = config.worker_id or default_worker_id()
    return [WorkerProcess(WorkerConfig(**{**config.__dict__, "worker_id": f"{base}-p{p}" if procs > 1 else base}), log_level)
            for p in range(procs)]
