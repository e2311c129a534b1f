"""The run directory of one run: created once, checkpointed at most every checkpoint_seconds (and at
a catch, a stop, the end), restored on --resume.

Plain data with a hash per part (coordinator/checkpoint.py, docs/run-directory.md); nothing read
from it is ever executed, and anything in it that is not exactly what was written is refused
naming the file.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from props.replay import Replay

from . import checkpoint as ckpt
from . import rewind
from .config import RunConfig


@dataclass(frozen=True)
class Restored:
    """What a checkpoint gives back: where the run was, and its counters."""

    iteration: int
    alg_state: object
    replay: Replay
    rejected: Counter
    lease_counts: Counter
    predicted: float | None
    alpha_hints: tuple
    elapsed_s: float
    generation: str = ckpt.CHECKPOINT  # the manifest resumed from (checkpoint.prev.json after a fallback)
    skipped: tuple[str, ...] = ()  # what a damaged newest checkpoint made the resume skip, and why
    rev: int = 0  # the run's revision (its rewinds)
    first_seen: dict | None = None  # each worker's first iteration with an accepted sample
    redone: int = 0  # iterations drawn again by rewinds (the redo budget spent)
    kept: tuple = ()  # rewind.Closed: the closed batches a rewind may return to, oldest first
    rewind_floor: int = 0  # no rewind returns before it


class RunDir:
    def __init__(self, config: RunConfig, task, alg) -> None:
        self.config, self.task, self.alg = config, task, alg
        self.path = Path(config.run_dir)
        self.parts = ckpt.PartStore()

    def create(self) -> None:
        """A new run's directory: its config and empty logs; refused where a run already is."""
        if ckpt.has_checkpoint(self.path):  # any generation: a run whose newest checkpoint is gone is still there
            older = " (written by an older version, which this one does not load)" if (
                self.path / ckpt.OLD_CHECKPOINT).exists() else ""
            raise FileExistsError(
                f"run directory {self.path} already holds a run{older}; continue it with --resume {self.path} "
                "or choose another --run-dir"
            )
        with ckpt.writing(self.path, self.path, None):
            self.path.mkdir(parents=True, exist_ok=True)
        # The manifest is signed (HMAC-SHA-256) with the run's state key, made here (mode 0600) unless
        # one is there: a checkpoint rewritten and re-hashed without it is refused (docs/run-directory.md).
        self.parts.key = ckpt.state_key(self.path, self.config.state_key or None, create=True)
        self.write_config(self.config)
        for name in (ckpt.PROGRESS, ckpt.EVENTS):
            with ckpt.writing(self.path, self.path / name, None):
                (self.path / name).write_bytes(b"")

    def write_config(self, config: RunConfig) -> None:
        self.config = config
        ckpt.write_config(self.path, self.parts, {"config": config.to_dict(), "task_spec": self.task.spec})

    def load(self, run: str) -> Restored:
        """The run as its newest whole checkpoint left it: a damaged newest generation (a truncated
        manifest, a part that fails its hash) is skipped for the one before, and `skipped` says what
        and why (the run is deterministic: resuming an iteration earlier gives the same result).
        CheckpointError (naming the file) when no generation is whole; nothing read is ever executed."""
        cfg, task, alg = self.config, self.task, self.alg
        if not ckpt.has_checkpoint(self.path) and cfg.batch_seconds and (self.path / ckpt.CONFIG).is_file():
            raise FileNotFoundError(
                f"--resume {self.path}: the run was stopped while it sized its batch (--batch-seconds), before its "
                f"first checkpoint: nothing to resume; start it again with props-coord start --run-dir {self.path}")

        def rebuild(loaded):
            state = alg.state_from_data(loaded.state_values, loaded.state_arrays,
                                        loaded.history() if alg.needs_history else ())
            if state.iteration != loaded.manifest["iteration"]:
                raise ValueError(f"the state is of iteration {state.iteration}, the manifest's {loaded.manifest['iteration']}")
            if alg.plan(state).n != task.n:
                raise ValueError(f"the state's policy has n = {alg.plan(state).n}, the task {task.n}")
            return state, self._kept(loaded)

        key = ckpt.state_key(self.path, cfg.state_key) if cfg.state_key else ckpt.FROM_RUN_DIR
        loaded = ckpt.read_checkpoint(self.path, run=run, algorithm=cfg.algorithm, L=cfg.L, M=cfg.M, n=task.n,
                                      b=float(task.cost_bound), fallback=True, check=rebuild, key=key)
        manifest = loaded.manifest
        if manifest["finished"]:
            raise ValueError(f"--resume {self.path}: this run already finished (see {ckpt.FINAL}); start a new run instead")
        saved = loaded.config
        if saved is None:
            config_path = self.path / ckpt.CONFIG
            try:
                saved = ckpt.read_json(config_path)
            except (OSError, ValueError) as e:
                raise ckpt.CheckpointError(config_path, f"unreadable ({e})") from None
        if not isinstance(saved, dict) or saved.get("task_spec") != task.spec:
            raise ValueError(f"--resume {self.path}: the task spec differs from the one the run started with")
        self.parts = loaded.store
        ckpt.truncate_progress(self.path / ckpt.PROGRESS, manifest["iteration"])
        ckpt.drop_torn_line(self.path / ckpt.EVENTS)
        rs = loaded.run_state
        state, kept = loaded.checked
        return Restored(manifest["iteration"], state, Replay(cfg.L, tuple(loaded.window)), Counter(rs["rejected"]),
                        Counter(rs["lease_counts"]), rs["predicted"], rs["alpha_hints"], rs["elapsed_s"],
                        loaded.path.name, tuple(str(x) for x in loaded.skipped), rs["rev"], dict(rs["first_seen"]), rs["redone"],
                        kept, rs["rewind_floor"])

    def _kept(self, loaded: ckpt.LoadedCheckpoint) -> tuple:
        """The closed batches a rewind may return to, as the checkpoint keeps them (format 4): each
        listed batch from the rewind floor on with its rewind part, the state that drew it rebuilt
        and checked against the batch's plan, and the window before it (all of it listed). None for
        an algorithm that rebuilds its state from every batch (CMA-ES), or a format-3 checkpoint."""
        if self.alg.needs_history:
            return ()
        L, floor, end = self.config.L, loaded.run_state["rewind_floor"], loaded.manifest["iteration"] + int(loaded.manifest["finished"])
        batches, kept = {}, []
        for it in range(end - 1, -1, -1):  # newest first, down to the first batch not listed
            got = loaded.listed(it)
            if got is None:
                break
            batches[it] = got
        for it in sorted(batches, reverse=True):  # newest first: the kept batches end with the newest, no gap
            batch, part = batches[it]
            before = range(max(0, it - L), it)
            if part is None or it < floor or any(j not in batches for j in before):
                break
            file = loaded.path.parent / next(e["file"] for e in loaded.manifest["batches"] if e["iteration"] == it)
            try:
                state = self.alg.state_from_data(part.state_values, part.state_arrays)
            except (TypeError, ValueError) as e:
                raise ckpt.CheckpointError(file, f"its rewind part's state: {e}") from None
            if not self.alg.plan(state).draws_as(batch.plan):
                raise ckpt.CheckpointError(file, "its rewind part's state does not draw the batch's plan")
            kept.append(rewind.Closed(it, state, part.predicted, part.alpha_hints, Replay(L, tuple(batches[j][0] for j in before)),
                                      batch, part.source.copy(), part.names, part.wall))
        return tuple(reversed(kept))

    def save(self, run: str, iteration: int, alg_state, replay: Replay, run_state: dict, finished: bool = False,
             kept: dict | None = None) -> None:
        """A checkpoint of `iteration` (its state, and the replay of the iterations just before it and,
        finished, this one's); run_state: the counters Restored gives back. kept (rewind.History.kept):
        the closed batches a rewind may return to; each batch file written now holds its rewind part,
        and the manifest goes on listing the kept batches and the windows before them."""
        values, arrays = self.alg.state_to_data(alg_state)
        end = iteration + int(finished)
        window = dict(zip(range(end - len(replay), end), replay.batches))
        kept = {} if self.alg.needs_history else (kept or {})
        listed_from = max(0, min(kept) - replay.L) if kept else None
        before = self._missing(kept, listed_from, window)
        # Each batch file written now holds its rewind part if a rewind may return to it: those of
        # the window, and those that left it since the last save (checkpoint_seconds apart, more
        # than L iterations may pass), else a resumed run could not rewind where this one could.
        closed = {it: self._closed_part(kept[it]) for it in (*before, *window) if it in kept and it not in self.parts.batches}
        ckpt.save_checkpoint(self.path, self.parts, ckpt.Checkpoint(
            run=run, algorithm=self.config.algorithm, iteration=iteration, finished=finished,
            L=replay.L, window=window, keep_history=self.alg.needs_history, state_values=values, state_arrays=arrays,
            run_state=run_state, closed=closed, listed_from=listed_from, before=before,
        ))

    def _missing(self, kept: dict, listed_from: int | None, window: dict) -> dict:
        """Batches before the window that the kept batches' windows need and the disk lacks: a window
        patched past a liar (recompute_window) gets new revisions of its batches, and those that left
        the window before the next save are written from here (the kept batch's `before`)."""
        if listed_from is None or not window:
            return {}
        gaps = [it for it in range(listed_from, min(window)) if it not in self.parts.batches]
        if not gaps:
            return {}
        known = {}
        for c in kept.values():
            known.update(zip(range(c.it - len(c.before), c.it), c.before.batches))
        return {it: known[it] for it in gaps if it in known}

    def _closed_part(self, c: rewind.Closed) -> ckpt.ClosedPart:
        values, arrays = self.alg.state_to_data(c.alg_state)
        return ckpt.ClosedPart(c.source.copy(), tuple(c.names), values, arrays, c.predicted, tuple(c.alpha_hints), c.wall)

    def revise(self, it: int) -> None:
        """Batch `it` changed (an audit recomputed it): its file gets a new revision at the next save."""
        self.parts.revise(it)
