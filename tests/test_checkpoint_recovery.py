"""State that survives one bad file, and state no one can rewrite without the key (issues 25, 22).

Checkpoint-level, on real files in a real run directory (no bus):
- two generations are kept (checkpoint.json, checkpoint.prev.json) and each shared part has a copy;
  whichever one file is truncated, edited or missing, read_checkpoint(fallback=True) loads the
  newest generation that is whole and says what it skipped and why, while the strict reader still
  refuses it naming the file; the next save repairs what it can, and continuing from the older
  generation writes the very bytes the undisturbed run wrote;
- whichever write a full disk (or a kill) interrupts, both kept generations stay loadable;
- a signed checkpoint rewritten and re-hashed without the key (window costs all 0) is refused by
  name, as are one stripped of its signature, one read with the wrong key, and key files of a wide
  mode or malformed content; a genuine one is accepted;
- doctor() reports what is intact and what --resume would use, with its exit status.
"""
from __future__ import annotations

import errno
import functools
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from coordinator import checkpoint as ckpt
from coordinator.checkpoint import CheckpointError, CheckpointWriteError, StateKeyError
from props.algorithms import make_algorithm
from props.replay import Batch, Replay
from props.sampling import draw_gains

M, N, L, B = 8, 4, 3, 50.0
RUN = "rec"
LAST = 5  # the checkpoints written: iterations 0 .. LAST


def draw_batch(alg, state, it: int) -> Batch:
    plan = alg.plan(state)
    xi = draw_gains(plan, 11, it, range(M))
    costs = np.clip(np.sum((xi - 0.5) ** 2, axis=1), 0.0, B)
    return Batch(plan, xi, costs, costs > 6.0, B)


@functools.cache
def trajectory():
    """PROPS's states and batches of iterations 0 .. LAST + 1 (deterministic: computed once)."""
    alg = make_algorithm("props", {"M": M, "L": L})
    states, batches, replay = {0: alg.init(np.zeros(N), 1.0)}, {}, Replay(L)
    for it in range(LAST + 2):
        batches[it] = draw_batch(alg, states[it], it)
        replay = replay.push(batches[it])
        states[it + 1] = alg.tell(states[it], replay)[0]
    return alg, states, batches


class Run:
    """A PROPS run's checkpoints written as the coordinator writes them: the state of iteration i is
    the algorithm's after telling batches 0 .. i-1 (so every generation holds a different state)."""

    def __init__(self, run_dir: Path, key: ckpt.StateKey | None = None, keep_history: bool = False):
        self.dir, self.keep_history = run_dir, keep_history
        self.alg, self.states, self.batches = trajectory()
        self.store = ckpt.PartStore(key=key)
        ckpt.write_config(run_dir, self.store, {"config": {"run_id": RUN, "algorithm": "props", "L": L, "M": M},
                                                "task_spec": {"name": "quadratic"}})

    def checkpoint(self, it: int, finished: bool = False) -> ckpt.Checkpoint:
        values, arrays = self.alg.state_to_data(self.states[it])
        end = it + int(finished)
        return ckpt.Checkpoint(run=RUN, algorithm="props", iteration=it, finished=finished, L=L,
                               window={k: self.batches[k] for k in range(max(0, end - L), end)},
                               keep_history=self.keep_history, state_values=values, state_arrays=arrays,
                               run_state={"rejected": {"stale": it}, "lease_counts": {"issued": 3 * it}, "predicted": None,
                                          "alpha_hints": (0.01, None), "elapsed_s": 2.5 * it})

    def save(self, it: int, store: ckpt.PartStore | None = None, finished: bool = False) -> None:
        ckpt.save_checkpoint(self.dir, store or self.store, self.checkpoint(it, finished))

    def save_all(self, upto: int = LAST) -> "Run":
        for it in range(upto + 1):
            self.save(it)
        return self


def read(run_dir: Path, **kw) -> ckpt.LoadedCheckpoint:
    return ckpt.read_checkpoint(run_dir, run=RUN, algorithm="props", L=L, M=M, n=N, b=B, **kw)


def snapshot(run_dir: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run_dir)): p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}


def window_costs(loaded: ckpt.LoadedCheckpoint) -> list[bytes]:
    return [b.costs.tobytes() for b in loaded.window]


def expected_costs(run: Run, it: int) -> list[bytes]:
    return [run.batches[k].costs.tobytes() for k in range(max(0, it - L), it)]


@pytest.fixture
def run(tmp_path) -> Run:
    return Run(tmp_path / "run").save_all()


# ---- two generations, and a copy of every shared part -------------------------------------------------


def test_two_generations_are_kept_with_a_copy_of_each_shared_part_and_the_rest_pruned(run):
    d = run.dir
    assert ckpt.read_manifest(d)["iteration"] == LAST
    assert ckpt.read_manifest(d, name=ckpt.PREVIOUS)["iteration"] == LAST - 1
    # Generation 5's window is batches 2-4, generation 4's 1-3: batch 0 and states 0-3 are gone.
    batches = [f"batch-{k:06d}{c}.npz" for k in range(1, LAST) for c in (".copy", "")]
    assert sorted(os.listdir(d / ckpt.PARTS)) == sorted(batches + ["config.copy.json", "state-000004.npz", "state-000005.npz"])
    assert (d / ckpt.CONFIG_COPY).read_bytes() == (d / ckpt.CONFIG).read_bytes()
    for k in range(1, LAST):
        assert (d / ckpt.copy_file(ckpt.batch_file(k))).read_bytes() == (d / ckpt.batch_file(k)).read_bytes()
    loaded = read(d, fallback=True)
    assert loaded.path == d / ckpt.CHECKPOINT and loaded.skipped == [] and window_costs(loaded) == expected_costs(run, LAST)
    assert loaded.config["config"]["run_id"] == RUN


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def flip(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


# (what is damaged, how; the generation the fallback loads; the file the skip names; its reason)
DAMAGE = {
    "manifest truncated": (ckpt.CHECKPOINT, truncate, LAST - 1, ckpt.CHECKPOINT, "not valid JSON, truncated or corrupt"),
    "manifest empty": (ckpt.CHECKPOINT, lambda p: p.write_bytes(b""), LAST - 1, ckpt.CHECKPOINT, "empty"),
    "manifest missing": (ckpt.CHECKPOINT, Path.unlink, LAST - 1, ckpt.CHECKPOINT, "missing"),
    "manifest edited": (ckpt.CHECKPOINT, lambda p: p.write_text(p.read_text().replace('"stale": 5', '"stale": 0')),
                        LAST - 1, ckpt.CHECKPOINT, "its SHA-256 does not match its contents"),
    "state truncated": (ckpt.state_file(LAST), truncate, LAST - 1, ckpt.state_file(LAST), "truncated or replaced"),
    "state edited": (ckpt.state_file(LAST), flip, LAST - 1, ckpt.state_file(LAST), "SHA-256 .* differs"),
    "state missing": (ckpt.state_file(LAST), Path.unlink, LAST - 1, ckpt.state_file(LAST), "missing: the manifest"),
    # a batch both generations share: its copy stands in, and the newest generation loads
    "batch truncated": (ckpt.batch_file(2), truncate, LAST, ckpt.batch_file(2), "truncated or replaced"),
    "batch edited": (ckpt.batch_file(3), flip, LAST, ckpt.batch_file(3), "SHA-256 .* differs"),
    "batch missing": (ckpt.batch_file(4), Path.unlink, LAST, ckpt.batch_file(4), "missing: the manifest"),
    "copy of a batch truncated": (ckpt.copy_file(ckpt.batch_file(3)), truncate, LAST, None, None),
    "config edited": (ckpt.CONFIG, lambda p: p.write_text(p.read_text().replace('"M": 8', '"M": 9')), LAST, ckpt.CONFIG,
                      "SHA-256 .* differs"),
    "config missing": (ckpt.CONFIG, Path.unlink, LAST, ckpt.CONFIG, "missing"),
}


@pytest.mark.parametrize("how", list(DAMAGE))
def test_one_bad_file_leaves_a_generation_loadable_and_says_what_it_skipped(how, run):
    victim, damage, loads, blamed, reason = DAMAGE[how]
    damage(run.dir / victim)
    if blamed is not None:  # the strict reader (export) refuses it, naming the file, as before
        with pytest.raises((CheckpointError, FileNotFoundError)) as e:
            read(run.dir)
        if isinstance(e.value, CheckpointError):
            assert e.value.path == run.dir / blamed
    loaded = read(run.dir, fallback=True)
    assert loaded.manifest["iteration"] == loads
    assert loaded.path == run.dir / (ckpt.CHECKPOINT if loads == LAST else ckpt.PREVIOUS)
    assert window_costs(loaded) == expected_costs(run, loads)
    values, arrays = run.alg.state_to_data(run.states[loads])
    assert loaded.state_values == values and ckpt.npz_bytes(loaded.state_arrays) == ckpt.npz_bytes(arrays)
    if blamed is None:  # a damaged copy is never read while its part is whole
        assert loaded.skipped == []
        return
    (skip,) = loaded.skipped
    assert skip.file == run.dir / blamed
    assert re.search(reason, skip.reason), skip.reason
    if loads == LAST:  # read from its copy, same bytes, and said so
        assert skip.copy == run.dir / ckpt.copy_file(blamed) and skip.generation == run.dir / ckpt.CHECKPOINT
        assert str(skip).endswith(f"read its copy {run.dir / ckpt.copy_file(blamed)} instead")
    else:  # the whole newest generation skipped
        assert skip.copy is None and skip.generation == run.dir / ckpt.CHECKPOINT
        assert str(skip).startswith("skipped ") and str(run.dir / blamed) in str(skip)
    again, skipped = ckpt.read_latest_good(run.dir, run=RUN, algorithm="props", L=L, M=M, n=N, b=B)
    assert again.manifest == loaded.manifest and [str(s) for s in skipped] == [str(s) for s in loaded.skipped]


def test_a_batch_damaged_with_its_copy_falls_back_to_the_generation_that_does_not_need_it(run):
    newest = ckpt.batch_file(LAST - 1)  # only generation 5's window holds batch 4
    truncate(run.dir / newest)
    (run.dir / ckpt.copy_file(newest)).unlink()
    loaded = read(run.dir, fallback=True)
    assert loaded.manifest["iteration"] == LAST - 1 and window_costs(loaded) == expected_costs(run, LAST - 1)
    (skip,) = loaded.skipped
    assert skip.file == run.dir / newest and skip.copy is None
    assert "truncated or replaced; and its copy checkpoint/batch-000004.copy.npz: missing" in skip.reason


def test_with_no_generation_whole_the_newest_fault_is_named_and_the_older_listed(run):
    truncate(run.dir / ckpt.CHECKPOINT)
    shared = ckpt.batch_file(2)  # in both windows, and its copy gone too
    flip(run.dir / shared)
    (run.dir / ckpt.copy_file(shared)).unlink()
    with pytest.raises(CheckpointError) as e:
        read(run.dir, fallback=True)
    assert e.value.path == run.dir / ckpt.CHECKPOINT and e.value.exit_code == 65
    assert "not valid JSON" in str(e.value) and "no older checkpoint to fall back to" in str(e.value)
    assert str(run.dir / shared) in str(e.value)
    assert [s.generation.name for s in e.value.skipped] == [ckpt.CHECKPOINT, ckpt.PREVIOUS]


def test_with_one_checkpoint_only_a_damaged_one_is_refused_as_before(tmp_path):
    run = Run(tmp_path / "run")
    run.save(0)
    truncate(run.dir / ckpt.CHECKPOINT)
    with pytest.raises(CheckpointError, match=f"no older checkpoint to fall back to: {run.dir / ckpt.PREVIOUS}: missing"):
        read(run.dir, fallback=True)
    with pytest.raises(FileNotFoundError, match="no checkpoint.json there"):
        read(tmp_path / "elsewhere", fallback=True)


def test_continuing_from_the_older_generation_writes_the_undisturbed_runs_bytes_and_repairs_the_rest(tmp_path):
    key_dir = tmp_path / "keys"
    key = ckpt.create_state_key(key_dir / "state.key")
    undisturbed = Run(tmp_path / "undisturbed", key=key).save_all()
    want = snapshot(undisturbed.dir)
    run = Run(tmp_path / "run", key=key).save_all(LAST - 1)  # the run killed after checkpoint 4 and...
    run.save(LAST)
    truncate(run.dir / ckpt.CHECKPOINT)  # ... its newest manifest cut short,
    flip(run.dir / ckpt.batch_file(2))  # a shared batch edited
    (run.dir / ckpt.CONFIG).write_text("{}")  # and config.json rewritten
    loaded = read(run.dir, key=key, fallback=True)
    assert loaded.path.name == ckpt.PREVIOUS and loaded.manifest["iteration"] == LAST - 1
    assert {s.file.name for s in loaded.skipped} == {ckpt.CHECKPOINT, "batch-000002.npz", ckpt.CONFIG}
    config, skipped = ckpt.read_config(run.dir, key=key)  # the settings --resume reads first
    assert config["config"]["run_id"] == RUN and {s.file.name for s in skipped} == {ckpt.CHECKPOINT, ckpt.CONFIG}
    # The deterministic run redoes iteration 4 and checkpoints 5 again from the loaded store.
    run.save(LAST, store=loaded.store)
    assert snapshot(run.dir) == want  # every file, byte for byte: repaired, and the older generation kept
    assert read(run.dir, key=key).skipped == []
    report = ckpt.doctor(run.dir, key=key)
    assert [g.status for g in report.generations] == ["intact", "intact"]
    assert not [p for g in report.generations for p in g.parts if p.status != "ok"]


def test_a_state_its_algorithm_refuses_falls_back_and_the_rebuilt_state_is_kept(run):
    def rebuild(loaded):  # as --resume rebuilds the state; this one takes iteration 5's for damaged
        state = run.alg.state_from_data(loaded.state_values, loaded.state_arrays)
        if state.iteration == LAST:
            raise ValueError("the state is of iteration 5, the manifest's 5, but say pycma disagrees")
        return state

    loaded = read(run.dir, fallback=True, check=rebuild)
    assert loaded.manifest["iteration"] == LAST - 1 and loaded.checked.iteration == LAST - 1
    (skip,) = loaded.skipped
    assert skip.file == run.dir / ckpt.state_file(LAST) and "pycma disagrees" in skip.reason
    with pytest.raises(CheckpointError, match="pycma disagrees") as e:
        read(run.dir, check=rebuild)
    assert e.value.path == run.dir / ckpt.state_file(LAST)


def test_a_damaged_batch_of_the_history_is_read_from_its_copy_while_the_state_is_rebuilt(tmp_path):
    run = Run(tmp_path / "run", keep_history=True).save_all()  # every batch since 0 listed, as for CMA-ES
    assert [e["iteration"] for e in ckpt.read_manifest(run.dir)["batches"]] == list(range(LAST))
    flip(run.dir / ckpt.batch_file(0))  # outside the window: read only by history()
    loaded = read(run.dir, fallback=True, check=lambda loaded: [b.costs.tobytes() for b in loaded.history()])
    assert loaded.path.name == ckpt.CHECKPOINT and loaded.checked == [run.batches[k].costs.tobytes() for k in range(LAST)]
    assert [s.file for s in loaded.skipped] == [run.dir / ckpt.batch_file(0)] and loaded.skipped[0].copy is not None
    ckpt.save_checkpoint(run.dir, loaded.store, run.checkpoint(LAST + 1))  # and the next save repairs it
    assert (run.dir / ckpt.batch_file(0)).read_bytes() == (run.dir / ckpt.copy_file(ckpt.batch_file(0))).read_bytes()
    assert ckpt.doctor(run.dir).generations[0].status == "intact"


def test_a_run_that_finished_keeps_its_last_iteration_as_the_older_generation(run):
    run.save(LAST, finished=True)
    newest, older = ckpt.read_manifest(run.dir), ckpt.read_manifest(run.dir, name=ckpt.PREVIOUS)
    assert (newest["iteration"], newest["finished"], older["iteration"], older["finished"]) == (LAST, True, LAST, False)
    assert newest["state"]["arrays"] == older["state"]["arrays"]  # one state file, named by both
    (run.dir / ckpt.CHECKPOINT).unlink()
    loaded = read(run.dir, fallback=True)  # the run redoes its last iteration and stops again
    assert not loaded.manifest["finished"] and loaded.manifest["iteration"] == LAST


def test_a_revised_batch_keeps_its_revision_across_a_load(run):
    run.store.revise(LAST - 1)
    run.save(LAST + 1)  # batch 4 again, as batch-000004-r1.npz: generation 5 still names the first
    loaded = read(run.dir)
    assert loaded.manifest["batches"][-2]["file"] == ckpt.batch_file(LAST - 1, 1)
    assert (run.dir / ckpt.batch_file(LAST - 1)).is_file()  # named by the older generation, kept
    assert loaded.store.revisions == {LAST - 1: 1}
    loaded.store.revise(LAST - 1)
    ckpt.save_checkpoint(run.dir, loaded.store, run.checkpoint(LAST + 1))
    assert ckpt.read_manifest(run.dir)["batches"][-2]["file"] == ckpt.batch_file(LAST - 1, 2)
    assert read(run.dir, fallback=True).skipped == [] and read(run.dir).manifest["iteration"] == LAST + 1


def test_a_format_2_run_directory_is_read_and_gets_its_copies_at_the_next_save(run):
    d = run.dir
    for name in ckpt.GENERATIONS:  # as the previous version wrote it: version 2, no signature, no copies
        body = json.loads((d / name).read_text())
        del body["signature"]
        body["version"] = 2
        body["sha256"] = ckpt._body_hash(body)
        (d / name).write_text(json.dumps(body, indent=1))
    for p in (d / ckpt.PARTS).glob("*.copy.*"):
        p.unlink()
    report = ckpt.doctor(d)
    assert [g.status for g in report.generations] == ["intact", "intact"]
    assert {f.status for g in report.generations for f in g.parts if ".copy." in f.file} == {"absent"}
    loaded = read(d)
    assert loaded.manifest["version"] == 2
    ckpt.save_checkpoint(d, loaded.store, run.checkpoint(LAST + 1))
    assert ckpt.read_manifest(d)["version"] == ckpt.CHECKPOINT_FORMAT == 4
    for k in range(LAST + 1 - L - 1, LAST + 1):  # both kept windows: batches 2-5, each with its copy now
        assert (d / ckpt.copy_file(ckpt.batch_file(k))).read_bytes() == (d / ckpt.batch_file(k)).read_bytes()
    assert (d / ckpt.CONFIG_COPY).read_bytes() == (d / ckpt.CONFIG).read_bytes()


# ---- whichever write fails, both kept generations stay loadable -------------------------------------


def record_writes(monkeypatch, run_dir: Path, fail_at: int | None = None) -> list[str]:
    """The files a save writes, in order (the older manifest kept by a hard link counts as one);
    fail_at: that write fails as on a full disk, nothing of it written."""
    seen: list[str] = []
    real_write, real_keep = ckpt.atomic_write, ckpt._keep_previous

    def step(name: str, path) -> None:
        seen.append(name)
        if len(seen) - 1 == fail_at:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))

    def write(path, data, sync_dir=True):
        step(str(Path(path).relative_to(run_dir)), path)
        return real_write(path, data, sync_dir)

    def keep(run_dir_, store):
        step(ckpt.PREVIOUS, run_dir_ / ckpt.PREVIOUS)
        return real_keep(run_dir_, store)

    monkeypatch.setattr(ckpt, "atomic_write", write)
    monkeypatch.setattr(ckpt, "_keep_previous", keep)
    return seen


def test_the_writes_of_a_checkpoint_come_in_the_order_that_keeps_the_last_good_one(tmp_path, monkeypatch):
    run = Run(tmp_path / "run").save_all(LAST - 1)
    seen = record_writes(monkeypatch, run.dir)
    inode = (run.dir / ckpt.CHECKPOINT).stat().st_ino
    run.save(LAST)
    assert seen == [ckpt.batch_file(4), ckpt.copy_file(ckpt.batch_file(4)), ckpt.state_file(5), ckpt.PREVIOUS, ckpt.CHECKPOINT]
    # The older manifest is the very file that was checkpoint.json (a hard link): no bytes written twice.
    assert (run.dir / ckpt.PREVIOUS).stat().st_ino == inode and (run.dir / ckpt.PREVIOUS).stat().st_nlink == 1
    assert json.loads((run.dir / ckpt.PREVIOUS).read_text())["iteration"] == LAST - 1


def test_the_older_manifest_is_written_from_its_bytes_where_checkpoint_json_changed_since(run):
    genuine = (run.dir / ckpt.CHECKPOINT).read_bytes()
    (run.dir / ckpt.CHECKPOINT).write_bytes(b"{}")  # damaged after it was written: not what the store holds
    run.save(LAST + 1)
    assert (run.dir / ckpt.PREVIOUS).read_bytes() == genuine
    assert read(run.dir).manifest["iteration"] == LAST + 1 and read(run.dir, fallback=True).skipped == []


@pytest.mark.parametrize("fails", range(5))
def test_a_save_interrupted_at_any_write_leaves_both_kept_generations_loadable(fails, tmp_path, monkeypatch):
    run = Run(tmp_path / "run").save_all(LAST - 1)
    before = snapshot(run.dir)
    seen = record_writes(monkeypatch, run.dir, fail_at=fails)
    with pytest.raises(CheckpointWriteError) as e:
        run.save(LAST)
    monkeypatch.undo()
    assert e.value.disk_full and e.value.last_good == LAST - 1 and e.value.path == run.dir / seen[-1]
    assert read(run.dir).manifest["iteration"] == LAST - 1
    older = ckpt.read_manifest(run.dir, name=ckpt.PREVIOUS)["iteration"]
    assert older == (LAST - 2 if fails < 4 else LAST - 1)  # past the 4th write generation 4 is the older too
    for name in ckpt.GENERATIONS:  # each manifest on disk loads whole: nothing it names was touched
        body = ckpt.read_manifest(run.dir, name=name)
        for entry in [body["config"], body["state"]["arrays"], *body["batches"]]:
            assert (run.dir / entry["file"]).read_bytes() == before[entry["file"]]
    run.save(LAST)  # space again: the same checkpoint goes through
    assert read(run.dir).manifest["iteration"] == LAST and ckpt.read_manifest(run.dir, name=ckpt.PREVIOUS)["iteration"] == LAST - 1
    assert (run.dir / ckpt.copy_file(ckpt.batch_file(LAST - 1))).is_file()  # a copy that failed is written again


# ---- authentic state: the state key -------------------------------------------------------------------


def reseal_with_zero_costs(run_dir: Path) -> None:
    """What an attacker who knows the format but not the key does: every window batch's costs set to
    0 (no collision), the file and its copy rewritten, the manifest's hashes recomputed."""
    path = run_dir / ckpt.CHECKPOINT
    body = json.loads(path.read_text())
    for entry in body["batches"]:
        arrays = ckpt.read_npz(run_dir / entry["file"], (run_dir / entry["file"]).read_bytes())
        arrays["costs"] = np.zeros_like(arrays["costs"])
        arrays["collided"] = np.zeros_like(arrays["collided"])
        data = ckpt.npz_bytes(arrays)
        for name in (entry["file"], ckpt.copy_file(entry["file"])):
            (run_dir / name).write_bytes(data)
        entry.update(sha256=ckpt.sha256(data), size=len(data))
    body["sha256"] = ckpt._body_hash(body)
    path.write_text(json.dumps(body, indent=1))


def test_a_checkpoint_resealed_without_the_key_is_refused_by_name(tmp_path):
    unsigned = Run(tmp_path / "unsigned").save_all()
    reseal_with_zero_costs(unsigned.dir)
    # Without a key the forgery is consistent and loads: what the key is for.
    assert all(not b.costs.any() for b in read(unsigned.dir).window)
    run = Run(tmp_path / "run", key=ckpt.state_key(tmp_path / "run", create=True)).save_all()
    genuine = read(run.dir)  # the key found in the run directory
    assert window_costs(genuine) == expected_costs(run, LAST) and genuine.store.key.id == run.store.key.id
    assert genuine.manifest["signature"]["alg"] == "HMAC-SHA-256"
    reseal_with_zero_costs(run.dir)
    with pytest.raises(CheckpointError, match="its signature does not match its contents: rewritten by someone "
                                              "without the state key") as e:
        read(run.dir)
    assert e.value.path == run.dir / ckpt.CHECKPOINT and str(run.dir / ckpt.CHECKPOINT) in str(e.value)
    with pytest.raises(CheckpointError, match="signature does not match"):
        ckpt.read_manifest(run.dir)
    # Nor does the fallback take it: the older generation is genuine, but the batches it shares with
    # the forged one no longer hold what it names.
    with pytest.raises(CheckpointError, match="signature does not match.*no older checkpoint to fall back to: "
                                              f"{run.dir / ckpt.batch_file(2)}: SHA-256 .* differs"):
        read(run.dir, fallback=True)
    report = ckpt.doctor(run.dir)
    assert report.generations[0].status == "refused" and "signature does not match" in report.generations[0].reason
    assert report.resume is None and report.exit_code == ckpt.EXIT_DATAERR


def test_a_forged_newest_manifest_is_skipped_for_the_genuine_generation_before_it(tmp_path):
    run = Run(tmp_path / "run", key=ckpt.state_key(tmp_path / "run", create=True)).save_all()
    path = run.dir / ckpt.CHECKPOINT
    body = json.loads(path.read_text())
    body["state"]["values"]["bound"] = 0.0  # a claim edited, the hash made to match, no key
    body["sha256"] = ckpt._body_hash(body)
    path.write_text(json.dumps(body))
    loaded = read(run.dir, fallback=True)
    assert loaded.path.name == ckpt.PREVIOUS and window_costs(loaded) == expected_costs(run, LAST - 1)
    (skip,) = loaded.skipped
    assert skip.file == path and "its signature does not match its contents" in skip.reason
    report = ckpt.doctor(run.dir)
    assert report.resume == ckpt.PREVIOUS and report.exit_code == ckpt.DOCTOR_RECOVERABLE


@pytest.mark.parametrize("how", ["stripped", "version 2"])
def test_a_signed_runs_checkpoint_without_a_signature_is_refused(how, tmp_path):
    run = Run(tmp_path / "run", key=ckpt.state_key(tmp_path / "run", create=True)).save_all()
    path = run.dir / ckpt.CHECKPOINT
    body = json.loads(path.read_text())
    if how == "stripped":
        body["signature"] = None
    else:  # downgraded to the format that had no signature
        del body["signature"]
        body["version"] = 2
    body["sha256"] = ckpt._body_hash(body)
    path.write_text(json.dumps(body))
    with pytest.raises(CheckpointError, match="not signed, but this run's checkpoints are signed with the state key "
                                              f"{run.dir / ckpt.STATE_KEY}") as e:
        read(run.dir)
    assert e.value.path == path


def test_the_wrong_key_is_refused_and_a_signed_checkpoint_is_not_read_without_one(tmp_path):
    run = Run(tmp_path / "run", key=ckpt.create_state_key(tmp_path / "mine.key")).save_all()
    other = ckpt.create_state_key(tmp_path / "other.key")
    with pytest.raises(CheckpointError, match=f"its signature does not match the state key {tmp_path / 'other.key'} "
                                              f"\\(key id {other.id}\\): it names another key \\(key id {run.store.key.id}\\)"):
        read(run.dir, key=other)
    with pytest.raises(CheckpointError, match=f"signed with a state key \\(key id {run.store.key.id}\\) and no key is at "
                                              f"hand to check it: restore {run.dir / ckpt.STATE_KEY}"):
        read(run.dir)  # no state.key in the run directory, none given
    with pytest.raises(CheckpointError, match="no key is at hand"):
        read(run.dir, key=None)
    assert read(run.dir, key=ckpt.state_key(run.dir, tmp_path / "mine.key")).manifest["iteration"] == LAST
    assert ckpt.doctor(run.dir).exit_code == 65  # nothing verifiable without the key
    assert ckpt.doctor(run.dir, key=run.store.key).exit_code in (0, 1)


def test_the_signature_covers_every_field_and_the_key_is_never_printed(tmp_path):
    key = ckpt.create_state_key(tmp_path / "k")
    run = Run(tmp_path / "run", key=key).save_all()
    path = run.dir / ckpt.CHECKPOINT
    original = json.loads(path.read_text())
    for edit in (lambda b: b["run_state"]["rejected"].update(stale=0), lambda b: b["state"]["values"].update(bound=0.0),
                 lambda b: b.update(finished=True), lambda b: b["signature"].update(key_id="0" * 16)):
        body = json.loads(json.dumps(original))
        edit(body)
        body["sha256"] = ckpt._body_hash(body)
        path.write_text(json.dumps(body))
        with pytest.raises(CheckpointError, match="signature does not match"):
            read(run.dir, key=key)
    secret = key.secret.hex()
    assert secret not in repr(key) and secret not in json.dumps(original) and secret not in ckpt.doctor(run.dir, key=key).render()
    assert key.id not in secret and len(key.id) == 16


def test_a_key_file_is_made_once_with_mode_0600_and_never_overwritten(tmp_path):
    d = tmp_path / "run"
    assert ckpt.state_key(d) is None  # none there, none made
    old_umask = os.umask(0)  # even with a permissive umask
    try:
        key = ckpt.state_key(d, create=True)
    finally:
        os.umask(old_umask)
    path = d / ckpt.STATE_KEY
    assert key.path == path and (path.stat().st_mode & 0o777) == 0o600
    text = path.read_text()
    assert len(text) == 65 and text.endswith("\n") and bytes.fromhex(text[:64]) == key.secret
    assert ckpt.state_key(d, create=True).secret == key.secret  # created once
    with pytest.raises(FileExistsError):
        ckpt.create_state_key(path)
    assert path.read_text() == text
    assert not [p for p in d.iterdir() if p.name.endswith(".tmp")]
    given = ckpt.state_key(d, tmp_path / "elsewhere" / "k.key", create=True)  # --state-key FILE, made there
    assert given.path == tmp_path / "elsewhere" / "k.key" and given.secret != key.secret


@pytest.mark.parametrize("mode, ok", [(0o600, True), (0o400, True), (0o644, False), (0o640, False), (0o604, False),
                                      (0o700, False)])
def test_a_key_file_of_a_mode_wider_than_0600_is_refused_naming_it(mode, ok, tmp_path):
    key = ckpt.create_state_key(tmp_path / "state.key")
    os.chmod(key.path, mode)
    if ok:
        assert ckpt.load_state_key(key.path).secret == key.secret
        return
    with pytest.raises(StateKeyError, match=f"state key refused: {key.path}: mode {mode:04o} is wider than 0600: .*"
                                            f"chmod 600 {key.path}") as e:
        ckpt.load_state_key(key.path)
    assert e.value.path == key.path and e.value.exit_code == 65 and isinstance(e.value, CheckpointError)
    run = Run(tmp_path / "run", key=None)
    run.save(0)
    shutil.copy(key.path, run.dir / ckpt.STATE_KEY)
    os.chmod(run.dir / ckpt.STATE_KEY, mode)
    with pytest.raises(StateKeyError, match="is wider than 0600"):  # a reader finding it refuses before anything
        read(run.dir)


@pytest.mark.parametrize("content", [b"", b"abc\n", b"g" * 64 + b"\n", b"a" * 63 + b"\n", b"a" * 65, b"a" * 64 + b"\n\n",
                                     b"a" * 64 + b"\nsecond line\n", b" " + b"a" * 64])
def test_a_malformed_key_file_is_refused_naming_it(content, tmp_path):
    path = tmp_path / "state.key"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, content)
    os.close(fd)
    with pytest.raises(StateKeyError, match=f"state key refused: {path}: not a state key: 64 hexadecimal digits"):
        ckpt.load_state_key(path)
    path.write_bytes(b"A" * 64)  # upper case, no newline: a key (openssl rand -hex 32 writes lower case)
    assert ckpt.load_state_key(path).secret == b"\xaa" * 32


def test_a_key_file_that_is_missing_or_not_a_file_is_refused_naming_it(tmp_path):
    with pytest.raises(StateKeyError, match=f"{tmp_path / 'none.key'}: no such file"):
        ckpt.state_key(tmp_path, tmp_path / "none.key")
    (tmp_path / "dir.key").mkdir(mode=0o700)
    with pytest.raises(StateKeyError, match="not a regular file"):
        ckpt.load_state_key(tmp_path / "dir.key")


# ---- doctor --------------------------------------------------------------------------------------------


def with_logs(run: Run) -> Run:
    for it in range(LAST):
        ckpt.append_line(run.dir / ckpt.PROGRESS, json.dumps({"iteration": it}).encode())
    ckpt.append_line(run.dir / ckpt.EVENTS, json.dumps({"event": "run_started", "iteration": 0}).encode())
    return run


def test_doctor_finds_an_intact_run_intact(tmp_path):
    run = with_logs(Run(tmp_path / "run", key=ckpt.state_key(tmp_path / "run", create=True)).save_all())
    report = ckpt.doctor(run.dir)
    assert report.exit_code == ckpt.DOCTOR_OK == 0 and report.problems == [] and report.skipped == ()
    assert report.resume == ckpt.CHECKPOINT and report.resume_iteration == LAST and not report.finished
    assert [(g.manifest, g.status, g.iteration, g.signed_by) for g in report.generations] == [
        (ckpt.CHECKPOINT, "intact", LAST, run.store.key.id), (ckpt.PREVIOUS, "intact", LAST - 1, run.store.key.id)]
    by_name = {f.file: f for f in report.files}
    assert by_name[ckpt.PROGRESS].detail == f"{LAST} records, iterations 0-{LAST - 1}"
    assert by_name[ckpt.STATE_KEY].status == "ok" and by_name[ckpt.FINAL].status == "absent"
    state = next(p for p in report.generations[0].parts if p.file == ckpt.state_file(LAST))
    assert state.sha256 == ckpt.sha256((run.dir / ckpt.state_file(LAST)).read_bytes())
    text = report.render()
    assert text.endswith(f"--resume would continue from checkpoint.json, iteration {LAST} (exit status 0)")
    assert f"checkpoint.prev.json (iteration {LAST - 1}, signed by key {run.store.key.id}): intact" in text
    assert json.loads(json.dumps(report.to_dict()))["generations"][0]["status"] == "intact"


def test_doctor_names_each_damaged_file_and_the_generation_resume_would_use(tmp_path):
    run = with_logs(Run(tmp_path / "run").save_all())
    flip(run.dir / ckpt.batch_file(3))
    (run.dir / ckpt.state_file(LAST)).unlink()
    with open(run.dir / ckpt.PROGRESS, "ab") as f:
        f.write(b'{"iteration": 5, "cost')  # torn by a kill: harmless
    report = ckpt.doctor(run.dir)
    assert report.exit_code == ckpt.DOCTOR_RECOVERABLE == 1
    assert report.resume == ckpt.PREVIOUS and report.resume_iteration == LAST - 1
    assert {f.file: f.status for f in report.problems} == {ckpt.state_file(LAST): "missing", ckpt.batch_file(3): "damaged"}
    newest, older = report.generations
    assert newest.status == "refused" and ckpt.state_file(LAST) in newest.reason and older.status == "recoverable"
    assert [s.split(": ")[0] for s in report.skipped] == [f"skipped {run.dir / ckpt.CHECKPOINT}", str(run.dir / ckpt.batch_file(3))]
    assert "its last line torn" in next(f for f in report.files if f.file == ckpt.PROGRESS).detail
    text = report.render()
    assert f"  damaged  {ckpt.batch_file(3)}" in text and f"  missing  {ckpt.state_file(LAST)}" in text
    assert "--resume would continue from checkpoint.prev.json, iteration 4, skipping 2 files (exit status 1)" in text


def test_doctor_exits_65_when_nothing_is_loadable_and_2_when_it_is_no_run(tmp_path):
    run = with_logs(Run(tmp_path / "run").save_all())
    for name in ckpt.GENERATIONS:
        truncate(run.dir / name)
    report = ckpt.doctor(run.dir)
    assert report.exit_code == ckpt.EXIT_DATAERR == 65 and report.resume is None
    assert [s.split(": ")[0] for s in report.skipped] == [f"skipped {run.dir / n}" for n in ckpt.GENERATIONS]
    assert report.summary == "2 problems found; no checkpoint is loadable: --resume would be refused (exit status 65)"
    assert ckpt.doctor(tmp_path / "nowhere").exit_code == ckpt.DOCTOR_NOT_A_RUN == 2
    (tmp_path / "empty").mkdir()
    assert "not a run directory" in ckpt.doctor(tmp_path / "empty").summary
    key_run = with_logs(Run(tmp_path / "keyed", key=ckpt.state_key(tmp_path / "keyed", create=True)).save_all())
    os.chmod(key_run.dir / ckpt.STATE_KEY, 0o644)
    report = ckpt.doctor(key_run.dir)
    assert report.exit_code == 65 and "mode 0644 is wider than 0600" in report.generations[0].reason


def test_doctor_of_a_finished_run_says_there_is_nothing_to_resume(tmp_path):
    run = with_logs(Run(tmp_path / "run").save_all())
    run.save(LAST, finished=True)
    ckpt.write_json(run.dir / ckpt.FINAL, {"iteration": LAST})
    (run.dir / "certificate.json").write_text("{not json")
    report = ckpt.doctor(run.dir)
    assert report.finished and report.resume_iteration == LAST
    assert {f.file: f.status for f in report.problems} == {"certificate.json": "damaged"}
    assert report.summary == f"1 problem found; the run finished (checkpoint.json, iteration {LAST}): nothing to resume"
