"""Flat tables of a run directory, as CSV or Parquet: its progress, its events and its samples.

    props-coord export RUN_DIR --format csv|parquet [--out DIR]      (default DIR: RUN_DIR/export)

Tables (columns: docs/run-directory.md, "Export"): progress, one row per iteration, nested keys
joined with '.' and the policy as policy.mu.<gain>, policy.sigma.<gain>; events, one row per event
with its detail as JSON; batches, one row per sample of each batch the checkpoint holds (iteration,
index, gains by name, cost, collided); certificate, one row per held-out sample, when certified.

A value the record lacks or holds as null is empty in CSV and null in Parquet. CSV floats are
written by repr (they read back to the same double); booleans as true/false. The batches are read
through coordinator.checkpoint's readers, every part checked against the manifest's SHA-256, and
never unpickled: a corrupt checkpoint is refused (CheckpointError) with the file named.
"""
from __future__ import annotations

import csv
import importlib.util
import json
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import checkpoint as ckpt
from .tensorboard import sigma_of

FORMATS = ("csv", "parquet")
INSTALL_HINT = "pip install 'props-zenoh[export]'"
CERTIFICATE_BATCH = "certificate_batch.npz"
FIRST = ("schema", "run", "iteration", "time")  # the columns every record starts with


class ExportError(ValueError):
    """An export that cannot be done as asked (a format, a missing package, not a run directory)."""


@dataclass(frozen=True)
class Table:
    """Columns by name, in order: lists of plain values (None, bool, int, float, str) or numpy arrays."""

    name: str
    columns: dict

    @property
    def rows(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0


def _flatten(prefix: str, value, out: dict) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}", v, out)
    elif isinstance(value, (list, tuple)):
        out[prefix] = json.dumps(value)
    else:
        out[prefix] = value


def flatten_progress(record: dict) -> dict:
    """One progress record as {column: value}; the policy as per-gain mu and sigma columns."""
    out: dict = {}
    for key, value in record.items():
        if key != "policy":
            _flatten(key, value, out)
    policy = record.get("policy")
    if policy:
        mu = np.asarray(policy["mu"], dtype=np.float64)
        names = policy.get("gain_names") or [f"x{i}" for i in range(len(mu))]
        for name, m, s in zip(names, mu.tolist(), sigma_of(policy["factor"]).tolist()):
            out[f"policy.mu.{name}"] = m
            out[f"policy.sigma.{name}"] = s
        if np.ndim(policy["factor"]) == 2:
            out["policy.factor"] = json.dumps(policy["factor"])
    return out


def _table(name: str, rows: list[dict]) -> Table:
    """Rows of {column: value} as columns: FIRST, then in order of first appearance; absent: None."""
    names = [c for c in FIRST if any(c in r for r in rows)]
    for r in rows:
        names += [c for c in r if c not in names]
    return Table(name, {c: [r.get(c) for r in rows] for c in names})


def progress_table(records: list[dict]) -> Table:
    return _table("progress", [flatten_progress(r) for r in records])


def events_table(records: list[dict]) -> Table:
    rows = [{**{k: v for k, v in r.items() if k != "detail"}, "detail": json.dumps(r.get("detail"))} for r in records]
    return _table("events", rows)


def gain_names(records: list[dict], n: int) -> list[str]:
    """The gains' names from the progress (the task need not be installed here), else x0, x1, ..."""
    names = records[-1]["policy"].get("gain_names") if records else None
    return list(names) if names and len(names) == n else [f"x{i}" for i in range(n)]


def _samples(iteration: np.ndarray, xi: list, costs: list, collided: list, names: list[str],
             lead: dict | None = None, extra: dict | None = None, index: np.ndarray | None = None) -> dict:
    """Columns of samples given as parts (one per batch or target): lead, iteration, index (default:
    0 .. n - 1 per part), gains by name, extra, cost, collided."""
    cols = dict(lead or {})
    cols["iteration"] = iteration
    cols["index"] = index if index is not None else np.concatenate([np.arange(len(c), dtype=np.int64) for c in costs])
    gains = np.concatenate(xi)
    taken = {*cols, *(extra or {}), "cost", "collided"}
    for j, name in enumerate(names):
        cols[f"gain.{name}" if name in taken else name] = gains[:, j]  # a gain named "cost" keeps both columns
    cols.update(extra or {})
    cols["cost"] = np.concatenate(costs)
    cols["collided"] = np.concatenate(collided)
    return cols


def batches_table(run_dir: Path, records: list[dict]) -> Table | None:
    """Every sample of the batches the checkpoint holds, read and checked as --resume reads them;
    None without a checkpoint (or without progress: no batch was ever complete)."""
    if not (run_dir / ckpt.CHECKPOINT).is_file() or not records:
        return None
    manifest = ckpt.read_manifest(run_dir)
    config = ckpt.read_json(run_dir / ckpt.CONFIG)["config"]
    last = records[-1]
    loaded = ckpt.read_checkpoint(run_dir, run=manifest["run"], algorithm=manifest["algorithm"], L=manifest["replay"]["L"],
                                  M=int(config["M"]), n=len(last["policy"]["mu"]), b=float(last["b"]))
    # Every batch listed: the window's, and before it those a rewind may return to with their windows
    # (coordinator/rewind.py; for CMA-ES every batch since 0).
    its = [e["iteration"] for e in manifest["batches"]]
    batches = [loaded.listed(it)[0] for it in its]
    if not batches:
        return None
    names = gain_names(records, batches[0].xi.shape[1])
    iteration = np.concatenate([np.full(len(b.costs), it, dtype=np.int64) for it, b in zip(its, batches)])
    return Table("batches", _samples(iteration, [b.xi for b in batches], [b.costs for b in batches],
                                     [b.collided for b in batches], names))


class _Target(NamedTuple):
    """One certified target's held-out samples in the order drawn: gains (K, n), seeds, costs,
    collided, iteration (its block's batch), index (within its block), recomputed (K,)."""

    target: str
    gains: np.ndarray
    seeds: np.ndarray
    costs: np.ndarray
    collided: np.ndarray
    iteration: np.ndarray
    index: np.ndarray
    recomputed: np.ndarray | None


def certificate_table(run_dir: Path, records: list[dict]) -> Table | None:
    """The held-out samples of the run's latest claim, one row per sample of each target in the order
    drawn, with its block: a sequential certification (--certify-until) draws blocks until its bounds
    prove the target, so the blocks a target used are its stopping time (certificate.json's
    `sequential` has the rule). None if the run was not certified."""
    path = run_dir / CERTIFICATE_BATCH
    if not path.is_file():
        return None
    arrays = ckpt.read_npz(path, path.read_bytes())
    cert = ckpt.read_json(run_dir / "certificate.json") if (run_dir / "certificate.json").is_file() else {}
    iteration_of = {t["target"]: int(t["iteration"]) for t in cert.get("targets", [])}
    first = (cert.get("seeds") or {}).get("first_iteration")  # block k of the ledger is batch first + k
    stored = sorted({k.rsplit("_", 1)[0] for k in arrays})
    targets = [t for t in iteration_of if t in stored] + [t for t in stored if t not in iteration_of]  # as certified
    parts = []
    for t in targets:
        try:
            gains, seeds, costs, collided = (arrays[f"{t}_{k}"] for k in ("gains", "seeds", "costs", "collided"))
        except KeyError as e:
            raise ckpt.CheckpointError(path, f"target {t!r} lacks its array {e.args[0]!r}") from None
        K = len(costs)
        # Samples files since the ledger keep each sample's block and index; an older one was one block.
        iteration = arrays.get(f"{t}_iteration", np.full(K, iteration_of.get(t, -1), dtype=np.int64))
        index = arrays.get(f"{t}_index", np.arange(K, dtype=np.int64))
        part = _Target(t, gains, seeds, costs, collided, iteration.astype(np.int64), index.astype(np.int64),
                       arrays.get(f"{t}_recomputed"))
        if part.gains.ndim != 2 or any(len(a) != K for a in (gains, seeds, collided, part.iteration, part.index)) or (
                part.recomputed is not None and len(part.recomputed) != K):
            raise ckpt.CheckpointError(path, f"target {t!r}: its arrays are not one row per sample")
        parts.append(part)
    if not parts:
        return None
    iteration = np.concatenate([p.iteration for p in parts])
    extra = {"seed": np.concatenate([p.seeds for p in parts])}
    if all(p.recomputed is not None for p in parts):
        extra["recomputed"] = np.concatenate([p.recomputed for p in parts]).astype(bool)
    lead = {"target": [p.target for p in parts for _ in range(len(p.costs))]}
    if first is not None:
        lead["block"] = iteration - int(first)
    return Table("certificate", _samples(iteration, [p.gains for p in parts], [p.costs for p in parts],
                                         [p.collided for p in parts], gain_names(records, parts[0].gains.shape[1]),
                                         lead=lead, extra=extra, index=np.concatenate([p.index for p in parts])))


def tables(run_dir: Path) -> list[Table]:
    """The run directory's tables: progress and events always, batches and certificate when there."""
    run_dir = Path(run_dir)
    if not (run_dir / ckpt.CONFIG).is_file():
        raise ExportError(f"{run_dir} is not a run directory of props-coord start (no {ckpt.CONFIG})")
    progress = ckpt.read_progress(run_dir)
    out = [progress_table(progress), events_table(ckpt.read_jsonl(run_dir / ckpt.EVENTS))]
    for make in (batches_table, certificate_table):
        t = make(run_dir, progress)
        if t is not None:
            out.append(t)
    return out


# ---- writers ---------------------------------------------------------------------------------------


def _csv_value(v) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def write_csv(table: Table, path: Path) -> None:
    cols = [c.tolist() if isinstance(c, np.ndarray) else c for c in table.columns.values()]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(table.columns)
        for row in zip(*cols):
            w.writerow([_csv_value(v) for v in row])


def _arrow_column(values):
    """One column as a typed pyarrow array: bool, int64, float64 (ints among floats are floats) or string."""
    import pyarrow as pa

    if isinstance(values, np.ndarray):
        return pa.array(values)
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return pa.array(values, pa.bool_())
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.array(values, pa.int64())
    if present and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return pa.array([None if v is None else float(v) for v in values], pa.float64())
    return pa.array([None if v is None else v if isinstance(v, str) else json.dumps(v) for v in values], pa.string())


def write_parquet(table: Table, path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({name: _arrow_column(col) for name, col in table.columns.items()}), path)


def export(run_dir: Path, out_dir: Path, fmt: str = "csv") -> list[tuple[Path, int]]:
    """Write the run directory's tables to out_dir as <table>.<fmt>; [(path, rows)] written."""
    if fmt not in FORMATS:
        raise ExportError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if fmt == "parquet" and importlib.util.find_spec("pyarrow") is None:
        raise ExportError(f"--format parquet needs the pyarrow package: {INSTALL_HINT}")
    found = tables(run_dir)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write = write_csv if fmt == "csv" else write_parquet
    written = []
    for t in found:
        path = out_dir / f"{t.name}.{fmt}"
        write(t, path)
        written.append((path, t.rows))
    return written
