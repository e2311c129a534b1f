"""`props-coord`: run PROPS (or a baseline) over Zenoh, and watch or query runs on the bus."""
from __future__ import annotations

import gc
import json
import logging
import os
import signal
import threading
import time
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

from protocol import bus, keys
from protocol.records import decode_record

from .config import ConfigError, RunConfig, load_toml

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="PROPS: PAC Robust Policy Search on a Zenoh bus. `props-coord start` runs the car scenario "
    "to its stopping rule with an embedded router and one local worker per core.",
)
console = Console()

ConnectOpt = Annotated[
    list[str],
    typer.Option("--connect", "-c", help="Router endpoint(s) to join as a client, e.g. tcp/10.0.0.5:7447 (repeatable)."),
]


@app.callback()
def main(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug messages.")] = False) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")


def _fail(message: str, code: int = 2):
    console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code)


@app.command()
def start(
    task: Annotated[Optional[str], typer.Option(help="Scenario: car | quadrotor | quadratic.")] = None,
    algorithm: Annotated[Optional[str], typer.Option("--algorithm", "-a", help="props | rwr | reps | pgpe | lsfd | cmaes.")] = None,
    M: Annotated[Optional[int], typer.Option("-M", help="Samples per batch (paper: 300).")] = None,
    L: Annotated[Optional[int], typer.Option("-L", help="Batches kept in the replay (paper: 20).")] = None,
    delta: Annotated[Optional[float], typer.Option(help="The bound holds with probability >= 1 - delta (paper: 0.05).")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Seed root: fixes every batch, whatever the workers.")] = None,
    bound_threshold: Annotated[Optional[float], typer.Option(help="Stop once the PAC bound on cost is at or below this.")] = None,
    collision_threshold: Annotated[Optional[float], typer.Option(help="Also stop once the PAC bound on P(collision) is at or below this.")] = None,
    max_iterations: Annotated[Optional[int], typer.Option(help="Stop after this many batches.")] = None,
    run_id: Annotated[Optional[str], typer.Option(help="Run id (key chunk on the bus); default <task>-<random>.")] = None,
    run_dir: Annotated[Optional[str], typer.Option(help="Run directory; default runs/<run id>.")] = None,
    listen: Annotated[Optional[list[str]], typer.Option("--listen", "-l", help="Endpoint(s) of the embedded router (default: the --zenoh-config file's, else tcp/127.0.0.1:7447; tcp/0.0.0.0:7447 for other hosts).")] = None,
    connect: ConnectOpt = [],
    zenoh_config: Annotated[Optional[str], typer.Option(help="Zenoh config file (TLS, access control; see deploy/).")] = None,
    worker_zenoh_config: Annotated[Optional[str], typer.Option(help="Zenoh config file of the local workers (their certificate, with a secure profile).")] = None,
    local_workers: Annotated[Optional[int], typer.Option(help="Worker processes on this machine (default: one per core; 0 for remote workers only).")] = None,
    config: Annotated[Optional[Path], typer.Option("--config", help="TOML file of settings (command-line options win).")] = None,
    resume: Annotated[Optional[Path], typer.Option(help="Continue the run in this directory from its last checkpoint.")] = None,
    display: Annotated[bool, typer.Option(help="Live progress table (--no-display: one JSON line per iteration).")] = True,
) -> None:
    """Run policy search to its stopping rule: PAC bound <= --bound-threshold, or --max-iterations.

    Publishes the policy, leases sample indices to workers, keeps the replay of the last L batches,
    certifies each policy with the PAC bound, writes progress, checkpoints and the final policy to
    the run directory. Kill it at any time and continue with --resume RUN_DIR.
    """
    from . import app as runner
    from .display import RunDisplay

    try:
        values: dict = {}
        if resume is not None:
            from . import checkpoint as ckpt

            path = resume / ckpt.CONFIG
            if not path.is_file():
                _fail(f"--resume {resume}: no {ckpt.CONFIG}; is it a run directory of props-coord start?")
            values = ckpt.read_json(path)["config"]
            values.update(run_dir=str(resume))
        elif config is not None:
            values = load_toml(config)
        given = {
            "task": task, "algorithm": algorithm, "M": M, "L": L, "delta": delta, "seed": seed,
            "bound_threshold": bound_threshold, "collision_threshold": collision_threshold, "max_iterations": max_iterations, "run_id": run_id, "run_dir": run_dir,
            "listen": listen, "connect": connect or None, "zenoh_config": zenoh_config, "worker_zenoh_config": worker_zenoh_config,
            "local_workers": local_workers,
        }
        if resume is not None:
            # A resumed run keeps what decides its result; only where it runs may change.
            fixed = [k for k in ("task", "algorithm", "M", "L", "delta", "seed", "run_id") if given[k] is not None]
            if fixed:
                _fail(f"--resume keeps the run's settings; drop {', '.join('--' + f.replace('_', '-') for f in fixed)}")
        values.update({k: v for k, v in given.items() if v is not None})
        cfg = RunConfig.from_dict(values, where=str(config or resume or "options"))
    except ConfigError as e:
        _fail(str(e))

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    view = RunDisplay(console) if display else None

    def on_progress(record):
        if view is not None:
            view.on_progress(record)
        else:
            print(json.dumps(record), flush=True)

    def attach(coordinator):
        if view is not None:
            view.coordinator = coordinator
        # This process is the run's: the modules, the task and its kernels, built by now, live as
        # long as it does. Out of the collector's sight, a full collection cannot stall an update for
        # tens of ms (measured in the workers: 35 ms, every ~75 batches).
        gc.freeze()

    try:
        if view is not None:
            view.__enter__()
        try:
            result = runner.start(cfg, resume=resume is not None, on_progress=on_progress, stop=stop, attach=attach)
        except KeyboardInterrupt:
            stop.set()
            result = {"interrupted": True}
        finally:
            if view is not None:
                view.__exit__(None, None, None)
    except (ValueError, FileExistsError, FileNotFoundError, ConnectionError) as e:
        _fail(str(e))
    if result.get("interrupted"):
        console.print(f"[yellow]interrupted[/]; continue with: props-coord start --resume {result.get('run_dir', cfg.resolved().run_dir)}")
        raise typer.Exit(130)
    b = result["bound"]
    fmt = lambda v: "undefined" if v is None else f"{v:.4g}"  # noqa: E731
    console.print()
    console.print(
        f"[bold green]done[/] after iteration {result['iteration']} ({', '.join(k for k, v in result['stopped_by'].items() if v)}): "
        f"with probability >= {1 - result['delta']:.0%} the expected cost is <= {fmt(b['cost'])} "
        f"and P(collision) <= {fmt(b['collision'])}. "
        f"Empirical cost {result['cost_mean']:.4g}, collisions {100 * result['collision_rate']:.1f}%. "
        f"Final policy: {Path(result['run_dir']) / 'final_policy.json'}"
    )


ZenohConfigOpt = Annotated[
    Optional[str], typer.Option("--zenoh-config", help="Zenoh config file (e.g. deploy/zenoh/observer-secure.json5).")
]


def _client(connect: list[str], zenoh_config: str | None = None):
    return bus.open_session(bus.make_config("client", connect=connect, config_file=zenoh_config))


@app.command()
def status(
    connect: ConnectOpt = [],
    run: Annotated[str, typer.Option("--run", help="Run id; default: every run on the bus.")] = "",
    as_json: Annotated[bool, typer.Option("--json", help="Print the raw status records.")] = False,
    timeout: Annotated[float, typer.Option(help="Seconds to wait for answers.")] = 3.0,
    zenoh_config: ZenohConfigOpt = None,
) -> None:
    """Ask the coordinators on the bus for their run's state, settings and latest progress."""
    import zenoh

    key = keys.RunKeys(run).status if run else keys.ALL_STATUS
    found = 0
    with _client(connect, zenoh_config) as session:
        for reply in session.get(key, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
            if reply.ok is None:
                continue
            rec = decode_record(reply.ok.payload.to_bytes())
            found += 1
            if as_json:
                print(json.dumps(rec))
                continue
            p = rec.get("progress") or {}
            bound = (p.get("bound") or {})
            console.print(
                f"[bold]{rec['run']}[/] {rec['config']['task']}/{rec['config']['algorithm']}: {rec['state']}, iteration {rec['iteration']}, "
                f"{rec['collected']}/{rec['config']['M']} samples, {len(rec['workers'])} workers; "
                f"bound on cost {bound.get('cost', 'n/a')}, on P(collision) {bound.get('collision', 'n/a')}"
            )
    if not found:
        _fail(f"no coordinator answered on {connect or 'the default endpoint'} within {timeout}s", 1)


@app.command()
def watch(
    connect: ConnectOpt = [],
    run: Annotated[str, typer.Option("--run", help="Run id; default: every run on the bus.")] = "",
    as_json: Annotated[bool, typer.Option("--json", help="Print each progress record as a JSON line.")] = False,
    count: Annotated[int, typer.Option(help="Exit after this many records (0: never).")] = 0,
    zenoh_config: ZenohConfigOpt = None,
) -> None:
    """Follow the progress of runs on the bus (any run, from any host that reaches a router)."""
    import queue

    from .display import progress_table

    key = keys.RunKeys(run).progress if run else keys.ALL_PROGRESS
    q: queue.SimpleQueue = queue.SimpleQueue()
    rows: dict[str, list] = {}
    seen = 0
    with _client(connect, zenoh_config) as session:
        sub = session.declare_subscriber(key, lambda s: q.put(s.payload.to_bytes()))
        try:
            while count == 0 or seen < count:
                try:
                    raw = q.get(timeout=0.5)
                except queue.Empty:
                    continue
                rec = decode_record(raw)
                seen += 1
                if as_json:
                    print(json.dumps(rec), flush=True)
                else:
                    rows.setdefault(rec["run"], []).append(rec)
                    console.print(progress_table(rows[rec["run"]][-1:], title=rec["run"]))
        except KeyboardInterrupt:
            pass
        finally:
            sub.undeclare()


@app.command()
def plot(
    run_dir: Annotated[Path, typer.Argument(help="A run directory written by props-coord start.")],
    out: Annotated[Optional[Path], typer.Option(help="Folder for the PNGs (default: the run directory).")] = None,
    rollouts: Annotated[int, typer.Option(help="Rollouts drawn in each trajectory figure.")] = 60,
) -> None:
    """Draw a run: convergence of cost, collisions and both PAC bounds, and the rollouts of its
    first and last policy on the task's static obstacle set (collided ones in red)."""
    from .plots import plot_convergence, plot_trajectories

    out = out or run_dir
    out.mkdir(parents=True, exist_ok=True)
    try:
        paths = [plot_convergence(run_dir, out / "convergence.png")]
    except (ValueError, FileNotFoundError) as e:
        _fail(str(e))
    try:
        paths += plot_trajectories(run_dir, out, rollouts)
    except ValueError as e:  # a task without trajectories (the synthetic quadratic)
        console.print(f"[yellow]no trajectory figures:[/] {e}")
    for p in paths:
        console.print(f"wrote {p}")


@app.command()
def evaluate(
    task: Annotated[Optional[str], typer.Option(help="Scenario: car | quadrotor | quadratic (default car).")] = None,
    trials: Annotated[Optional[int], typer.Option(help="Training trials T per algorithm (paper: 10).")] = None,
    test_contexts: Annotated[Optional[int], typer.Option("--test-contexts", "-K", help="Test contexts K each final policy runs on (paper: 1000).")] = None,
    algorithms: Annotated[Optional[str], typer.Option(help="Comma list; the first is Table I's reference (default props,rwr,reps,pgpe,lsfd,cmaes).")] = None,
    iterations: Annotated[Optional[int], typer.Option(help="Batches per training run (default 100).")] = None,
    M: Annotated[Optional[int], typer.Option("-M", help="Samples per batch (paper: 300).")] = None,
    L: Annotated[Optional[int], typer.Option("-L", help="Batches kept in the replay (paper: 20).")] = None,
    delta: Annotated[Optional[float], typer.Option(help="Confidence parameter (paper: 0.05).")] = None,
    seed: Annotated[Optional[int], typer.Option(help="Trial t trains on seed root SEED + t; the test contexts use SEED + 1000000.")] = None,
    eval_dir: Annotated[Optional[Path], typer.Option(help="Evaluation directory (default runs/evaluate-<task>); an existing one is continued.")] = None,
    algorithm_config: Annotated[Optional[Path], typer.Option(help="TOML of hyperparameters: [<alg>] and [<task>.<alg>] tables (default: the tuned values shipped in coordinator/tuned_hyperparameters.toml).")] = None,
    listen: Annotated[Optional[list[str]], typer.Option("--listen", "-l", help="Endpoint(s) of the embedded router (default tcp/127.0.0.1:7447).")] = None,
    connect: ConnectOpt = [],
    zenoh_config: Annotated[Optional[str], typer.Option(help="Zenoh config file (TLS, access control; see deploy/).")] = None,
    worker_zenoh_config: Annotated[Optional[str], typer.Option(help="Zenoh config file of the local workers (their certificate, with a secure profile).")] = None,
    local_workers: Annotated[Optional[int], typer.Option(help="Worker processes on this machine, kept for every run (default: one per core).")] = None,
    report_only: Annotated[bool, typer.Option(help="Only recompute statistics, figures and report.md of a complete evaluation.")] = False,
) -> None:
    """Reproduce the paper's comparison: T training trials of every algorithm on common sample seeds,
    every final policy on K common test contexts, then Table I (matched-pair CIs of PROPS minus each
    baseline, Holm-corrected), Table II (collision probabilities, Clopper-Pearson), how often the
    predicted bound was exceeded, the figures and report.md in the evaluation directory.

    All runs go through the workers on one bus. Interrupt it at any time and run the same command
    again: completed runs are skipped and an interrupted one resumes from its checkpoint. Workers on
    other hosts: props-coord follow --connect ROUTER --prefix <eval id> (printed at the start).
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from . import evaluate as ev
    from .campaign import BusConfig

    task_name = task or "car"
    out = eval_dir or Path("runs") / f"evaluate-{task_name}"
    try:
        if report_only:
            ev.analyze(out)
            console.print(f"wrote {out / 'report.md'}")
            return
        existing = (out / ev.EVALUATION).is_file()
        requested = {
            "task": task, "trials": trials, "test_contexts": test_contexts, "iterations": iterations, "M": M, "L": L,
            "delta": delta, "seed": seed,
            "algorithms": tuple(a.strip() for a in algorithms.split(",") if a.strip()) if algorithms else None,
        }
        if algorithm_config is not None or not existing:
            source = algorithm_config or ev.DEFAULT_HYPERPARAMETERS
            requested["hyperparameters"] = ev.load_hyperparameters(source, task_name, M or 300)
            requested["hyperparameters_source"] = str(source) if algorithm_config is not None else ev.DEFAULT_SOURCE
        ec = ev.prepare(out, requested)
        bus_config = BusConfig(
            listen=tuple(listen) if listen else BusConfig.listen, connect=tuple(connect), zenoh_config=zenoh_config or "",
            local_workers=local_workers if local_workers is not None and local_workers >= 0 else (os.cpu_count() or 1),
        )
    except (ev.EvalError, ConfigError, FileNotFoundError) as e:
        _fail(str(e))

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    console.print(f"evaluation [bold]{ec.eval_id}[/] in {out}: {ec.task}, {ec.trials} trials x {len(ec.algorithms)} algorithms "
                  f"x {ec.iterations} iterations, K = {ec.test_contexts}; workers on other hosts: "
                  f"props-coord follow --connect ROUTER --prefix {ec.eval_id}")
    t0 = time.monotonic()
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("runs"), TimeElapsedColumn(),
                  TextColumn("{task.fields[detail]}"), console=console, transient=False) as bar:
        job = bar.add_task(f"{ec.task}", total=len(ev.run_plan(ec)), detail="starting workers")
        label = {"text": ""}

        def on_run(done, total, text, state):
            label["text"] = text
            if done == total:
                bar.update(job, completed=done, detail="all runs done; statistics, figures, report")
                return
            bar.update(job, completed=done, detail=f"{text} ({'skipped: done' if state == 'done' else 'resumed' if state == 'partial' else 'running'})")

        def on_progress(record):
            b = record["bound"]["cost"]
            bar.update(job, detail=f"{label['text']}: iteration {record['iteration'] + 1}, cost {record['cost']['mean']:.4g}, "
                                   f"bound {'undefined' if b is None else format(b, '.4g')}")

        try:
            outcome = ev.evaluate(ec, out, bus_config, stop=stop, on_run=on_run, on_progress=on_progress)
        except KeyboardInterrupt:
            stop.set()
            outcome = {"complete": False}
        except (ValueError, FileExistsError, FileNotFoundError, ConnectionError) as e:
            _fail(str(e))
    if not outcome["complete"]:
        console.print(f"[yellow]interrupted[/] after {time.monotonic() - t0:.0f}s; continue with the same command (--eval-dir {out})")
        raise typer.Exit(130)
    res = outcome["results"]
    console.print(f"[bold green]done[/] in {time.monotonic() - t0:.0f}s ({outcome['computed']} runs computed, {outcome['skipped']} skipped). Report: {out / 'report.md'}")
    for row in res["table2"]:
        console.print(f"  {row['algorithm']:>6}: test cost {res['algorithms'][row['algorithm']]['test_cost_mean']:.4g}, "
                      f"collision probability {100 * row['rate']:.1f}% [{100 * row['ci'][0]:.1f}%, {100 * row['ci'][1]:.1f}%]")


@app.command()
def follow(
    connect: ConnectOpt = [],
    prefix: Annotated[str, typer.Option(help="Serve the runs whose id starts with this (an evaluation's id).")] = "ev",
    procs: Annotated[int, typer.Option("--procs", "-p", min=1, help="Worker processes on this machine.")] = 1,
    zenoh_config: Annotated[Optional[str], typer.Option(help="Zenoh config file (TLS, credentials; see deploy/).")] = None,
) -> None:
    """A worker for a sequence of runs (an evaluation): serve each run whose id starts with --prefix,
    one after another, until interrupted."""
    from rollout_worker.worker import WorkerConfig

    from .campaign import start_followers, stop_followers

    procs_ = start_followers(WorkerConfig(connect=tuple(connect or [bus.DEFAULT_LISTEN]), zenoh_config=zenoh_config or ""), prefix, procs, logging.INFO)
    try:
        for p in procs_:
            p.join()
    except KeyboardInterrupt:
        pass
    finally:
        stop_followers(procs_)


def main() -> None:
    """The console script: the typer app, then a fast exit (rollout_worker.worker.exit_process)."""
    from rollout_worker.worker import run_then_exit

    run_then_exit(app)


if __name__ == "__main__":
    main()
