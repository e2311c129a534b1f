"""State on disk is data, never code (issue 13): the checkpoint format of docs/run-directory.md.

- a run stopped mid-run and resumed gives exactly the uninterrupted run's policies (PROPS, CMA-ES),
  each batch written once, the old ones deleted (PROPS) or kept (CMA-ES rebuilds pycma from them);
- a kill between a result (its progress line written) and the checkpoint holding it resumes to the
  uninterrupted run (issue 24: the writer thread saves after the results are in);
- every algorithm's state round-trips to the bit; CMA-ES's is rebuilt from its batches;
- a corrupt, truncated, empty, edited, foreign-version or incomplete checkpoint, in both kept
  generations (one of them damaged is resumed from the other: test_checkpoint_recovery.py), is
  refused naming the file, and a hostile one (an object array, an old pickle) is refused without
  running anything;
- a full disk (a real tmpfs, filled) keeps the last good checkpoint, which then resumes.
"""
from __future__ import annotations

import ast
import dataclasses
import errno
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import threading
import uuid
from pathlib import Path

import numpy as np
import pytest

from coordinator import app
from coordinator import checkpoint as ckpt
from coordinator import rewind
from coordinator.checkpoint import CheckpointError, CheckpointWriteError
from coordinator.config import RunConfig
from coordinator.run import Coordinator
from helpers import free_port, policies, stop_all
from props.algorithms import ALGORITHMS, make_algorithm
from props.replay import Batch, Replay
from props.sampling import draw_gains
from rollout_worker.worker import WorkerConfig, start_processes

pytestmark = pytest.mark.timeout(180)

ROOT = Path(__file__).resolve().parents[1]
SEED, M, L, ITERATIONS = 29, 24, 3, 7
STOP_AFTER = 3  # the interrupted runs stop while collecting iteration STOP_AFTER + 1 (or, on a
# loaded machine, the next one: the batch may be in before the worker is frozen)
PAGE = 4096
# Busy-loop iterations per simulate call: enough that a batch is still being collected when the
# previous iteration has been reported (the interrupted runs also freeze their worker, SIGSTOP). At
# 100_000 a fresh run's first batch, audited in full while its workers are on probation, took the
# fixtures past their 180 s on a quiet CI machine.
WORK = 10_000
# The held-out certification after the stopping rule (most of a run's time here) is not what these
# tests check.
NO_CERTIFICATE = {"certify_samples": 0} if "certify_samples" in RunConfig.__dataclass_fields__ else {}


def run_config(run_dir: Path, algorithm: str, **kw) -> RunConfig:
    base = dict(task="quadratic", task_params={"work": WORK}, algorithm=algorithm, M=M, L=L, seed=SEED, max_iterations=ITERATIONS,
                bound_threshold=1e-9, run_id=f"ck-{algorithm}-{uuid.uuid4().hex[:6]}", run_dir=str(run_dir),
                listen=(f"tcp/127.0.0.1:{free_port()}",), local_workers=1, link_lease_ms=1000, **NO_CERTIFICATE,
                checkpoint_seconds=0)  # a checkpoint per iteration: these tests read each one's files (cadence: its own tests)
    base.update(kw)
    return RunConfig(**base)


class Run:
    """coordinator.app.start in a thread; on_record(run, record) is called on the coordinator's
    thread after each progress record (so what it does happens at a known point of the iteration)."""

    def __init__(self, config: RunConfig, resume: bool = False, on_record=None):
        self.records, self.result, self.error = [], None, None
        self.stop = threading.Event()

        def on_progress(record):
            self.records.append(record)
            if on_record is not None:
                on_record(self, record)

        def target():
            try:
                self.result = app.start(config, resume=resume, on_progress=on_progress, stop=self.stop)
            except BaseException as e:  # surfaced by join()
                self.error = e

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()

    def join(self, timeout: float = 120):
        self.thread.join(timeout)
        if self.thread.is_alive():
            self.stop.set()
            self.thread.join(15)
            raise TimeoutError(f"run did not finish within {timeout}s; last progress {self.records[-1:] or None}")
        if self.error is not None:
            raise self.error
        return self.result


def stop_after(iteration: int, worker):
    """Stop the run while it collects iteration + 1: its worker frozen (SIGSTOP) at once, so that
    the batch cannot be completed before the coordinator sees the stop event."""
    def on_record(run, record):
        if record["iteration"] == iteration:
            os.kill(worker.pid, signal.SIGSTOP)
            run.stop.set()

    return on_record


def parts(run_dir: Path) -> list[str]:
    return sorted(os.listdir(Path(run_dir) / ckpt.PARTS))


def batch_names(iterations) -> list[str]:
    return [Path(ckpt.batch_file(i)).name for i in iterations]


def kept_parts(batches, states) -> list[str]:
    """checkpoint/ holding the two kept generations: their batches, each with its copy, their states
    and the copy of config.json."""
    copies = [Path(ckpt.copy_file(ckpt.batch_file(i))).name for i in batches]
    return sorted(batch_names(batches) + copies + [Path(ckpt.CONFIG_COPY).name] + [f"state-{i:06d}.npz" for i in states])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted runs, one per algorithm: their policies and final policy."""
    out = {}
    for algorithm in ("props", "cmaes"):
        run_dir = tmp_path_factory.mktemp(f"reference-{algorithm}") / "run"
        final = Run(run_config(run_dir, algorithm)).join()
        out[algorithm] = {"policies": policies(ckpt.read_progress(run_dir)), "mu": final["mu"], "factor": final["factor"]}
        assert [p[0] for p in out[algorithm]["policies"]] == list(range(ITERATIONS))
    return out


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
    """{algorithm: (config, run directory, iteration of its checkpoint)} of runs stopped mid-run
    (the directories are snapshots: copy before use)."""
    out = {}
    for algorithm in ("props", "cmaes"):
        run_dir = tmp_path_factory.mktemp(f"interrupted-{algorithm}") / "run"
        cfg = run_config(run_dir, algorithm, local_workers=0)
        (worker,) = start_processes(WorkerConfig(connect=cfg.listen, run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
        try:
            result = Run(cfg, on_record=stop_after(STOP_AFTER, worker)).join()
        finally:
            os.kill(worker.pid, signal.SIGCONT)
            worker.terminate()
            stop_all([worker])
        at = ckpt.read_manifest(run_dir)["iteration"]
        assert result["interrupted"] and STOP_AFTER + 1 <= at <= STOP_AFTER + 2 < ITERATIONS - 1
        out[algorithm] = (cfg, run_dir, at)
    return out


def copy_run(interrupted, algorithm: str, tmp_path: Path) -> tuple[RunConfig, Path, int]:
    """A copy of the interrupted run: (its config, its directory, the iteration of its checkpoint)."""
    cfg, src, at = interrupted[algorithm]
    dst = tmp_path / "run"
    shutil.copytree(src, dst)
    return dataclasses.replace(cfg, run_dir=str(dst), listen=(f"tcp/127.0.0.1:{free_port()}",), local_workers=1), dst, at


# ---- resume: exactly the uninterrupted run ---------------------------------------------------------


@pytest.mark.parametrize("algorithm", ["props", "cmaes"])
def test_run_stopped_mid_run_and_resumed_gives_the_uninterrupted_runs_policies(algorithm, tmp_path, interrupted, reference):
    cfg, run_dir, at = copy_run(interrupted, algorithm, tmp_path)
    # Incremental: each batch in its own file. PROPS keeps the batches a rewind may return to and
    # the windows before them (coordinator/rewind.py: the last 100 here, so every one), CMA-ES every
    # batch (it rebuilds pycma's state from them).
    assert rewind.horizon(M, L) >= ITERATIONS
    assert ckpt.read_manifest(run_dir, name=ckpt.PREVIOUS)["iteration"] == at - 1
    kept = range(at)
    assert parts(run_dir) == kept_parts(kept, [at - 1, at])
    inode = (run_dir / ckpt.batch_file(at - 1)).stat().st_ino
    final = Run(cfg, resume=True).join()
    assert policies(ckpt.read_progress(run_dir)) == reference[algorithm]["policies"]
    assert final["mu"] == reference[algorithm]["mu"] and final["factor"] == reference[algorithm]["factor"]
    last = ITERATIONS - 1
    manifest = ckpt.read_manifest(run_dir)
    assert manifest["finished"] and manifest["iteration"] == last
    older = ckpt.read_manifest(run_dir, name=ckpt.PREVIOUS)
    assert (older["iteration"], older["finished"]) == (last, False)  # the last iteration's own checkpoint
    kept = range(last + 1)
    assert parts(run_dir) == kept_parts(kept, [last])
    assert [e["iteration"] for e in manifest["batches"]] == list(kept)
    if algorithm == "cmaes":  # written once, when it joined the replay: the same file, not a copy
        assert (run_dir / ckpt.batch_file(at - 1)).stat().st_ino == inode
    with pytest.raises(ValueError, match="already finished"):
        Coordinator(cfg, resume=True)


def test_a_kill_between_a_result_and_its_checkpoint_write_resumes_to_the_identical_run(tmp_path, reference, monkeypatch):
    """The writer thread saves checkpoints after the results they hold are in (and published): a
    kill in between leaves a progress line whose checkpoint never landed. The disk is copied as a
    SIGKILL would leave it, at the moment the writer starts the checkpoint holding batch K - 1 (its
    progress line written, the run going on); resumed from that copy, the run is the uninterrupted one:
    the newest checkpoint that landed is taken, the orphaned line dropped, batch K - 1 drawn again."""
    from coordinator.rundir import RunDir

    K = STOP_AFTER + 1
    killed = tmp_path / "killed"
    save = RunDir.save

    def save_after_a_kill(self, run, iteration, *args, **kw):
        if iteration == K and not killed.exists():
            shutil.copytree(self.path, killed)  # what a kill now leaves: this save has not begun
        return save(self, run, iteration, *args, **kw)

    monkeypatch.setattr(RunDir, "save", save_after_a_kill)
    cfg = run_config(tmp_path / "run", "props")
    Run(cfg).join()
    monkeypatch.setattr(RunDir, "save", save)
    assert ckpt.read_manifest(killed)["iteration"] == K - 1  # the checkpoint before it landed, this one did not
    lines = [json.loads(line) for line in (killed / ckpt.PROGRESS).read_text().splitlines()]
    assert lines[-1]["iteration"] == K - 1  # ... while batch K - 1's result was in: its line is there
    final = Run(dataclasses.replace(cfg, run_dir=str(killed), listen=(f"tcp/127.0.0.1:{free_port()}",)), resume=True).join()
    assert policies(ckpt.read_progress(killed)) == reference["props"]["policies"]
    assert final["mu"] == reference["props"]["mu"] and final["factor"] == reference["props"]["factor"]


# ---- the cadence: at most every checkpoint_seconds ----------------------------------------------------


def saves_seen(monkeypatch) -> list[tuple[int, bool]]:
    """(iteration, finished) of every checkpoint the run writes from now on (RunDir.save, called through)."""
    from coordinator.rundir import RunDir

    seen, save = [], RunDir.save

    def spy(self, run, iteration, *args, finished=False, **kw):
        seen.append((iteration, finished))
        return save(self, run, iteration, *args, finished=finished, **kw)

    monkeypatch.setattr(RunDir, "save", spy)
    return seen


def test_checkpoints_come_at_most_every_checkpoint_seconds_and_a_stop_writes_the_one_skipped(tmp_path, reference, monkeypatch):
    """checkpoint_seconds = an hour: the first checkpoint, then none until the run stops, when the
    one skipped last is written (the stop loses nothing), then, resumed, none until the end. The
    cadence never changes a result: the run ends as the reference run, which saved every iteration."""
    seen = saves_seen(monkeypatch)
    cfg = run_config(tmp_path / "run", "props", local_workers=0, checkpoint_seconds=3600.0)
    (worker,) = start_processes(WorkerConfig(connect=cfg.listen, run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    try:
        assert Run(cfg, on_record=stop_after(STOP_AFTER, worker)).join()["interrupted"]
    finally:
        os.kill(worker.pid, signal.SIGCONT)
        worker.terminate()
        stop_all([worker])
    at = ckpt.read_manifest(tmp_path / "run")["iteration"]
    assert seen == [(0, False), (at, False)] and at >= STOP_AFTER + 1, seen
    # Batch 0 left the window (L = 3) between the two saves: still written whole, with its rewind
    # part (who delivered each sample, the state that drew it), so the resumed run may rewind to it.
    for it in range(at):
        with np.load(tmp_path / "run" / ckpt.batch_file(it)) as batch:
            assert ckpt.ClosedPart.PREFIX + "source" in batch.files, (it, batch.files)
    del seen[:]
    final = Run(dataclasses.replace(cfg, local_workers=1, listen=(f"tcp/127.0.0.1:{free_port()}",)), resume=True).join()
    assert seen == [(ITERATIONS - 1, True)], seen
    assert policies(ckpt.read_progress(tmp_path / "run")) == reference["props"]["policies"]
    assert final["mu"] == reference["props"]["mu"] and final["factor"] == reference["props"]["factor"]


def test_a_kill_between_checkpoints_loses_only_work_that_the_resumed_run_redoes_to_the_same_bytes(tmp_path, reference):
    """checkpoint_seconds = an hour: killed after iteration K (the directory copied as the kill
    leaves it, a progress line perhaps half written), the newest checkpoint is iteration 0's. The
    resumed run drops the progress lines after it and draws iterations 0 to K again: the same
    policies, the same final policy as the run never killed."""
    K = STOP_AFTER
    killed = tmp_path / "killed"

    def kill_after(run, record):
        if record["iteration"] == K and not killed.exists():
            shutil.copytree(Path(run_dir), killed)

    run_dir = tmp_path / "run"
    cfg = run_config(run_dir, "props", checkpoint_seconds=3600.0)
    Run(cfg, on_record=kill_after).join()
    assert ckpt.read_manifest(killed)["iteration"] == 0
    assert (killed / ckpt.PROGRESS).read_text().splitlines()  # work the kill loses (the writer may lag: some lines, not all)
    final = Run(dataclasses.replace(cfg, run_dir=str(killed), listen=(f"tcp/127.0.0.1:{free_port()}",)), resume=True).join()
    assert policies(ckpt.read_progress(killed)) == reference["props"]["policies"]
    assert final["mu"] == reference["props"]["mu"] and final["factor"] == reference["props"]["factor"]


@pytest.mark.parametrize("data, kept", [
    (b"", b""), (b"a\n", b"a\n"), (b"a\nb", b"a\n"), (b"torn", b""),
    (b"x\n" + b"y" * 200_000, b"x\n"),  # the torn line longer than one read from the end
    (b"z" * 70_000 + b"\n" + b"q" * 70_000, b"z" * 70_000 + b"\n"),
])
def test_drop_torn_line_keeps_exactly_the_whole_lines(tmp_path, data, kept):
    path = tmp_path / "events.jsonl"
    path.write_bytes(data)
    ckpt.drop_torn_line(path)
    assert path.read_bytes() == kept


def test_an_event_line_torn_by_a_kill_is_cut_on_resume_so_the_resumed_runs_events_are_whole(tmp_path, interrupted):
    """A kill can tear the line events.jsonl was being given. Resumed, the run's first event would be
    appended to the fragment, one line that no reader can parse (read_jsonl skips it): the event lost.
    --resume cuts the log after its last whole line first."""
    cfg, run_dir, _ = copy_run(interrupted, "props", tmp_path)
    events = run_dir / ckpt.EVENTS
    before = events.read_bytes()
    assert before.endswith(b"\n")
    events.write_bytes(before + b'{"schema":"props.event/1","run":"torn by a ki')
    Run(cfg, resume=True).join()
    after = events.read_bytes()
    assert after.startswith(before)
    lines = after[len(before):].splitlines()
    assert lines and all(json.loads(line) for line in lines)  # every line of the resumed run whole
    first = json.loads(lines[0])
    assert first["event"] == "run_started" and first["detail"]["resumed_at"] >= 1  # the first event, not lost


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_algorithm_state_round_trips_through_plain_data_to_the_bit(name):
    cfg = {"M": 20, "L": 3, **({"mu": [0.5, 0.0, -1.0], "factor": [1.0, 2.0, 0.5]} if name == "fixed" else {})}
    alg = make_algorithm(name, cfg)
    state, replay, history = alg.init(np.zeros(3), 1.0), Replay(3), []

    def step(state, replay, it):
        plan = alg.plan(state)
        xi = draw_gains(plan, 7, it, range(20))
        costs = np.clip(np.sum((xi - 1.0) ** 2, axis=1), 0.0, 50.0)
        batch = Batch(plan, xi, costs, costs > 4.0, 50.0)
        replay = replay.push(batch)
        return alg.tell(state, replay)[0], replay, batch

    for it in range(4):
        state, replay, batch = step(state, replay, it)
        history.append(batch)
    values, arrays = alg.state_to_data(state)
    # Through the bytes a checkpoint holds: JSON text and an .npz read back with allow_pickle=False.
    text = json.dumps(values, allow_nan=False)
    back = ckpt.read_npz(Path("state.npz"), ckpt.npz_bytes(arrays))
    batches = [Batch.from_arrays(ckpt.read_npz(Path("b.npz"), ckpt.npz_bytes(b.to_arrays()))) for b in history]
    restored = alg.state_from_data(json.loads(text), back, iter(batches))
    assert json.dumps(alg.state_to_data(restored)[0]) == text
    assert ckpt.npz_bytes(alg.state_to_data(restored)[1]) == ckpt.npz_bytes(arrays)
    # ...and it goes on exactly as the original does.
    a, b, ra, rb = state, restored, replay, Replay(3, tuple(batches[-3:]))
    for it in range(4, 7):
        a, ra, _ = step(a, ra, it)
        b, rb, _ = step(b, rb, it)
        pa, pb = alg.plan(a), alg.plan(b)
        assert pa.mu.tobytes() == pb.mu.tobytes() and pa.factor.tobytes() == pb.factor.tobytes()
        assert json.dumps(alg.state_to_data(a)[0]) == json.dumps(alg.state_to_data(b)[0])


def test_state_from_data_refuses_what_is_not_the_state_naming_the_field():
    alg = make_algorithm("props")
    values, arrays = alg.state_to_data(alg.init(np.zeros(2), 1.0))
    with pytest.raises(ValueError, match=r"props state.mu must be a float64 array"):
        alg.state_from_data(values, {**arrays, "mu": arrays["mu"].astype(np.float32)})
    with pytest.raises(ValueError, match=r"props state.sigma must be finite"):
        alg.state_from_data(values, {**arrays, "sigma": np.array([1.0, np.nan])})
    with pytest.raises(ValueError, match=r"unknown fields \['code'\]"):
        alg.state_from_data({**values, "code": "print(1)"}, arrays)
    with pytest.raises(ValueError, match=r"props state.iteration must be an integer >= 0, got '3'"):
        alg.state_from_data({**values, "iteration": "3"}, arrays)
    with pytest.raises(ValueError, match=r"not a valid policy.*sigma.*> 0"):
        alg.state_from_data(values, {**arrays, "sigma": np.array([1.0, -1.0])})


def test_batch_round_trips_through_an_npz_and_refuses_other_arrays():
    plan = make_algorithm("pgpe", {"M": 6}).plan(make_algorithm("pgpe", {"M": 6}).init(np.zeros(2), 1.0))
    xi = draw_gains(plan, 5, 0, range(6))
    batch = Batch(plan, xi, np.clip(np.sum(xi**2, axis=1), 0, 9.0), np.array([0, 1, 0, 0, 1, 0], bool), 9.0)
    back = Batch.from_arrays(ckpt.read_npz(Path("b.npz"), ckpt.npz_bytes(batch.to_arrays())))
    for name, arr in batch.to_arrays().items():
        assert back.to_arrays()[name].tobytes() == arr.tobytes() and back.to_arrays()[name].dtype == arr.dtype
    assert back.plan.antithetic and ckpt.npz_bytes(back.to_arrays()) == ckpt.npz_bytes(batch.to_arrays())
    arrays = batch.to_arrays()
    with pytest.raises(ValueError, match=r"Batch array 'costs' must be float64 with 1 dimensions, got float32"):
        Batch.from_arrays({**arrays, "costs": arrays["costs"].astype(np.float32)})
    with pytest.raises(ValueError, match=r"must be exactly .* got .*'extra'"):
        Batch.from_arrays({**arrays, "extra": np.zeros(1)})
    with pytest.raises(ValueError, match=r"costs must lie in \[0, b\]"):
        Batch.from_arrays({**arrays, "costs": arrays["costs"] + 10.0})


def test_non_finite_floats_of_a_state_round_trip_as_strings():
    alg = make_algorithm("pgpe", {"M": 4})
    state = dataclasses.replace(alg.init(np.zeros(2), 1.0), baseline=-np.inf, best=float("nan"))
    values, arrays = alg.state_to_data(state)
    assert (values["baseline"], values["best"]) == ("-inf", "nan")
    back = alg.state_from_data(json.loads(json.dumps(values, allow_nan=False)), arrays)
    assert back.baseline == -np.inf and np.isnan(back.best)


def test_cmaes_state_is_rebuilt_from_the_batches_told_and_refused_if_they_differ():
    alg = make_algorithm("cmaes", {"M": 12})
    state, history = alg.init(np.zeros(3), 1.0), []
    for it in range(5):
        plan = alg.plan(state)
        xi = draw_gains(plan, 3, it, range(12))
        batch = Batch(plan, xi, np.clip(np.sum(xi**2, axis=1), 0, 50), np.zeros(12, bool), 50.0)
        history.append(batch)
        state, _ = alg.tell(state, Replay(1).push(batch))
    values, arrays = alg.state_to_data(state)
    assert set(arrays) == {"mu", "factor", "mu0", "sigma0"} and "es" not in values  # no pycma object on disk
    rebuilt = alg.state_from_data(values, arrays, iter(history))
    assert rebuilt.es.sigma == state.es.sigma and np.array_equal(rebuilt.es.sm.C, state.es.sm.C)
    assert rebuilt.es.countiter == state.es.countiter == 5
    with pytest.raises(ValueError, match="needs 5 batches to rebuild pycma's state, the history holds 4"):
        alg.state_from_data(values, arrays, iter(history[:4]))
    costs = history[4].costs.copy()
    costs[[0, 1]] = costs[[1, 0]]  # two costs swapped: another ranking, another update
    other = Batch(history[4].plan, history[4].xi, costs, history[4].collided, 50.0)
    with pytest.raises(ValueError, match="does not give the saved mu and factor"):
        alg.state_from_data(values, arrays, iter(history[:4] + [other]))


# ---- refused: never loaded, never executed -------------------------------------------------------------


def rewrite_manifest(run_dir: Path, edit, name: str = ckpt.CHECKPOINT) -> None:
    """Edit a manifest as someone who knows the format, and holds the run's state key, would: its
    own SHA-256 made to match and, where the run signs, its signature too (so that the check after
    the signature's is the one that refuses it; a forger without the key: test_checkpoint_recovery.py)."""
    path = run_dir / name
    body = json.loads(path.read_text())
    edit(body)
    if body.get("signature"):
        body["signature"] = ckpt._signature({**body, "signature": None}, ckpt.state_key(run_dir))
    body["sha256"] = ckpt._body_hash(body)
    path.write_text(json.dumps(body))


# A resume loads the newest whole generation (tests/test_checkpoint_recovery.py, test_resume_damaged.py):
# it is refused only when the damage leaves none whole, so each damage below hits both generations.


def flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def test_one_flipped_byte_in_a_batch_file_and_its_copy_is_refused_naming_it(tmp_path, interrupted):
    cfg, run_dir, at = copy_run(interrupted, "props", tmp_path)
    victim = run_dir / ckpt.batch_file(at - 2)  # in both generations' windows
    flip_byte(victim)
    flip_byte(run_dir / ckpt.copy_file(ckpt.batch_file(at - 2)))
    with pytest.raises(CheckpointError, match="SHA-256 .* differs from the manifest's .* and its copy .* differs") as e:
        Coordinator(cfg, resume=True)
    assert e.value.path == victim and str(victim) in str(e.value)
    assert [s.generation.name for s in e.value.skipped] == [ckpt.CHECKPOINT, ckpt.PREVIOUS]


@pytest.mark.parametrize("how", ["empty", "truncated", "edited", "version", "missing part", "foreign path", "config edited"])
def test_a_damaged_checkpoint_is_refused_naming_the_file(how, tmp_path, interrupted):
    cfg, run_dir, at = copy_run(interrupted, "props", tmp_path)
    manifest = run_dir / ckpt.CHECKPOINT
    blame, match = manifest, None
    for name, it in ((ckpt.CHECKPOINT, at), (ckpt.PREVIOUS, at - 1)):
        path = run_dir / name
        if how == "empty":
            path.write_bytes(b"")
            match = "empty"
        elif how == "truncated":
            path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
            match = "not valid JSON, truncated or corrupt"
        elif how == "edited":  # a count changed by hand, the hash left as it was
            path.write_text(path.read_text().replace(f'"iteration": {it}', f'"iteration": {it - 1}', 1))
            match = "its SHA-256 does not match its contents"
        elif how == "version":
            rewrite_manifest(run_dir, lambda body: body.update(version=5), name)
            match = "checkpoint format version 5; this version of props-coord reads versions 2, 3 and 4 only"
        elif how == "missing part":
            blame = run_dir / ckpt.state_file(at)
            (run_dir / ckpt.state_file(it)).unlink()
            match = "missing: the manifest .* names it"
        elif how == "foreign path":
            def edit(body):
                body["batches"][0]["file"] = "../../../etc/passwd"
            rewrite_manifest(run_dir, edit, name)
            match = "a batch file is not named by its iteration"
        elif how == "config edited":
            blame = run_dir / ckpt.CONFIG
            for victim in (ckpt.CONFIG, ckpt.CONFIG_COPY):
                (run_dir / victim).write_text((run_dir / victim).read_text().replace(f'"seed": {SEED}', f'"seed": {SEED + 1}'))
            match = "SHA-256 .* differs"
            break
    with pytest.raises(CheckpointError, match=match) as e:
        Coordinator(cfg, resume=True)
    assert e.value.path == blame and str(blame) in str(e.value)
    assert "no older checkpoint to fall back to" in str(e.value)


class Marker:
    """Unpickling this creates the marker file: proof that a pickle was run."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_an_npz_holding_an_object_array_is_refused_without_unpickling(tmp_path, interrupted):
    cfg, run_dir, at = copy_run(interrupted, "props", tmp_path)
    marker = tmp_path / "pwned"
    victim = run_dir / ckpt.batch_file(at - 2)  # a batch both generations hold
    with np.load(victim) as z:
        arrays = dict(z)
    arrays["costs"] = np.array([Marker(marker)] * M, dtype=object)
    np.savez(victim, **arrays)  # np.savez pickles object arrays: the hostile file
    data = victim.read_bytes()
    shutil.copy(victim, run_dir / ckpt.copy_file(ckpt.batch_file(at - 2)))

    def edit(body):  # an attacker who writes the whole checkpoint consistently (the key in hand)
        entry = next(e for e in body["batches"] if e["iteration"] == at - 2)
        entry.update(sha256=ckpt.sha256(data), size=len(data))
    for name in ckpt.GENERATIONS:
        rewrite_manifest(run_dir, edit, name)
    with pytest.raises(CheckpointError, match="Object arrays cannot be loaded when allow_pickle=False") as e:
        Coordinator(cfg, resume=True)
    assert e.value.path == victim
    assert not marker.exists()
    np.load(victim, allow_pickle=True)["costs"]  # the file does run code when unpickled: the test is real
    assert marker.exists()


def test_an_old_pickle_checkpoint_is_refused_without_running_it(tmp_path, interrupted):
    cfg, run_dir, at = copy_run(interrupted, "props", tmp_path)
    marker = tmp_path / "pwned"
    for name in (*ckpt.GENERATIONS, ckpt.STATE_KEY, ckpt.PARTS):  # a run directory as the older version left it
        shutil.rmtree(run_dir / name) if (run_dir / name).is_dir() else (run_dir / name).unlink()
    (run_dir / ckpt.OLD_CHECKPOINT).write_bytes(pickle.dumps({"format": 1, "alg_state": Marker(marker)}))
    with pytest.raises(CheckpointError, match="written by an older version .* pickles are not loaded") as e:
        Coordinator(cfg, resume=True)
    assert e.value.path == run_dir / ckpt.OLD_CHECKPOINT and not marker.exists()
    with pytest.raises(FileExistsError, match="older version"):
        Coordinator(cfg)  # nor is it overwritten by a new run
    assert not marker.exists()


@pytest.mark.parametrize("algorithm", ["props", "cmaes"])
def test_loading_a_checkpoint_never_unpickles(algorithm, tmp_path, interrupted, monkeypatch):
    cfg, run_dir, at = copy_run(interrupted, algorithm, tmp_path)

    def tripwire(*args, **kwargs):
        raise AssertionError("pickle was called while loading a checkpoint")

    for name in ("load", "loads", "Unpickler"):
        monkeypatch.setattr(pickle, name, tripwire)
    c = Coordinator(cfg, resume=True)
    assert c.iteration == at and len(c.replay) == L
    for path in [ROOT / "coordinator" / "checkpoint.py", *sorted((ROOT / "props" / "algorithms").glob("*.py"))]:
        tree = ast.parse(path.read_text())
        imported = {a.name for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)) for a in n.names}
        imported |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert not imported & {"pickle", "_pickle", "cPickle", "dill", "cloudpickle", "joblib"}, path


# ---- a full disk ---------------------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """A real 1 MiB tmpfs, unmounted afterwards (root only)."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def fill(disk: Path, leave_pages: int = 0) -> Path:
    """Fill the filesystem, leaving `leave_pages` pages free (tmpfs counts whole pages)."""
    st = os.statvfs(disk)
    assert st.f_frsize == PAGE
    filler = disk / "filler"
    with open(filler, "wb") as f:
        f.write(b"\0" * ((st.f_bavail - leave_pages) * PAGE))
        f.flush()
        os.fsync(f.fileno())
    assert os.statvfs(disk).f_bavail == leave_pages
    return filler


def small_checkpoint(it: int, batches: dict, alg, state) -> ckpt.Checkpoint:
    values, arrays = alg.state_to_data(state)
    return ckpt.Checkpoint(run="r", algorithm=alg.name, iteration=it, finished=False, L=3,
                           window={k: batches[k] for k in range(max(0, it - 3), it)}, keep_history=False,
                           state_values=values, state_arrays=arrays,
                           run_state={"rejected": {}, "lease_counts": {}, "predicted": None, "alpha_hints": (None, None), "elapsed_s": 1.0})


# The writes of a checkpoint that take a page each: the batch, its copy, the state. The last good
# manifest is then kept as checkpoint.prev.json by a hard link, freeing the page of the one it
# replaces, so the new manifest always fits here: a failure of those two is injected in
# tests/test_checkpoint_recovery.py.
@pytest.mark.parametrize("free_pages, fails", [(0, "batch"), (1, "batch copy"), (2, "state")])
def test_a_full_disk_keeps_the_last_good_checkpoint_whichever_write_fails(free_pages, fails, small_disk):
    run_dir = small_disk / "run"
    alg = make_algorithm("props", {"M": 8, "L": 3})
    state = alg.init(np.zeros(4), 1.0)
    batches = {}
    for it in range(4):
        xi = draw_gains(alg.plan(state), 1, it, range(8))
        costs = np.clip(np.sum(xi**2, axis=1), 0, 50)
        batches[it] = Batch(alg.plan(state), xi, costs, costs > 4, 50.0)
    store = ckpt.PartStore()
    ckpt.write_config(run_dir, store, {"config": {}, "task_spec": {}})
    for it in (1, 2):
        ckpt.save_checkpoint(run_dir, store, small_checkpoint(it, batches, alg, state))
    assert max(p.stat().st_size for p in (run_dir / ckpt.PARTS).iterdir()) < PAGE  # one page each
    assert (run_dir / ckpt.CHECKPOINT).stat().st_size < PAGE
    before = (run_dir / ckpt.CHECKPOINT).read_bytes()
    filler = fill(small_disk, free_pages)
    with pytest.raises(CheckpointWriteError) as e:
        ckpt.save_checkpoint(run_dir, store, small_checkpoint(3, batches, alg, state))
    path = run_dir / {"batch": ckpt.batch_file(2), "batch copy": ckpt.copy_file(ckpt.batch_file(2)), "state": ckpt.state_file(3)}[fails]
    assert e.value.errno == errno.ENOSPC and e.value.disk_full and e.value.path == path and e.value.last_good == 2
    assert str(e.value) == f"disk full writing {path}: the last good checkpoint is iteration 2; free space and --resume {run_dir}"
    assert (run_dir / ckpt.CHECKPOINT).read_bytes() == before  # no half manifest replaced it
    assert not [n for n in os.listdir(run_dir / ckpt.PARTS) + os.listdir(run_dir) if n.endswith(".tmp")]
    loaded = ckpt.read_checkpoint(run_dir, run="r", algorithm="props", L=3, M=8, n=4, b=50.0)
    assert loaded.manifest["iteration"] == 2 and [b.costs.tobytes() for b in loaded.window] == [batches[k].costs.tobytes() for k in (0, 1)]
    filler.unlink()  # space freed: the same checkpoint goes through, and the orphans go
    ckpt.save_checkpoint(run_dir, store, small_checkpoint(3, batches, alg, state))
    assert ckpt.read_manifest(run_dir)["iteration"] == 3
    assert parts(run_dir) == kept_parts([0, 1, 2], [2, 3])
    assert ckpt.read_manifest(run_dir, name=ckpt.PREVIOUS)["iteration"] == 2


def test_a_run_that_fills_its_disk_stops_with_the_last_good_checkpoint_and_resumes(small_disk, reference):
    run_dir = small_disk / "run"
    cfg = run_config(run_dir, "props")
    fillers = []

    def on_record(run, record):  # after iteration 2's report, on the coordinator's thread
        if record["iteration"] == 2:
            fillers.append(fill(small_disk))

    run = Run(cfg, on_record=on_record)
    with pytest.raises(CheckpointWriteError) as e:
        run.join()
    # Iteration 2 was reported, so checkpoint 3 was being written: 2 is the last good one.
    assert e.value.disk_full and e.value.last_good == 2
    assert str(e.value).startswith(f"disk full writing {run_dir}/")
    assert str(e.value).endswith(f": the last good checkpoint is iteration 2; free space and --resume {run_dir}")
    assert ckpt.read_manifest(run_dir)["iteration"] == 2
    fillers[0].unlink()
    final = Run(dataclasses.replace(cfg, listen=(f"tcp/127.0.0.1:{free_port()}",)), resume=True).join()
    assert policies(ckpt.read_progress(run_dir)) == reference["props"]["policies"]
    assert final["mu"] == reference["props"]["mu"]


# ---- props-coord start: the exit statuses -------------------------------------------------------------


def coord(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "coordinator.cli", "start", *args, "--no-display", "--local-workers", "0",
                           "--listen", f"tcp/127.0.0.1:{free_port()}"], cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_props_coord_start_exits_65_on_a_refused_checkpoint_and_75_on_a_full_disk(tmp_path, interrupted, small_disk):
    _, run_dir, at = copy_run(interrupted, "props", tmp_path)
    victim = run_dir / ckpt.batch_file(at - 2)  # and its copy: no generation is whole
    for path in (victim, run_dir / ckpt.copy_file(ckpt.batch_file(at - 2))):
        path.write_bytes(path.read_bytes()[:-10])
    r = coord("--resume", str(run_dir))
    assert (r.returncode, ckpt.EXIT_DATAERR) == (65, 65), r.stderr[-3000:]
    assert str(victim) in r.stderr and "Traceback" not in r.stderr
    fill(small_disk)
    r = coord("--task", "quadratic", "-M", "8", "--run-dir", str(small_disk / "new"))
    assert (r.returncode, ckpt.EXIT_TEMPFAIL) == (75, 75), r.stderr[-3000:]
    # The run's first write is its state key (then config.json): refused whole, never half a key.
    assert f"disk full writing {small_disk / 'new' / ckpt.STATE_KEY}: no checkpoint was written yet" in r.stderr
    assert "Traceback" not in r.stderr and not (small_disk / "new" / ckpt.STATE_KEY).exists()
