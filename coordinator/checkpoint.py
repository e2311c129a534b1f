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

One bad file loses nothing: the generation before the newest stays on disk (checkpoint.prev.json
and the state it names), and each part two generations share (a batch, config.json) has a copy
with the same bytes, so read_checkpoint(..., fallback=True) loads the newest generation that is
whole and says what it skipped. doctor() reports what is intact and what --resume would use.

Authentic state: with a state key (state.key, 32 random bytes, mode 0600) the manifest carries an
HMAC-SHA-256 of its contents; through the parts' hashes it covers every byte the checkpoint names.
A checkpoint rewritten without the key, however consistently re-hashed, is refused.
"""
from __future__ import annotations

import errno
import hashlib
import hmac
import io
import json
import os
import re
import secrets
import stat
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Not props.algorithms here: its package imports every algorithm, scipy.optimize and numba (1 s),
# and `props-coord ls`, `doctor` and `verify` read run directories without them.
from props.replay import Batch

CHECKPOINT = "checkpoint.json"  # the manifest: the run's last consistent checkpoint
PREVIOUS = "checkpoint.prev.json"  # the manifest of the generation before it, kept whole
GENERATIONS = (CHECKPOINT, PREVIOUS)  # newest first
STATE_KEY = "state.key"  # the run's secret for signing manifests (mode 0600), unless given elsewhere
PARTS = "checkpoint"  # the directory of its parts
OLD_CHECKPOINT = "checkpoint.pkl"  # format 1 (a pickle): refused, never loaded
CONFIG = "config.json"
PROGRESS = "progress.jsonl"
EVENTS = "events.jsonl"
FINAL = "final_policy.json"
FINAL_BATCH = "final_batch.npz"
FORMAT = "props-checkpoint"
CHECKPOINT_FORMAT = 4  # the manifest's "version" written: 3 and what rewinds need (Closed parts); 1 was the pickle
READ_FORMATS = (2, 3, 4)  # versions read (2: unsigned, as written before signing existed; 3: no rewind history)
SIGNATURE_ALG = "HMAC-SHA-256"

# Exit statuses of props-coord for these errors (sysexits.h; docs/run-directory.md): not 1 (a crash)
# nor 2 (a refused setting), so that the service units can tell them apart.
EXIT_DATAERR = 65  # CheckpointError: restarting cannot help, a person must look
EXIT_TEMPFAIL = 75  # CheckpointWriteError: the last good checkpoint is intact; free space and resume

_HEX = re.compile(r"[0-9a-f]{64}")
_KEY_ID = re.compile(r"[0-9a-f]{16}")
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
    """The iteration of the newest manifest on disk that parses (what --resume would most likely
    continue), or None; for messages only: nothing is checked."""
    for name in GENERATIONS:
        try:
            value = json.loads((Path(run_dir) / name).read_bytes()).get("iteration")
        except (OSError, ValueError, AttributeError):
            continue
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    return None


def has_checkpoint(run_dir: Path) -> bool:
    """Whether the run directory holds a checkpoint of any generation (or an old pickle): a new run
    must not start there, and a service should --resume it."""
    return any((Path(run_dir) / name).exists() for name in (*GENERATIONS, OLD_CHECKPOINT))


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


def drop_torn_line(path: Path) -> None:
    """On resume: cut an appended log (events) after its last whole line. A kill can tear the line
    being written, and the resumed run's first line would be appended to the fragment, making one
    line nobody can read, so the first new event would be lost with the torn one."""
    if not path.is_file():
        return
    with writing(path.parent, path), open(path, "rb+") as f:
        end = f.seek(0, os.SEEK_END)  # read from the end only: a long run's events are many megabytes
        f.seek(max(0, end - 1))
        if end == 0 or f.read(1) == b"\n":
            return
        cut, pos = 0, end  # cut: just after the last newline (0: none, the whole file is the torn line)
        while pos > 0:
            start = max(0, pos - 65536)
            f.seek(start)
            i = f.read(pos - start).rfind(b"\n")
            if i >= 0:
                cut = start + i + 1
                break
            pos = start
        f.truncate(cut)
        os.fsync(f.fileno())


def read_progress(run_dir: Path) -> list[dict]:
    """The run's progress records that stand (records.standing: a rewound run's superseded ones
    left out); read_jsonl(RUN_DIR / progress.jsonl) has them all."""
    from protocol.records import standing

    return standing(read_jsonl(Path(run_dir) / PROGRESS))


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


# ---- the state key ----------------------------------------------------------------------------------------


class StateKeyError(CheckpointError):
    """A state key refused (missing, unreadable, mode wider than 0600, malformed): `path` names its file."""

    def __init__(self, path: Path | str, reason: str) -> None:
        super().__init__(path, reason)
        self.args = (f"state key refused: {self.path}: {reason}",)


_KEY_TEXT = re.compile(rb"[0-9a-fA-F]{64}\n?")
_KEY_MODE = 0o600  # the widest mode a key file may have: read and write for its owner only


@dataclass(frozen=True)
class StateKey:
    """A run's secret for signing checkpoint manifests: 32 bytes, read from `path`. `id` names it
    (a hash of the secret, safe to print); the secret itself is never printed (repr hides it)."""

    path: Path
    secret: bytes = field(repr=False)

    @property
    def id(self) -> str:
        return hashlib.sha256(b"props-state-key-id\0" + self.secret).hexdigest()[:16]

    def sign(self, message: bytes) -> str:
        """HMAC-SHA-256 of `message`, in lowercase hex."""
        return hmac.new(self.secret, message, hashlib.sha256).hexdigest()


def create_state_key(path: Path | str) -> StateKey:
    """A new key file at `path`: 32 random bytes (secrets) as 64 hex digits and a newline, mode 0600,
    made atomically and only where no file is: FileExistsError otherwise, since overwriting a key
    would orphan every checkpoint it signed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = (secrets.token_hex(32) + "\n").encode()
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")  # mode 0600
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.link(tmp, path)  # atomic, and refused where a file is: never overwrites
        except FileExistsError:
            raise
        except OSError:  # a filesystem without hard links: an exclusive create instead
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, _KEY_MODE)
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
    finally:
        os.unlink(tmp)
    fsync_dir(path.parent)
    return load_state_key(path)


def load_state_key(path: Path | str) -> StateKey:
    """The key in `path`; StateKeyError (naming the file) if it is missing or unreadable, not a
    regular file, of a mode wider than 0600 (others could read it and forge checkpoints), or not
    64 hex digits with at most a newline after them."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY)
    except FileNotFoundError:
        raise StateKeyError(path, "no such file; if the key was moved, give its new place with --state-key FILE "
                                  "(props-coord start --resume, props-coord certify)") from None
    except OSError as e:
        raise StateKeyError(path, f"cannot be read ({e.strerror})") from None
    try:
        st = os.fstat(fd)  # of the file opened, not of whatever the name points at later
        if not stat.S_ISREG(st.st_mode):
            raise StateKeyError(path, "not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode & ~_KEY_MODE:
            raise StateKeyError(path, f"mode {mode:04o} is wider than 0600: whoever it lets read the key can forge this "
                                      f"run's checkpoints; chmod 600 {path}")
        data = os.read(fd, 4096) if st.st_size <= 4096 else b""
    finally:
        os.close(fd)
    if not _KEY_TEXT.fullmatch(data):
        raise StateKeyError(path, "not a state key: 64 hexadecimal digits (32 random bytes) and a newline expected, "
                                  "as props-coord writes it (or: openssl rand -hex 32 > FILE; chmod 600 FILE)")
    return StateKey(path, bytes.fromhex(data[:64].decode()))


def state_key(run_dir: Path | str, file: Path | str | None = None, *, create: bool = False) -> StateKey | None:
    """The run's state key: `file` (--state-key FILE) if given, else RUN_DIR/state.key if it is
    there. create: make that file (mode 0600) where it is missing (an OSError while writing it is
    CheckpointWriteError). None: no key (file None, none in the run directory, create False)."""
    path = Path(file) if file is not None else Path(run_dir) / STATE_KEY
    if create and not os.path.lexists(path):
        try:
            with writing(Path(run_dir), path, None):
                return create_state_key(path)
        except FileExistsError:
            pass  # made by another process just now: read that one
    if file is None and not os.path.lexists(path):
        return None
    return load_state_key(path)


class _FromRunDir:
    def __repr__(self) -> str:
        return "FROM_RUN_DIR"


FROM_RUN_DIR = _FromRunDir()  # a reader's key: RUN_DIR/state.key where there is one, else no key


def _key(run_dir: Path, key) -> StateKey | None:
    return state_key(run_dir) if key is FROM_RUN_DIR else key


def _canonical(obj: dict) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _mac_message(body: dict) -> bytes:
    """What the signature covers: the manifest but its own sha256 and the MAC itself, as canonical
    JSON (so the algorithm and key id named are covered too)."""
    signed = {k: v for k, v in body.items() if k not in ("sha256", "signature")}
    signed["signature"] = {k: v for k, v in body["signature"].items() if k != "hmac"}
    return b"props-checkpoint-manifest\0" + _canonical(signed)


def _signature(body: dict, key: StateKey) -> dict:
    sig = {"alg": SIGNATURE_ALG, "key_id": key.id}
    return {**sig, "hmac": key.sign(_mac_message({**body, "signature": sig}))}


def _check_signature(path: Path, body: dict, key: StateKey | None) -> None:
    sig = body.get("signature")  # version 2 has none
    if sig is None:
        if key is not None:
            raise CheckpointError(path, f"not signed, but this run's checkpoints are signed with the state key {key.path} "
                                        f"(key id {key.id}): written by someone without the key (or by a version of "
                                        "props-coord that did not sign); not loaded")
        return
    if not (isinstance(sig, dict) and set(sig) == {"alg", "key_id", "hmac"} and sig["alg"] == SIGNATURE_ALG
            and isinstance(sig["key_id"], str) and _KEY_ID.fullmatch(sig["key_id"])
            and isinstance(sig["hmac"], str) and _HEX.fullmatch(sig["hmac"])):
        raise CheckpointError(path, f"its signature must be {{alg: {SIGNATURE_ALG!r}, key_id, hmac}} or null")
    if key is None:
        raise CheckpointError(path, f"signed with a state key (key id {sig['key_id']}) and no key is at hand to check it: "
                                    f"restore {path.parent / STATE_KEY}, or give the key's file (--state-key FILE)")
    if hmac.compare_digest(key.sign(_mac_message(body)), sig["hmac"]):
        return
    if sig["key_id"] != key.id:
        raise CheckpointError(path, f"its signature does not match the state key {key.path} (key id {key.id}): it names "
                                    f"another key (key id {sig['key_id']}); give that key (--state-key FILE), or it is forged")
    raise CheckpointError(path, f"its signature does not match its contents: rewritten by someone without the state key "
                                f"{key.path} (its hashes recomputed?); not loaded")


# ---- checkpoints ------------------------------------------------------------------------------------------


def batch_file(iteration: int, revision: int = 0) -> str:
    """A batch's file. A batch is written once, unless a quarantined worker's samples in it were
    recomputed (coordinator/run.py, recompute_window): then under its next revision, a new name, so
    that the last good manifest keeps naming bytes that are still on disk until the next one lands."""
    return f"{PARTS}/batch-{iteration:06d}" + (f"-r{revision}" if revision else "") + ".npz"


_BATCH_FILE = re.compile(re.escape(PARTS) + r"/batch-(\d{6,})(?:-r([1-9]\d*))?\.npz")


def state_file(iteration: int, rev: int = 0) -> str:
    """The algorithm state of a checkpoint; rev: the run's revision (a run that rewound, run.py,
    checkpoints an iteration again with another state, under a new name: the kept generation's
    file stays what its manifest says)."""
    return f"{PARTS}/state-{iteration:06d}" + (f"-r{rev}" if rev else "") + ".npz"


CONFIG_COPY = f"{PARTS}/config.copy.json"


def has_copy(name: str) -> bool:
    """Whether a part has a copy: those two generations share (config.json, the batches); a state
    belongs to one generation, whose predecessor stands in for it."""
    return name == CONFIG or bool(_BATCH_FILE.fullmatch(name))


def copy_file(name: str) -> str:
    """The copy of a shared part (the same bytes, the same hash): checkpoint/config.copy.json,
    checkpoint/batch-000012.copy.npz."""
    if not has_copy(name):
        raise ValueError(f"{name}: only config.json and batch files have copies")
    return _copy_name(name)


def _copy_name(name: str) -> str:
    """copy_file of a name has_copy holds (unchecked: the checkpoint's own loops over its parts)."""
    return CONFIG_COPY if name == CONFIG else name[: -len(".npz")] + ".copy.npz"


_OURS = re.compile(r"(batch|state)-\d{6,}(-r\d+)?(\.copy)?\.npz|\.(batch|state)-\d{6,}(-r\d+)?(\.copy)?\.npz\.\w+\.tmp")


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
    file, the config file's Part and the manifest's iteration (None before the first checkpoint).

    key: signs every manifest written (None: unsigned). redundant: keep the generation before the
    newest (checkpoint.prev.json and the files it names) and a copy of every shared part; False
    writes one generation and one copy, as format 2 did (for a benchmark, or a disk too small)."""

    batches: dict[int, Part] = field(default_factory=dict)
    config: Part | None = None
    state: Part | None = None
    last_good: int | None = None
    revisions: dict[int, int] = field(default_factory=dict)  # iteration -> revision of its batch file (0: none)
    key: StateKey | None = None
    redundant: bool = True
    manifest: bytes | None = None  # the last good manifest, as written or loaded: the next save keeps it as PREVIOUS
    manifest_name: str | None = None  # where those bytes are: CHECKPOINT, or PREVIOUS after a fallback
    named: dict[str, Part] = field(default_factory=dict)  # the parts (batches, state) that manifest names
    older: dict[str, Part] = field(default_factory=dict)  # ... and those of the generation before it, still kept
    repairs: dict[str, str] = field(default_factory=dict)  # a damaged file -> its good copy: restored by the next save
    copies_checked: bool = False  # the named parts' copies were looked for (once per store: a format-2 run has none)
    manifest_stat: tuple | None = None  # checkpoint.json as found holding `manifest`: then it is linked, not copied

    def revise(self, iteration: int) -> None:
        """The batch of `iteration` changed (recomputed samples): the next save writes its next revision.
        Counted whether or not the batch is on disk yet, so that a file's name says how often its
        batch changed whatever the checkpoint cadence (checkpoint_seconds) had written meanwhile."""
        self.revisions[iteration] = self.revisions.get(iteration, 0) + 1
        self.batches.pop(iteration, None)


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
    closed: dict[int, "ClosedPart"] = field(default_factory=dict)  # what rewinds need of batches written now
    listed_from: int | None = None  # list the batches from here (a rewind's batches and their windows), those on disk
    before: dict[int, Batch] = field(default_factory=dict)  # batches before the window to write (not on disk)


@dataclass(frozen=True)
class ClosedPart:
    """What a rewind needs of a closed training batch beside its samples (coordinator/rewind.py
    Closed), kept in the batch's own file from format 4 on, so that a liar who delivered samples
    before a --resume is rewound past after it: who delivered each sample (source: an index into
    names, -1 the coordinator), the algorithm state that drew the batch (state_to_data's values and
    arrays), the bound its update predicted, the alpha hints the batch's report started from, and
    the seconds the batch took."""

    source: np.ndarray
    names: tuple[str, ...]
    state_values: dict
    state_arrays: dict[str, np.ndarray]
    predicted: float | None
    alpha_hints: tuple
    wall: float

    PREFIX = "rewind."

    def to_arrays(self) -> dict[str, np.ndarray]:
        from props.algorithms.base import float_to_data

        meta = {"state": self.state_values, "predicted": None if self.predicted is None else float_to_data(self.predicted),
                "alpha_hints": [None if a is None else float_to_data(a) for a in self.alpha_hints],
                "wall": float_to_data(self.wall)}
        p = self.PREFIX
        return {p + "source": np.asarray(self.source, dtype=np.int64), p + "names": np.array(self.names, dtype=np.str_),
                p + "meta": np.array(json.dumps(meta, sort_keys=True, allow_nan=False)),
                **{p + "state." + k: v for k, v in self.state_arrays.items()}}

    @classmethod
    def pop_from(cls, arrays: dict[str, np.ndarray], M: int, path: Path) -> "ClosedPart | None":
        """The rewind part of a batch file's arrays, taken out of them (None: the file has none)."""
        from props.algorithms.base import float_from_data

        p = cls.PREFIX
        mine = {k[len(p):]: arrays.pop(k) for k in [k for k in arrays if k.startswith(p)]}
        if not mine:
            return None
        source, names, meta = mine.pop("source", None), mine.pop("names", None), mine.pop("meta", None)
        state = {k[len("state."):]: mine.pop(k) for k in [k for k in mine if k.startswith("state.")]}
        if mine:
            raise CheckpointError(path, f"unknown arrays {sorted(p + k for k in mine)}")
        ok = (isinstance(names, np.ndarray) and names.ndim == 1 and names.dtype.kind == "U"
              and isinstance(source, np.ndarray) and source.dtype == np.int64 and source.shape == (M,)
              and bool(np.all((source >= -1) & (source < len(names)))))
        if not ok:
            raise CheckpointError(path, f"{p}source must be int64 (M = {M},) indices into {p}names (a 1-d string array), -1 for none")
        try:
            m = json.loads(str(meta[()])) if isinstance(meta, np.ndarray) and meta.dtype.kind == "U" and meta.ndim == 0 else None
            if not (isinstance(m, dict) and set(m) == {"state", "predicted", "alpha_hints", "wall"} and isinstance(m["state"], dict)
                    and isinstance(m["alpha_hints"], list) and len(m["alpha_hints"]) == 2):
                raise ValueError("must be {state, predicted, alpha_hints: [cost, collision], wall}")
            opt = (lambda v, w: None if v is None else float_from_data(v, w))
            return cls(source, tuple(str(n) for n in names), m["state"], state, opt(m["predicted"], "predicted"),
                       tuple(opt(a, "alpha_hints") for a in m["alpha_hints"]), float_from_data(m["wall"], "wall"))
        except ValueError as e:
            raise CheckpointError(path, f"{p}meta: {e}") from None


def write_config(run_dir: Path, store: PartStore, obj: dict) -> None:
    """config.json (and, redundant, its copy), at the start of a run: its hash goes into every manifest."""
    run_dir = Path(run_dir)
    data = (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode()
    for name in (CONFIG, CONFIG_COPY) if store.redundant else (CONFIG,):
        with writing(run_dir, run_dir / name, None):
            atomic_write(run_dir / name, data)
    store.config = Part(CONFIG, sha256(data), len(data))


def _write_part(run_dir: Path, name: str, data: bytes, kept: dict[str, Part], last: int | None) -> Part:
    part = Part(name, sha256(data), len(data))
    known = kept.get(name)
    if known is not None and (known.sha256, known.size) != (part.sha256, part.size):
        # Names go by iteration and the bytes are deterministic, so this cannot happen; if it did, a
        # kept manifest would name a file that no longer holds what it says.
        raise RuntimeError(f"{run_dir / name}: would replace a part a kept checkpoint names with other bytes")
    if known is not None and (run_dir / name).is_file():
        return part  # the same bytes are there already (the state of a run that just finished)
    with writing(run_dir, run_dir / name, last):
        atomic_write(run_dir / name, data, sync_dir=False)
    return part


def _kept(store: PartStore) -> dict[str, Part]:
    """Every file the manifests on disk name (copies included): never replaced with other bytes."""
    out = {}
    for parts in (store.older, store.named):
        for name, part in parts.items():
            out[name] = part
            if store.redundant and has_copy(name):
                out[_copy_name(name)] = part
    return out


def _restore(run_dir: Path, store: PartStore, last: int | None) -> None:
    """Damaged files the last load read from their copy get their bytes back, and, once per store,
    shared parts without a copy get one (a run directory of format 2); what does not check out is left."""
    for damaged, source in list(store.repairs.items()):
        part = store.config if damaged == CONFIG else store.named.get(damaged)
        try:
            data = (run_dir / source).read_bytes()
        except OSError:
            continue
        if part is not None and sha256(data) == part.sha256:
            with writing(run_dir, run_dir / damaged, last):
                atomic_write(run_dir / damaged, data, sync_dir=False)
    store.repairs.clear()
    if store.copies_checked:
        return
    for part in [store.config, *store.named.values()]:
        if part is None or not has_copy(part.file) or (run_dir / copy_file(part.file)).is_file():
            continue
        try:
            data = (run_dir / part.file).read_bytes()
        except OSError:
            continue
        if sha256(data) == part.sha256:
            with writing(run_dir, run_dir / copy_file(part.file), last):
                atomic_write(run_dir / copy_file(part.file), data, sync_dir=False)
    store.copies_checked = True


def save_checkpoint(run_dir: Path, store: PartStore, ck: Checkpoint) -> None:
    """Write `ck`: the window's batches not on disk yet (and their copies), the state's arrays, then
    the manifests: the last good one kept as checkpoint.prev.json, the new one as checkpoint.json,
    signed with store.key if there is one. A failure (CheckpointWriteError) leaves the previous
    manifests and their parts as they were. Then what neither manifest names is deleted."""
    run_dir = Path(run_dir)
    last = store.last_good
    kept = _kept(store)
    for it, batch in {**ck.before, **ck.window}.items():
        if it not in store.batches:
            closed = ck.closed[it].to_arrays() if it in ck.closed else {}
            data = npz_bytes({**batch.to_arrays(), **closed, "iteration": np.array(it, dtype=np.int64)})
            name = batch_file(it, store.revisions.get(it, 0))
            part = _write_part(run_dir, name, data, kept, last)
            if store.redundant:
                _write_part(run_dir, copy_file(name), data, kept, last)
            store.batches[it] = part  # only now: a save that failed before the copy writes both again
    if store.config is None:
        raise RuntimeError(f"{run_dir}: config.json was not written (write_config) before the first checkpoint")
    state = _write_part(run_dir, state_file(ck.iteration, int(ck.run_state.get("rev", 0))), npz_bytes(dict(ck.state_arrays)),
                        kept, last)
    if store.redundant:
        _restore(run_dir, store, last)
    with writing(run_dir, run_dir / PARTS, last):
        fsync_dir(run_dir / PARTS)  # the parts are durable before a manifest names them
    listed = sorted(store.batches) if ck.keep_history else _listed(store, ck)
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
        "signature": None,
    }
    if store.key is not None:
        body["signature"] = _signature(body, store.key)
    body["sha256"] = _body_hash(body)
    data = (json.dumps(body, indent=1, allow_nan=False) + "\n").encode()
    if store.redundant and store.manifest is not None and store.manifest_name != PREVIOUS:
        # The last good manifest, whole, before the new one replaces it; both renames are made
        # durable by the directory fsync below, and nothing either names is deleted before that.
        with writing(run_dir, run_dir / PREVIOUS, last):
            _keep_previous(run_dir, store)
    with writing(run_dir, run_dir / CHECKPOINT, last):
        atomic_write(run_dir / CHECKPOINT, data)
    store.manifest_stat = _stat_of(run_dir / CHECKPOINT)
    store.older = store.named if store.redundant else {}
    store.named = {e["file"]: store.batches[e["iteration"]] for e in body["batches"]} | {state.file: state}
    store.manifest, store.manifest_name = data, CHECKPOINT
    store.last_good, store.state = ck.iteration, state
    # The new manifest is in place: what it and the kept one before it do not name can go.
    listed_set = set(listed)
    for it in [it for it in store.batches if it not in listed_set]:
        del store.batches[it]
        store.revisions.pop(it, None)
    keep = {name.rpartition("/")[2] for name in _kept(store)}  # (names are "checkpoint/<file>": no Path per name)
    _prune(run_dir / PARTS, keep)


def _listed(store: PartStore, ck: Checkpoint) -> list[int]:
    """The window's iterations, and before them, from ck.listed_from on, those whose batch is on disk
    already (a rewind's batches and their windows: written while they were in the window), back to
    the first that is not: the manifest lists consecutive iterations."""
    listed = list(ck.window)
    first = listed[0] if listed else ck.iteration + int(ck.finished)
    while ck.listed_from is not None and first - 1 >= ck.listed_from and first - 1 in store.batches:
        first -= 1
    return list(range(first, listed[0])) + listed if listed else listed


def _stat_of(path: Path) -> tuple | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns


def _keep_previous(run_dir: Path, store: PartStore) -> None:
    """checkpoint.prev.json := the last good manifest. Where checkpoint.json is still the file that
    was written (or read) with those bytes, a hard link to it: no data to write or fsync, since its
    bytes are durable already. Otherwise (no hard links here, or the file changed since) the bytes."""
    prev = run_dir / PREVIOUS
    if store.manifest_stat is not None and _stat_of(run_dir / CHECKPOINT) == store.manifest_stat:
        tmp = run_dir / f".{PREVIOUS}.{secrets.token_hex(6)}.tmp"
        try:
            os.link(run_dir / CHECKPOINT, tmp)
            os.replace(tmp, prev)
            return
        except OSError:
            if os.path.lexists(tmp):
                os.unlink(tmp)
    atomic_write(prev, store.manifest, sync_dir=False)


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
    return sha256(_canonical({k: v for k, v in body.items() if k != "sha256"}))


def _run_state_to_data(rs: dict) -> dict:
    from props.algorithms.base import float_to_data

    def opt(v):
        return None if v is None else float_to_data(v)

    return {
        "rejected": {str(k): int(v) for k, v in rs["rejected"].items()},
        "lease_counts": {str(k): int(v) for k, v in rs["lease_counts"].items()},
        "predicted": opt(rs["predicted"]),
        "alpha_hints": [opt(a) for a in rs["alpha_hints"]],
        "elapsed_s": float_to_data(rs["elapsed_s"]),
        # The run's revision (its rewinds, run.py) and each worker's first iteration with an accepted
        # sample: after a --resume, a liar who delivered before the oldest batch kept (in the batch
        # files' rewind parts) is known to be beyond any rewind.
        "rev": int(rs.get("rev", 0)),
        "first_seen": {str(k): int(v) for k, v in rs.get("first_seen", {}).items()},
        "redone": int(rs.get("redone", 0)),  # iterations drawn again by rewinds: the redo budget spent (rewind.py)
        "rewind_floor": int(rs.get("rewind_floor", 0)),  # no rewind returns before it (rewind.History.floor)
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


def _no_checkpoint(run_dir: Path, name: str = CHECKPOINT) -> FileNotFoundError:
    return FileNotFoundError(f"--resume {run_dir}: no {name} there; is it a run directory of props-coord start?")


def read_manifest(run_dir: Path, *, key=FROM_RUN_DIR, name: str = CHECKPOINT) -> dict:
    """The manifest of the run directory's checkpoint (name: PREVIOUS for the generation before),
    checked (format, version, its own SHA-256, its signature, every field's type); its parts are not
    read. key: the state key (default: RUN_DIR/state.key where there is one; None: no key, so a
    signed manifest is refused). FileNotFoundError if there is none."""
    run_dir = Path(run_dir)
    _refuse_old(run_dir)
    if not (run_dir / name).is_file():
        raise _no_checkpoint(run_dir, name)
    return _read_manifest_file(run_dir / name, _key(run_dir, key))[0]


def _read_manifest_file(path: Path, key: StateKey | None) -> tuple[dict, bytes]:
    try:
        size = path.stat().st_size
        if size > _MAX_MANIFEST:
            raise CheckpointError(path, f"{size} bytes, more than any manifest ({_MAX_MANIFEST})")
        raw = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(path, "missing") from None
    except OSError as e:
        raise CheckpointError(path, f"cannot be read ({e.strerror})") from None
    if not raw.strip():
        raise CheckpointError(path, "empty: the manifest holds nothing (a checkpoint cut short?)")
    try:
        body = json.loads(raw, parse_constant=_no_constant)
    except ValueError as e:
        raise CheckpointError(path, f"not valid JSON, truncated or corrupt ({e})") from None
    if not isinstance(body, dict) or body.get("format") != FORMAT:
        raise CheckpointError(path, f"not a PROPS checkpoint manifest (\"format\" must be {FORMAT!r})")
    version = body.get("version")
    if type(version) is not int or version not in READ_FORMATS:
        raise CheckpointError(path, f"checkpoint format version {version!r}; this version of props-coord reads versions "
                                    f"{', '.join(map(str, READ_FORMATS[:-1]))} and {READ_FORMATS[-1]} only")
    if body.get("sha256") != _body_hash(body):
        raise CheckpointError(path, "its SHA-256 does not match its contents: edited or corrupt")
    _check_signature(path, body, key)
    _check_manifest(path, body)
    return body, raw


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
            "run_state", "sha256"} | ({"signature"} if body["version"] >= 3 else set())
    need(set(body) == keys, f"fields must be {sorted(keys)}, got {sorted(body)}")
    need(isinstance(body["run"], str) and isinstance(body["algorithm"], str), "run and algorithm must be strings")
    need(is_int(body["iteration"]) and isinstance(body["finished"], bool), "iteration must be an integer >= 0, finished a bool")
    need(part_ok(body["config"]) and body["config"]["file"] == CONFIG, f"config must name {CONFIG} with its sha256 and size")
    st = body["state"]
    rev = body["run_state"].get("rev", 0) if isinstance(body["run_state"], dict) and is_int(body["run_state"].get("rev", 0)) else 0
    need(isinstance(st, dict) and set(st) == {"values", "arrays"} and isinstance(st["values"], dict) and part_ok(st["arrays"])
         and st["arrays"]["file"] == state_file(body["iteration"], rev),
         f"state must be {{values, arrays}}, its arrays in {state_file(body['iteration'], rev)}")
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
    base = {"rejected", "lease_counts", "predicted", "alpha_hints", "elapsed_s"}
    later = {"rev", "first_seen", "redone", "rewind_floor"}
    need(isinstance(rs, dict) and set(rs) in (base, base | {"rev", "first_seen"}, base | (later - {"rewind_floor"}), base | later),
         "run_state must be {rejected, lease_counts, predicted, alpha_hints, elapsed_s[, rev, first_seen[, redone[, rewind_floor]]]}")
    for name in ("rev", "redone", "rewind_floor"):
        need(is_int(rs.get(name, 0)), f"run_state.{name} must be a count")
    for name in ("rejected", "lease_counts", *(("first_seen",) if "first_seen" in rs else ())):
        need(isinstance(rs[name], dict) and all(is_int(v) for v in rs[name].values()), f"run_state.{name} must map names to counts")
    need(isinstance(rs["alpha_hints"], list) and len(rs["alpha_hints"]) == 2, "run_state.alpha_hints must be [cost, collision]")


def _read_exact(path: Path, entry: dict, manifest: Path) -> bytes:
    try:
        size = path.stat().st_size
        if size != entry["size"]:
            raise CheckpointError(path, f"{size} bytes, the manifest {manifest} says {entry['size']}: truncated or replaced")
        data = path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(path, f"missing: the manifest {manifest} names it") from None
    except OSError as e:
        raise CheckpointError(path, f"cannot be read ({e.strerror})") from None
    if sha256(data) != entry["sha256"]:
        raise CheckpointError(path, f"SHA-256 {sha256(data)[:16]}... differs from the manifest's {entry['sha256'][:16]}...: corrupt or edited")
    return data


def _read_part(run_dir: Path, entry: dict, manifest: Path, skipped: list | None = None,
               repairs: dict[str, str] | None = None) -> bytes:
    """A part's bytes, exactly as the manifest names them. skipped (the lenient reader): a damaged
    part with a copy is read from its copy, and recorded there (and in repairs, for the next save)."""
    try:
        return _read_exact(run_dir / entry["file"], entry, manifest)
    except CheckpointError as e:
        if skipped is None or not has_copy(entry["file"]):
            raise
        copy = run_dir / copy_file(entry["file"])
        try:
            data = _read_exact(copy, entry, manifest)
        except CheckpointError as e2:
            raise CheckpointError(e.path, f"{e.reason}; and its copy {copy_file(entry['file'])}: {e2.reason}") from None
        skipped.append(Skipped(e.path, e.reason, manifest, copy))
        if repairs is not None:
            repairs[entry["file"]] = copy_file(entry["file"])
        return data


@dataclass(frozen=True)
class Skipped:
    """A file a lenient read did not use, and why. copy: the file read in its place (the same bytes,
    the same SHA-256); None: the whole checkpoint `generation` (a manifest) was skipped for it."""

    file: Path
    reason: str
    generation: Path
    copy: Path | None = None

    def __str__(self) -> str:
        if self.copy is not None:
            return f"{self.file}: {self.reason}; read its copy {self.copy} instead"
        if self.file == self.generation:
            return f"skipped {self.file}: {self.reason}"
        return f"skipped {self.generation}: {self.file}: {self.reason}"


@dataclass
class LoadedCheckpoint:
    """A checked checkpoint: its manifest, the replay window's batches, the state's data and what is
    on disk (for the next save). history() yields the batches of iterations 0, 1, ... (CMA-ES).
    path: the manifest read (checkpoint.json, or checkpoint.prev.json after a fallback). skipped:
    what a fallback read did not use, newest first (empty for a checkpoint read whole). config:
    config.json's content, as the manifest's hash of it vouches. checked: check(loaded)'s result."""

    manifest: dict
    path: Path
    window: list[Batch]
    state_values: dict
    state_arrays: dict[str, np.ndarray]
    run_state: dict
    store: PartStore
    history: Callable[[], Iterator[Batch]]
    skipped: list[Skipped] = field(default_factory=list)
    config: dict | None = None
    checked: object = None  # what check(loaded) returned (the algorithm's state it rebuilt, say)
    # listed(it): the listed batch of iteration `it` (read and checked now, once) and its rewind part
    # (None: written without one, format 3), or None when the manifest lists no batch of `it`.
    listed: Callable[[int], "tuple[Batch, ClosedPart | None] | None"] = lambda it: None


@dataclass(frozen=True)
class _Expect:
    """What a checkpoint must agree with (None: not checked, as doctor() reads a run it knows nothing of)."""

    run: str | None
    algorithm: str | None
    L: int | None
    M: int | None
    n: int | None
    b: float | None


def read_checkpoint(run_dir: Path, *, run: str, algorithm: str, L: int, M: int, n: int, b: float, key=FROM_RUN_DIR,
                    fallback: bool = False, check: Callable[[LoadedCheckpoint], object] | None = None) -> LoadedCheckpoint:
    """Read and check the run directory's whole checkpoint against the run (its id, algorithm, L, M,
    the task's n and cost bound b): every part's size and SHA-256, every array's dtype and shape, and
    the manifest's signature (key: the state key; default RUN_DIR/state.key where there is one; None:
    no key). CheckpointError names the file at fault (StateKeyError: the key file refused).

    fallback: the newest generation that is whole is loaded instead of refusing a damaged one: a part
    that fails its hash is read from its copy, and a generation that still fails (its manifest or
    state damaged, a part and its copy both) is skipped for the one before. `skipped` says what was
    not used and why; `path` which manifest was. Only when no generation is whole: CheckpointError,
    naming the newest's fault and listing the others' (its .skipped). check(loaded): called on each
    candidate (rebuild the algorithm's state there, consuming history()), its result kept as
    loaded.checked: a CheckpointError, ValueError or TypeError from it counts as damage (the last two
    blamed on the state's file)."""
    run_dir = Path(run_dir)
    _refuse_old(run_dir)
    key = _key(run_dir, key)
    expect = _Expect(run, algorithm, L, M, n, b)
    if not fallback:
        if not (run_dir / CHECKPOINT).is_file():
            raise _no_checkpoint(run_dir)
        loaded = _load_generation(run_dir, CHECKPOINT, key, expect, lenient=False)
        if check is not None:
            _run_check(check, loaded)
        return loaded
    return _newest_good(run_dir, key, expect, check)


def read_latest_good(run_dir: Path, *, run: str, algorithm: str, L: int, M: int, n: int, b: float, key=FROM_RUN_DIR,
                     check: Callable[[LoadedCheckpoint], object] | None = None) -> tuple[LoadedCheckpoint, list[Skipped]]:
    """read_checkpoint(..., fallback=True): the newest whole generation and what was skipped to reach it."""
    loaded = read_checkpoint(run_dir, run=run, algorithm=algorithm, L=L, M=M, n=n, b=b, key=key, fallback=True, check=check)
    return loaded, loaded.skipped


def _run_check(check, loaded: LoadedCheckpoint) -> None:
    try:
        loaded.checked = check(loaded)
    except CheckpointError:
        raise
    except (TypeError, ValueError) as e:
        raise CheckpointError(loaded.path.parent / loaded.manifest["state"]["arrays"]["file"], str(e)) from None


def _newest_good(run_dir: Path, key: StateKey | None, expect: _Expect, check) -> LoadedCheckpoint:
    if not any((run_dir / g).is_file() for g in GENERATIONS):
        raise _no_checkpoint(run_dir)
    skipped: list[Skipped] = []
    errors: list[CheckpointError] = []
    for g in GENERATIONS:
        try:
            loaded = _load_generation(run_dir, g, key, expect, lenient=True)
            if check is not None:
                _run_check(check, loaded)
        except CheckpointError as e:
            skipped.append(Skipped(e.path, e.reason, run_dir / g))
            errors.append(e)
            continue
        loaded.skipped[:0] = skipped
        return loaded
    older = "; ".join(f"{s.file}: {s.reason}" for s in skipped[1:])
    error = CheckpointError(errors[0].path, f"{errors[0].reason}; and no older checkpoint to fall back to: {older}")
    error.skipped = skipped
    raise error


def _load_generation(run_dir: Path, name: str, key: StateKey | None, expect: _Expect, lenient: bool) -> LoadedCheckpoint:
    path = run_dir / name
    body, raw = _read_manifest_file(path, key)
    for what, have, want in (("run", body["run"], expect.run), ("algorithm", body["algorithm"], expect.algorithm),
                             ("replay L", body["replay"]["L"], expect.L)):
        if want is not None and have != want:
            raise CheckpointError(path, f"{what} is {have!r}, the run's config.json says {want!r}")
    skipped: list[Skipped] | None = [] if lenient else None
    repairs: dict[str, str] = {}
    config_path = run_dir / CONFIG
    config_bytes = _read_part(run_dir, body["config"], path, skipped, repairs)
    try:
        config = json.loads(config_bytes)
    except ValueError as e:
        raise CheckpointError(config_path, f"not valid JSON ({e})") from None
    shape = {"M": expect.M, "n": expect.n, "b": expect.b}  # None: taken from the first batch, then held

    def batch(entry: dict) -> Batch:
        file = run_dir / entry["file"]
        arrays = read_npz(file, _read_part(run_dir, entry, path, skipped, repairs))
        it = arrays.pop("iteration", None)
        if it is None or it.dtype != np.int64 or it.shape != () or int(it) != entry["iteration"]:
            raise CheckpointError(file, f"does not hold the batch of iteration {entry['iteration']}")
        closed = ClosedPart.pop_from(arrays, arrays["costs"].shape[0] if "costs" in arrays else 0, file)
        try:
            out = Batch.from_arrays(arrays)
        except (TypeError, ValueError) as e:
            raise CheckpointError(file, str(e)) from None
        if closed is not None:
            rewind_parts[entry["iteration"]] = closed
        for k, v in (("M", out.M), ("n", out.n), ("b", out.b)):
            shape[k] = v if shape[k] is None else shape[k]
        if (out.M, out.n, out.b) != (shape["M"], shape["n"], shape["b"]):
            raise CheckpointError(file, f"a batch of M = {out.M}, n = {out.n}, b = {out.b}; the run has M = {shape['M']}, "
                                        f"n = {shape['n']}, b = {shape['b']}")
        return out

    entries = body["batches"]
    first = body["replay"]["from"]
    rewind_parts: dict[int, ClosedPart] = {}
    window = {e["iteration"]: batch(e) for e in entries if e["iteration"] >= first}
    by_it = {e["iteration"]: e for e in entries}

    def listed(it: int) -> tuple[Batch, ClosedPart | None] | None:
        if it in window:
            return window[it], rewind_parts.get(it)
        if it not in by_it:
            return None
        b = batch(by_it[it])
        return b, rewind_parts.pop(it, None)

    def history() -> Iterator[Batch]:
        if entries and entries[0]["iteration"] != 0:
            raise CheckpointError(path, f"the algorithm's state is rebuilt from every batch since iteration 0; "
                                        f"the oldest listed is {entries[0]['iteration']}")
        for e in entries:
            yield window[e["iteration"]] if e["iteration"] in window else batch(e)

    state_entry = body["state"]["arrays"]
    state_arrays = read_npz(run_dir / state_entry["file"], _read_part(run_dir, state_entry, path))
    run_state = _run_state_of(body["run_state"], path)
    store = _store_of(body, raw, name, key, repairs, path)
    return LoadedCheckpoint(body, path, list(window.values()), body["state"]["values"], state_arrays, run_state, store,
                            history, skipped if skipped is not None else [], config, listed=listed)


def _run_state_of(rs: dict, path: Path) -> dict:
    """The manifest's run_state (validated already) as the run takes it back."""
    from props.algorithms.base import float_from_data

    def opt(v, where):
        return None if v is None else float_from_data(v, where)

    try:
        return {
            "rejected": dict(rs["rejected"]), "lease_counts": dict(rs["lease_counts"]),
            "predicted": opt(rs["predicted"], "run_state.predicted"),
            "alpha_hints": tuple(opt(a, "run_state.alpha_hints") for a in rs["alpha_hints"]),
            "elapsed_s": float_from_data(rs["elapsed_s"], "run_state.elapsed_s"),
            "rev": int(rs.get("rev", 0)), "first_seen": dict(rs.get("first_seen", {})),
            "redone": int(rs.get("redone", 0)), "rewind_floor": int(rs.get("rewind_floor", 0)),
        }
    except ValueError as e:
        raise CheckpointError(path, str(e)) from None


def _store_of(body: dict, raw: bytes, name: str, key, repairs: dict, path: Path) -> "PartStore":
    """The parts a loaded generation holds, as the next save starts from (unchanged parts are not written again)."""
    state_entry = body["state"]["arrays"]
    batches = {e["iteration"]: Part(e["file"], e["sha256"], e["size"]) for e in body["batches"]}
    state = Part(state_entry["file"], state_entry["sha256"], state_entry["size"])
    return PartStore(
        batches=batches,
        config=Part(CONFIG, body["config"]["sha256"], body["config"]["size"]),
        state=state,
        last_good=body["iteration"],
        revisions={it: int(m.group(2)) for it, p in batches.items() if (m := _BATCH_FILE.fullmatch(p.file)) and m.group(2)},
        key=key,
        manifest=raw,
        manifest_name=name,
        named={p.file: p for p in batches.values()} | {state.file: state},
        repairs=repairs,
        manifest_stat=st if (st := _stat_of(path)) is not None and st[2] == len(raw) else None,
    )


def read_config(run_dir: Path, *, key=FROM_RUN_DIR) -> tuple[dict, list[Skipped]]:
    """config.json's content as the newest manifest that checks out names it (its SHA-256), read from
    its copy where config.json is damaged, and what was skipped; the run's settings for --resume
    before anything else is read. Without any checkpoint (a run stopped before its first), config.json
    as it is, nothing to check it against. CheckpointError when no manifest checks out or neither
    copy matches; FileNotFoundError when there is neither a checkpoint nor config.json."""
    run_dir = Path(run_dir)
    _refuse_old(run_dir)
    key = _key(run_dir, key)
    skipped: list[Skipped] = []
    for g in GENERATIONS:
        path = run_dir / g
        if not path.is_file():
            continue
        try:
            body, _ = _read_manifest_file(path, key)
            data = _read_part(run_dir, body["config"], path, skipped)
            config = json.loads(data)
        except CheckpointError as e:
            skipped.append(Skipped(e.path, e.reason, path))
            continue
        except ValueError as e:
            skipped.append(Skipped(run_dir / CONFIG, f"not valid JSON ({e})", path))
            continue
        return config, skipped
    if skipped:
        raise CheckpointError(skipped[0].file, skipped[0].reason + "".join(f"; and {s.file}: {s.reason}" for s in skipped[1:]))
    path = run_dir / CONFIG
    try:
        return json.loads(path.read_bytes()), []
    except ValueError as e:
        raise CheckpointError(path, f"not valid JSON ({e})") from None


# ---- doctor: what is intact, what --resume would use ------------------------------------------------------


CERTIFICATE = "certificate.json"  # written by coordinator/certification.py (not imported: heavy)
CERTIFICATE_BATCH = "certificate_batch.npz"
DOCTOR_OK, DOCTOR_RECOVERABLE, DOCTOR_NOT_A_RUN = 0, 1, 2  # and EXIT_DATAERR: no checkpoint loadable


@dataclass(frozen=True)
class FileReport:
    """One file of a run directory. status: "ok"; "damaged" (detail says how); "missing" (needed, not
    there); "absent" (optional, not written: a run not finished has no final_policy.json)."""

    file: str  # relative to the run directory (or the path of a key given from elsewhere)
    status: str
    detail: str = ""
    sha256: str | None = None
    size: int | None = None


@dataclass(frozen=True)
class GenerationReport:
    """One checkpoint generation. status: "intact"; "recoverable" (whole with the copies of damaged
    parts); "refused" (reason: the file at fault and why); "missing". parts: each file it names
    (and each copy), as found."""

    manifest: str
    status: str
    iteration: int | None = None
    finished: bool | None = None
    signed_by: str | None = None  # the key id that signed it; None: unsigned (or unreadable)
    version: int | None = None  # the manifest's format version (2 wrote no copies)
    reason: str = ""
    parts: tuple[FileReport, ...] = ()


@dataclass(frozen=True)
class DoctorReport:
    """doctor()'s findings, as plain data (to_dict) and text (render). resume: the manifest --resume
    would load (None: none is loadable), its iteration, whether that run finished (then there is
    nothing to resume), and what the resume would skip. exit_code: 0 every file there intact;
    1 something damaged or missing, and a checkpoint is loadable; 65 a checkpoint was written and
    none is loadable; 2 not a run directory."""

    run_dir: str
    files: tuple[FileReport, ...]
    generations: tuple[GenerationReport, ...]
    resume: str | None
    resume_iteration: int | None
    finished: bool
    skipped: tuple[str, ...]
    exit_code: int
    summary: str

    @property
    def problems(self) -> list[FileReport]:
        seen, out = set(), []
        for f in [*self.files, *(p for g in self.generations for p in g.parts)]:
            if f.status in ("damaged", "missing") and f.file not in seen:
                seen.add(f.file)
                out.append(f)
        return out

    def to_dict(self) -> dict:
        import dataclasses as _dc

        return _dc.asdict(self)

    def render(self) -> str:
        def row(f: FileReport) -> str:
            what = f.detail or (f"{f.size:,} bytes, sha256 {f.sha256[:12]}..." if f.sha256 else "")
            return f"  {f.status:<8} {f.file:<36} {what}".rstrip()

        lines = [f"run directory {self.run_dir}"]
        lines += [row(f) for f in self.files]
        for g in self.generations:
            head = g.manifest
            if g.iteration is not None:
                signed = f"signed by key {g.signed_by}" if g.signed_by else "unsigned"
                head += f" (iteration {g.iteration}{', finished' if g.finished else ''}, {signed})"
            head += f": {g.status}" + (f": {g.reason}" if g.reason else "")
            lines.append(head)
            ok = [p for p in g.parts if p.status == "ok"]
            lines += [row(p) for p in g.parts if p.status != "ok"]
            if ok:
                lines.append(f"  {'ok':<8} {len(ok)} part{'s' if len(ok) != 1 else ''} and copies as the manifest names them")
        lines += [f"  skips: {s}" for s in self.skipped]
        lines.append(f"{self.summary} (exit status {self.exit_code})")
        return "\n".join(lines)


def _file_report(run_dir: Path, name: str, entry: dict | None = None) -> FileReport:
    """A file as found; entry: the manifest's {sha256, size} it must match (None: only that it reads)."""
    path = run_dir / name
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return FileReport(name, "missing", "a manifest names it" if entry else "")
    except OSError as e:
        return FileReport(name, "damaged", f"cannot be read ({e.strerror})")
    digest = sha256(data)
    if entry is not None and len(data) != entry["size"]:
        return FileReport(name, "damaged", f"{len(data):,} bytes, the manifest says {entry['size']:,}: truncated or replaced",
                          digest, len(data))
    if entry is not None and digest != entry["sha256"]:
        return FileReport(name, "damaged", f"SHA-256 {digest[:16]}... differs from the manifest's {entry['sha256'][:16]}...",
                          digest, len(data))
    return FileReport(name, "ok", "", digest, len(data))


def _log_report(run_dir: Path, name: str) -> FileReport:
    path = run_dir / name
    try:
        lines = path.read_bytes().splitlines()
    except FileNotFoundError:
        return FileReport(name, "missing", "every run has one (written from the start)")
    except OSError as e:
        return FileReport(name, "damaged", f"cannot be read ({e.strerror})")
    torn, its = [], []
    for i, line in enumerate(lines):
        try:
            rec = json.loads(line)
            its.append(rec.get("iteration") if isinstance(rec, dict) else None)
        except ValueError:
            torn.append(i + 1)
    span = [i for i in its if isinstance(i, int)]
    count = len(lines) - len(torn)
    detail = f"{count} record{'s' if count != 1 else ''}" + (f", iterations {min(span)}-{max(span)}" if span and name == PROGRESS else "")
    if torn == [len(lines)]:  # only the last: a kill while appending, dropped on resume
        return FileReport(name, "ok", detail + ", its last line torn (a kill while writing; dropped on resume)")
    if torn:
        return FileReport(name, "damaged", detail + f"; lines {torn[:5]}{'...' if len(torn) > 5 else ''} are not JSON")
    return FileReport(name, "ok", detail)


def _final_report(run_dir: Path, name: str) -> FileReport:
    path = run_dir / name
    if not path.exists():
        return FileReport(name, "absent", "not written (written when the run finishes or is certified)")
    try:
        data = path.read_bytes()
        if name.endswith(".npz"):
            read_npz(path, data)
        elif not isinstance(json.loads(data), dict):
            raise ValueError("not a JSON object")
    except CheckpointError as e:
        return FileReport(name, "damaged", e.reason)
    except (OSError, ValueError) as e:
        return FileReport(name, "damaged", f"unreadable ({e})")
    return FileReport(name, "ok", "readable (no manifest vouches for it)", sha256(data), len(data))


def _doctor_key(run_dir: Path, key, files: list) -> tuple:
    """doctor's state key: the run directory's (FROM_RUN_DIR) or the one given, reported in `files`;
    (the key or None, why the run directory's was refused or None)."""
    if key is FROM_RUN_DIR:
        if not os.path.lexists(run_dir / STATE_KEY):
            files.append(FileReport(STATE_KEY, "absent", "no state key: checkpoints are not signed"))
            return None, None
        try:
            key = load_state_key(run_dir / STATE_KEY)
        except StateKeyError as e:
            files.append(FileReport(STATE_KEY, "damaged", e.reason))
            return None, e
        files.append(FileReport(STATE_KEY, "ok", f"{SIGNATURE_ALG} key id {key.id}, mode 0600 or narrower"))
    elif key is not None:
        files.append(FileReport(str(key.path), "ok", f"{SIGNATURE_ALG} key id {key.id} (given)"))
    return key, None


def _doctor_config(run_dir: Path, files: list):
    """config.json and its copy reported in `files`; the config of the first that parses (None: neither)."""
    config = None
    for name in (CONFIG, CONFIG_COPY):
        f = _file_report(run_dir, name)
        if f.status == "ok":
            try:
                parsed = json.loads((run_dir / name).read_bytes())
                config = config or (parsed.get("config") if isinstance(parsed, dict) else None)
            except (OSError, ValueError) as e:
                f = FileReport(name, "damaged", f"not valid JSON ({e})", f.sha256, f.size)
        files.append(f)
    return config


def _doctor_generation(run_dir: Path, g: str, key, key_error, expect, check) -> tuple:
    """One checkpoint generation examined: (its GenerationReport, the checkpoint when loadable, else
    what a resume passes over in it, or None for a second generation not written yet)."""
    path = run_dir / g
    if not path.exists():
        first = g == PREVIOUS and (run_dir / CHECKPOINT).exists()  # a second generation comes with the second checkpoint
        found = GenerationReport(g, "absent" if first else "missing", reason="not written yet" if first else "")
        return found, None, None if first else Skipped(path, "missing", path)
    try:
        if key_error is not None:
            raise CheckpointError(key_error.path, f"the state key is refused: {key_error.reason}")
        body, _ = _read_manifest_file(path, key)
    except CheckpointError as e:
        return GenerationReport(g, "refused", reason=f"{e.path}: {e.reason}"), None, Skipped(e.path, e.reason, path)
    parts = []
    for e in [body["config"], body["state"]["arrays"], *body["batches"]]:
        parts.append(_file_report(run_dir, e["file"], e))
        if has_copy(e["file"]):
            copy = _file_report(run_dir, copy_file(e["file"]), e)
            if copy.status == "missing" and body["version"] < 3:
                copy = FileReport(copy.file, "absent", "format 2 wrote no copies")
            parts.append(copy)
    base = dict(iteration=body["iteration"], finished=body["finished"], version=body["version"],
                signed_by=(body.get("signature") or {}).get("key_id"), parts=tuple(parts))
    try:
        loaded = _load_generation(run_dir, g, key, expect, lenient=True)
        if check is not None:
            _run_check(check, loaded)
    except CheckpointError as e:
        return GenerationReport(g, "refused", reason=f"{e.path}: {e.reason}", **base), None, Skipped(e.path, e.reason, path)
    return GenerationReport(g, "recoverable" if loaded.skipped else "intact", **base), loaded, None


def doctor(run_dir: Path, *, key=FROM_RUN_DIR, check: Callable[[LoadedCheckpoint], object] | None = None) -> DoctorReport:
    """What in the run directory is intact and what --resume could recover: config.json and its copy,
    the state key, each checkpoint generation with each part (and copy) against its hash, the logs,
    the final files and the certificate, and the generation read_checkpoint(fallback=True) would load.
    Reads only; never raises for what it finds (key, check: as read_checkpoint)."""
    run_dir = Path(run_dir)

    def report(files, gens, resume=None, finished=False, skipped=(), code=DOCTOR_OK, summary=""):
        return DoctorReport(str(run_dir), tuple(files), tuple(gens), resume.path.name if resume else None,
                            resume.manifest["iteration"] if resume else None, finished,
                            tuple(str(s) for s in skipped), code, summary)

    if not run_dir.is_dir():
        return report([], [], code=DOCTOR_NOT_A_RUN, summary=f"{run_dir}: no such directory")
    if not any((run_dir / n).exists() for n in (CONFIG, CONFIG_COPY, *GENERATIONS, OLD_CHECKPOINT)):
        return report([], [], code=DOCTOR_NOT_A_RUN, summary=f"{run_dir} is not a run directory of props-coord start "
                                                             f"(no {CONFIG}, no {CHECKPOINT})")
    files: list[FileReport] = []
    if (run_dir / OLD_CHECKPOINT).exists():
        files.append(FileReport(OLD_CHECKPOINT, "damaged", "checkpoint format 1 (a pickle) of an older version: never "
                                                           "loaded; start a new run in another directory"))
        return report(files, [], code=EXIT_DATAERR, summary="an older version's checkpoint: nothing this version can resume")
    key, key_error = _doctor_key(run_dir, key, files)
    config = _doctor_config(run_dir, files)
    files += [_log_report(run_dir, PROGRESS), _log_report(run_dir, EVENTS)]
    files += [_final_report(run_dir, n) for n in (FINAL, FINAL_BATCH, CERTIFICATE, CERTIFICATE_BATCH)]
    c = config if isinstance(config, dict) else {}

    def want(k, kind):
        return c.get(k) if isinstance(c.get(k), kind) and not isinstance(c.get(k), bool) else None

    expect = _Expect(want("run_id", str), want("algorithm", str), want("L", int), want("M", int), None, None)
    gens, resume, skipped = [], None, []  # skipped: what the resume passes over (all, when none is loadable)
    for g in GENERATIONS:
        examined, loaded, passed_over = _doctor_generation(run_dir, g, key, key_error, expect, check)
        gens.append(examined)
        if resume is None and loaded is not None:
            resume = loaded
            skipped += loaded.skipped
        elif resume is None and passed_over is not None:
            skipped.append(passed_over)
    if not any(g.version == 3 for g in gens):  # format 2 (or no manifest readable): no copy of config.json expected
        files = [FileReport(f.file, "absent", "format 2 wrote no copies") if f.file == CONFIG_COPY and f.status == "missing"
                 else f for f in files]
    problems = len({f.file for f in files if f.status in ("damaged", "missing")}
                   | {p.file for g in gens for p in g.parts if p.status != "ok"}
                   | {g.manifest for g in gens if g.status in ("refused", "missing")})
    found = f"{problems} problem{'s' if problems != 1 else ''} found; " if problems else ""
    if resume is None:
        if not any((run_dir / g).exists() for g in GENERATIONS):
            return report(files, gens, code=DOCTOR_RECOVERABLE if problems else DOCTOR_OK,
                          summary=f"{found}no checkpoint was written yet: nothing to resume; start the run again")
        return report(files, gens, skipped=skipped, code=EXIT_DATAERR,
                      summary=f"{found}no checkpoint is loadable: --resume would be refused (exit status 65)")
    finished = bool(resume.manifest["finished"])
    where = f"{resume.path.name}, iteration {resume.manifest['iteration']}"
    if finished:
        summary = f"the run finished ({where}): nothing to resume"
    else:
        summary = f"--resume would continue from {where}"
        if skipped:
            summary += f", skipping {len(skipped)} file{'s' if len(skipped) != 1 else ''}"
    return report(files, gens, resume, finished, skipped, DOCTOR_RECOVERABLE if problems else DOCTOR_OK, found + summary)
