"""One PROPS run on the bus: publish, collect, tell, report, checkpoint, until a stopping rule fires.

The shell of the run. The main thread runs the iteration as a short sequence of named steps; the
rooms it calls are functions of the run's state (state.py) and of the search's (search.py: the
window, the algorithm's state, the rewinds): serving.py answers the bus's queries on
zenoh threads under the state's one short-held lock, audit.py re-simulates, sizing.py measures M,
events.py queues what callbacks saw so that no callback ever blocks on the bus, progress.py builds
the records, rundir.py keeps the run directory, certification.py the held-out certificates; the
bus itself is protocol/endpoints/coordinator.py.
"""
from __future__ import annotations

import dataclasses
import logging
import threading
import time
from typing import Callable

import numpy as np
from threadpoolctl import threadpool_limits

from props.algorithms import make_algorithm
from props.bound import set_threads, warm_up
from props.replay import Replay
from props.sampling import FixedGains, SamplingPlan
from props.termination import TerminationConfig, check_termination
from protocol import RunKeys
from protocol.endpoints.coordinator import CoordinatorEndpoint, CoordinatorHandlers
from protocol.messages import MAX_SAMPLES
from protocol import records
from rollout_worker.tasks import make_task, published_spec

from . import audit, certification, certify_phase, rewind
from . import checkpoint as ckpt
from .batches import Batches
from .config import CUSTOM_ALGORITHM, ConfigError, RunConfig
from .events import EventLog
from .progress import final_record, progress_record
from .rundir import RunDir
from .search import Search
from .serving import Serving
from . import sizing
from .sizing import Sizer
from .state import IterationState, Phase, RunState
from .writer import Writer

log = logging.getLogger("props.coordinator")


class Coordinator:
    def __init__(self, config: RunConfig, *, resume: bool = False, on_progress: Callable[[dict], None] | None = None,
                 certify_only: tuple[dict, list] | None = None, algorithm=None):
        """resume: continue the run in config.run_dir from its checkpoint. certify_only: (final record,
        targets) of a finished run to certify (props-coord certify): no search, no checkpoint.
        algorithm: the object of a run whose config names CUSTOM_ALGORITHM (coordinator.api.run)."""
        self.config = config.resolved()
        self.certify_only = certify_only
        self.keys = RunKeys(self.config.run_id)
        self.on_progress = on_progress or (lambda record: None)
        self.task = make_task(self.config.task_spec())  # RunConfig refused bad task_params already
        self.published_spec = published_spec(self.task)  # with the distribution a worker lacking it must install
        self.alg = self._algorithm(algorithm)
        self.dir = RunDir(self.config, self.task, self.alg)
        self.run_dir = self.dir.path
        self.endpoint: CoordinatorEndpoint | None = None  # while run() is on the bus
        self.audited = 0  # samples re-simulated by audits
        self.elapsed_before = 0.0
        self.t0 = time.monotonic()
        # --batch-seconds on a fresh run: M is measured while iteration 0 is drawn (size_batch).
        self.needs_sizing = bool(self.config.batch_seconds) and certify_only is None and not resume
        self.certify_default = self.config.certify_samples == -1  # "10 M" of the M found, once sized (resolved keeps -1)
        # The closed batches a caught liar's rewind may return to, with who delivered each sample, the
        # revision and the redo budget (rewind.py); checkpointed, so a resumed run rewinds as this one would.
        self.search = Search(self.alg, self.config, self.task, 0, None, Replay(self.config.L),
                             rewind.Rewinds(self.config.M, self.config.L))
        rejected = lease_counts = None
        if certify_only is not None:
            self.search.iteration = int(certify_only[0]["iteration"])
        elif resume:
            r = self.dir.load(self.keys.run)
            for line in r.skipped:
                log.warning("--resume %s: %s", self.run_dir, line)
            if r.skipped:
                log.warning("--resume %s: resuming from %s (iteration %d), the newest whole checkpoint", self.run_dir,
                            r.generation, r.iteration)
            self.search = Search(self.alg, self.config, self.task, r.iteration, r.alg_state, r.replay,
                                 rewind.Rewinds(self.config.M, self.config.L, r.rev, r.first_seen, r.redone, r.kept,
                                                r.rewind_floor),
                                 r.predicted, r.alpha_hints)
            rejected, lease_counts, self.elapsed_before = r.rejected, r.lease_counts, r.elapsed_s
        else:
            mu0, sigma0 = self.task.default_policy()
            self.search.alg_state = self.alg.init(np.asarray(mu0, float), np.asarray(sigma0, float))
            self.dir.create()
        self.state = RunState(IterationState.nothing(self.search.iteration, self.task.n))
        if certify_only is not None:
            self.state.finished_reason = certify_only[0].get("stopped_by") or {}
        if rejected is not None:
            self.state.rejected, self.state.lease_counts = rejected, lease_counts
        self.events = EventLog(self.keys.run, self.run_dir / ckpt.EVENTS, lambda: self.state.current.it)
        self.auditor = audit.Auditor(self.task, self.config.seed, self.config.audit_fraction,
                                     lambda *checked: self.serving.on_checked(*checked))
        self.serving = Serving(self.state, self.keys.run, float(self.task.cost_bound), self.events,
                               lambda: {"config": self.config.to_dict(), "task_spec": self.task.spec},
                               probation=self.config.audit_fraction > 0, auditor=self.auditor)
        c = self.config
        self.batches = Batches(self.keys.run, c.seed, c.algorithm, c.lease, self.task, self.published_spec, self.state,
                               self.events, self.serving)
        self.writer = Writer()  # progress lines and checkpoints, in order, off the critical path
        self.saved_at, self.save_due, self.unsaved = time.monotonic(), False, False  # checkpoint(periodic=True)
        if certify_only is None and not resume and not self.needs_sizing:
            self.checkpoint(now=True)  # so that a run killed during its first batch resumes too (sized runs: once M is known)

    def _algorithm(self, algorithm):
        if self.config.algorithm.startswith(CUSTOM_ALGORITHM):
            if algorithm is None:
                raise ConfigError(f"run {self.config.run_id!r} uses the algorithm object {self.config.algorithm!r}: only "
                                  "coordinator.api.run(algorithm=<the same object>) can run or resume it")
            return algorithm
        return make_algorithm(self.config.algorithm, self.config.algorithm_hyperparameters())

    # What tools and tests read of a live run (the state itself is self.state, the search self.search).
    @property
    def iteration(self) -> int:
        return self.search.iteration

    @property
    def alg_state(self):
        return self.search.alg_state

    @property
    def replay(self) -> Replay:
        return self.search.replay

    @property
    def current(self) -> IterationState:
        return self.state.current

    @property
    def published(self) -> bool:
        """A batch has been published (before, `current` is the empty placeholder of IterationState.nothing)."""
        return self.state.current.policy is not None

    @property
    def phase(self) -> Phase:
        return self.state.phase

    @property
    def lock(self) -> threading.Lock:
        return self.state.lock

    @property
    def workers(self) -> set[str]:
        return self.state.workers.tokens

    def status_record(self) -> bytes:
        return self.serving.status_record()

    def checkpoint(self, finished: bool = False, now: bool = False, periodic: bool = False) -> None:
        """The run as it is, saved by the writer thread (in order after the writes before it), or at
        once (now: before the run is on the bus). periodic (the end of an iteration): saved only
        when checkpoint_seconds have passed since the last save, or something since then must not
        be lost (a liar caught, a rewind, a patched window: save_due), or the algorithm needs every
        batch on disk (CMA-ES); else skipped (`unsaved`: a stop saves the run then). A save's CPU
        comes out of the workers' cores: 6.5 ms of the coordinator's 25-29 per iteration at M = 300."""
        at = time.monotonic()
        if periodic and not self.save_due and not self.alg.needs_history and at - self.saved_at < self.config.checkpoint_seconds:
            self.unsaved = True
            return
        self.save_due = self.unsaved = False
        self.saved_at = at
        save = self._snapshot(finished)
        if now:
            save()
        else:
            self.writer.submit(save)

    def _snapshot(self, finished: bool):
        """A save of the run as it is now (its objects are immutable or copied here), to call later."""
        search = self.search
        args = (self.keys.run, search.iteration, search.alg_state, search.replay, {
            "rejected": dict(self.state.rejected),
            "lease_counts": dict(self.state.lease_counts),
            "predicted": search.predicted,
            "alpha_hints": search.alpha_hints,
            "elapsed_s": self.elapsed_before + time.monotonic() - self.t0,
            **search.rewinds.saved(),
        })
        kept = search.rewinds.history.kept()  # (a snapshot: the writer saves later, the history moves on)
        return lambda: self.dir.save(*args, finished=finished, kept=kept)

    # ---- the run -------------------------------------------------------------------------------
    def run(self, session, stop: threading.Event | None = None) -> dict:
        """Run to a stopping rule on an open session; returns the final record."""
        stop = stop or threading.Event()
        self.t0 = time.monotonic()
        s = self.serving
        self.endpoint = CoordinatorEndpoint(session, self.keys, CoordinatorHandlers(
            lease=s.on_lease, submit=s.on_submit, policy=s.on_policy, status=s.on_status, stop=s.on_stop,
            worker=s.worker_seen))
        self.events.publish = self.endpoint.publish_event
        self.batches.endpoint = self.endpoint
        # One BLAS thread for the whole run: L-BFGS-B's small products gain nothing from threads, an
        # OpenBLAS thread spinning beside the local workers made updates 5-8x slower on 2 cores, and
        # setting the limit per update cost 0.5-4 ms each time (threadpoolctl scans the libraries).
        blas = threadpool_limits(limits=1)
        try:
            if self.certify_only is None:
                self.events.emit("run_started", config=self.config.to_dict(), resumed_at=self.iteration)
                final = self.train(stop)
                targets = certification.of_run(self.config, final) if final is not None else []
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
            self.writer.close()  # what is queued lands (a failure after the last flush stays unraised: it was not needed)
            if self.state.finished_reason:
                self.batches.linger(stop)
            self.endpoint.close()
            # After the queryables are gone (and a callback already running has finished), so that no
            # refusal is counted but never published or written, and no lease request is left held.
            time.sleep(0.05)
            self.serving.answer_parked()
            self.serving.slow.close()
            self.auditor.close()
            self.events.flush(force=True)

    def train(self, stop: threading.Event) -> dict | None:
        """The search: publish, collect, close, tell (ahead), report, check the stopping rule,
        checkpoint; the final record, or None when stopped. With pipeline_depth 1 the tell of the
        next policy runs beside the collection (tell_beside), on the window without this batch."""
        self.publish(self.iteration, self.alg.plan(self.alg_state), M=MAX_SAMPLES if self.needs_sizing else None,
                     whole=not self.needs_sizing)
        set_threads(self.config.coordinator_threads)  # a resource, never a result (props/bound_kernel.py: fixed blocks)
        warm_up(None if self.needs_sizing else self.config.L * self.config.M)  # while the first batch is out: the first update would pay for it
        if self.needs_sizing and not self.size_batch(stop):
            return None
        search = self.search
        while True:
            beside = search.tell_beside()
            if not self.collect(stop):
                if self.unsaved or self.save_due:
                    # Stopped: what the skipped checkpoints held is saved now (the state is still that
                    # of the last iteration's end, or that with a liar caught in this batch quarantined
                    # and the window patched, as the run goes on from here), so --resume redoes nothing.
                    self.checkpoint()
                return None
            # A liar caught with samples in a closed batch: back to the first such batch, drawn
            # honestly, and on from there (rewind.py); else this batch joins the replay.
            done = self.rewind() if search.rewinds.to is not None else self.close_batch()
            ahead = search.tell(beside)
            if ahead is not None:
                # Workers start on the next batch while this one is certified and reported. If
                # the stopping rule then fires, that batch is abandoned: wasted, never wrong.
                self.publish(self.iteration + 1, self.alg.plan(ahead[0]))
            record = self.report(done)
            c = self.config
            reasons = check_termination(self.iteration + 1, record["bound"]["cost"], TerminationConfig(
                bound_threshold=c.bound_threshold or None, collision_threshold=c.collision_threshold,  # 0: none
                max_iterations=c.max_iterations), record["bound"]["collision"])
            if self.state.stop_requested is not None:  # props-coord stop: at this iteration boundary
                reasons["stop_requested"] = True
            if any(reasons.values()) or ahead is None:
                return self.conclude(done, record, reasons)
            search.advance(ahead)
            self.checkpoint(periodic=True)

    # size the batch (--batch-seconds, sizing.py): M measured on iteration 0 itself
    def size_batch(self, stop: threading.Event) -> bool:
        """Measure, audit what was measured, shrink the batch to M, write M to config.json (which
        --resume keeps) and checkpoint. False when stopped meanwhile (nothing checkpointed: the run
        starts again)."""
        cur, sizer, lock = self.state.current, Sizer(self.config.batch_seconds), self.state.lock
        b = self.batches
        now = sizing.measure(sizer, cur, lock, stop, lambda: (self.events.flush(), b.expire(cur), b.check_contract()))
        if now is None:
            return False
        # Audited before they count: a liar caught is quarantined, its samples discarded and
        # re-leased, and what it delivered does not count; the audit's picks are unpredictable as always.
        self.audit(cur)
        with lock:
            by_worker = sizing.delivered(cur.book)
        sized = sizer.size(now, by_worker, self.state.workers.quarantined, self.config.M, cur.plan.antithetic)
        with lock:
            cur.book.shrink(sized.M)
        self.search.rewinds.resize(sized.M, self.config.L)
        certify_samples = min(10 * sized.M, MAX_SAMPLES) if self.certify_default else self.config.certify_samples
        self.config = self.search.config = dataclasses.replace(self.config, M=sized.M, certify_samples=certify_samples)
        if not self.config.algorithm.startswith(CUSTOM_ALGORITHM):
            self.alg = self.dir.alg = self.search.alg = make_algorithm(self.config.algorithm, self.config.algorithm_hyperparameters())
            self.search.alg_state = sizing.same_first_policy(self.alg, self.task, cur.plan)
        self.dir.write_config(self.config)
        self.checkpoint()
        self.events.emit("batch_sized", it=0, M=sized.M, batch_seconds=sizer.seconds, rollouts_per_s=sized.rollouts_per_s,
                         measured_s=sized.measured_s, samples_measured=sized.samples_measured, workers=sized.workers)
        log.info("--batch-seconds %g: %.0f rollouts/s measured over %.1f s from %d worker(s): M = %d", sizer.seconds,
                 sized.rollouts_per_s, sized.measured_s, len(sized.workers), sized.M)
        with lock:
            if cur.book.complete:
                cur.done.set()
        return True

    # publish (batches.py): a new lease book and the policy of iteration `it`, of the run's M by default
    def publish(self, it: int, plan: SamplingPlan | FixedGains, job: str = "train", M: int | None = None,
                whole: bool = True) -> None:
        self.batches.publish(it, plan, M or self.config.M, self.search.rewinds.rev, job=job, whole=whole)

    # collect: wait until every sample index is in and audited, expiring leases meanwhile (batches.py)
    def collect(self, stop: threading.Event) -> bool:
        """Until every sample index is in and the audit of the batch found no liar; False when stopped."""
        cur, batches = self.state.current, self.batches
        drawing = batches.draw_ahead(cur, self.config.M)  # the next batch's draws, while the workers simulate this one
        while True:
            if stop.is_set() or not batches.wait(cur, stop, drawing):  # (stop: also between batches that fill fast)
                return False
            drawing = drawing and batches.drawing()  # a batch reopened by an audit: go on with them
            if not self.audit(cur) or self.search.rewinds.to is not None:
                break
        self.events.flush()
        return True

    # audit (audit.py): re-simulate an unpredictable share of every worker's samples before the batch is used
    def audit(self, cur: IterationState) -> bool:
        """The verdict of the training batch's audits, made as its results arrived (audit.Auditor):
        a worker caught is quarantined for the run and every sample it delivered is discarded and
        leased again, and its samples in the window recomputed. True when someone was caught (the
        batch is open again)."""
        verdict = self.auditor.verdict(cur.it, cur.rev)
        self.audited += verdict.audited
        if verdict.liars:
            self.save_due = True  # a quarantine, and what it undid, is saved at this iteration's end
        for liar in verdict.liars:
            discarded, dropped = self.state.quarantine(liar, discard=True)
            self.events.emit("worker_quarantined", worker=liar, audited=verdict.checked[liar],
                             mismatches=verdict.mismatches[liar], discarded=discarded, leases_dropped=dropped)
            log.warning("worker %s quarantined: %d of its audited samples differ from their re-simulation", liar,
                        verdict.mismatches[liar])
        if verdict.liars:
            liars = set(verdict.liars)
            # Lies in a batch already told move every policy after it: the run goes back to the
            # first batch that holds one (rewind.py), or, where it cannot, patches the window.
            rewinds = self.search.rewinds
            over = 0 if cur.job != "train" else rewinds.ask(liars, cur.it, self.task, self.config.seed)
            if rewinds.to is not None:
                return True  # this batch is abandoned: the run draws it again later
            with self.state.lock:
                if not cur.book.complete:  # (a probation liar's results never counted: the batch may be whole)
                    cur.done.clear()
            self.recompute_window(liars, over_budget=over)
        return bool(verdict.liars)

    def recompute_window(self, liars: set[str], over_budget: int = 0) -> None:
        """The samples that quarantined workers delivered in the replay window's closed batches are
        simulated again and replaced, before the next update and bound use them (what a rewind cannot
        undo: lies older than the rewind horizon or than a format-3 checkpoint resumed from, or beyond
        the redo budget). Their batch files get a new revision at the next checkpoint. The policies the lies moved stay
        moved: the event says so, and no later rewind returns past this point. over_budget: the
        iterations the rewind would have drawn again, beyond the redo budget (rewind.within_budget)."""
        redone, why = self.search.patch(liars, over_budget)
        it = self.search.iteration
        if why is not None:
            self.events.emit("rewind_impossible", it=it, workers=sorted(liars), why=why)
            log.warning("iteration %d: %s cannot be rewound past (%s): its samples in the window are recomputed, the "
                        "policies its lies moved stay moved", it, ", ".join(sorted(liars)), why)
        for r in redone:
            self.writer.submit(lambda it=r.it: self.dir.revise(it))  # in order with the saves (the writer's PartStore)
            self.events.emit("window_recomputed", it=r.it, workers=r.workers, samples=r.samples, changed=r.changed)
            log.warning("iteration %d: %d samples of quarantined worker(s) recomputed (%d differed)", r.it, r.samples, r.changed)

    # close the batch: it joins the replay
    def close_batch(self) -> IterationState:
        cur = self.state.current
        with self.state.lock:
            self.state.phase = Phase.UPDATE
            for name, v in cur.book.counts.items():
                self.state.lease_counts[name] += v
        cur.wall = time.monotonic() - cur.started
        self.search.close(cur.it, cur.job, cur.plan, cur.book, cur.wall)
        return cur

    # rewind (rewind.py): a liar caught late leaves no trace
    def rewind(self) -> rewind.Closed:
        """Back to the state that drew batch rewinds.to, that batch with the liars' samples simulated
        here: what the run would have had without them. The batches after it are drawn again, under
        a new revision; their files and progress records are superseded (docs/protocol.md, "Rewinds")."""
        with self.state.lock:
            quarantined = set(self.state.workers.quarantined)
        back, rewinds = self.search.go_back(quarantined), self.search.rewinds  # (re-simulates: still collecting meanwhile)
        with self.state.lock:
            self.state.phase = Phase.UPDATE
        for it in range(back.at, back.was):  # their batch files hold what the lies made: the next save writes new revisions
            self.writer.submit(lambda it=it: self.dir.revise(it))
        self.events.emit("rewound", it=back.at, abandoned=back.was, rev=rewinds.rev, redone=rewinds.redone,
                         workers=sorted(self.state.workers.quarantined), samples=back.redone.samples if back.redone else 0,
                         changed=back.redone.changed if back.redone else 0)
        log.warning("rewound to iteration %d (from %d, rev %d): the batches after it are drawn again without the lies",
                    back.at, back.was, rewinds.rev)
        return back.closed

    # report: the in-run bound of the policy that drew the batch, published and written
    def report(self, cur: IterationState) -> dict:
        search = self.search
        record = progress_record(self.config, self.task, search.replay.newest, search.inrun_bound(), search.predicted,
                                 self.alg.policy(search.alg_state), self.state, self.audited, cur.wall,
                                 self.elapsed_before + time.monotonic() - self.t0, rev=search.rewinds.rev)
        raw = records.encode_record(records.PROGRESS, self.keys.run, cur.it, record)
        self.writer.submit(lambda: ckpt.append_line(self.run_dir / ckpt.PROGRESS, raw))
        self.endpoint.publish_progress(raw)
        self.state.latest = records.decode_record(raw)
        self.on_progress(self.state.latest)
        return record

    def conclude(self, cur: IterationState, record: dict, reasons: dict) -> dict:
        """The stopping rule fired: the final policy and its last batch are written."""
        self.writer.flush()  # every progress line first (and a failed write raised here)
        self.state.finished_reason = reasons
        final = final_record(self.keys.run, cur.it, self.task, self.config, self.alg.policy(self.alg_state), record, reasons)
        ckpt.write_json(self.run_dir / ckpt.FINAL, records._clean(final))
        # The last batch sample by sample (evaluations pair costs across policies by sample index).
        last = self.replay.newest
        ckpt.save_arrays(self.run_dir / ckpt.FINAL_BATCH, xi=last.xi, costs=last.costs, collided=last.collided)
        return final

    # certify: the next claim of the run's ledger, its blocks through the same leases, acks and backups as a batch
    def certify(self, stop: threading.Event, final: dict, targets: list) -> bool:
        """Certificates of `targets` (certification.Targets, or [(name, plan or FixedGains)]) as the next
        claim of the run's ledger: written to certificates/ (and certificate.json, the latest) and
        published; final["certificate"] is set (final_policy.json keeps the run's own). False when
        stopped meanwhile. Every sample is audited on its own coin after its block is in
        (certify_phase), not by the per-worker audit of training batches."""
        if not targets:
            return True
        targets = targets if isinstance(targets, certification.Targets) else certification.Targets(targets)

        def batch(it, plan, job, M):
            return self.batches.job(stop, it, plan, job, M or self.config.M, self.search.rewinds.rev)

        def quarantine(worker, mismatches):
            _, dropped = self.state.quarantine(worker, discard=False)
            self.events.emit("worker_quarantined", worker=worker, audited=None, mismatches=mismatches, discarded=0,
                             leases_dropped=dropped)
            log.warning("worker %s quarantined: a certification sample it sent differs from its re-simulation", worker)
            self.training_lies_stay(worker, final["iteration"])

        cert = certify_phase.certify(batch, targets, final["iteration"], self.task, self.published_spec, self.config,
                                     self.run_dir, self.keys.run, quarantine, self.events.emit, verified=self.state.credit)
        if cert is None:
            return False
        self.endpoint.publish_certificate(records.to_json(cert))
        self.events.emit("certified", it=final["iteration"], certificate=cert)
        # Without the publication time: final_policy.json is a pure function of the run's settings.
        # It keeps the run's own claim; a later one is in certificates/ and certificate.json.
        own = "certificate" not in final or self.certify_only is None
        final["certificate"] = {k: v for k, v in cert.items() if k != "time"}
        if own:
            ckpt.write_json(self.run_dir / ckpt.FINAL, records._clean(final))
        return True

    def training_lies_stay(self, liar: str, final_iteration: int) -> None:
        """A liar caught in certification whose lies in training escaped the training audits: they
        moved the final policy, and training is over, so they are said (rewind_impossible), not
        undone. Rewinding now would mean certifying another policy after this claim's reservation,
        whose samples were seen, took its number of the ledger: the later claim's share of delta and
        its blocks would differ from an honest run's, so the two could not be the same anyway. The
        claim itself holds: every certification sample is on its own audit coin."""
        rewinds = self.search.rewinds
        if self.certify_only is not None or liar not in rewinds.first_seen:  # a finished run's certify; no training sample
            return
        stays = "the final policy stays (the claim holds: every certification sample is on its own audit coin)"
        if rewinds.history.beyond({liar}, rewinds.first_seen):
            why = (f"caught during certification, after training: it delivered training samples from batch "
                   f"{rewinds.first_seen[liar]} on, before the oldest batch kept, so its lies there, if any, are not "
                   f"known here; {stays}")
        else:
            at = rewinds.history.point({liar}, rewinds.first_seen, self.task, self.config.seed)
            if at is None:
                return
            why = f"caught during certification, after training: its lies from training batch {at} on moved the final policy; {stays}"
        self.events.emit("rewind_impossible", it=final_iteration, workers=[liar], why=why)
        log.warning("worker %s: %s", liar, why)

    def finish(self, final: dict) -> dict:
        """The run is over: workers are told so, and the final checkpoint says it (a certification of
        a finished run leaves its checkpoint and its run_finished event as they were)."""
        if self.certify_only is None:
            self.checkpoint(finished=True)
            self.writer.flush()
        with self.state.lock:
            self.state.phase = Phase.FINISHED
        self.serving.answer_parked()
        self.events.flush(force=True)  # the refusals before the end are written before it
        if self.certify_only is None:
            # Numbered by the final policy's iteration, not by the certification batches after it.
            self.events.emit("run_finished", it=final["iteration"], reasons=self.state.finished_reason, final=final)
        return final
