"""`props-coord`: run PROPS (or a baseline) over Zenoh, and watch or query runs on the bus."""
from __future__ import annotations

import gc
import json
import logging
import os
import signal
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape

from protocol import bus, keys
from protocol import records
from protocol.records import decode_record

from .checkpoint import CheckpointError, CheckpointWriteError
from .config import ConfigError, RunConfig, load_toml, read_saved_config
from .display import bound_text, progress_line

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    # Plain help: metavars a person reads (N, FILE, EP) and "[default: ...]", not rich's <bool> boxes cut at 80 columns.
    rich_markup_mode=None,
    help="PROPS: PAC Robust Policy Search on a Zenoh bus. `props-coord start` runs the car scenario "
    "to its stopping rule with an embedded router and one local worker per core.",
)
console = Console()
# What a person reads when stdout carries machine output (--no-display, --json): errors, notes, closing text.
err_console = Console(stderr=True, soft_wrap=True)  # no hard wraps: a path or a command stays copyable

ConnectOpt = Annotated[
    list[str],
    typer.Option("--connect", "-c", metavar="EP", help="Router endpoint(s) to join as a client, e.g. tcp/10.0.0.5:7447 (repeatable)."),
]


TensorBoardOpt = Annotated[
    Optional[Path],
    typer.Option("--tensorboard", metavar="DIR", help="Write TensorBoard event files to DIR/<run id>: the progress as scalars "
                 "(cost, bounds, collisions, mu, sigma, rollouts/s) and trajectory figures; needs pip install 'props-zenoh[tensorboard]'."),
]
FiguresEveryOpt = Annotated[
    int,
    typer.Option("--tensorboard-figures-every", min=0, metavar="K", help="With --tensorboard: the policy's rollouts as an image "
                 "every K iterations and at the last one (0: never); tasks with positions only, drawn by a low-priority process."),
]


def _need_tensorboard(log_dir: Path | None) -> None:
    """--tensorboard without the tensorboard package: refused (exit 2) before anything is written."""
    if log_dir is not None:
        from .tensorboard import TensorBoardMissing, require

        try:
            require()
        except TensorBoardMissing as e:
            _fail(escape(str(e)))  # [tensorboard] is not rich markup


def _tensorboard_log(log_dir: Path | None, figures_every: int, run_dir_of):
    """The TensorBoard progress consumer (coordinator/tensorboard.py), or None without --tensorboard."""
    if log_dir is None:
        return None
    from .tensorboard import TensorBoardLog

    return TensorBoardLog(log_dir, run_dir_of=run_dir_of, figures_every=figures_every)


@app.callback()
def _options(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug messages.")] = False) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")


def _fail(message: str, code: int = 2):
    err_console.print(f"[bold red]error:[/] {message}")
    raise typer.Exit(code)


@contextmanager
def _stop_on_sigterm(stop: threading.Event):
    """SIGTERM sets `stop` (the run checkpoints and leaves) while the command runs, and the previous
    handler is back afterwards: a process that ran a command in-process (a test runner) must still
    die of SIGTERM."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _setting(name: str, *flags: str, metavar: str | None = None, default: str | None = None):
    """An option of `start` documented by its RunConfig field: one help text, one default, in one place."""
    shown = RunConfig.default_of(name) if default is None else default
    text = RunConfig.field_docs()[name]
    if shown not in ("", None, (), -1) and "default" not in text:
        text += f"  [default: {shown}]"
    return typer.Option(*(flags or ("--" + name.replace("_", "-"),)), metavar=metavar, help=text)


@app.command()
def start(
    task: Annotated[Optional[str], _setting("task", metavar="NAME")] = None,
    algorithm: Annotated[Optional[str], _setting("algorithm", "--algorithm", "-a", metavar="NAME")] = None,
    M: Annotated[Optional[int], _setting("M", "-M", metavar="N")] = None,
    batch_seconds: Annotated[Optional[float], _setting("batch_seconds", metavar="S")] = None,
    L: Annotated[Optional[int], _setting("L", "-L", metavar="N")] = None,
    delta: Annotated[Optional[float], _setting("delta", metavar="P")] = None,
    seed: Annotated[Optional[int], _setting("seed", metavar="N")] = None,
    bound_threshold: Annotated[Optional[float], _setting("bound_threshold", metavar="X")] = None,
    collision_threshold: Annotated[Optional[float], _setting("collision_threshold", metavar="P")] = None,
    max_iterations: Annotated[Optional[int], _setting("max_iterations", metavar="N")] = None,
    pipeline_depth: Annotated[Optional[int], _setting("pipeline_depth", metavar="D")] = None,
    certify_samples: Annotated[Optional[int], _setting("certify_samples", metavar="K")] = None,
    run_id: Annotated[Optional[str], _setting("run_id", metavar="ID")] = None,
    run_dir: Annotated[Optional[str], _setting("run_dir", metavar="DIR")] = None,
    listen: Annotated[Optional[list[str]], _setting("listen", "--listen", "-l", metavar="EP")] = None,
    connect: Annotated[Optional[list[str]], _setting("connect", "--connect", "-c", metavar="EP")] = None,
    zenoh_config: Annotated[Optional[str], _setting("zenoh_config", metavar="FILE")] = None,
    worker_zenoh_config: Annotated[Optional[str], _setting("worker_zenoh_config", metavar="FILE")] = None,
    local_workers: Annotated[Optional[int], _setting("local_workers", metavar="N")] = None,
    coordinator_threads: Annotated[Optional[int], _setting("coordinator_threads", metavar="N")] = None,
    config: Annotated[Optional[Path], typer.Option("--config", metavar="FILE", help="TOML file of settings (README, \"Commands\"); options given on the command line win.")] = None,
    resume: Annotated[Optional[Path], typer.Option(metavar="RUN_DIR", help="Continue the run in this directory from its last checkpoint; it keeps the settings that decide its result.")] = None,
    display: Annotated[bool, typer.Option(help="Live progress table; --no-display prints one JSON progress line per iteration on stdout (and everything else on stderr).")] = True,
    tensorboard: TensorBoardOpt = None,
    tensorboard_figures_every: FiguresEveryOpt = 10,
) -> None:
    """Run policy search to its stopping rule: PAC bound <= --bound-threshold, or --max-iterations.

    Publishes the policy, leases sample indices to workers, keeps the replay of the last L batches,
    certifies each policy with the PAC bound, writes progress, checkpoints and the final policy to
    the run directory. Kill it at any time and continue with --resume RUN_DIR.
    """
    options = {
        "task": task, "algorithm": algorithm, "M": M, "batch_seconds": batch_seconds, "L": L, "delta": delta, "seed": seed, "bound_threshold": bound_threshold,
        "collision_threshold": collision_threshold, "max_iterations": max_iterations, "certify_samples": certify_samples,
        "pipeline_depth": pipeline_depth, "run_id": run_id, "run_dir": run_dir,
        "listen": listen or None, "connect": connect or None, "zenoh_config": zenoh_config,
        "worker_zenoh_config": worker_zenoh_config, "local_workers": local_workers,
        "coordinator_threads": coordinator_threads,
    }
    say = console if display else err_console
    _need_tensorboard(tensorboard)
    try:
        cfg, notes = RunConfig.from_sources(
            options, toml=load_toml(config) if config else None, toml_path=config,
            resumed=read_saved_config(resume) if resume else None, resume_dir=resume,
        )
    except ConfigError as e:
        _fail(str(e))
    cfg = cfg.resolved()  # once: the run id (and so the run directory) is drawn here
    board = _tensorboard_log(tensorboard, tensorboard_figures_every, lambda run: Path(cfg.run_dir))
    for note in notes:
        say.print(f"[yellow]note:[/] {note}", soft_wrap=True)
    result = None
    try:
        result = _run(cfg, resume is not None, display, say, also=board)
    finally:
        if board is not None:  # its last figure and the certificate once the run finished; flushed
            board.close(finished=result is not None and not result.get("interrupted"))
    if result.get("interrupted"):
        if result.get("nothing_written"):  # stopped while waiting for a router
            say.print("[yellow]interrupted[/] before the run began; nothing was written", soft_wrap=True)
        else:
            say.print(f"[yellow]interrupted[/]; continue with: props-coord start --resume {cfg.run_dir}", soft_wrap=True)
        raise typer.Exit(130)
    say.print()
    say.print(closing_text(result), soft_wrap=True)


def _run(cfg: RunConfig, resume: bool, display: bool, say: Console, certify_only=None, also=None) -> dict:
    """The run with its live view (or JSON lines), stopped cleanly by Ctrl-C or SIGTERM; `say` tells
    a person what it waits for (a router that is not up yet); `also` gets every progress record too."""
    from . import app as runner
    from .display import RunDisplay

    stop = threading.Event()
    view = RunDisplay(console) if display else None

    def on_progress(record):
        if view is not None:
            view.on_progress(record)
        else:
            print(json.dumps(record), flush=True)
        if also is not None:
            also(record)

    def attach(coordinator):
        if view is not None:
            view.coordinator = coordinator
        # This process is the run's: the modules, the task and its kernels, built by now, live as
        # long as it does. Out of the collector's sight, a full collection cannot stall an update for
        # tens of ms (measured in the workers: 35 ms, every ~75 batches).
        gc.freeze()

    with _stop_on_sigterm(stop):
        try:
            if view is not None:
                view.__enter__()
            try:
                return runner.start(cfg, resume=resume, on_progress=on_progress, stop=stop, attach=attach,
                                    on_wait=lambda message: say.print(f"[yellow]{message}[/]", soft_wrap=True),
                                    certify_only=certify_only)
            except KeyboardInterrupt:
                stop.set()
                # Ctrl-C may come before the coordinator wrote its directory (waiting for a router).
                return {"interrupted": True, "nothing_written": not (Path(cfg.run_dir) / "config.json").is_file()}
            finally:
                if view is not None:
                    view.__exit__(None, None, None)
        except CheckpointWriteError as e:  # the last good checkpoint is kept: free space and --resume
            _fail(str(e), CheckpointWriteError.exit_code)
        except CheckpointError as e:  # refused, never loaded: a service must not restart into it
            _fail(str(e), CheckpointError.exit_code)
        except (ValueError, FileExistsError, FileNotFoundError, ConnectionError, runner.LocalWorkersFailed) as e:
            _fail(str(e))
    raise AssertionError("unreachable")


def closing_text(result: dict) -> str:
    """The run's last words: why it stopped and its bounds, read as a person should (vacuous, undefined and why)."""
    b, trivial = result["bound"], result.get("b", float("inf"))
    reasons = ", ".join(k for k, v in result["stopped_by"].items() if v) or "stopped"
    return (
        f"[bold green]done[/] after iteration {result['iteration']} ({reasons}): "
        f"with probability >= {1 - result['delta']:.0%} the expected cost is <= {bound_text(b['cost'], trivial, b.get('undefined_reason'))} "
        f"and P(collision) <= {bound_text(b['collision'], 1.0, b.get('undefined_reason'))} "
        f"(the paper's bound, on the replay window that chose the policy). "
        f"Empirical cost {result['cost_mean']:.4g}, collisions {100 * result['collision_rate']:.1f}%. "
        f"Final policy: {Path(result['run_dir']) / 'final_policy.json'}"
        + "".join(f"\n[bold]certificate[/] ({t['target']}): {t['text']}" for t in (result.get("certificate") or {}).get("targets", []))
    )


@app.command()
def certify(
    run_dir: Annotated[Path, typer.Argument(metavar="RUN_DIR", help="A finished run's directory.")],
    samples: Annotated[Optional[int], typer.Option("--samples", "-K", metavar="K", help="Held-out rollouts per target (default: the run's --certify-samples, else 10 M).")] = None,
    gains: Annotated[str, typer.Option(metavar="mean|k1=..,k2=..", help="The gain vector certified beside the policy: its mean, or every gain by name.")] = "mean",
    listen: Annotated[Optional[list[str]], _setting("listen", "--listen", "-l", metavar="EP")] = None,
    connect: Annotated[Optional[list[str]], _setting("connect", "--connect", "-c", metavar="EP")] = None,
    zenoh_config: Annotated[Optional[str], _setting("zenoh_config", metavar="FILE")] = None,
    worker_zenoh_config: Annotated[Optional[str], _setting("worker_zenoh_config", metavar="FILE")] = None,
    local_workers: Annotated[Optional[int], _setting("local_workers", metavar="N")] = None,
) -> None:
    """Certify a finished run on held-out rollouts: its final Gaussian policy, and one gain vector
    (the controller a robot runs), each on K samples drawn after they were fixed, from seed streams no
    training batch uses. Writes certificate.json and certificate_batch.npz and publishes the
    certificate; the same K and gains give the same certificate as the run's own."""
    from . import certification

    options = {"listen": listen or None, "connect": connect or None, "zenoh_config": zenoh_config,
               "worker_zenoh_config": worker_zenoh_config, "local_workers": local_workers, "certify_samples": samples}
    try:
        cfg, _ = RunConfig.from_sources(options, resumed=read_saved_config(run_dir), resume_dir=run_dir)
        cfg = cfg.resolved()
        final_path = run_dir / "final_policy.json"
        if not final_path.is_file():
            raise ConfigError(f"{run_dir} has not finished (no final_policy.json); continue it with props-coord start --resume {run_dir}")
        final = json.loads(final_path.read_text())
        targets = certification.targets(final, certification.parse_gains(gains, final["gain_names"], final["mu"]))
        if cfg.certify_samples == 0:
            raise ConfigError("--samples 0 certifies nothing; give K >= 1")
    except (ConfigError, certification.GainsError, ValueError) as e:
        _fail(str(e))
    result = _run(cfg, False, False, console, certify_only=(final, targets))
    if result.get("interrupted"):
        console.print("[yellow]interrupted[/]; nothing is certified until all K samples are in: run the same command again", soft_wrap=True)
        raise typer.Exit(130)
    for t in result["certificate"]["targets"]:
        console.print(f"[bold]certificate[/] ({t['target']}): {t['text']}", soft_wrap=True)
    console.print(f"wrote {run_dir / certification.CERTIFICATE} and {run_dir / certification.CERTIFICATE_BATCH}", soft_wrap=True)


ZenohConfigOpt = Annotated[
    Optional[str], typer.Option("--zenoh-config", help="Zenoh config file (e.g. deploy/zenoh/observer-secure.json5).")
]


def _client(connect: list[str], zenoh_config: str | None = None, *, give_up_s: float | None = None):
    """A client session. No router within give_up_s ends the command (exit 1, naming the endpoints);
    without give_up_s it waits, saying so on stderr; Ctrl-C while it waits exits 130."""
    conf = bus.make_config("client", connect=connect, config_file=zenoh_config)
    try:
        return bus.open_session(conf, on_wait=lambda message: typer.echo(message, err=True), give_up_s=give_up_s)
    except ConnectionError as e:
        _fail(str(e), 1)
    except KeyboardInterrupt:
        raise typer.Exit(130) from None


@app.command()
def status(
    connect: ConnectOpt = [],
    run: Annotated[str, typer.Option("--run", help="Run id; default: every run on the bus.")] = "",
    as_json: Annotated[bool, typer.Option("--json", help="Print the raw status records.")] = False,
    timeout: Annotated[float, typer.Option(help="Seconds to wait for answers.")] = 3.0,
    zenoh_config: ZenohConfigOpt = None,
) -> None:
    """Ask the coordinators on the bus for their run's state, settings and latest progress."""
    key = keys.RunKeys(run).status if run else keys.ALL_STATUS
    found = 0
    with _client(connect, zenoh_config, give_up_s=timeout) as session:
        for payload in bus.ask_all(session, key, timeout):
            rec = decode_record(payload)
            found += 1
            if as_json:
                print(json.dumps(rec))
                continue
            p = rec.get("progress") or {}
            bound, trivial = p.get("bound") or {}, p.get("b", float("inf"))
            reason = bound.get("undefined_reason")
            bounds = (f"bound on cost {bound_text(bound.get('cost'), trivial, reason)}, on P(collision) {bound_text(bound.get('collision'), 1.0, reason)}"
                      if bound else "no bound yet (first batch)")
            console.print(
                f"[bold]{rec['run']}[/] {rec['config']['task']}/{rec['config']['algorithm']}: {rec['state']}, iteration {rec['iteration']}, "
                f"{rec['collected']}/{rec['config']['M']} samples, {len(rec['workers'])} workers; {bounds}"
            )
    if not found:
        _fail(f"no coordinator answered on {connect or 'the default endpoint'} within {timeout}s", 1)


@app.command()
def watch(
    connect: ConnectOpt = [],
    run: Annotated[str, typer.Option("--run", metavar="ID", help="Run id; default: every run on the bus. With --run, watch exits when that run finishes.")] = "",
    as_json: Annotated[bool, typer.Option("--json", help="Print each progress record, and the certified and run_finished events, as one JSON line on stdout.")] = False,
    count: Annotated[int, typer.Option(metavar="N", help="Exit after this many progress records (0: never).")] = 0,
    zenoh_config: ZenohConfigOpt = None,
) -> None:
    """Follow the progress of runs on the bus (any run, from any host that reaches a router): one
    line per iteration, the held-out certificate, and a line when a run finishes."""
    import queue

    k = keys.RunKeys(run) if run else None
    q: queue.SimpleQueue = queue.SimpleQueue()
    seen = 0
    with _client(connect, zenoh_config) as session:
        subs = [session.declare_subscriber(key, lambda s: q.put(s.payload.to_bytes()))
                for key in ((k.progress, k.events) if k else (keys.ALL_PROGRESS, keys.ALL_EVENTS))]
        try:
            while count == 0 or seen < count:
                try:
                    rec = decode_record(q.get(timeout=0.5))
                except queue.Empty:
                    continue
                except ValueError as e:  # a stranger's bytes on our keys: say so, keep watching
                    err_console.print(f"[yellow]ignoring an unreadable record:[/] {e}")
                    continue
                if rec.get("schema") == records.EVENT:
                    if rec.get("event") == "certified":
                        if as_json:
                            print(json.dumps(rec), flush=True)
                        for t in (rec.get("detail", {}).get("certificate") or {}).get("targets", []) if not as_json else []:
                            console.print(f"{rec['run']} certificate ({t['target']}): {t['text']}", soft_wrap=True, highlight=False)
                        continue
                    if rec.get("event") != "run_finished":
                        continue
                    reasons = ", ".join(r for r, fired in (rec.get("detail", {}).get("reasons") or {}).items() if fired)
                    if as_json:
                        print(json.dumps(rec), flush=True)
                    else:
                        console.print(f"{rec['run']} finished after iteration {rec['iteration']} ({reasons or 'stopped'})")
                    if k is not None:
                        return
                    continue
                seen += 1
                if as_json:
                    print(json.dumps(rec), flush=True)
                else:
                    console.print(progress_line(rec), soft_wrap=True, highlight=False)
        except KeyboardInterrupt:
            pass
        finally:
            for sub in subs:
                sub.undeclare()


@app.command()
def dashboard(
    listen: Annotated[str, typer.Option("--listen", "-l", metavar="HOST:PORT", help="Address of the web page (http://HOST:PORT also accepted; port 0 picks a free one).")] = "127.0.0.1:8050",
    connect: ConnectOpt = [],
    zenoh_config: ZenohConfigOpt = None,
    runs: Annotated[Optional[Path], typer.Option("--runs", metavar="DIR", help="Also show the run directories in DIR (finished runs; the history of live ones), e.g. runs.")] = None,
) -> None:
    """A local web page of every run on the bus, live: cost with the PAC and the predicted bound,
    collisions with their bound, mu and sigma of each gain, workers, rollouts/s, leases, refusals,
    the held-out certificate and the ETA to the stopping rule. Needs the extra:
    pip install 'props-zenoh[dashboard]'."""
    try:
        from .dashboard import server
    except ImportError as e:
        if e.name not in ("starlette", "uvicorn") and not str(e.name).startswith(("starlette.", "uvicorn.")):
            raise
        # "\\[" is a literal "[" for rich, not markup
        _fail(f"the dashboard needs its extra ({e.name.split('.')[0]} is not installed): pip install 'props-zenoh\\[dashboard]'")
    stop = threading.Event()
    try:
        with _stop_on_sigterm(stop):
            server.serve(listen, connect, zenoh_config, runs, stop=stop,
                         on_ready=lambda url: typer.echo(f"dashboard on {url} (Ctrl-C to stop)"))
    except KeyboardInterrupt:
        pass
    except (ValueError, OSError) as e:  # a bad --listen, a port in use, a bad or missing --zenoh-config
        _fail(str(e))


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
def export(
    run_dir: Annotated[Path, typer.Argument(metavar="RUN_DIR", help="A run directory written by props-coord start.")],
    fmt: Annotated[str, typer.Option("--format", metavar="csv|parquet",
                                     help="Table format; parquet needs pip install 'props-zenoh[export]'.")] = "csv",
    out: Annotated[Optional[Path], typer.Option(metavar="DIR", help="Folder for the tables (default: RUN_DIR/export).")] = None,
) -> None:
    """Flatten a run into tables: progress (one row per iteration), events (one per event), the
    checkpoint's batches and the certificate's held-out samples (one row per sample); columns in
    docs/run-directory.md."""
    from .export import ExportError
    from .export import export as write_tables

    try:
        written = write_tables(run_dir, out or run_dir / "export", fmt)
    except CheckpointError as e:
        _fail(escape(str(e)), CheckpointError.exit_code)
    except (ExportError, FileNotFoundError) as e:
        _fail(escape(str(e)))  # [export] is not rich markup
    for path, rows in written:
        console.print(f"wrote {path} ({rows} rows)", soft_wrap=True, highlight=False)


@app.command("check-task")
def check_task(
    name: Annotated[str, typer.Argument(metavar="NAME", help="A task installed on this host (props-worker --list-tasks).")],
    samples: Annotated[int, typer.Option("--samples", "-n", min=4, metavar="N", help="Rollouts drawn from the task's default policy.")] = 64,
    seed: Annotated[int, typer.Option(metavar="N", help="Seed of the gains and context seeds drawn.")] = 0,
) -> None:
    """Check a task against the task contract (docs/tasks.md), with its default parameters: declared
    attributes, spec round trip, output shapes, costs in [0, b] and a collision costing b,
    bit-identical results in any grouping of rows, prepare, trajectories, and its speed. Exit 0 when
    every check passes, 1 when one does not, 2 when there is no such task."""
    from rollout_worker.tasks import TaskSpecError, default_task
    from rollout_worker.tasks.conformance import check_task as run_checks

    from .leases import LeasePolicy

    try:
        task = default_task(name)
    except TaskSpecError as e:
        _fail(str(e))
    except Exception as e:  # the plugin's own code (its Params defaults, its __init__)
        _fail(f"task {name!r} cannot be built with its default parameters: {type(e).__name__}: {e}", 1)
    lease = LeasePolicy()  # a first lease (first_size samples) must be in before min_deadline_s
    report = run_checks(task, samples=samples, seed=seed, max_rollout_s=lease.min_deadline_s / lease.first_size)
    console.print(report.text(), markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(0 if report.passed else 1)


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
    algorithm_config: Annotated[Optional[Path], typer.Option(help="TOML of hyperparameters: [<alg>] and [<task>.<alg>] tables (default: the tuned values shipped in coordinator/evaluation/tuned_hyperparameters.toml).")] = None,
    listen: Annotated[Optional[list[str]], typer.Option("--listen", "-l", help="Endpoint(s) of the embedded router (default tcp/127.0.0.1:7447).")] = None,
    connect: ConnectOpt = [],
    zenoh_config: Annotated[Optional[str], typer.Option(help="Zenoh config file (TLS, access control; see deploy/).")] = None,
    worker_zenoh_config: Annotated[Optional[str], typer.Option(help="Zenoh config file of the local workers (their certificate, with a secure profile).")] = None,
    local_workers: Annotated[Optional[int], typer.Option(help="Worker processes on this machine, kept for every run (default: one per core).")] = None,
    report_only: Annotated[bool, typer.Option(help="Only recompute statistics, figures and report.md of a complete evaluation.")] = False,
    tensorboard: TensorBoardOpt = None,
    tensorboard_figures_every: FiguresEveryOpt = 10,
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

    from .evaluation import evaluate as ev
    from .evaluation.campaign import BusConfig

    out = eval_dir or Path("runs") / f"evaluate-{task or 'car'}"
    options = {"task": task, "trials": trials, "test_contexts": test_contexts, "iterations": iterations, "M": M, "L": L,
               "delta": delta, "seed": seed, "algorithms": algorithms}
    _need_tensorboard(tensorboard)
    try:
        if report_only:
            ev.analyze(out)
            console.print(f"wrote {out / 'report.md'}")
            return
        ec = ev.prepare(out, ev.requested_settings(out, options, algorithm_config))
        bus_config = BusConfig(
            listen=tuple(listen) if listen else BusConfig.listen, connect=tuple(connect), zenoh_config=zenoh_config or "",
            local_workers=local_workers if local_workers is not None and local_workers >= 0 else (os.cpu_count() or 1),
        )
    except (ev.EvalError, ConfigError, FileNotFoundError) as e:
        _fail(str(e))
    # One TensorBoard subdirectory per training run; test runs (one batch of a fixed policy) are left out.
    trained = {c.run_id: Path(c.run_dir)
               for c in (ev.training_config(ec, out, alg, t) for kind, alg, t in ev.run_plan(ec) if kind == "train")}
    board = _tensorboard_log(tensorboard, tensorboard_figures_every, trained.get)

    stop = threading.Event()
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
            bound = bound_text(record["bound"]["cost"], record.get("b", float("inf")), why=False)
            bar.update(job, detail=f"{label['text']}: iteration {record['iteration'] + 1}, cost {record['cost']['mean']:.4g}, bound {bound}")
            if board is not None:
                board(record)

        outcome = {"complete": False}
        try:
            with _stop_on_sigterm(stop):
                outcome = ev.evaluate(ec, out, bus_config, stop=stop, on_run=on_run, on_progress=on_progress)
        except KeyboardInterrupt:
            stop.set()
            outcome = {"complete": False}
        except CheckpointWriteError as e:
            _fail(str(e), CheckpointWriteError.exit_code)
        except CheckpointError as e:
            _fail(str(e), CheckpointError.exit_code)
        except (ValueError, FileExistsError, FileNotFoundError, ConnectionError) as e:
            _fail(str(e))
        finally:
            if board is not None:
                board.close(finished=outcome["complete"])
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

    from .evaluation.campaign import start_followers, stop_followers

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
