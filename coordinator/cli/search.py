"""`props-coord start` and `certify`: a run to its stopping rule, and the held-out certificate of a finished one."""
from __future__ import annotations

import gc
import json
import threading
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from ..config import ConfigError, RunConfig, check_endpoints, load_toml, read_saved_config
from ..display import INRUN_WHAT, bound_claim
from . import options as o
from .common import (
    app, console, err_console, fail, given, need_run_dir, need_tensorboard, note, refusals, stop_on_sigterm, tensorboard_log,
)

# The options of `start` that are RunConfig settings, by the name of both.
START_SETTINGS = ("task", "algorithm", "M", "batch_seconds", "L", "delta", "seed", "bound_threshold", "collision_threshold",
                  "max_iterations", "pipeline_depth", "certify_samples", "run_id", "run_dir", "listen", "connect", "zenoh_config",
                  "worker_zenoh_config", "local_workers", "coordinator_threads", "tensorboard", "tensorboard_figures_every",
                  "state_key", "certify_until", "checkpoint_seconds")
CERTIFY_SETTINGS = ("listen", "connect", "zenoh_config", "worker_zenoh_config", "local_workers", "certify_samples",
                    "certify_until", "state_key")


@app.command()
def start(
    task: o.Task = None, algorithm: o.Algorithm = None, M: o.M = None, batch_seconds: o.BatchSeconds = None, L: o.L = None,
    delta: o.Delta = None, seed: o.Seed = None, bound_threshold: o.BoundThreshold = None,
    collision_threshold: o.CollisionThreshold = None, max_iterations: o.MaxIterations = None,
    pipeline_depth: o.PipelineDepth = None, certify_samples: o.CertifySamples = None, run_id: o.RunId = None,
    run_dir: o.RunDirOpt = None, listen: o.Listen = None, connect: o.Connect = None, zenoh_config: o.ZenohConfig = None,
    worker_zenoh_config: o.WorkerZenohConfig = None, local_workers: o.LocalWorkers = None,
    coordinator_threads: o.CoordinatorThreads = None, config: o.ConfigFile = None, resume: o.Resume = None,
    display: o.Display = True, tensorboard: o.TensorBoard = None, tensorboard_figures_every: o.FiguresEvery = None,
    state_key: o.StateKey = None, certify_until: o.CertifyUntil = None, checkpoint_seconds: o.CheckpointSeconds = None,
) -> None:
    """Run policy search to its stopping rule: in-run bound <= --bound-threshold, or --max-iterations.

    Publishes the policy, leases sample indices to workers, keeps the replay of the last L batches,
    bounds each policy with the paper's in-run bound (eq. 5; it steers the search, it is no
    guarantee), writes progress, checkpoints and the final policy to the run directory, and
    certifies the final policy on held-out samples. Kill it at any time and continue with --resume RUN_DIR.
    """
    say = console if display else err_console
    need_tensorboard(tensorboard)
    if tensorboard is not None:
        tensorboard = str(tensorboard.resolve())  # absolute: --resume from another folder writes to the same place
    cfg = run_config(given(locals(), *START_SETTINGS), config, resume, say)
    board_dir = Path(cfg.tensorboard) if cfg.tensorboard else None  # a resumed run's own, from its config.json
    need_tensorboard(board_dir)
    board = tensorboard_log(board_dir, cfg.tensorboard_figures_every, lambda run: Path(cfg.run_dir))
    result = run(cfg, resume is not None, display, say, also=board)
    if result.get("interrupted"):
        say.print("[yellow]interrupted[/] before the run began; nothing was written" if result.get("nothing_written") else
                  f"[yellow]interrupted[/]; continue with: props-coord start --resume {cfg.run_dir}", soft_wrap=True)
        raise typer.Exit(130)
    say.print()
    say.print(closing_text(result), soft_wrap=True)


def run_config(options: dict, config: Path | None, resume: Path | None, say: Console) -> RunConfig:
    """The resolved RunConfig of `start` (its run id drawn, once), its notes said; a refused setting ends the command."""
    try:
        for name in ("listen", "connect"):  # before the settings that load a task or the algorithms
            check_endpoints(f"--{name}", options[name] or ())
        cfg, notes = RunConfig.from_sources(
            options, toml=load_toml(config) if config else None, toml_path=config,
            resumed=read_saved_config(resume) if resume else None, resume_dir=resume,
        )
    except ConfigError as e:
        fail(str(e))
    for text in notes:
        note(text, say)
    return cfg.resolved()


def run(cfg: RunConfig, resume: bool, display: bool, say: Console, certify_only=None, also=None) -> dict:
    """The run with its live view (or JSON lines), stopped cleanly by Ctrl-C or SIGTERM; `say` tells
    a person what it waits for (a router that is not up yet); `also` gets every progress record too
    and is closed at the end (its last figure, the certificate once the run finished)."""
    result = None
    try:
        result = _run(cfg, resume, display, say, certify_only, also)
    finally:
        if also is not None:
            also.close(finished=result is not None and not result.get("interrupted"))
    return result


def _run(cfg: RunConfig, resume: bool, display: bool, say: Console, certify_only, also) -> dict:
    from .. import app as runner
    from ..display import RunDisplay

    stop = threading.Event()
    view = RunDisplay(console) if display else None
    first = threading.Event()  # the first progress record (or the run's end): the starting notices stop
    coordinators = []

    def on_progress(record):
        first.set()
        if view is not None:
            view.on_progress(record)
        else:
            print(json.dumps(record), flush=True)
        if also is not None:
            also(record)

    def attach(coordinator):
        coordinators.append(coordinator)
        if view is not None:
            view.coordinator = coordinator
        # This process is the run's: the modules, the task and its kernels, built by now, live as
        # long as it does. Out of the collector's sight, a full collection cannot stall an update for
        # tens of ms (measured in the workers: 35 ms, every ~75 batches).
        gc.freeze()

    def notices():  # without the live view: a line on stderr after 0.5 s, then every 4 s, until results come
        t0, wait = time.monotonic(), 0.5
        while not first.wait(wait):
            from ..display import starting_line

            tokens = len(coordinators[0].workers) if coordinators else 0
            err_console.print(f"[dim]{starting_line(time.monotonic() - t0, tokens)}[/]", soft_wrap=True, highlight=False)
            wait = 4.0

    with refusals(), stop_on_sigterm(stop, sigint=certify_only is None):
        if view is not None:
            view.__enter__()
        # The live view draws nothing until the end where stdout is no terminal (a log file, a pipe):
        # there, as without the view, the starting notices go to stderr (measured: 18 s of silence
        # from `props-coord start > log` on a fresh host while the workers compiled).
        if certify_only is None and (view is None or not console.is_terminal):
            threading.Thread(target=notices, name="props-starting-notices", daemon=True).start()
        try:
            return runner.start(cfg, resume=resume, on_progress=on_progress, stop=stop, attach=attach,
                                on_wait=lambda message: say.print(f"[yellow]{message}[/]", soft_wrap=True),
                                certify_only=certify_only)
        except KeyboardInterrupt:
            stop.set()
            first.set()
            # Ctrl-C may come before the coordinator wrote its directory (waiting for a router).
            return {"interrupted": True, "nothing_written": not (Path(cfg.run_dir) / "config.json").is_file()}
        finally:
            first.set()
            if view is not None:
                view.__exit__(None, None, None)
    raise AssertionError("unreachable")


def closing_text(result: dict) -> str:
    """The run's last words, the deployable claim first: the held-out certificates (each with its
    probability), then why it stopped and the in-run bound, named for what it is (eq. 5 on the data
    that chose the policy: no probability is claimed for it, and lies no audit caught may sit in that
    data), as a person should read it (vacuous, undefined and why)."""
    b, trivial = result["bound"], result.get("b", float("inf"))
    reasons = ", ".join(k for k, v in result["stopped_by"].items() if v) or "stopped"
    cert = result.get("certificate") or {}
    certificates = "".join(f"[bold]certificate[/] ({t['target']}): {t['text']}\n" for t in cert.get("targets", []))
    if cert.get("joint"):
        certificates += f"{cert['joint']}\n"
    return (
        certificates
        + f"[bold green]done[/] after iteration {result['iteration']} ({reasons}); in-run bound ({INRUN_WHAT}): cost "
        f"{bound_claim(b['cost'], trivial, b.get('undefined_reason'))}, P(collision) "
        f"{bound_claim(b['collision'], 1.0, b.get('undefined_reason'))}. "
        f"Empirical cost {result['cost_mean']:.4g}, collisions {100 * result['collision_rate']:.1f}%. "
        f"Final policy: {Path(result['run_dir']) / 'final_policy.json'}"
    )


@app.command(cls=o.renamed("certify"))
def certify(
    run_dir: o.RunDir, certify_samples: o.CertifySamples = None, gains: o.Gains = "mean", listen: o.Listen = None,
    connect: o.Connect = None, zenoh_config: o.ZenohConfig = None, worker_zenoh_config: o.WorkerZenohConfig = None,
    local_workers: o.LocalWorkers = None, certify_until: o.CertifyUntil = None, state_key: o.StateKey = None,
) -> None:
    """Certify a finished run on held-out rollouts: its final Gaussian policy, and one gain vector
    (the controller a robot runs), each on K samples drawn after they were fixed, from seed blocks no
    training batch and no earlier claim used. Each call is the run's next claim in its ledger
    (certificates/NNNN.json, certificate.json the latest), and every claim ever made for the run holds
    jointly at the level printed; the same request again returns its earlier claim (K: the run's
    --certify-samples, else 10 times M)."""
    cfg, job = certification_job(run_dir, given(locals(), *CERTIFY_SETTINGS), gains)
    result = run(cfg, False, False, console, certify_only=job)
    if result.get("interrupted"):
        console.print("[yellow]interrupted[/]; nothing is certified until its samples are in: run the same command "
                      "again (it takes up the same reservation)", soft_wrap=True)
        raise typer.Exit(130)
    cert = result["certificate"]
    for t in cert["targets"]:
        console.print(f"[bold]certificate[/] ({t['target']}): {t['text']}", soft_wrap=True)
    if cert.get("joint"):
        console.print(cert["joint"], soft_wrap=True)
    claim = cert.get("claim")
    console.print(f"wrote {run_dir / 'certificates' / f'{claim:04d}.json'} (claim {claim})" if isinstance(claim, int)
                  else f"wrote {run_dir / 'certificate.json'}", soft_wrap=True)


@app.command()
def verify(
    path: Annotated[Path, typer.Argument(metavar="CERTIFICATE", help="A certificate file (certificates/NNNN.json, certificate.json) or a run directory.")],
    resimulate: Annotated[int, typer.Option(min=0, metavar="N", help="Random samples re-simulated here with the named task version.")] = 100,
) -> None:
    """Check a certificate offline, with no bus and no coordinator: every bound recomputed from its
    samples file, the file's SHA-256, N samples re-simulated with the named task version, and the
    seeds the stated certification blocks (disjoint from training). Exit 0 only when all holds;
    one line per failure otherwise."""
    from .. import verify as check

    raise typer.Exit(check.main(path, resimulate))


def certification_job(run_dir: Path, options: dict, gains: str) -> tuple[RunConfig, tuple[dict, list]]:
    """The finished run's config on this bus, and (its final record, the targets to certify); a
    run that has not finished, bad gains or K = 0 end the command."""
    from .. import certification

    need_run_dir(run_dir)
    try:
        cfg, _ = RunConfig.from_sources(options, resumed=read_saved_config(run_dir), resume_dir=run_dir)
        cfg = cfg.resolved()
        final_path = run_dir / "final_policy.json"
        if not final_path.is_file():
            raise ConfigError(f"{run_dir} has not finished (no final_policy.json); continue it with props-coord start --resume {run_dir}")
        final = json.loads(final_path.read_text())
        targets = certification.targets(final, certification.parse_gains(gains, final["gain_names"], final["mu"]),
                                        until=certification.parse_until(cfg.certify_until))
        if cfg.certify_samples == 0:
            raise ConfigError("--certify-samples 0 certifies nothing; give K >= 1")
    except (ConfigError, certification.GainsError, ValueError) as e:
        fail(str(e))
    return cfg, (final, targets)
