"""TensorBoard event files of runs: every progress record as scalars, each batch's costs as a
histogram, the run's settings as hparams, the policy's rollouts as images.

    log = TensorBoardLog("runs/tb", run_dir_of=lambda run: Path("runs/car-1"))
    coordinator.app.start(cfg, on_progress=log)     # the same records as on_progress (or a chain of them)
    log.close(finished=True)                         # the final figure, the certificate, flushed

One subdirectory per run, `<log_dir>/<run id>/`, so that `tensorboard --logdir <log_dir>` compares runs
(an evaluation's algorithms and trials). Step = the record's iteration, wall time = its `time`.

Two kinds of bound, never one name: `inrun_bound/` is the paper's eq. 5 on the replay window that
chose the policy (it steers the search; not a guarantee), `certificate/` the held-out one.

Scalars (`scalars(record)`; TensorBoard keeps them as float32):
    cost/mean, cost/std, cost/min, cost/max        the batch's empirical cost
    collision/rate                                 the batch's collision rate
    inrun_bound/cost, inrun_bound/collision        the paper's in-run PAC bound (eq. 5, each at delta/2): not a guarantee
    inrun_bound/cost_alpha, inrun_bound/collision_alpha   the Renyi orders that gave them
    inrun_bound/predicted                          what the PROPS update minimized before the batch was drawn
    inrun_bound/undefined                          1 where the bound is undefined (its reason: text inrun_bound/undefined_reason)
    policy/mu/<gain>, policy/sigma/<gain>          the policy that drew the batch (sigma: sqrt diag of a full factor)
    run/rollouts_per_s, run/batch_wall_s, run/elapsed_s, run/workers, run/tokens, run/audited,
    run/rejected (refusals so far, all codes), run/quarantined (workers caught), leases/<count>
At the end of a run: certificate/<target>/{cost_mean, cost_bound, collision_rate, collision_bound, K}
from its certificate.json (held out, the numbers a deployment relies on), and the claim as text
certificate/<target>. Text run/config: the run's settings, once.

Histogram cost/batch: the M costs of each batch (step: its iteration), read from the run directory's
checkpoint (its signature and hashes checked) by a thread of its own soon after the coordinator wrote
it (CostReader). The checkpoint holds the last L batches only: a batch that left it before the
reader came has no histogram, none is made up (with a short window, L = 2, and iterations of tens
of ms, the reader can miss one while torch is imported); those the finished run's checkpoint holds
are always there.

HParams (the HParams dashboard, one session per run): the run's settings from config.json (`hparams`:
nested tables flattened as lease.max_size, lists as JSON text; where the run lives and is watched left
out), against the metrics METRICS: the last in-run bound, cost and collision rate, and the
certificate's bounds.

An undefined value (null in the record: a bound whose domain is violated, no prediction at
iteration 0) is not written at all: its curve has no point at that step, never an inf or a NaN, and
inrun_bound/undefined says where. A vacuous bound (>= b, or >= 1 for collisions) is a number the
coordinator published, and is written as it is; TensorBoard's "ignore outliers in chart scaling" (on
by default) keeps a spike of a vacuous bound from flattening the curve.

Images `trajectories`: the policy's rollouts on the task's static obstacle set
(rollout_worker/tasks/figures.py plot_rollouts, collided ones in red) every `figures_every` iterations
(0, K, 2K, ...) and at the run's last iteration, for tasks with `position_axes` only. Each costs
simulation and drawing (0.3-1.5 s for 50 car rollouts on a shared 2-vCPU VM, the first 2-5 s with the
imports and compilation), done by a figure process of its own at nice 10, so it takes the CPU the
workers leave, and rests four times as long as its last figure took (FIGURE_DUTY: it draws a fifth
of the time at most). One figure waits at most: a figure still waiting when the next is due gives
way to it (`dropped`), so fast iterations skip figure steps rather than fall behind; the last
iteration's figure is always drawn.

Off the hot path: calling the log puts the record on two queues (bench/bench_tensorboard.py: about a
microsecond); a thread of its own turns records into events (about 3 ms a record with its
histograms) and the writer flushes every few seconds, so a slow disk or a slow figure delays the
event files, never an iteration. A failure to write (a full disk) stops the logging with a
warning; the run goes on.
"""
from __future__ import annotations

import importlib.util
import json
import logging
import math
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from . import checkpoint as ckpt

log = logging.getLogger("props.tensorboard")

INSTALL_HINT = "pip install 'props-zenoh[tensorboard]'"
FIGURE_TAG = "trajectories"
FIGURE_ROLLOUTS = 50  # rollouts drawn in each figure
FLUSH_S = 5.0  # the event files are at most this far behind the run
FIGURE_DUTY = 0.2  # the figure process draws at most this share of the time (the first figure aside)
COLORSPACE = {"L": 1, "LA": 2, "RGB": 3, "RGBA": 4}  # PIL's image modes as TensorBoard's Summary.Image numbers them
HISTOGRAM_TAG = "cost/batch"
CERTIFIED = ("policy", "controller")  # the targets `start` certifies (coordinator/certification.py)
METRICS = ("inrun_bound/cost", "inrun_bound/collision", "cost/mean", "collision/rate") + tuple(
    f"certificate/{t}/{k}" for t in CERTIFIED for k in ("cost_bound", "collision_bound"))
# Settings that say where a run lives and who watches it, not what it computes: no hparams.
NOT_HPARAMS = ("run_id", "run_dir", "listen", "connect", "zenoh_config", "worker_zenoh_config", "state_key",
               "tensorboard", "tensorboard_figures_every")


class TensorBoardMissing(ImportError):
    """The `tensorboard` package is not installed: --tensorboard cannot write anything."""


def require() -> None:
    """Refuse at once, before any run starts, when the writer cannot be imported."""
    if importlib.util.find_spec("tensorboard") is None:
        raise TensorBoardMissing(f"--tensorboard needs the tensorboard package: {INSTALL_HINT}")


def sigma_of(factor) -> np.ndarray:
    """Per-gain standard deviations: a diagonal factor itself, or sqrt diag(F F^T) of a full one."""
    f = np.asarray(factor, dtype=np.float64)
    return f if f.ndim == 1 else np.sqrt(np.einsum("ij,ij->i", f, f))


def scalars(record: dict) -> dict[str, float]:
    """{tag: value} of one progress record (props.progress/1); undefined (null) values are left out."""
    out: dict[str, float] = {}

    def put(tag: str, value) -> None:
        if value is not None and math.isfinite(value):  # records hold no non-finite number; be sure
            out[tag] = float(value)

    for k in ("mean", "std", "min", "max"):
        put(f"cost/{k}", record["cost"][k])
    put("collision/rate", record["collision_rate"])
    bound = record["bound"]
    for k in ("cost", "collision", "cost_alpha", "collision_alpha"):
        put(f"inrun_bound/{k}", bound.get(k))
    put("inrun_bound/predicted", record.get("predicted_bound"))
    out["inrun_bound/undefined"] = float(bound.get("undefined_reason") is not None or bound.get("cost") is None
                                   or bound.get("collision") is None)
    policy = record["policy"]
    for name, mu, sigma in zip(policy["gain_names"], policy["mu"], sigma_of(policy["factor"]).tolist()):
        put(f"policy/mu/{name}", mu)
        put(f"policy/sigma/{name}", sigma)
    for k in ("rollouts_per_s", "batch_wall_s", "elapsed_s", "workers", "tokens", "audited"):
        put(f"run/{k}", record.get(k))
    put("run/rejected", sum((record.get("rejected") or {}).values()))
    put("run/quarantined", len(record.get("quarantined") or ()))
    for k, v in (record.get("leases") or {}).items():
        put(f"leases/{k}", v)
    return out


def hparams(config: dict) -> dict[str, float | int | str]:
    """The run's settings (config.json's "config") as hparams: numbers and text as they are, nested
    tables flattened (lease.max_size), lists as JSON text, None left out (torch would skip it), and
    NOT_HPARAMS left out."""
    out: dict[str, float | int | str] = {}

    def put(name: str, value) -> None:
        if isinstance(value, dict):
            for k, v in value.items():
                put(f"{name}.{k}", v)
        elif isinstance(value, bool):  # torch would write True as the number 1
            out[name] = str(value).lower()
        elif isinstance(value, (int, float, str)):
            out[name] = value
        elif value is not None:
            out[name] = json.dumps(value)

    for k, v in config.items():
        if k not in NOT_HPARAMS:
            put(k, v)
    return out


def certificate_scalars(certificate: dict) -> dict[str, float]:
    """{tag: value} of a certificate record (props.certificate/2), one group per target."""
    out = {}
    for t in certificate.get("targets", []):
        for k in ("cost_mean", "cost_bound", "collision_rate", "collision_bound", "K"):
            if t.get(k) is not None:
                out[f"certificate/{t['target']}/{k}"] = float(t[k])
    return out


def batch_costs(run_dir: Path, run_id: str, have=()) -> dict[int, np.ndarray | str]:
    """{iteration: costs (M,)} of the batches run `run_id`'s checkpoint holds that are not in
    `have`, each read as --resume reads it (the manifest's signature, the part's SHA-256), or
    {iteration: why} for a part that fails its check. Empty without a checkpoint (yet), or with
    another run's; a part gone meanwhile (it left the window as the next checkpoint landed) is skipped."""
    try:
        manifest = ckpt.read_manifest(run_dir)
    except (OSError, ValueError):  # none yet, or one the run itself refuses (and says so)
        return {}
    if manifest.get("run") != run_id:
        return {}
    out: dict[int, np.ndarray | str] = {}
    for entry in manifest.get("batches", []):
        it = int(entry["iteration"])
        if it in have:
            continue
        path = run_dir / entry["file"]
        try:
            data = path.read_bytes()
            if ckpt.sha256(data) != entry["sha256"]:
                raise ValueError(f"{entry['file']}: its SHA-256 differs from the checkpoint's")
            out[it] = np.asarray(ckpt.read_npz(path, data)["costs"], dtype=np.float64)
        except FileNotFoundError:
            continue
        except (OSError, ValueError, KeyError) as e:
            out[it] = f"{type(e).__name__}: {e}"
    return out


class CostReader:
    """Each batch's costs, read from its run's checkpoint soon after the coordinator wrote it, by a
    thread of its own that imports nothing heavy: the checkpoint holds the last L batches only, and
    the log's thread may be seconds behind (importing torch while a run's first iterations go by).
    `poke(run)` at each record (a queue put); the log takes what was read with `take`."""

    POLL_S = 0.5  # also read the latest run again this often: its checkpoint lands after its record

    def __init__(self, run_dir_of: Callable[[str], Path | None]) -> None:
        self.run_dir_of = run_dir_of
        self.read: dict[str, set[int]] = {}  # run -> every iteration read so far
        self._costs: dict[str, dict[int, np.ndarray | str]] = {}  # run -> iteration -> costs (or why not), until taken
        self._dirs: dict[str, Path | None] = {}
        self._lock = threading.Lock()  # one reading at a time (this thread's, or the log's at a run's end)
        self._pokes: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._loop, name="props-tensorboard-costs", daemon=True)
        self._thread.start()

    def poke(self, run_id: str) -> None:
        self._pokes.put(run_id)

    def read_now(self, run_id: str) -> None:
        with self._lock:
            if run_id not in self._dirs:
                self._dirs[run_id] = self.run_dir_of(run_id)
            run_dir = self._dirs[run_id]
            if run_dir is None:
                return
            got = batch_costs(Path(run_dir), run_id, self.read.setdefault(run_id, set()))
            self.read[run_id].update(got)
            self._costs.setdefault(run_id, {}).update(got)

    def take(self, run_id: str, ready: Callable[[int], bool]) -> dict[int, np.ndarray | str]:
        """What was read of run `run_id`'s batches for which ready(iteration), handed over once."""
        with self._lock:
            mine = self._costs.get(run_id, {})
            out = {it: c for it, c in mine.items() if ready(it)}
            for it in out:
                del mine[it]
        return dict(sorted(out.items()))

    def close(self) -> None:
        self._pokes.put(None)
        self._thread.join(5.0)

    def _loop(self) -> None:
        latest = None
        while True:
            try:
                runs = [self._pokes.get(timeout=self.POLL_S if latest is not None else None)]
            except queue.Empty:
                runs = [latest]
            while True:  # a burst of records is one reading
                try:
                    runs.append(self._pokes.get_nowait())
                except queue.Empty:
                    break
            if None in runs:
                return
            for run_id in dict.fromkeys(runs):
                try:
                    self.read_now(run_id)
                except Exception as e:  # run_dir_of's own failure: no histograms, never a stopped run
                    log.warning("no cost histograms for run %s: %s", run_id, e)
                    with self._lock:
                        self._dirs[run_id] = None
            latest = runs[-1]


class FigureProcess:
    """`python -m coordinator.tensorboard`: a fresh interpreter (never the caller's __main__, like
    rollout_worker.worker.WorkerProcess) at nice 10 that draws figures. One JSON request a line on its
    stdin, one JSON reply a line on its stdout, the PNG in the file the request names. It exits at the
    end of its stdin, which is also when this process dies."""

    def __init__(self) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="props-tb-"))
        self.replies: queue.SimpleQueue = queue.SimpleQueue()
        # A process group of its own: a Ctrl-C is the run's to handle (it then closes this one's stdin).
        self.popen = subprocess.Popen([sys.executable, "-m", "coordinator.tensorboard"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, text=True, bufsize=1, process_group=0)
        threading.Thread(target=self._read, name="props-tensorboard-figures", daemon=True).start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            try:
                self.replies.put(json.loads(line))
            except ValueError:  # not a reply: say it, do not stop reading
                log.warning("the figure process wrote %r", line[:200])
        self.replies.put(None)  # it died, or closed

    def ask(self, job: int, task_spec: dict, mu: list, sigma: list, rollouts: int, title: str) -> None:
        request = {"job": job, "task_spec": task_spec, "mu": mu, "sigma": sigma, "rollouts": rollouts, "title": title,
                   "path": str(self.dir / f"{job}.png")}
        self.popen.stdin.write(json.dumps(request) + "\n")
        self.popen.stdin.flush()

    def close(self, wait: bool) -> None:
        try:
            self.popen.stdin.close()
        except OSError:
            pass
        try:
            self.popen.wait(10 if wait else 0.5)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait()
        shutil.rmtree(self.dir, ignore_errors=True)


def serve_figures(requests=sys.stdin, replies=sys.stdout) -> None:
    """The figure process's loop (FigureProcess): each request's rollouts of N(mu, diag(sigma^2)) on
    the task's static obstacle set, drawn by plot_rollouts; replies {job, width, height, s}, {job,
    none} for a task without positions, or {job, error}."""
    from PIL import Image
    from threadpoolctl import threadpool_limits

    from rollout_worker.tasks import make_task
    from rollout_worker.tasks.figures import plot_rollouts

    os.nice(10)  # CFS weight about a tenth of the workers' and the coordinator's
    limits = threadpool_limits(limits=1)
    tasks: dict[str, object] = {}
    for line in requests:
        req = json.loads(line)
        t0 = time.perf_counter()
        try:
            key = json.dumps(req["task_spec"], sort_keys=True)
            if key not in tasks:
                tasks[key] = make_task(req["task_spec"])
            task = tasks[key]
            if not getattr(task, "position_axes", None):
                reply = {"job": req["job"], "none": True}
            else:
                plot_rollouts(task, np.asarray(req["mu"], dtype=np.float64), np.asarray(req["sigma"], dtype=np.float64),
                              req["rollouts"], req["path"], title=req["title"])
                with Image.open(req["path"]) as im:
                    width, height, mode = im.width, im.height, im.mode
                reply = {"job": req["job"], "width": width, "height": height, "colorspace": COLORSPACE.get(mode, 3),
                         "s": time.perf_counter() - t0}
        except Exception as e:  # the task's own code: say so, keep serving
            reply = {"job": req["job"], "error": f"{type(e).__name__}: {e}"}
        try:
            replies.write(json.dumps(reply) + "\n")
            replies.flush()
        except BrokenPipeError:  # the log is gone (its process died): so is the reason to draw
            return
    del limits


class _Run:
    """What the log keeps of one run: its writer, task spec (for figures), last record, figure steps."""

    def __init__(self, run_id: str, run_dir: Path, writer, task_spec: dict | None) -> None:
        self.run_id = run_id
        self.run_dir = run_dir
        self.writer = writer
        self.task_spec = task_spec  # None: no figures (no config.json, or a task without positions)
        self.last: dict | None = None
        self.figures: list[int] = []  # steps whose figure was asked for
        self.first: int | None = None  # the first iteration this log wrote (a resumed run's: its purge step)
        self.times: dict[int, float | None] = {}  # iteration -> its record's time (the histograms' wall time)
        self.histograms: set[int] = set()  # iterations whose costs were written
        self.session_end = None  # the hparams' SessionEndInfo, written when the run finishes
        self.rev = 0  # the revision of the records written (a run that rewound draws iterations again)


class _Job:
    def __init__(self, job: int, run: _Run, record: dict, final: bool) -> None:
        self.job, self.run, self.step, self.wall, self.final = job, run, int(record["iteration"]), record.get("time"), final
        policy = record["policy"]
        self.args = (run.task_spec, list(policy["mu"]), sigma_of(policy["factor"]).tolist())
        self.title = f"{record['run']}: {record['algorithm']}, iteration {self.step}"


class TensorBoardLog:
    """A progress consumer: call it with each progress record; close() once the runs are over.

    log_dir: event files go to log_dir/<run id>/. run_dir_of(run id): the run's directory (its
    config.json gives the task for figures, its certificate.json the certificate), or None to leave
    that run out (an evaluation's test runs). figures_every: K, 0 for no figures."""

    def __init__(self, log_dir: str | Path, *, run_dir_of: Callable[[str], Path | None],
                 figures_every: int = 10, rollouts: int = FIGURE_ROLLOUTS, flush_s: float = FLUSH_S) -> None:
        require()
        if figures_every < 0:
            raise ValueError(f"figures_every must be >= 0, got {figures_every}")
        self.log_dir = Path(log_dir)
        self.run_dir_of = run_dir_of
        self.figures_every = figures_every
        self.rollouts = rollouts
        self.flush_s = flush_s
        self.busy_s = 0.0  # the log thread's time on records and figures' events (not their drawing)
        self.figure_s: list[float] = []  # each figure's time in the figure process
        self.dropped: list[tuple[str, int]] = []  # (run, step) of figures that gave way to a newer one
        self.failed: str | None = None
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._hurry = threading.Event()  # closing without waiting for figures
        self._runs: dict[str, _Run] = {}
        self._current: _Run | None = None
        self._figures: FigureProcess | None = None  # started at the first figure
        self._drawing: _Job | None = None  # asked of the figure process
        self._waiting: list[_Job] = []  # at most one regular figure, and final ones
        self._rest_until = 0.0  # monotonic time before which no regular figure starts (FIGURE_DUTY)
        self._jobs = 0
        self._closed = False
        self._writer_class = None  # torch.utils.tensorboard.SummaryWriter, imported by the thread
        self.costs = CostReader(run_dir_of)
        # Its imports (torch: seconds) happen in the thread too, while the run starts.
        self._thread = threading.Thread(target=self._loop, name="props-tensorboard", daemon=True)
        self._thread.start()

    def __call__(self, record: dict) -> None:
        self._queue.put(record)
        self.costs.poke(record["run"])

    def close(self, finished: bool = True, timeout: float | None = None) -> None:
        """Write what is queued, then (finished) the last run's final figure and certificate, and
        close the event files. Not finished (interrupted): figures not drawn yet are dropped."""
        if self._closed:
            return
        self._closed = True
        if not finished:
            self._hurry.set()
        self._queue.put(("close", finished))
        self._thread.join(timeout if timeout is not None or finished else 10.0)  # interrupted: a hung disk must not hold the exit

    def __enter__(self) -> "TensorBoardLog":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.close(finished=exc_type is None)

    # ---- the log's thread ------------------------------------------------------------------------
    def _loop(self) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except Exception as e:  # an installed but broken tensorboard, or torch
            self._fail(f"cannot import torch.utils.tensorboard ({type(e).__name__}: {e}); {INSTALL_HINT}")
            SummaryWriter = None
        self._writer_class = SummaryWriter
        while True:
            try:
                item = self._queue.get(timeout=0.5 if self._drawing is not None or self._waiting else None)
            except queue.Empty:  # no record for a while: a figure may be ready
                item = None
            t0 = time.perf_counter()
            if isinstance(item, tuple):  # ("close", finished)
                self._end(finished=item[1])
                return
            if self.failed is None:
                try:
                    if item is not None:
                        self._record(item)
                    self._collect(wait=False)
                except Exception as e:  # a full disk, an unreadable directory: the run must go on
                    self._fail(f"{type(e).__name__}: {e}")
            self.busy_s += time.perf_counter() - t0

    def _fail(self, why: str) -> None:
        self.failed = why
        log.warning("TensorBoard logging to %s stopped: %s; the run goes on", self.log_dir, why)

    def _record(self, record: dict) -> None:
        run_id = record["run"]
        if self._current is not None and self._current.run_id != run_id:
            self._finish(self._current)  # an evaluation's next run: the previous one has finished
            self._current = None
        run = self._runs.get(run_id)
        if run is None:
            run_dir = self.run_dir_of(run_id)
            if run_dir is None:
                return
            # A resumed run: events of the iterations it recomputes are hidden (purge_step).
            writer = self._writer_class(log_dir=str(self.log_dir / run_id), purge_step=int(record["iteration"]),
                                        max_queue=1000, flush_secs=self.flush_s)
            config = self._read(Path(run_dir) / "config.json") or {}
            run = self._runs[run_id] = _Run(run_id, Path(run_dir), writer, config.get("task_spec"))
            run.first = int(record["iteration"])
            if "config" in config:
                writer.add_text("run/config", "```\n" + json.dumps(config["config"], indent=2) + "\n```",
                                int(record["iteration"]), walltime=record.get("time"))
                self._hparams(run, config["config"], record)
        self._current = run
        step, wall = int(record["iteration"]), record.get("time")
        rev = int(record.get("rev", 0))
        if rev > run.rev:
            # The run rewound past a liar: what was written from this iteration on is superseded, and
            # hidden as a resume's is (purge_step); the histograms of those iterations are drawn again.
            run.writer.close()
            run.writer = self._writer_class(log_dir=str(self.log_dir / run_id), purge_step=step, max_queue=1000,
                                            flush_secs=self.flush_s)
            run.rev = rev
            run.histograms = {i for i in run.histograms if i < step}
            run.figures = [i for i in run.figures if i < step]
        for tag, value in scalars(record).items():
            run.writer.add_scalar(tag, value, step, walltime=wall)
        reason = record["bound"].get("undefined_reason")
        if reason is not None:
            run.writer.add_text("inrun_bound/undefined_reason", reason, step, walltime=wall)
        run.last = record
        run.times[step] = wall
        self._histograms(run)
        if self.figures_every and step % self.figures_every == 0:
            self._figure(run, record, final=False)

    def _finish(self, run: _Run) -> None:
        """A run that finished: its last iteration's figure and its certificate."""
        if run.last is None:
            return
        step = int(run.last["iteration"])
        if self.figures_every and step not in run.figures:
            self._figure(run, run.last, final=True)
        self.costs.read_now(run.run_id)  # the finished checkpoint holds the last batch
        self._histograms(run)
        cert = self._read(run.run_dir / "certificate.json")
        if cert is not None and cert.get("run") == run.run_id:
            for tag, value in certificate_scalars(cert).items():
                run.writer.add_scalar(tag, value, step, walltime=cert.get("time"))
            for t in cert.get("targets", []):
                if t.get("text"):
                    run.writer.add_text(f"certificate/{t['target']}", t["text"], step, walltime=cert.get("time"))
        if run.session_end is not None:
            run.writer._get_file_writer().add_summary(run.session_end, step, cert.get("time") if cert else None)
            run.session_end = None

    def _end(self, finished: bool) -> None:
        self.costs.close()  # what it read is kept; a run's end reads its checkpoint once more itself
        try:
            if finished and self.failed is None and self._current is not None:
                self._finish(self._current)
            if self.failed is None and not self._hurry.is_set():
                self._collect(wait=True, rest=False)
        except Exception as e:
            self._fail(f"{type(e).__name__}: {e}")
        if self._figures is not None:
            self._figures.close(wait=not self._hurry.is_set())
        for run in self._runs.values():
            try:
                run.writer.close()
            except Exception as e:
                if self.failed is None:
                    self._fail(f"{type(e).__name__}: {e}")

    def _hparams(self, run: _Run, config: dict, record: dict) -> None:
        """The run's settings as one HParams session, in the run's own event files: add_hparams would
        write them to a subdirectory, a second run beside the one whose scalars are the metrics."""
        from torch.utils.tensorboard.summary import hparams as hparams_summaries

        experiment, start, run.session_end = hparams_summaries(hparams(config), {tag: None for tag in METRICS})
        writer = run.writer._get_file_writer()
        for summary in (experiment, start):
            writer.add_summary(summary, int(record["iteration"]), record.get("time"))

    def _histograms(self, run: _Run) -> None:
        """cost/batch of each batch the cost reader has read, once its progress record is written
        (its step's wall time). A resumed run's batches from before it resumed: the log of the
        process before wrote them (purge_step keeps them)."""
        for it, costs in self.costs.take(run.run_id, lambda it: it in run.times or it < run.first).items():
            if it < run.first or it in run.histograms:
                continue
            run.histograms.add(it)
            if isinstance(costs, str):
                log.warning("no cost histogram for iteration %d of run %s: %s", it, run.run_id, costs)
                continue
            run.writer.add_histogram(HISTOGRAM_TAG, costs, it, walltime=run.times[it])

    @staticmethod
    def _read(path: Path) -> dict | None:
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None

    # ---- figures: drawn by the figure process --------------------------------------------------
    def _figure(self, run: _Run, record: dict, final: bool) -> None:
        """Ask for the figure of the record's policy (the image `trajectories` at its iteration)."""
        if run.task_spec is None or self._hurry.is_set():
            return
        self._jobs += 1
        job = _Job(self._jobs, run, record, final)
        run.figures.append(job.step)
        if not final:  # the regular figure still waiting gives way
            self.dropped += [(j.run.run_id, j.step) for j in self._waiting if not j.final]
            self._waiting = [j for j in self._waiting if j.final]
        self._waiting.append(job)
        self._next()

    def _next(self, rest: bool = True) -> None:
        """The next waiting figure to the figure process, if it is free (and, for a regular figure
        with rest, once the figure process has rested: FIGURE_DUTY)."""
        while self._drawing is None and self._waiting:
            if rest and not self._waiting[0].final and time.monotonic() < self._rest_until:
                return
            job = self._waiting.pop(0)
            if job.run.task_spec is None:  # its run's figures failed meanwhile
                continue
            if self._figures is None:
                self._figures = FigureProcess()
            self._figures.ask(job.job, *job.args, self.rollouts, job.title)
            self._drawing = job

    def _collect(self, wait: bool, rest: bool = True) -> None:
        """Write the figures drawn (with wait: every figure asked for, without rest: at once)."""
        self._next(rest)
        while self._drawing is not None:
            try:
                reply = self._figures.replies.get(timeout=120) if wait else self._figures.replies.get_nowait()
            except queue.Empty:
                if wait:  # a figure process that hangs: give up figures, keep the scalars
                    reply = None
                else:
                    return
            job, self._drawing = self._drawing, None
            if reply is None:  # the figure process died
                log.warning("no more trajectory figures: the figure process ended (status %s)", self._figures.popen.poll())
                for run in self._runs.values():
                    run.task_spec = None
                self._waiting = []
                return
            if "width" in reply:
                if self.figure_s:  # the first one's time is mostly the figure process's start
                    self._rest_until = time.monotonic() + reply["s"] * (1 / FIGURE_DUTY - 1)
                self._write_figure(job, reply)
            else:  # a task without positions, or one whose simulation failed here
                if "error" in reply:
                    log.warning("no trajectory figures for run %s: %s", job.run.run_id, reply["error"])
                job.run.task_spec = None
            self._next(rest)

    def _write_figure(self, job: _Job, reply: dict) -> None:
        from tensorboard.compat.proto.summary_pb2 import Summary

        path = self._figures.dir / f"{job.job}.png"
        png = path.read_bytes()
        path.unlink()
        # The PNG as drawn, not decoded and encoded again (add_image would: 0.2 s a figure here).
        image = Summary.Image(height=reply["height"], width=reply["width"], colorspace=reply["colorspace"], encoded_image_string=png)
        job.run.writer._get_file_writer().add_summary(Summary(value=[Summary.Value(tag=FIGURE_TAG, image=image)]), job.step, job.wall)
        self.figure_s.append(reply["s"])


if __name__ == "__main__":
    # The replies keep stdout's pipe; anything else printed (by a task's code) goes to stderr.
    out = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    serve_figures(sys.stdin, out)
