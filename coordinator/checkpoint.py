"""The run directory: config, progress lines, checkpoints and the final policy, written atomically.

A checkpoint is written after every iteration with write-to-temp, fsync, rename, so a coordinator
killed at any instant leaves either the previous or the new checkpoint, never half of one. It is a
local pickle (algorithm states include pycma objects); it is never sent over the bus, and loading one
is as trusted as running this code: only resume run directories you wrote.
"""
from __future__ import annotations

import json
import os
import pickle
import tempfile
from pathlib import Path

CHECKPOINT = "checkpoint.pkl"
CONFIG = "config.json"
PROGRESS = "progress.jsonl"
EVENTS = "events.jsonl"
FINAL = "final_policy.json"
FINAL_BATCH = "final_batch.npz"
CHECKPOINT_FORMAT = 1


def atomic_write(path: Path, data: bytes) -> None:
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
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def save_checkpoint(run_dir: Path, state: dict) -> None:
    atomic_write(run_dir / CHECKPOINT, pickle.dumps({"format": CHECKPOINT_FORMAT, **state}, protocol=5))


def load_checkpoint(run_dir: Path) -> dict:
    path = Path(run_dir) / CHECKPOINT
    if not path.is_file():
        raise FileNotFoundError(f"--resume {run_dir}: no {CHECKPOINT} there; is it a run directory of props-coord start?")
    with open(path, "rb") as f:
        state = pickle.load(f)
    if state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: checkpoint format {state.get('format')!r}, this version reads {CHECKPOINT_FORMAT}")
    return state


def save_arrays(path: Path, **arrays) -> None:
    import io

    import numpy as np

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write(path, buf.getvalue())


def write_json(path: Path, obj: dict) -> None:
    atomic_write(path, (json.dumps(obj, indent=2, allow_nan=False) + "\n").encode())


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def append_line(path: Path, line: bytes) -> None:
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
    atomic_write(path, b"".join(k + b"\n" for k in kept))


def read_progress(run_dir: Path) -> list[dict]:
    path = Path(run_dir) / PROGRESS
    if not path.is_file():
        return []
    out = []
    for line in path.read_bytes().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            pass
    return out
