"""The run directory: config, progress lines, checkpoints and the final policy, written atomically.

A checkpoint is plain data with integrity (docs/run-directory.md): a JSON manifest, checkpoint.json,
and parts under checkpoint/ (.npz files of float64 and bool arrays, read with allow_pickle=False),
each named with its SHA-256 in the manifest, which carries its own SHA-256 and a format version.
Nothing here unpickles or executes anything; a checkpoint that is corrupt, truncated, empty, edited,
of another version or missing a part is refused with CheckpointError naming the file.

Incremental: a batch is written once, as checkpoint/batch-<iteration>.npz, when it joins the replay;
each iteration then writes the algorithm state's arrays and, last, the manifest, which lists the
window's batch files (all batches where the algorithm rebuilds its state from them: CMA-ES). Every
file is written with write-to-temp, fsync, rename, and a part is never replaced while a manifest
refers to it, so a coordinator killed at any instant (or out of disk space) leaves the previous
manifest and everything it names intact. Files no manifest names are deleted after the next one is
in place.
"""
from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import re
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from props.algorithms.base import float_from_data, float_to_data
from props.replay import Batch

CHECKPOINT = "checkpoint.json"  # the manifest: the run's last consistent checkpoint
PARTS = "checkpoint"  # the directory of its parts
OLD_CHECKPOINT = "checkpoint.pkl"  # format 1 (a pickle): refused, never loaded
CONFIG = "config.json"
PROGRESS = "progress.jsonl"
EVENTS = "events.jsonl"
FINAL = "final_policy.json"
FINAL_BATCH = "final_batch.npz"
FORMAT = "props-checkpoint"
CHECKPOINT_FORMAT = 2  # the manifest's "version"; 1 was the pickle

# Exit statuses of props-coord for these errors (sysexits.h; docs/run-directory.md): not 1 (a crash)
# nor 2 (a refused setting), so that the service units can tell them apart.
EXIT_DATAERR = 65  # CheckpointError: restarting cannot help, a person must look
EXIT_TEMPFAIL = 75  # CheckpointWriteError: the last good checkpoint is intact; free space and resume

_HEX = re.compile(r"[0-9a-f]{64}")
_MAX_MANIFEST = 64 << 20  # bytes: far above any real manifest (about 120 bytes per batch listed)


class CheckpointError(ValueError):
    """A checkpoint refused (never loaded, never executed): `path` is the file at fault."""

    exit_code = EXIT_DATAERR

    def __init__(self, path: Path | str, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"checkpoint refused: {self.path}: {reason}")


class CheckpointWriteError(OSError):
    """Writing the run directory failed (a full disk, or any OSError): the last good checkpoint, on
    disk untouched, is iteration `last_good` (None: none was written yet)."""

    exit_code = EXIT_TEMPFAIL

    def __init__(self, path: Path | str, cause: OSError, run_dir: Path | str, last_good: int | None) -> None:
        super().__init__(cause.errno, cause.strerror or str(cause), str(path))
        self.path, self.cause, self.run_dir, self.last_good = Path(path), cause, Path(run_dir), last_good

    @property
    def disk_full(self) -> bool:
        return self.errno in (errno.ENOSPC, errno.EDQUOT)

    def __str__(self) -> str:
        what = "disk full" if self.disk_full else f"cannot write ({self.strerror})"
        fix = "free space" if self.disk_full else "fix that"
        if self.last_good is None:
            return f"{what} writing {self.path}: no checkpoint was written yet; {fix} and start the run again"
        return (f"{what} writing {self.path}: the last good checkpoint is iteration {self.last_good}; "
                f"{fix} and --resume {self.run_dir}")


# ---- files, written atomically -----------------------------------------------------------------------


def atomic_write(path: Path, data: bytes, sync_dir: bool = True) -> None:
    """Write-to-temp, fsync, rename, and (sync_dir) fsync the directory: `path` holds either its
    old bytes or `data`, never part of either. On any error the temporary file is removed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    if sync_dir:
        fsync_dir(path.parent)


def fsync_dir(path: Path) -> None:
    dir_fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def last_good(run_dir: Path) -> int | None:
    """The iteration of the manifest on disk (what --resume would continue), or None; for messages."""
    try:
        value = json.loads((Path(run_dir) / CHECKPOINT).read_bytes()).get("iteration")
    except (OSError, ValueError, AttributeError):
        return None
    return value if isinstance(value, int) and not isinstance(value, bool) else None


@contextmanager
def writing(run_dir: Path, path: Path, last: int | None | Callable[[Path], int | None] = last_good):
    """OSError while writing `path` of the run directory -> CheckpointWriteError (naming the last good
    checkpoint: `last`, or read from the manifest on disk)."""
    try:
        yield
    except CheckpointWriteError:
        raise
    except OSError as e:
        good = last(run_dir) if callable(last) else last
        raise CheckpointWriteError(path, e, run_dir, good) from e


def save_arrays(path: Path, **arrays) -> None:
    """An .npz of plain arrays (final_batch.npz, ...), atomically; OSError -> CheckpointWriteError."""
    path = Path(path)
    data = npz_bytes(arrays)
    with writing(path.parent, path):
        atomic_write(path, data)


def write_json(path: Path, obj: dict) -> None:
    """A JSON file (final_policy.json, ...), atomically; OSError -> CheckpointWriteError."""
    path = Path(path)
    data = (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode()
    with writing(path.parent, path):
        atomic_write(path, data)


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def append_line(path: Path, line: bytes) -> None:
    """Append one line (progress, events) and fsync; OSError -> CheckpointWriteError (a line torn by
    a full disk is dropped on resume, as one torn by a kill)."""
    path = Path(path)
    with writing(path.parent, path):
        with open(path, "ab") as f:
            f.write(line.rstrip(b"\n") + b"\n")
            f.flush()
            os.fsync(f.fileno())


def truncate_progress(path: Path, keep_below: int) -> None:
    """On resume: drop progress lines of iterations that will be recomputed (>= keep_below)."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_bytes().splitlines():
        try:
            if json.loads(line).get("iteration", 0) < keep_below:
                kept.append(line)
        except ValueError:
            pass  # a line torn by the kill: it is recomputed
    with writing(path.parent, path):
        atomic_write(path, b"".join(k + b"\n" for k in kept))


def read_progress(run_dir: Path) -> list[dict]:
    return read_jsonl(Path(run_dir) / PROGRESS)


def read_jsonl(path: Path) -> list[dict]:
    """The records of an appended log (progress, events); a line torn by a kill is skipped."""
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    for line in path.read_bytes().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out


# ---- .npz of plain arrays ---------------------------------------------------------------------------------


def npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """An .npz (uncompressed zip of .npy files, as np.savez writes) of plain arrays, byte for byte
    the same for the same arrays (fixed timestamps, sorted names): a part rewritten after a resume
    keeps its hash. Object arrays are refused (allow_pickle=False)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            with z.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asarray(arrays[name]), allow_pickle=False)
    return buf.getvalue()


def read_npz(path: Path, data: bytes) -> dict[str, np.ndarray]:
    """The arrays of an .npz's bytes, with allow_pickle=False (an object array is refused, never
    unpickled) and only stored members (no decompression: memory stays bounded by the file)."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            for info in z.infolist():
                if info.compress_type != zipfile.ZIP_STORED or not info.filename.endswith(".npy"):
                    raise CheckpointError(path, f"member {info.filename!r} is not a stored .npy array")
        npz = np.load(io.BytesIO(data), allow_pickle=False)
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise CheckpointError(path, "not an .npz archive")
        with npz:
            return {name: npz[name] for name in npz.files}
    except CheckpointError:
        raise
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as e:
        raise CheckpointError(path, f"not an .npz of plain arrays ({e})") from None


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# ---- checkpoints ------------------------------------------------------------------------------------------


def batch_file(iteration: int, revision: int = 0) -> str:
    """A batch's file. A batch is written once, unless a quarantined worker's samples in it were
    recomputed (coordinator/run.py, recompute_window): then under its next revision, a new name, so
    that the last good manifest keeps naming bytes that are still on disk until the next one lands."""
    return f"{PARTS}/batch-{iteration:06d}" + (f"-r{revision}" if revision else "") + ".npz"


_BATCH_FILE = re.compile(re.escape(PARTS) + r"/batch-(\d{6,})(?:-r[1-9]\d*)?\.npz")


def state_file(iteration: int) -> str:
    return f"{PARTS}/state-{iteration:06d}.npz"


_OURS = re.compile(r"(batch|state)-\d{6,}(-r\d+)?\.npz|\.(batch|state)-\d{6,}(-r\d+)?\.npz\.\w+\.tmp")


@dataclass(frozen=True)
class Part:
    """One file of a checkpoint: its path in the run directory, SHA-256 and size in bytes."""

    file: str
    sha256: str
    size: int

    def entry(self, **extra) -> dict:
        return {**extra, "file": self.file, "sha256": self.sha256, "size": self.size}


@dataclass
class PartStore:
    """What is on disk: the batch files (iteration -> Part) the current manifest may name, its state
    file, the config file's Part and the manifest's iteration (None before the first checkpoint)."""

    batches: dict[int, Part] = field(default_factory=dict)
    config: Part | None = None
    state: Part | None = None
    last_good: int | None = None
    revisions: dict[int, int] = field(default_factory=dict)  # iteration -> revision of its batch file (0: none)

    def revise(self, iteration: int) -> None:
        """The batch of `iteration` changed (recomputed samples): the next save writes its next revision."""
        if iteration in self.batches:
            self.revisions[iteration] = self.revisions.get(iteration, 0) + 1
            del self.batches[iteration]


@dataclass(frozen=True)
class Checkpoint:
    """One iteration's checkpoint, in memory. iteration: the coordinator's (the batch it collects
    next, or, finished, its last). window: the replay's batches by iteration, oldest first.
    keep_history: the manifest lists every batch since iteration 0, not only the window's."""

    run: str
    algorithm: str
    iteration: int
    finished: bool
    L: int
    window: dict[int, Batch]
    keep_history: bool
    state_values: dict
    state_arrays: dict[str, np.ndarray]
    run_state: dict


def write_config(run_dir: Path, store: PartStore, obj: dict) -> None:
    """config.json, once, at the start of a run: its hash goes into every manifest."""
    data = (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode()
    path = Path(run_dir) / CONFIG
    with writing(run_dir, path, None):
        atomic_write(path, data)
    store.config = Part(CONFIG, sha256(data), len(data))


def _write_part(run_dir: Path, name: str, data: bytes, known: Part | None, last: int | None) -> Part:
    part = Part(name, sha256(data), len(data))
    if known == part and (run_dir / name).is_file():
        return part  # the same bytes are there already (the state of a run that just finished)
    if known is not None and known.file == name:
        # Names go by iteration and the bytes are deterministic, so this cannot happen; if it did, the
        # manifest on disk would name a file that no longer holds what it says until the next one lands.
        raise RuntimeError(f"{run_dir / name}: would replace a part the last good checkpoint names with other bytes")
    with writing(run_dir, run_dir / name, last):
        atomic_write(run_dir / name, data, sync_dir=False)
    return part


def save_checkpoint(run_dir: Path, store: PartStore, ck: Checkpoint) -> None:
    """Write `ck`: the window's batches not on disk yet, the state's arrays, then the manifest. A
    failure (CheckpointWriteError) leaves the previous manifest and its parts as they were."""
    run_dir = Path(run_dir)
    last = store.last_good
    for it, batch in ck.window.items():
        if it not in store.batches:
            arrays = {**batch.to_arrays(), "iteration": np.array(it, dtype=np.int64)}
            store.batches[it] = _write_part(run_dir, batch_file(it, store.revisions.get(it, 0)), npz_bytes(arrays), None, last)
    if store.config is None:
        raise RuntimeError(f"{run_dir}: config.json was not written (write_config) before the first checkpoint")
    state = _write_part(run_dir, state_file(ck.iteration), npz_bytes(dict(ck.state_arrays)), store.state, last)
    with writing(run_dir, run_dir / PARTS, last):
        fsync_dir(run_dir / PARTS)  # the parts are durable before a manifest names them
    listed = sorted(store.batches) if ck.keep_history else list(ck.window)
    body = {
        "format": FORMAT,
        "version": CHECKPOINT_FORMAT,
        "run": ck.run,
        "algorithm": ck.algorithm,
        "iteration": ck.iteration,
        "finished": ck.finished,
        "config": store.config.entry(),
        "state": {"values": ck.state_values, "arrays": state.entry()},
        "replay": {"L": ck.L, "from": min(ck.window) if ck.window else ck.iteration + int(ck.finished)},
        "batches": [store.batches[it].entry(iteration=it) for it in listed],
        "run_state": _run_state_to_data(ck.run_state),
    }
    body["sha256"] = _body_hash(body)
    data = (json.dumps(body, indent=1, allow_nan=False) + "\n").encode()
    with writing(run_dir, run_dir / CHECKPOINT, last):
        atomic_write(run_dir / CHECKPOINT, data)
    store.last_good, store.state = ck.iteration, state
    # The new manifest is in place: what it does not name can go.
    keep = {Path(e["file"]).name for e in body["batches"]} | {Path(state.file).name}
    for it in [it for it in store.batches if it not in set(listed)]:
        del store.batches[it]
        store.revisions.pop(it, None)
    _prune(run_dir / PARTS, keep)


def _prune(parts: Path, keep: set[str]) -> None:
    try:
        names = os.listdir(parts)
    except OSError:
        return
    for name in names:
        if name not in keep and _OURS.fullmatch(name):
            try:
                os.unlink(parts / name)
            except OSError:
                pass  # left for the next checkpoint: a file no manifest names is never read


def _body_hash(body: dict) -> str:
    """SHA-256 of the manifest without its "sha256" key, as canonical JSON (sorted keys, no spaces;
    floats by repr, so reading and writing again gives the same text)."""
    canonical = {k: v for k, v in body.items() if k != "sha256"}
    return sha256(json.dumps(canonical, sort_keys=True, separators=(",", ":"), allow_nan=False).encode())


def _run_state_to_data(rs: dict) -> dict:
    def opt(v):
        return None if v is None else float_to_data(v)

    return {
        "rejected": {str(k): int(v) for k, v in rs["rejected"].items()},
        "lease_counts": {str(k): int(v) for k, v in rs["lease_counts"].items()},
        "predicted": opt(rs["predicted"]),
        "alpha_hints": [opt(a) for a in rs["alpha_hints"]],
        "elapsed_s": float_to_data(rs["elapsed_s"]),
    }


# ---- reading ----------------------------------------------------------------------------------------------


def _refuse_old(run_dir: Path) -> None:
    old = Path(run_dir) / OLD_CHECKPOINT
    if old.exists():
        raise CheckpointError(
            old, "written by an older version of props-coord (checkpoint format 1, a Python pickle); pickles are "
                 "not loaded, since loading one can run any code, and there is no migration. Start a new run in "
                 "another directory (or finish this one with the version that wrote it)",
        )


def read_manifest(run_dir: Path) -> dict:
    """The manifest of the run directory's checkpoint, checked (format, version, its own SHA-256,
    every field's type); its parts are not read. FileNotFoundError if there is none."""
    run_dir = Path(run_dir)
    _refuse_old(run_dir)
    path = run_dir / CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(f"--resume {run_dir}: no {CHECKPOINT} there; is it a run directory of props-coord start?")
    if path.stat().st_size > _MAX_MANIFEST:
        raise CheckpointError(path, f"{path.stat().st_size} bytes, more than any manifest ({_MAX_MANIFEST})")
    raw = path.read_bytes()
    if not raw.strip():
        raise CheckpointError(path, "empty: the manifest holds nothing (a checkpoint cut short?)")
    try:
        body = json.loads(raw, parse_constant=_no_constant)
    except ValueError as e:
        raise CheckpointError(path, f"not valid JSON, truncated or corrupt ({e})") from None
    if not isinstance(body, dict) or body.get("format") != FORMAT:
        raise CheckpointError(path, f"not a PROPS checkpoint manifest (\"format\" must be {FORMAT!r})")
    if body.get("version") != CHECKPOINT_FORMAT:
        raise CheckpointError(path, f"checkpoint format version {body.get('version')!r}; this version of props-coord "
                                    f"reads version {CHECKPOINT_FORMAT} only")
    if body.get("sha256") != _body_hash(body):
        raise CheckpointError(path, "its SHA-256 does not match its contents: edited or corrupt")
    _check_manifest(path, body)
    return body


def load_checkpoint(run_dir: Path) -> dict:
    """The checked manifest (a dict: "iteration", "finished", ...); see read_manifest."""
    return read_manifest(run_dir)


def _no_constant(name: str):
    raise ValueError(f"{name} is not JSON")


def _check_manifest(path: Path, body: dict) -> None:
    def need(ok: bool, what: str) -> None:
        if not ok:
            raise CheckpointError(path, what)

    def is_int(v, lo=0) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and v >= lo

    def part_ok(e, **extra) -> bool:
        return (isinstance(e, dict) and set(e) == {"file", "sha256", "size", *extra} and isinstance(e["file"], str)
                and isinstance(e["sha256"], str) and bool(_HEX.fullmatch(e["sha256"])) and is_int(e["size"]))

    keys = {"format", "version", "run", "algorithm", "iteration", "finished", "config", "state", "replay", "batches",
            "run_state", "sha256"}
    need(set(body) == keys, f"fields must be {sorted(keys)}, got {sorted(body)}")
    need(isinstance(body["run"], str) and isinstance(body["algorithm"], str), "run and algorithm must be strings")
    need(is_int(body["iteration"]) and isinstance(body["finished"], bool), "iteration must be an integer >= 0, finished a bool")
    need(part_ok(body["config"]) and body["config"]["file"] == CONFIG, f"config must name {CONFIG} with its sha256 and size")
    st = body["state"]
    need(isinstance(st, dict) and set(st) == {"values", "arrays"} and isinstance(st["values"], dict) and part_ok(st["arrays"])
         and st["arrays"]["file"] == state_file(body["iteration"]),
         f"state must be {{values, arrays}}, its arrays in {state_file(body['iteration'])}")
    rp = body["replay"]
    need(isinstance(rp, dict) and set(rp) == {"L", "from"} and is_int(rp["L"], 1) and is_int(rp["from"]), "replay must be {L >= 1, from >= 0}")
    batches = body["batches"]
    need(isinstance(batches, list) and all(part_ok(e, iteration=None) and is_int(e["iteration"]) for e in batches),
         "batches must be a list of {iteration, file, sha256, size}")
    end = body["iteration"] + int(body["finished"])  # the batches of iterations < end are in
    its = [e["iteration"] for e in batches]
    need(its == list(range(end - len(its), end)), f"batches must be those of consecutive iterations up to {end - 1}, got {its[:3]}...{its[-3:]}")
    need(all((m := _BATCH_FILE.fullmatch(e["file"])) and int(m.group(1)) == e["iteration"] for e in batches),
         "a batch file is not named by its iteration")
    need(rp["from"] == max(0, end - rp["L"]) and (not its or rp["from"] >= its[0]),
         f"the replay window (from {rp['from']}, L = {rp['L']}) is not the last L of the {end} batches, or not listed")
    rs = body["run_state"]
    need(isinstance(rs, dict) and set(rs) == {"rejected", "lease_counts", "predicted", "alpha_hints", "elapsed_s"},
         "run_state must be {rejected, lease_counts, predicted, alpha_hints, elapsed_s}")
    for name in ("rejected", "lease_counts"):
        need(isinstance(rs[name], dict) and all(is_int(v) for v in rs[name].values()), f"run_state.{name} must map names to counts")
    need(isinstance(rs["alpha_hints"], list) and len(rs["alpha_hints"]) == 2, "run_state.alpha_hints must be [cost, collision]")


def _read_part(run_dir: Path, entry: dict, manifest: Path) -> bytes:
    path = run_dir / entry["file"]
    try:
        size = path.stat().st_size
        if size != entry["size"]:
            raise CheckpointError(path, f"{size} bytes, the manifest {manifest} says {entry['size']}: truncated or replaced")
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(path, f"missing: the manifest {manifest} names it") from None
    if sha256(data) != entry["sha256"]:
        raise CheckpointError(path, f"SHA-256 {sha256(data)[:16]}... differs from the manifest's {entry['sha256'][:16]}...: corrupt or edited")
    return data


@dataclass
class LoadedCheckpoint:
    """A checked checkpoint: its manifest, the replay window's batches, the state's data and what is
    on disk (for the next save). history() yields the batches of iterations 0, 1, ... (CMA-ES)."""

    manifest: dict
    path: Path
    window: list[Batch]
    state_values: dict
    state_arrays: dict[str, np.ndarray]
    run_state: dict
    store: PartStore
    history: Callable[[], Iterator[Batch]]


def read_checkpoint(run_dir: Path, *, run: str, algorithm: str, L: int, M: int, n: int, b: float) -> LoadedCheckpoint:
    """Read and check the run directory's whole checkpoint against the run (its id, algorithm, L, M,
    the task's n and cost bound b): every part's size and SHA-256, every array's dtype and shape.
    CheckpointError names the file at fault."""
    run_dir = Path(run_dir)
    body = read_manifest(run_dir)
    path = run_dir / CHECKPOINT
    for name, have, want in (("run", body["run"], run), ("algorithm", body["algorithm"], algorithm), ("replay L", body["replay"]["L"], L)):
        if have != want:
            raise CheckpointError(path, f"{name} is {have!r}, the run's config.json says {want!r}")
    config = _read_part(run_dir, body["config"], path)
    del config  # read for its hash only: config.json is what the run's settings were read from

    def batch(entry: dict) -> Batch:
        file = run_dir / entry["file"]
        arrays = read_npz(file, _read_part(run_dir, entry, path))
        it = arrays.pop("iteration", None)
        if it is None or it.dtype != np.int64 or it.shape != () or int(it) != entry["iteration"]:
            raise CheckpointError(file, f"does not hold the batch of iteration {entry['iteration']}")
        try:
            out = Batch.from_arrays(arrays)
        except (TypeError, ValueError) as e:
            raise CheckpointError(file, str(e)) from None
        if out.M != M or out.n != n or out.b != b:
            raise CheckpointError(file, f"a batch of M = {out.M}, n = {out.n}, b = {out.b}; the run has M = {M}, n = {n}, b = {b}")
        return out

    entries = body["batches"]
    first = body["replay"]["from"]
    window = {e["iteration"]: batch(e) for e in entries if e["iteration"] >= first}

    def history() -> Iterator[Batch]:
        if entries and entries[0]["iteration"] != 0:
            raise CheckpointError(path, f"the algorithm's state is rebuilt from every batch since iteration 0; "
                                        f"the oldest listed is {entries[0]['iteration']}")
        for e in entries:
            yield window[e["iteration"]] if e["iteration"] in window else batch(e)

    state_path = run_dir / body["state"]["arrays"]["file"]
    state_arrays = read_npz(state_path, _read_part(run_dir, body["state"]["arrays"], path))
    rs = body["run_state"]
    try:
        def opt(v, where):
            return None if v is None else float_from_data(v, where)

        run_state = {
            "rejected": dict(rs["rejected"]), "lease_counts": dict(rs["lease_counts"]),
            "predicted": opt(rs["predicted"], "run_state.predicted"),
            "alpha_hints": tuple(opt(a, "run_state.alpha_hints") for a in rs["alpha_hints"]),
            "elapsed_s": float_from_data(rs["elapsed_s"], "run_state.elapsed_s"),
        }
    except ValueError as e:
        raise CheckpointError(path, str(e)) from None
    store = PartStore(
        batches={e["iteration"]: Part(e["file"], e["sha256"], e["size"]) for e in entries},
        config=Part(CONFIG, body["config"]["sha256"], body["config"]["size"]),
        state=Part(body["state"]["arrays"]["file"], body["state"]["arrays"]["sha256"], body["state"]["arrays"]["size"]),
        last_good=body["iteration"],
    )
    return LoadedCheckpoint(body, path, list(window.values()), body["state"]["values"], state_arrays, run_state, store, history)
