"""`props-coord ls`, `plot` and `export`: run directories on disk (docs/run-directory.md)."""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape

from ..display import bound_text
from . import options as o
from .common import CONFIG, app, console, fail, is_run_dir, need_run_dir

@app.command("ls")
def ls(
    directory: Annotated[Path, typer.Argument(metavar="DIR", help="Where the runs are: a folder of run directories, or one run directory.")] = Path("runs"),
    as_json: o.Json = False,
) -> None:
    """List the runs on disk: run id, task, algorithm, iterations done, status (finished, resumable
    or damaged, and why), the best in-run bound on cost and whether a held-out certificate was
    written. Reads the run directories and their checkpoint manifests; changes nothing."""
    if not directory.is_dir():
        fail(f"{directory}: no such directory (props-coord start writes its runs to runs/, or to --run-dir)")
    dirs = [directory] if is_run_dir(directory) else sorted(d for d in directory.iterdir() if d.is_dir() and is_run_dir(d))
    rows = [describe_run(d) for d in dirs]
    if as_json:
        for row in rows:
            print(json.dumps(row))
        return
    if not rows:
        console.print(f"no runs in {directory} (a run directory holds a {CONFIG})", soft_wrap=True, highlight=False)
        return
    console.print(runs_table(rows), soft_wrap=True, highlight=False, markup=False)


def describe_run(run_dir: Path) -> dict:
    """One run directory as ls shows it. status: 'finished' (the stopping rule fired), 'resumable'
    (a checkpoint --resume continues from) or 'damaged' (none it can: `why` says what is wrong)."""
    from .. import checkpoint as ckpt

    row = {"dir": str(run_dir), "run": run_dir.name, "task": None, "algorithm": None, "iterations": 0, "status": "damaged",
           "why": "", "best_bound": None, "b": None, "certificate": (run_dir / "certificate.json").is_file()}
    try:
        config = ckpt.read_json(run_dir / ckpt.CONFIG)["config"]
        row.update(run=config["run_id"], task=config["task"], algorithm=config["algorithm"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        row["why"] = f"{ckpt.CONFIG} unreadable ({type(e).__name__}: {e})"
        return row
    progress = ckpt.read_progress(run_dir)
    row["iterations"] = len(progress)
    bounds = [r["bound"]["cost"] for r in progress if isinstance((r.get("bound") or {}).get("cost"), (int, float))]
    finite = [b for b in bounds if math.isfinite(b)]
    row["best_bound"], row["b"] = (min(finite) if finite else None), (progress[-1].get("b") if progress else None)
    try:
        manifest = ckpt.read_manifest(run_dir)
    except FileNotFoundError:
        row["why"] = f"no {ckpt.CHECKPOINT}: killed before its first checkpoint; start it again"
        return row
    except ckpt.CheckpointError as e:
        row["why"] = str(e)
        return row
    finished = bool(manifest["finished"])
    row["status"] = "finished" if finished else "resumable"
    row["iterations"] = manifest["iteration"] + 1 if finished else manifest["iteration"]
    return row


def runs_table(rows: list[dict]) -> str:
    head = ("run", "task", "algorithm", "iterations", "status", "best bound", "certificate")
    cells = [head] + [(r["run"], r["task"] or "?", r["algorithm"] or "?", str(r["iterations"]), r["status"],
                       bound_text(r["best_bound"], r["b"] if r["b"] is not None else float("inf"), why=False) if r["best_bound"] is not None else "-",
                       "yes" if r["certificate"] else "no") for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(head))]
    lines = ["  ".join(c[i].ljust(widths[i]) for i in range(len(head))).rstrip() for c in cells]
    lines += [f"{r['dir']}: damaged: {r['why']}" for r in rows if r["status"] == "damaged"]
    return "\n".join(lines)


@app.command()
def plot(
    run_dir: o.RunDir,
    out: Annotated[Optional[Path], typer.Option(metavar="DIR", help="Folder for the PNGs (default: the run directory).")] = None,
    rollouts: Annotated[int, typer.Option(metavar="N", help="Rollouts drawn in each trajectory figure.")] = 60,
) -> None:
    """Draw a run: convergence of cost, collisions and both PAC bounds, and the rollouts of its
    first and last policy on the task's static obstacle set (collided ones in red)."""
    need_run_dir(run_dir)
    from ..plots import plot_convergence, plot_trajectories

    out = out or run_dir
    out.mkdir(parents=True, exist_ok=True)
    try:
        paths = [plot_convergence(run_dir, out / "convergence.png")]
    except (ValueError, FileNotFoundError) as e:
        fail(str(e))
    try:
        paths += plot_trajectories(run_dir, out, rollouts)
    except ValueError as e:  # a task without trajectories (the synthetic quadratic)
        console.print(f"[yellow]no trajectory figures:[/] {escape(str(e))}")
    for p in paths:
        console.print(f"wrote {p}")


@app.command()
def export(
    run_dir: o.RunDir,
    fmt: Annotated[str, typer.Option("--format", metavar="csv|parquet", help="Table format; parquet needs pip install 'props-zenoh[export]'.")] = "csv",
    out: Annotated[Optional[Path], typer.Option(metavar="DIR", help="Folder for the tables (default: RUN_DIR/export).")] = None,
) -> None:
    """Flatten a run into tables: progress (one row per iteration), events (one per event), the
    checkpoint's batches and the certificate's held-out samples (one row per sample); columns in
    docs/run-directory.md."""
    from ..checkpoint import CheckpointError
    from ..export import ExportError
    from ..export import export as write_tables

    try:
        written = write_tables(run_dir, out or run_dir / "export", fmt)
    except CheckpointError as e:
        fail(str(e), CheckpointError.exit_code)
    except (ExportError, FileNotFoundError) as e:
        fail(str(e))
    for path, rows in written:
        console.print(f"wrote {path} ({rows} rows)", soft_wrap=True, highlight=False)


@app.command()
def doctor(run_dir: o.RunDir, as_json: o.Json = False) -> None:
    """What in a run directory is intact and what --resume would recover: config.json and its copy,
    the state key, each checkpoint generation part by part against its SHA-256, the logs, the final
    files and the certificate. Reads only. Exit 0: intact; 1: damaged but resumable (from the
    generation named); 65: no generation loadable; 2: not a run directory."""
    from .. import checkpoint as ckpt

    report = ckpt.doctor(run_dir)
    if as_json:
        print(json.dumps(report.to_dict()))
    else:
        console.print(escape(report.render()), soft_wrap=True, highlight=False)
    raise typer.Exit(report.exit_code)
