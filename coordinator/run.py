"""One PROPS run on the bus: publish, collect, tell, report, checkpoint, until a stopping rule fires.

The main thread runs the iteration; zenoh threads answer lease, submit, policy and status queries
under one short-held lock. Anything a callback wants published goes through a queue that the main
thread drains, so no callback ever blocks on the bus.
"""
from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import queue
import secrets
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from threadpoolctl import threadpool_limits

from props.algorithms import make_algorithm
from props.bound import set_threads, warm_up
from props.replay import Batch, Replay
from props.sampling import FixedGains, SamplingPlan, context_seeds, gains_from_draws, standard_draws
from props.termination import check_termination
from protocol import Ack, Lease, LeaseRequest, Policy, ProtocolError, Reject, RunKeys, Submit, Wait, decode
from protocol.messages import MAX_SAMPLES
from protocol import bus, records
from rollout_worker.tasks import make_task, published_spec

from .evaluation import certification
from . import checkpoint as ckpt
from .config import CUSTOM_ALGORITHM, ConfigError, RunConfig
from .leases import LeaseBook, batch_size, check_submit

log = logging.getLogger("props.coordinator")
AUDIT_TOLERANCE = 1e-6  # of b: an audited cost differing by more is a lie (the simulators are deterministic float64)
MAX_STRIKES = 3  # expired leases after which a worker gets no more in this batch (unless a result of it is accepted)
REJECTION_WINDOW_S = 1.0  # at most one input_rejected event per window (a flood costs bounded bytes)
REJECTION_EXAMPLE_CHARS = 200
MAX_REASON = 512  # characters of a refusal's reason (UTF-8: at most 2 KiB, under the 4 KiB string cap)
# --batch-seconds: the workers' throughput is measured over this long (clamped to [MIN, MAX]) after
# the first accepted result, which excludes their start; leases of about 0.25 s make it a dozen each.
SIZING_WINDOW_S = (1.0, 5.0)

@dataclass
class IterationState:
    """What the callbacks read: replaced (not mutated) at each iteration under the lock."""

    it: int
    plan: SamplingPlan
    policy: Policy
    book: LeaseBook
    started: float
    draws: "ExpectedDraws"
    done: threading.Event = field(default_factory=threading.Event)
    wall: float = 0.0  # seconds from publication to the last sample in


class Beside:
    """The update of pipeline_depth 1, in a thread of its own: fn() -> (state, info), of `state` on
    `replay`; or `value` at once. The main thread takes its result (or its exception)."""

    def __init__(self, fn: Callable | None, state, replay: Replay, value=None) -> None:
        self.state, self.replay = state, replay
        self._out, self._err, self._thread = value, None, None
        if fn is not None:
            def target():
                try:
                    self._out = fn()
                except BaseException as e:  # re-raised in the main thread
                    self._err = e
            self._thread = threading.Thread(target=target, name="props-tell-beside", daemon=True)
            self._thread.start()

    def result(self):
        if self._thread is not None:
            self._thread.join()
        if self._err is not None:
            raise self._err
        return self._out


class ExpectedDraws:
    """The standard draws z of one iteration's samples (props.sampling.standard_draws), from which the
    coordinator checks and stores every submitted gain (xi = mu + F z), computed for each range as
    its first submission arrives (about 0.1 ms for 300 samples) and kept for backup copies."""

    def __init__(self, seed: int, it: int, M: int, n: int, antithetic: bool, purpose: str = "train") -> None:
        self.seed, self.it, self.n, self.antithetic, self.purpose = seed, it, n, antithetic, purpose
        self.z = np.empty((M, n))
        self.ready = np.zeros(M, dtype=bool)

    def fill(self, start: int, stop: int) -> np.ndarray:
        """z of samples [start, stop), computing the rows not ready yet (threads may race on a row:
        both write the same values)."""
        missing = start + np.flatnonzero(~self.ready[start:stop])
        if missing.size:
            self.z[missing] = standard_draws(self.seed, self.it, missing, self.n, self.antithetic, self.purpose)
            self.ready[missing] = True
        return self.z[start:stop]


class Coordinator:
    MAX_PARKED = 1024  # lease requests held at once; beyond, "wait" (a flood must not pile up queries)

    def __init__(self, config: RunConfig, *, resume: bool = False, on_progress: Callable[[dict], None] | None = None,
                 certify_only: tuple[dict, list] | None = None, algorithm=None):
        """resume: continue the run in config.run_dir from its checkpoint. certify_only: (final record,
        targets) of a finished run to certify (props-coord certify): no search, no checkpoint.
        algorithm: the object of a run whose config names CUSTOM_ALGORITHM (coordinator.api.run)."""
        self.config = config.resolved()
        self.certify_only = certify_only
        self.keys = RunKeys(self.config.run_id)
        self.run_dir = Path(self.config.run_dir)
        self.on_progress = on_progress or (lambda record: None)
        self.task = make_task(self.config.task_spec())  # RunConfig refused bad task_params already
        self.published_spec = published_spec(self.task)  # with the distribution a worker lacking it must install
        if self.config.algorithm.startswith(CUSTOM_ALGORITHM):
            if algorithm is None:
                raise ConfigError(f"run {self.config.run_id!r} uses the algorithm object {self.config.algorithm!r}: only "
                                  "coordinator.api.run(algorithm=<the same object>) can run or resume it")
            self.alg = algorithm
        else:
            self.alg = make_algorithm(self.config.algorithm, self.config.algorithm_hyperparameters())
        self.lock = threading.Lock()
        self.outbox: queue.SimpleQueue = queue.SimpleQueue()
        self.workers: set[str] = set()
        self.rates: dict[str, float] = {}  # each worker's last claimed samples/s (lease sizes)
        self.measured: dict[str, float] = {}  # each worker's samples/s as measured here (lease timing)
        self.strikes: Counter = Counter()  # leases of a worker that expired in this batch since its last accepted result
        self.quarantined: set[str] = set()  # workers caught by an audit: refused for the rest of the run
        # Who delivered each sample of the replay window's batches, by iteration: (source, names) as
        # the LeaseBook had them. A worker caught later has its samples there recomputed. In memory
        # only: batches from before a --resume are not attributed (docs/protocol.md, "Audits").
        self.window_sources: dict[int, tuple[np.ndarray, list[str]]] = {}
        self.audited = 0  # samples re-simulated by audits
        self.working: set[str] = set()  # workers with results accepted in this batch
        self.working_before: set[str] = set()  # ... and in the one before
        self.asking: dict[str, None] = {}  # live workers that asked for a lease in this batch, in order of asking
        self.asking_before: dict[str, None] = {}  # ... and in the one before
        self.alpha_hints: tuple = (None, None)  # the last certified (cost, collision) alphas
        self.rejected: Counter = Counter()
        self.lease_counts: Counter = Counter()
        self.phase = "starting"  # starting | collect | update | finished
        self.parked: list = []  # (query, LeaseRequest) held during an update, answered by publish()
        self._rejections: Counter = Counter()  # refusals not written yet (aggregated, _flush)
        self._rejection_examples: dict[str, str] = {}
        self._rejections_since: float | None = None
        self.latest: dict | None = None
        self.finished_reason: dict | None = None
        self.history_predicted: float | None = None
        self.elapsed_before = 0.0
        # --batch-seconds on a fresh run: M is measured while iteration 0 is drawn (size_batch).
        self.needs_sizing = bool(self.config.batch_seconds) and certify_only is None and not resume
        self._certify_default = self.config.certify_samples == -1  # "10 M" of the M found, once sized (resolved keeps -1)
        if certify_only is not None:
            self.iteration = int(certify_only[0]["iteration"])
            self.finished_reason = certify_only[0].get("stopped_by") or {}
            self.t0 = time.monotonic()
        elif resume:
            self._load()
        else:
            self.iteration = 0
            mu0, sigma0 = self.task.default_policy()
            self.alg_state = self.alg.init(np.asarray(mu0, float), np.asarray(sigma0, float))
            self.replay = Replay(self.config.L)
            self._init_run_dir()
            self.t0 = time.monotonic()
            if not self.needs_sizing:  # else once M is known: a run killed before has nothing to resume
                self._checkpoint()  # so that a run killed during its first batch resumes too

    # ---- run directory ---------------------------------------------------------------------
    def _init_run_dir(self) -> None:
        for name in (ckpt.CHECKPOINT, ckpt.OLD_CHECKPOINT):
            if (self.run_dir / name).exists():
                older = " (written by an older version, which this one does not load)" if name == ckpt.OLD_CHECKPOINT else ""
                raise FileExistsError(
                    f"run directory {self.run_dir} already holds a run{older}; continue it with --resume {self.run_dir} "
                    "or choose another --run-dir"
                )
        self._parts = ckpt.PartStore()
        with ckpt.writing(self.run_dir, self.run_dir, None):
            self.run_dir.mkdir(parents=True, exist_ok=True)
        ckpt.write_config(self.run_dir, self._parts, {"config": self.config.to_dict(), "task_spec": self.task.spec})
        for name in (ckpt.PROGRESS, ckpt.EVENTS):
            with ckpt.writing(self.run_dir, self.run_dir / name, None):
                (self.run_dir / name).write_bytes(b"")

    def _load(self) -> None:
        """The run as its checkpoint left it; CheckpointError (naming the file) if anything in it is
        not exactly what was written, and nothing of it is ever executed (docs/run-directory.md)."""
        try:
            manifest = ckpt.read_manifest(self.run_dir)
        except FileNotFoundError:
            if self.config.batch_seconds and (self.run_dir / ckpt.CONFIG).is_file():
                raise FileNotFoundError(
                    f"--resume {self.run_dir}: the run was stopped while it sized its batch (--batch-seconds), before its "
                    f"first checkpoint: nothing to resume; start it again with props-coord start --run-dir {self.run_dir}"
                ) from None
            raise
        if manifest["finished"]:
            raise ValueError(
                f"--resume {self.run_dir}: this run already finished (see {ckpt.FINAL}); start a new run instead"
            )
        config_path = self.run_dir / ckpt.CONFIG
        try:
            saved = ckpt.read_json(config_path)
        except (OSError, ValueError) as e:
            raise ckpt.CheckpointError(config_path, f"unreadable ({e})") from None
        if not isinstance(saved, dict) or saved.get("task_spec") != self.task.spec:
            raise ValueError(f"--resume {self.run_dir}: the task spec differs from the one the run started with")
        loaded = ckpt.read_checkpoint(self.run_dir, run=self.keys.run, algorithm=self.config.algorithm, L=self.config.L,
                                      M=self.config.M, n=self.task.n, b=float(self.task.cost_bound))
        try:
            self.alg_state = self.alg.state_from_data(loaded.state_values, loaded.state_arrays,
                                                      loaded.history() if self.alg.needs_history else ())
            if self.alg_state.iteration != manifest["iteration"]:
                raise ValueError(f"the state is of iteration {self.alg_state.iteration}, the manifest's {manifest['iteration']}")
            if self.alg.plan(self.alg_state).n != self.task.n:
                raise ValueError(f"the state's policy has n = {self.alg.plan(self.alg_state).n}, the task {self.task.n}")
        except ckpt.CheckpointError:
            raise
        except (TypeError, ValueError) as e:
            raise ckpt.CheckpointError(self.run_dir / manifest["state"]["arrays"]["file"], str(e)) from None
        self.iteration = manifest["iteration"]
        self.replay = Replay(self.config.L, tuple(loaded.window))
        rs = loaded.run_state
        self.rejected = Counter(rs["rejected"])
        self.lease_counts = Counter(rs["lease_counts"])
        self.history_predicted = rs["predicted"]
        self.alpha_hints = rs["alpha_hints"]
        self.elapsed_before = rs["elapsed_s"]
        self._parts = loaded.store
        ckpt.truncate_progress(self.run_dir / ckpt.PROGRESS, self.iteration)

    def _checkpoint(self, finished: bool = False) -> None:
        values, arrays = self.alg.state_to_data(self.alg_state)
        # The replay holds the batches of the iterations just before this one (and, finished, this one's).
        end = self.iteration + int(finished)
        window = dict(zip(range(end - len(self.replay), end), self.replay.batches))
        ckpt.save_checkpoint(self.run_dir, self._parts, ckpt.Checkpoint(
            run=self.keys.run, algorithm=self.config.algorithm, iteration=self.iteration, finished=finished,
            L=self.replay.L, window=window, keep_history=self.alg.needs_history, state_values=values, state_arrays=arrays,
            run_state={
                "rejected": dict(self.rejected),
                "lease_counts": dict(self.lease_counts),
                "predicted": self.history_predicted,
                "alpha_hints": self.alpha_hints,
                "elapsed_s": self.elapsed_before + time.monotonic() - self.t0,
            },
        ))

    # ---- the run -------------------------------------------------------------------------------
    def run(self, session: bus.Session, stop: threading.Event | None = None) -> dict:
        """Run to a stopping rule on an open session; returns the final record."""
        stop = stop or threading.Event()
        self.t0 = time.monotonic()
        k = self.keys
        self.pub_policy = bus.publisher(session, k.policy, bus.MSGPACK)
        self.pub_progress = bus.publisher(session, k.progress, bus.JSON)
        self.pub_events = bus.publisher(session, k.events, bus.JSON)
        self.pub_certificate = bus.publisher(session, k.certificate, bus.JSON)
        handles = [
            session.liveliness().declare_token(k.alive_coordinator),
            session.declare_queryable(k.lease, self._on_lease, complete=True),
            session.declare_queryable(k.submit, self._on_submit, complete=True),
            session.declare_queryable(k.policy, self._on_policy_query, complete=True),
            session.declare_queryable(k.status, self._on_status_query, complete=True),
            session.liveliness().declare_subscriber(k.alive_workers, self._on_liveliness, history=True),
        ]
        # One BLAS thread for the whole run: L-BFGS-B's small products gain nothing from threads, an
        # OpenBLAS thread spinning beside the local workers made updates 5-8x slower on 2 cores, and
        # setting the limit per update cost 0.5-4 ms each time (threadpoolctl scans the libraries).
        blas = threadpool_limits(limits=1)
        try:
            if self.certify_only is None:
                self._event("run_started", config=self.config.to_dict(), resumed_at=self.iteration)
                final = self.train(stop)
                targets = self.certification_targets(final) if final is not None else []
            else:
                final, targets = self.certify_only
            # Held out: certification samples come after the policy is fixed, from streams no
            # training batch uses, and never enter the replay. A kill meanwhile resumes from the last
            # training checkpoint, which stops and certifies again: the same samples, the same result.
            if final is None or not self.certify(stop, final, targets):
                return {"interrupted": True, "iteration": self.iteration}
            return self.finish(final)
        finally:
            blas.restore_original_limits()
            if self.finished_reason:
                self._linger(stop)
            for h in reversed(handles):
                try:
                    h.undeclare()
                except Exception:  # the session may already be closing
                    pass
            # After the queryables are gone (and a callback already running has finished), so that no
            # refusal is counted but never published or written, and no lease request is left held.
            time.sleep(0.05)
            self._answer_parked()
            self._flush(force=True)

    def train(self, stop: threading.Event) -> dict | None:
        """The search: publish, collect, close, tell (ahead), report, check the stopping rule,
        checkpoint; the final record, or None when stopped. With pipeline_depth 1 the tell of the
        next policy runs beside the collection (tell_beside), on the window without this batch."""
        self.publish(self.iteration, self.alg.plan(self.alg_state), M=MAX_SAMPLES if self.needs_sizing else None)
        set_threads(self.config.coordinator_threads)  # a resource, never a result (props/bound_kernel.py: fixed blocks)
        warm_up()  # while the first batch is out: the first update would pay for it
        if self.needs_sizing and not self.size_batch(stop):
            return None
        while True:
            beside = self.tell_beside()
            if not self.collect(stop):
                return None
            done = self.close_batch()
            ahead = self.tell_beside_result(beside) if beside is not None else self.tell_ahead()
            if ahead is not None:
                # Workers start on the next batch while this one is certified and reported. If
                # the stopping rule then fires, that batch is abandoned: wasted, never wrong.
                self.publish(self.iteration + 1, self.alg.plan(ahead[0]))
            record = self.report(done)
            reasons = check_termination(
                self.iteration + 1, record["bound"]["cost"], self._termination_config(), record["bound"]["collision"]
            )
            if any(reasons.values()) or ahead is None:
                return self.conclude(done, record, reasons)
            self.alg_state, info = ahead
            self.history_predicted = info.get("bound") if isinstance(info, dict) else None
            self.iteration += 1
            self._checkpoint()

    # size the batch (--batch-seconds): M from the workers' throughput, measured on iteration 0 itself
    def size_batch(self, stop: threading.Event) -> bool:
        """Iteration 0 is published with room for MAX_SAMPLES; leases go lowest index first. Once the
        workers' throughput is measured (accepted samples per second on this coordinator's clock over
        SIZING_WINDOW_S after the first result: claimed rates never count, and a worker that hoards
        only lowers it), M = batch_seconds x throughput within [-M, MAX_SAMPLES], and the batch
        shrinks to its first M indices. Sample j depends on (seed, 0, j) alone, so the run is the one
        -M <that M> gives, bit for bit; M is written to config.json, which --resume keeps. False
        when stopped meanwhile (nothing checkpointed: the run starts again)."""
        cur, S = self.current, self.config.batch_seconds
        window = min(max(S, SIZING_WINDOW_S[0]), SIZING_WINDOW_S[1])
        first = None  # (time, samples in by worker) at the first accepted result
        while True:
            if stop.is_set():
                return False
            cur.done.wait(0.02)
            self._flush()
            self._expire(cur)
            now = time.monotonic()
            with self.lock:
                got, complete = cur.book.counts["accepted"], cur.book.complete
            if first is None and got:
                first = (now, self._delivered(cur))
            elif first is not None and (complete or now - first[0] >= window):
                break
        # Audited before they count: a worker returning made-up costs fast would otherwise set M (up
        # to 100000) for the whole run. A liar caught is quarantined, its samples discarded and
        # re-leased, and what it delivered does not count; the audit's picks are unpredictable as always.
        self.audit(cur)
        delivered = self._delivered(cur)
        samples = sum(max(0, k - first[1].get(w, 0)) for w, k in delivered.items() if w not in self.quarantined)
        rate = samples / max(now - first[0], 1e-9)
        M = batch_size(S, rate, floor=self.config.M, cap=MAX_SAMPLES, even=cur.plan.antithetic)
        workers = sorted(w for w, k in delivered.items() if k and w not in self.quarantined)
        with self.lock:
            cur.book.shrink(M)
        certify_samples = min(10 * M, MAX_SAMPLES) if self._certify_default else self.config.certify_samples
        self.config = dataclasses.replace(self.config, M=M, certify_samples=certify_samples)
        if not self.config.algorithm.startswith(CUSTOM_ALGORITHM):
            self.alg = make_algorithm(self.config.algorithm, self.config.algorithm_hyperparameters())
            mu0, sigma0 = self.task.default_policy()
            state = self.alg.init(np.asarray(mu0, float), np.asarray(sigma0, float))
            plan = self.alg.plan(state)
            if not (np.array_equal(plan.mu, cur.plan.mu) and np.array_equal(plan.factor, cur.plan.factor)):
                raise RuntimeError(f"{self.config.algorithm}: the first policy depends on M; --batch-seconds cannot size it")
            self.alg_state = state
        ckpt.write_config(self.run_dir, self._parts, {"config": self.config.to_dict(), "task_spec": self.task.spec})
        self._checkpoint()
        self._event("batch_sized", it=0, M=M, batch_seconds=S, rollouts_per_s=rate, measured_s=now - first[0],
                    samples_measured=samples, workers=workers)
        log.info("--batch-seconds %g: %.0f rollouts/s measured over %.1f s from %d worker(s): M = %d", S, rate,
                 now - first[0], len(workers), M)
        with self.lock:
            if cur.book.complete:
                cur.done.set()
        return True

    def _delivered(self, cur: IterationState) -> dict[str, int]:
        """Samples of the batch in, by the worker that delivered them."""
        with self.lock:
            source, names = cur.book.source, list(cur.book.sources)
            counts = np.bincount(source[source >= 0], minlength=len(names))
        return {w: int(k) for w, k in zip(names, counts)}

    def _linger(self, stop: threading.Event, grace_s: float = 5.0) -> None:
        """Keep answering "finished" for a moment so workers learn the run ended and leave cleanly."""
        end = time.monotonic() + grace_s
        while time.monotonic() < end and not stop.is_set():
            with self.lock:
                if not self.workers:
                    return
            self._flush()
            time.sleep(0.05)

    def _termination_config(self):
        from props.termination import TerminationConfig

        c = self.config
        return TerminationConfig(
            bound_threshold=c.bound_threshold, collision_threshold=c.collision_threshold, max_iterations=c.max_iterations
        )

    # publish: a new lease book and the policy of iteration `it`
    def publish(self, it: int, plan: SamplingPlan | FixedGains, job: str = "train", M: int | None = None) -> None:
        """A batch of M samples (default the run's M) of `plan`; job "train", or a certification job
        (protocol.messages.JOBS) whose samples come from the certification streams."""
        M = M or self.config.M
        policy = Policy(
            run=self.keys.run, it=it, job=job, task=self.published_spec, algorithm=self.config.algorithm,
            M=M, seed=self.config.seed, mu=plan.mu, factor=plan.factor, antithetic=plan.antithetic,
            b=float(self.task.cost_bound),
        )
        with self.lock:
            prev = getattr(self, "current", None)
            # Workers are offered their previous range again: they prepared its seed-only work.
            affinity = prev.book.first_ranges() if prev is not None else {}
            book = LeaseBook(M, self.task.n, self.config.lease, affinity)
            draws = ExpectedDraws(self.config.seed, it, M, plan.n, plan.antithetic, policy.purpose)
            self.current = IterationState(it, plan, policy, book, time.monotonic(), draws)
            self.working_before, self.working = self.working, set()
            self.asking_before, self.asking = self.asking, {}
            self.strikes = Counter()  # a worker locked out by expired leases gets a new chance each batch
            self.phase = "collect"
        self.pub_policy.put(policy.encode())
        self._answer_parked()

    # collect: wait until every sample index is in, expiring leases meanwhile
    def collect(self, stop: threading.Event) -> bool:
        """Until every sample index is in and the audit of the batch found no liar; False when stopped."""
        cur = self.current
        while True:
            if stop.is_set():  # also between batches that fill faster than the wait below
                return False
            while not cur.done.wait(0.05):
                self._flush()
                if stop.is_set():
                    return False
                self._expire(cur)
            if not self.audit(cur):
                break
        self._flush()
        return True

    def _expire(self, cur: IterationState) -> None:
        """Leases past their deadline closed: their indices are free again, their holders struck."""
        with self.lock:
            expired = cur.book.expire(time.monotonic())
        for rec in expired:
            self.strikes[rec.worker] += 1
            self._event("lease_expired", lease=rec.lease, worker=rec.worker, start=rec.start, stop=rec.stop, why="deadline")

    # audit: re-simulate an unpredictable share of every worker's samples before the batch is used
    def audit(self, cur: IterationState) -> bool:
        """Re-simulate max(1, ceil(fraction x n_w)) random samples of each worker w of the complete
        batch (simulation is deterministic: sample j depends on its gains and context seed alone).
        A worker whose result differs beyond AUDIT_TOLERANCE x b, or in its collision flag, is
        quarantined for the run and every sample it delivered is discarded and leased again. True when
        someone was caught (the batch is open again). The choice of samples comes from the OS's
        entropy, so no worker can predict it; it never enters a result."""
        book = cur.book
        fraction = self.config.certify_audit_fraction if cur.policy.job != "train" else self.config.audit_fraction
        if fraction <= 0:
            return False
        rng = np.random.default_rng(secrets.randbits(128))
        with self.lock:
            source, names = book.source.copy(), list(book.sources)
        picks = []
        for w in np.unique(source[source >= 0]):
            mine = np.flatnonzero(source == w)
            picks.append(rng.choice(mine, size=min(mine.size, max(1, math.ceil(fraction * mine.size))), replace=False))
        if not picks:
            return False
        idx = np.sort(np.concatenate(picks))
        truth = self.task.simulate(book.xi[idx], context_seeds(self.config.seed, cur.it, idx, cur.policy.purpose))
        b = float(self.task.cost_bound)
        wrong = (np.abs(truth.costs - book.costs[idx]) > AUDIT_TOLERANCE * b) | (truth.collided != book.collided[idx])
        self.audited += int(idx.size)
        liars = sorted({names[source[j]] for j in idx[wrong]})
        for liar in liars:
            mismatches = int(np.count_nonzero(wrong & (source[idx] == names.index(liar))))
            with self.lock:
                self.quarantined.add(liar)
                discarded = book.discard(liar)
                dropped = book.drop_worker(liar)
                cur.done.clear()
            self._event("worker_quarantined", worker=liar, audited=int(np.count_nonzero(source[idx] == names.index(liar))),
                        mismatches=mismatches, discarded=discarded, leases_dropped=len(dropped))
            log.warning("worker %s quarantined: %d of its audited samples differ from their re-simulation", liar, mismatches)
        if liars and cur.policy.job == "train":
            self.recompute_window(set(liars))
        return bool(liars)

    def recompute_window(self, liars: set[str]) -> None:
        """The samples that quarantined workers delivered in the replay window's closed batches are
        simulated again here and replaced, before the next update and certificate use them: the bound
        is computed only on audited-honest data. Their batch files get a new revision at the next
        checkpoint. Run in the coordinator (the trusted party); a liar's share of one window of car
        samples is ~0.1 ms a rollout."""
        window = dict(zip(range(self.iteration - len(self.replay), self.iteration), self.replay.batches))
        changed = False
        for it, batch in window.items():
            if it not in self.window_sources:
                continue
            source, names = self.window_sources[it]
            mine = np.isin(source, [names.index(w) for w in liars if w in names])
            idx = np.flatnonzero(mine)
            if idx.size == 0:
                continue
            truth = self.task.simulate(batch.xi[idx], context_seeds(self.config.seed, it, idx, "train"))
            costs, collided = batch.costs.copy(), batch.collided.copy()
            differ = int(np.count_nonzero((costs[idx] != truth.costs) | (collided[idx] != truth.collided)))
            costs[idx], collided[idx] = truth.costs, truth.collided
            window[it] = Batch(plan=batch.plan, xi=batch.xi, costs=costs, collided=collided, b=batch.b)
            source[idx] = -1  # recomputed here: nobody's anymore
            self._parts.revise(it)
            changed = True
            self._event("window_recomputed", it=it, workers=sorted(liars & set(names)), samples=int(idx.size), changed=differ)
            log.warning("iteration %d: %d samples of quarantined worker(s) recomputed (%d differed)", it, idx.size, differ)
        if changed:
            self.replay = Replay(self.config.L, tuple(window.values()))

    # close the batch: it joins the replay
    def close_batch(self) -> IterationState:
        cur = self.current
        with self.lock:
            self.phase = "update"
            book = cur.book
            for name, v in book.counts.items():
                self.lease_counts[name] += v
        cur.wall = time.monotonic() - cur.started
        batch = Batch(plan=cur.plan, xi=book.xi.copy(), costs=book.costs.copy(), collided=book.collided.copy(), b=float(self.task.cost_bound))
        self.previous_window = self.replay  # what tell_beside must have used (recompute_window replaces it)
        self.replay = self.replay.push(batch)
        self.window_sources[cur.it] = (book.source.copy(), list(book.sources))
        for it in [i for i in self.window_sources if i <= cur.it - self.config.L]:
            del self.window_sources[it]
        return cur

    # tell, ahead of the report: the algorithm's update from the replay (None when the run ends anyway)
    def tell_ahead(self):
        if self.iteration + 1 >= self.config.max_iterations:
            return None
        return self.alg.tell(self.alg_state, self.replay)

    # tell, beside the collection (pipeline_depth 1): the policy of batch k + 1 from the batches up
    # to k - 1, computed while batch k is drawn, so workers never wait for an update. Until there is
    # a batch to learn from, the next batch is drawn from the same policy. A deterministic function
    # of the state and the window, like tell_ahead: a resumed run recomputes it the same way.
    def tell_beside(self) -> "Beside | None":
        if not self.config.pipeline_depth:
            return None
        if self.iteration + 1 >= self.config.max_iterations:
            return Beside(None, self.alg_state, self.replay)
        state, replay = self.alg_state, self.replay
        if not replay.batches:  # the same policy again, one iteration on (states count their iterations)
            return Beside(None, state, replay, value=(dataclasses.replace(state, iteration=state.iteration + 1), {}))
        return Beside(lambda: self.alg.tell(state, replay, lagged=True), state, replay)

    def tell_beside_result(self, beside: "Beside"):
        ahead = beside.result()
        if ahead is not None and beside.replay.batches and self.previous_window is not beside.replay:
            # A worker caught during this batch had its older samples recomputed (recompute_window):
            # the update is done again, on the corrected window.
            ahead = self.alg.tell(beside.state, self.previous_window, lagged=True)
        return ahead

    # report: the bound of the policy that drew the batch is certified and published
    def report(self, cur: IterationState) -> dict:
        batch = self.replay.newest
        # The searches for alpha start from the last iteration's (checkpointed, so a resumed run
        # certifies exactly as an uninterrupted one).
        cost_bound, collision_bound = self.alg.inrun_bound(self.alg_state, self.replay, self.config.delta,
                                                           alpha_hints=self.alpha_hints)
        self.alpha_hints = (cost_bound.alpha, collision_bound.alpha)
        wall = cur.wall
        policy = self.alg.policy(self.alg_state)
        record = {
            "algorithm": self.config.algorithm,
            "task": self.config.task,
            "M": self.config.M,
            "L": self.config.L,
            "delta": self.config.delta,
            "b": float(self.task.cost_bound),
            "cost": {
                "mean": float(batch.costs.mean()),
                "std": float(batch.costs.std()),
                "min": float(batch.costs.min()),
                "max": float(batch.costs.max()),
            },
            "collision_rate": float(batch.collided.mean()),
            "bound": {
                "cost": cost_bound.value,
                "cost_alpha": cost_bound.alpha,
                "collision": collision_bound.value,
                "collision_alpha": collision_bound.alpha,
                "undefined_reason": cost_bound.reason or collision_bound.reason,
            },
            "predicted_bound": self.history_predicted,
            "policy": {"mu": policy.mu.tolist(), "factor": policy.factor.tolist(), "gain_names": list(self.task.gain_names)},
            "workers": len(self.working | self.working_before),  # counted by their work (_active)
            "tokens": len(self.workers),
            "audited": self.audited,  # samples re-simulated by the coordinator so far
            "quarantined": sorted(self.quarantined),
            "rollouts_per_s": self.config.M / wall if wall > 0 else None,
            "batch_wall_s": wall,
            "elapsed_s": self.elapsed_before + time.monotonic() - self.t0,
            "rejected": dict(self.rejected),
            "leases": dict(self.lease_counts),
        }
        raw = records.encode_record(records.PROGRESS, self.keys.run, cur.it, record)
        ckpt.append_line(self.run_dir / ckpt.PROGRESS, raw)
        self.pub_progress.put(raw)
        self.latest = records.decode_record(raw)
        self.on_progress(self.latest)
        return record

    def conclude(self, cur: IterationState, record: dict, reasons: dict) -> dict:
        """The stopping rule fired: the final policy and its last batch are written."""
        self.finished_reason = reasons
        policy = self.alg.policy(self.alg_state)
        final = {
            "run": self.keys.run,
            "iteration": cur.it,
            "task": self.task.spec,
            "algorithm": self.config.algorithm,
            "gain_names": list(self.task.gain_names),
            "mu": policy.mu.tolist(),
            "factor": policy.factor.tolist(),
            "bound": record["bound"],
            "delta": self.config.delta,
            "b": record["b"],
            "cost_mean": record["cost"]["mean"],
            "collision_rate": record["collision_rate"],
            "stopped_by": reasons,
        }
        ckpt.write_json(self.run_dir / ckpt.FINAL, records._clean(final))
        # The last batch sample by sample (evaluations pair costs across policies by sample index).
        last = self.replay.newest
        ckpt.save_arrays(self.run_dir / ckpt.FINAL_BATCH, xi=last.xi, costs=last.costs, collided=last.collided)
        return final

    def certification_targets(self, final: dict) -> list:
        """What `start` certifies: the final Gaussian policy, and its mean gains (the controller a
        robot runs); none with certify_samples = 0."""
        if self.config.certify_samples == 0:
            return []
        return certification.targets(final, gains=None)

    # certify: each target's K held-out samples through the same leases, acks and backups as a batch
    def certify(self, stop: threading.Event, final: dict, targets: list) -> bool:
        """Certificates of `targets` ([(name, plan or FixedGains)]), written to the run directory and
        published; final["certificate"] is set. False when stopped meanwhile."""
        if not targets:
            return True
        K = self.config.certify_samples
        claims, books = [], []
        for t, (name, plan) in enumerate(targets):
            it = certification.iteration_of(final["iteration"], t)
            self.publish(it, plan, job=certification.job_of(plan), M=K)
            if not self.collect(stop):
                return False
            books.append((name, plan, it, self.current.book))
        # A worker caught in a later target's batch lied in the earlier ones too, perhaps: those of
        # its samples are recomputed before any claim is made.
        for name, plan, it, book in books:
            self.recompute_certification(book, it)
            claims.append(certification.claim(name, plan, it, self.config.seed, book.xi, book.costs, book.collided,
                                              float(self.task.cost_bound), self.config.delta, list(self.task.gain_names)))
        cert = certification.save(self.run_dir, self.keys.run, claims, self.config.delta)
        raw = records.to_json(cert)
        self.pub_certificate.put(raw)
        self._event("certified", it=final["iteration"], certificate=cert)
        # Without the publication time: final_policy.json is a pure function of the run's settings.
        final["certificate"] = {k: v for k, v in cert.items() if k != "time"}
        ckpt.write_json(self.run_dir / ckpt.FINAL, records._clean(final))
        return True

    def recompute_certification(self, book: LeaseBook, it: int) -> None:
        """Certification samples of quarantined workers, simulated again here and replaced."""
        liars = [book.sources.index(w) for w in self.quarantined if w in book.sources]
        idx = np.flatnonzero(np.isin(book.source, liars))
        if idx.size == 0:
            return
        truth = self.task.simulate(book.xi[idx], context_seeds(self.config.seed, it, idx, "certify"))
        differ = int(np.count_nonzero((book.costs[idx] != truth.costs) | (book.collided[idx] != truth.collided)))
        book.costs[idx], book.collided[idx], book.source[idx] = truth.costs, truth.collided, -1
        self._event("window_recomputed", it=it, workers=sorted(self.quarantined & set(book.sources)), samples=int(idx.size), changed=differ)

    def finish(self, final: dict) -> dict:
        """The run is over: workers are told so, and the final checkpoint says it (a certification of
        a finished run leaves its checkpoint and its run_finished event as they were)."""
        if self.certify_only is None:
            self._checkpoint(finished=True)
        with self.lock:
            self.phase = "finished"
        self._answer_parked()
        self._flush(force=True)  # the refusals before the end are written before it
        if self.certify_only is None:
            # Numbered by the final policy's iteration, not by the certification batches after it.
            self._event("run_finished", it=final["iteration"], reasons=self.finished_reason, final=final)
        return final

    # ---- callbacks (zenoh threads) ---------------------------------------------------------------
    def _reject(self, query: bus.Query, it: int, code: str, reason: str, count: bool = True) -> None:
        # A reason may quote the offending input: keep it short, or a huge field would make a Reject
        # over the message cap (no reply at all) or over the string cap (no reader could decode it).
        if len(reason) > MAX_REASON:
            reason = reason[: MAX_REASON - 20] + f"... ({len(reason)} chars)"
        if count:
            with self.lock:
                self.rejected[code] += 1
            self.outbox.put(("input_rejected", {"code": code, "reason": reason}))
        query.reply_err(Reject(run=self.keys.run, it=it, code=code, reason=reason).encode(), encoding=bus.MSGPACK)

    def _decode(self, query: bus.Query, *types):
        try:
            msg = decode(query.payload.to_bytes() if query.payload is not None else None, *types)
        except ProtocolError as e:
            self._reject(query, 0, e.code, str(e))
            return None
        if msg.run != self.keys.run:
            self._reject(query, msg.it, "wrong_run", f"this coordinator runs {self.keys.run!r}, not {msg.run!r}")
            return None
        return msg

    def _on_lease(self, query: bus.Query) -> None:
        parked = False
        try:
            req = self._decode(query, LeaseRequest)
            if req is None:
                return
            with self.lock:
                cur = getattr(self, "current", None)
                between = self.phase == "update" or (self.phase == "collect" and cur is not None and cur.book.complete)
                if between and len(self.parked) < self.MAX_PARKED:
                    # Held, not answered "wait": the next policy is being computed (or is about to
                    # be: the batch is in) and publish() answers with a lease of it at once, a push
                    # and a lease round trip sooner than a worker woken by the push could ask (the
                    # worker waits within its query timeout: an update takes milliseconds).
                    self.parked.append((query, req))
                    parked = True
                    return
                reply = self._lease_reply(req)
            query.reply(self.keys.lease, reply.encode(), encoding=bus.MSGPACK)
        finally:
            if not parked:
                query.drop()

    def _lease_reply(self, req: LeaseRequest) -> Lease | Wait:
        """The answer to a lease request now (under the lock): a lease, or why to wait."""
        cur, phase = getattr(self, "current", None), self.phase
        if req.worker in self.workers and req.worker not in self.quarantined and req.worker not in self.working:
            self.asking[req.worker] = None  # only those waiting for work matter (_active)
        if phase == "finished":
            return Wait(run=self.keys.run, it=cur.it if cur else 0, retry_s=1.0, reason="run finished", finished=True)
        if phase != "collect" or cur is None:
            # Short: the push of the next policy normally wakes the worker sooner, but the run may
            # end instead, and a worker that asks again soon learns it and leaves at once.
            return Wait(run=self.keys.run, it=cur.it if cur else 0, retry_s=0.05, reason=f"coordinator is in {phase}")
        if req.worker in self.quarantined:
            return Wait(run=self.keys.run, it=cur.it, retry_s=60.0, reason="quarantined: an audit found your results wrong")
        if self.strikes[req.worker] >= MAX_STRIKES:
            # Its leases keep expiring: no more work for it until one of its results is accepted
            # (a backup lease it already holds may still bring one).
            return Wait(run=self.keys.run, it=cur.it, retry_s=1.0, reason=f"{MAX_STRIKES} of your leases expired; no more leases")
        active = self._active(req.worker)
        rec = cur.book.grant(req.worker, req.rate, len(active), time.monotonic(), self._pool_rate(req.worker, req.rate, active),
                             self._ref_rate(req.worker))
        if rec is None:
            return Wait(run=self.keys.run, it=cur.it, retry_s=0.1, reason="batch fully leased")
        return Lease(run=self.keys.run, it=cur.it, lease=rec.lease, start=rec.start, stop=rec.stop,
                     deadline_s=rec.deadline - rec.issued, last=cur.book.fully_leased, key=rec.key)

    def _answer_parked(self) -> None:
        """Answer the lease requests held during the update, as they would be answered now."""
        with self.lock:
            held, self.parked = self.parked, []
            replies = [(query, self._lease_reply(req)) for query, req in held]
        for query, reply in replies:
            try:
                query.reply(self.keys.lease, reply.encode(), encoding=bus.MSGPACK)
            except Exception as e:  # the worker gave up meanwhile: its lease expires like any other
                log.info("a held lease request could not be answered: %s", e)
            finally:
                query.drop()

    def _active(self, worker: str) -> set[str]:
        """The workers that count (under the lock): those with a live token that had results accepted
        in this batch or the last, the one asking, and live workers that asked for work in this batch
        or the last and have none accepted yet, at most as many of these as work (one when none does).
        Counted by work, not by tokens: 2000 tokens of one client shrank every lease to one sample
        (measured), and requests under made-up ids are capped the same way. But a worker waiting for
        work counts: without it the first asker of every batch (the worker whose request was held
        during the update) took the whole batch, and a second worker got no lease for 20 to 40
        batches (measured: W = 2 no faster than W = 1 on the car)."""
        working = (self.working | self.working_before) & self.workers
        need, waiting = max(1, len(working)), set()
        # The first to ask (ids cannot be chosen to win), looked through only until enough are found:
        # this runs for every lease request, and 2000 made-up ids may be asking.
        for w in itertools.chain(self.asking_before, self.asking):
            if len(waiting) == need:
                break
            if w in self.workers and w not in working and w != worker:
                waiting.add(w)
        return working | waiting | {worker}

    def _pool_rate(self, worker: str, rate: float, active: set[str]) -> float:
        """The active workers' summed speed (under the lock), a worker not measured yet counted at the
        mean of those that are: lease shares follow speed. Rates are kept for live workers only, so
        requests under made-up ids cannot grow this table. Only the rates of workers with results in
        this batch or the last count (and the asker's own): a waiting worker's rate is stale or
        claimed, and is counted at the mean too. A stale one was the rate of a worker's first,
        compiling lease (a few samples/s): the first asker of every batch took it whole, and that
        worker, given nothing, never measured another (measured: a second car worker idle for 20
        to 40 batches, W = 2 no faster than W = 1)."""
        ok = rate > 0 and math.isfinite(rate)
        if ok and worker in self.workers:
            self.rates[worker] = rate
        current = self.working | self.working_before
        known = {w: self.rates[w] for w in active if w in self.rates and w in current}
        if ok:
            known[worker] = rate
        if not known:
            return 0.0
        return sum(known.values()) * len(active) / len(known)

    def _ref_rate(self, worker: str) -> float:
        """A typical peer's speed as this coordinator measured it (the median over the live workers with
        accepted results, `worker` itself excluded when others exist; 0: none yet)."""
        peers = [r for w, r in self.measured.items() if w in self.workers and w != worker] or \
                [r for w, r in self.measured.items() if w in self.workers]
        return float(np.median(peers)) if peers else 0.0

    def _on_submit(self, query: bus.Query) -> None:
        with query:
            sub = self._decode(query, Submit)
            if sub is None:
                return
            with self.lock:
                cur, phase = getattr(self, "current", None), self.phase
            if cur is None:
                self._reject(query, sub.it, "not_ready", "no batch is being collected yet")
                return
            if sub.it > cur.it:
                self._reject(query, sub.it, "wrong_iteration", f"iteration {sub.it} is ahead of the current {cur.it}")
                return
            if sub.it < cur.it or phase != "collect":
                # Late: that batch is complete and the first valid results won. Acknowledge, so the
                # worker stops retrying, with every sample counted as a duplicate.
                with self.lock:
                    self.rejected["stale"] += 1
                k = sub.stop - sub.start
                query.reply(self.keys.submit, Ack(run=self.keys.run, it=sub.it, lease=sub.lease, accepted=0, duplicates=k).encode(), encoding=bus.MSGPACK)
                return
            rec = cur.book.known(sub.lease)
            expected = None

            def gains():
                nonlocal expected
                expected = gains_from_draws(cur.plan, cur.draws.fill(sub.start, sub.stop))
                return expected

            refused = check_submit(sub, rec, quarantined=self.quarantined, n=cur.plan.n, expected=gains,
                                   b=float(self.task.cost_bound))
            if refused is not None:
                self._reject(query, sub.it, *refused)
                return
            with self.lock:
                if self.current is not cur:  # the batch moved on while we checked
                    accepted, dup, complete = 0, sub.stop - sub.start, False
                else:
                    accepted, dup = cur.book.accept(rec, sub.start, expected, sub.costs, sub.collided)
                    complete = cur.book.complete
                    if accepted:
                        # The rate as measured here, on this coordinator's clock: what it trusts.
                        self.working.add(sub.worker)
                        self.strikes.pop(sub.worker, None)
                        if sub.worker in self.workers:
                            self.measured[sub.worker] = (sub.stop - sub.start) / max(time.monotonic() - rec.issued, 1e-3)
            # The batch is announced complete after the reply: the main thread wakes into the update
            # and holds the GIL for milliseconds; an ack sent after that reached its worker up to
            # 7 ms late (measured), and that worker then prepared its next lease late.
            try:
                query.reply(self.keys.submit, Ack(run=self.keys.run, it=sub.it, lease=sub.lease, accepted=accepted, duplicates=dup).encode(), encoding=bus.MSGPACK)
            finally:
                if complete:
                    cur.done.set()

    def _on_policy_query(self, query: bus.Query) -> None:
        with query:
            cur = getattr(self, "current", None)
            if cur is None:
                query.reply_err(Reject(run=self.keys.run, it=0, code="not_ready", reason="no policy yet").encode(), encoding=bus.MSGPACK)
            else:
                query.reply(self.keys.policy, cur.policy.encode(), encoding=bus.MSGPACK)

    def status_record(self) -> bytes:
        cur = getattr(self, "current", None)
        with self.lock:
            body = {
                "state": self.phase,
                "config": self.config.to_dict(),
                "task_spec": self.task.spec,
                "workers": sorted(self.workers),
                "collected": cur.book.n_filled if cur else 0,
                "progress": self.latest,
                "rejected": dict(self.rejected),
                "stopped_by": self.finished_reason,
            }
        return records.encode_record(records.STATUS, self.keys.run, cur.it if cur else self.iteration, body)

    def _on_status_query(self, query: bus.Query) -> None:
        with query:
            query.reply(self.keys.status, self.status_record(), encoding=bus.JSON)

    def _on_liveliness(self, sample: bus.Sample) -> None:
        worker = self.keys.worker_of(str(sample.key_expr))
        if worker is None:
            return
        if bus.appeared(sample):
            with self.lock:
                self.workers.add(worker)
            self.outbox.put(("worker_joined", {"worker": worker}))
        else:
            with self.lock:
                self.workers.discard(worker)
                self.rates.pop(worker, None)
                self.measured.pop(worker, None)
                cur = getattr(self, "current", None)
                dropped = cur.book.drop_worker(worker) if cur else []
            self.outbox.put(("worker_left", {"worker": worker}))
            for rec in dropped:
                self.outbox.put(("lease_expired", {"lease": rec.lease, "worker": worker, "start": rec.start, "stop": rec.stop, "why": "worker left"}))

    # ---- events ------------------------------------------------------------------------------------
    def _event(self, kind: str, it: int | None = None, **detail) -> None:
        ckpt.append_line(self.run_dir / ckpt.EVENTS, self._publish_event(kind, detail, it))

    def _publish_event(self, kind: str, detail: dict, it: int | None = None) -> bytes:
        """`it`: the iteration the event is about (default: the batch being collected)."""
        if it is None:
            it = self.current.it if getattr(self, "current", None) else self.iteration
        raw = records.event(self.keys.run, it, kind, **detail)
        self.pub_events.put(raw)
        return raw

    def _flush(self, force: bool = False) -> None:
        """Publish and write what the callbacks queued until now, with one fsync for all of it.

        Only what is queued when called: under a flood of bad input the queue refills as fast as it
        drains, and draining "until empty" kept the main loop here, the run stalled for good.
        Refusals are aggregated: one input_rejected event per REJECTION_WINDOW_S at most (counts per
        code, one example reason each, cut short), so a flood costs bounded bytes per second on the
        bus and on disk (measured before: 1.2 MB/s of events.jsonl); force writes what is pending."""
        lines = []
        for _ in range(self.outbox.qsize()):
            try:
                kind, detail = self.outbox.get_nowait()
            except queue.Empty:
                break
            if kind == "input_rejected":
                self._rejections[detail["code"]] += 1
                self._rejection_examples.setdefault(detail["code"], detail["reason"][:REJECTION_EXAMPLE_CHARS])
                self._rejections_since = self._rejections_since or time.time()
                continue
            lines.append(self._publish_event(kind, detail))
        if self._rejections and (force or time.time() - self._rejections_since >= REJECTION_WINDOW_S):
            counts, examples = dict(self._rejections), self._rejection_examples
            log.warning("rejected input: %s; e.g. %s", counts, next(iter(examples.values())))
            lines.append(self._publish_event("input_rejected", {"counts": counts, "examples": examples,
                                                                 "since": self._rejections_since, "until": time.time()}))
            self._rejections, self._rejection_examples, self._rejections_since = Counter(), {}, None
        if lines:
            ckpt.append_line(self.run_dir / ckpt.EVENTS, b"\n".join(lines))
