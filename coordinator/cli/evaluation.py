"""`props-coord evaluate` and `follow`: the paper's comparison as a campaign of runs on one bus, and a
worker for such a campaign on another host."""
from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import typer

from ..display import bound_text
from . import options as o
from .common import app, console, fail, given, need_tensorboard, refusals, stop_on_sigterm, tensorboard_log

# The options of `evaluate` that are EvalConfig settings, and those that are BusConfig's, by the name of both.
EVAL_SETTINGS = ("task", "trials", "test_contexts", "algorithms", "max_iterations", "M", "L", "delta", "seed")
BUS_SETTINGS = ("listen", "connect", "zenoh_config", "worker_zenoh_config", "local_workers")


@app.command(cls=o.renamed("evaluate"))
def evaluate(
    task: o.Task = None, trials: o.Trials = None, test_contexts: o.TestContexts = None, algorithms: o.Algorithms = None,
    max_iterations: o.TrainingIterations = None, M: o.M = None, L: o.L = None, delta: o.Delta = None, seed: o.EvalSeed = None,
    eval_dir: o.EvalDir = None, hyperparameters: o.Hyperparameters = None, listen: o.Listen = None, connect: o.Connect = None,
    zenoh_config: o.ZenohConfig = None, worker_zenoh_config: o.WorkerZenohConfig = None, local_workers: o.LocalWorkers = None,
    report_only: o.ReportOnly = False, tensorboard: o.TensorBoard = None, tensorboard_figures_every: o.FiguresEvery = 10,
) -> None:
    """Reproduce the paper's comparison: T training trials of every algorithm on common sample seeds,
    every final policy on K common test contexts, then Table I (matched-pair CIs of PROPS minus each
    baseline, Holm-corrected), Table II (collision probabilities, Clopper-Pearson), how often the
    predicted bound was exceeded, the figures and report.md in the evaluation directory.

    All runs go through the workers on one bus. Interrupt it at any time and run the same command
    again: completed runs are skipped and an interrupted one resumes from its checkpoint. Workers on
    other hosts: props-coord follow --connect ROUTER --prefix <eval id> (printed at the start).
    """
    out = eval_dir or Path("runs") / f"evaluate-{task or 'car'}"
    need_tensorboard(tensorboard)
    if report_only:
        return report(out)
    ec, bus_config = open_evaluation(out, given(locals(), *EVAL_SETTINGS), hyperparameters, given(locals(), *BUS_SETTINGS))
    t0 = time.monotonic()
    outcome = run_evaluation(ec, out, bus_config, tensorboard, tensorboard_figures_every)
    if not outcome["complete"]:
        console.print(f"[yellow]interrupted[/] after {time.monotonic() - t0:.0f}s; continue with the same command (--eval-dir {out})")
        raise typer.Exit(130)
    say_results(outcome, out, time.monotonic() - t0)


def report(out: Path) -> None:
    from ..evaluation import evaluate as ev

    try:
        ev.analyze(out)
    except (ev.EvalError, FileNotFoundError) as e:
        fail(str(e))
    console.print(f"wrote {out / 'report.md'}")


def open_evaluation(out: Path, settings: dict, hyperparameters: Path | None, bus_settings: dict):
    """The evaluation in `out` (continued, or new and written there) and the bus its runs use; a
    refused setting ends the command."""
    from ..config import ConfigError
    from ..evaluation import evaluate as ev
    from ..evaluation.campaign import BusConfig

    try:
        return ev.prepare(out, settings, hyperparameters), BusConfig.from_options({"listen": (), **bus_settings})
    except (ev.EvalError, ConfigError, FileNotFoundError) as e:
        fail(str(e))


def run_evaluation(ec, out: Path, bus_config, tensorboard: Path | None, figures_every: int) -> dict:
    """Every run of the evaluation with a progress bar (and TensorBoard, one directory per training
    run); Ctrl-C or SIGTERM stop it at the next run."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from ..evaluation import evaluate as ev

    trained = {c.run_id: Path(c.run_dir) for c in (ev.training_config(ec, out, alg, t) for kind, alg, t in ev.run_plan(ec) if kind == "train")}
    board = tensorboard_log(tensorboard, figures_every, trained.get)
    console.print(f"evaluation [bold]{ec.eval_id}[/] in {out}: {ec.task}, {ec.trials} trials x {len(ec.algorithms)} algorithms "
                  f"x {ec.max_iterations} iterations, K = {ec.test_contexts}; workers on other hosts: "
                  f"props-coord follow --connect ROUTER --prefix {ec.eval_id}")
    stop, outcome = threading.Event(), {"complete": False}
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("runs"), TimeElapsedColumn(),
                  TextColumn("{task.fields[detail]}"), console=console, transient=False) as bar:
        job = bar.add_task(f"{ec.task}", total=len(ev.run_plan(ec)), detail="starting workers")
        label = {"text": ""}

        def on_run(done, total, text, state):
            label["text"] = text
            what = "skipped: done" if state == "done" else "resumed" if state == "partial" else "running"
            bar.update(job, completed=done, detail="all runs done; statistics, figures, report" if done == total else f"{text} ({what})")

        def on_progress(record):
            bound = bound_text(record["bound"]["cost"], record.get("b", float("inf")), why=False)
            bar.update(job, detail=f"{label['text']}: iteration {record['iteration'] + 1}, cost {record['cost']['mean']:.4g}, bound {bound}")
            if board is not None:
                board(record)

        try:
            with refusals(), stop_on_sigterm(stop):
                outcome = ev.evaluate(ec, out, bus_config, stop=stop, on_run=on_run, on_progress=on_progress)
        except KeyboardInterrupt:
            stop.set()
        finally:
            if board is not None:
                board.close(finished=outcome["complete"])
    return outcome


def say_results(outcome: dict, out: Path, wall_s: float) -> None:
    res = outcome["results"]
    console.print(f"[bold green]done[/] in {wall_s:.0f}s ({outcome['computed']} runs computed, {outcome['skipped']} skipped). Report: {out / 'report.md'}")
    for row in res["table2"]:
        console.print(f"  {row['algorithm']:>6}: test cost {res['algorithms'][row['algorithm']]['test_cost_mean']:.4g}, "
                      f"collision probability {100 * row['rate']:.1f}% [{100 * row['ci'][0]:.1f}%, {100 * row['ci'][1]:.1f}%]")


@app.command()
def follow(connect: o.Connect = None, prefix: o.Prefix = "ev", procs: o.Procs = 1, zenoh_config: o.ZenohConfig = None) -> None:
    """A worker for a sequence of runs (an evaluation): serve each run whose id starts with --prefix,
    one after another, until interrupted."""
    from protocol import bus
    from rollout_worker.worker import WorkerConfig

    from ..config import ConfigError, check_endpoints
    from ..evaluation.campaign import start_followers, stop_followers

    try:
        check_endpoints("--connect", connect or ())
    except ConfigError as e:
        fail(str(e))
    followers = start_followers(WorkerConfig(connect=tuple(connect or [bus.DEFAULT_LISTEN]), zenoh_config=zenoh_config or ""),
                                prefix, procs, logging.INFO)
    try:
        for p in followers:
            p.join()
    except KeyboardInterrupt:
        pass
    finally:
        stop_followers(followers)
