"""Every option of props-coord, declared once: a typed alias per setting, shared by each command that
takes it, its help from the config class that owns the setting (RunConfig, EvalConfig), and the
spellings renamed for consistency, still accepted (hidden) with a note. docs/cli.md is this table
written out: option, commands, config key, JSON field.

Nothing here imports more than typer and the config module: the help and every refusal of a bad
option start fast (tests/test_cli.py checks which modules a refusal loads).
"""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from typer.core import TyperCommand

from ..config import RunConfig


def run_setting(name: str, *flags: str, metavar: str, **kw):
    """An option documented by its RunConfig field: one help text and one default, in one place.
    The command's own default stays None ("not given"), so RunConfig.from_sources decides."""
    shown, text = RunConfig.default_of(name), RunConfig.field_docs()[name]
    if shown not in ("", None, (), -1) and "default" not in text:
        text += f"  [default: {shown}]"
    return typer.Option(*(flags or ("--" + name.replace("_", "-"),)), metavar=metavar, help=text, **kw)


# ---- the bus: start, certify, evaluate (a router of their own or --connect); status, watch, dashboard, follow
Connect = Annotated[Optional[list[str]], typer.Option(
    "--connect", "-c", metavar="EP", help="Router endpoint(s) to join as a client, e.g. tcp/10.0.0.5:7447 (repeatable); "
    "start, certify and evaluate embed a router instead when none is given; the others join tcp/127.0.0.1:7447.")]
Listen = Annotated[Optional[list[str]], run_setting("listen", "--listen", "-l", metavar="EP")]
ZenohConfig = Annotated[Optional[str], typer.Option(
    "--zenoh-config", metavar="FILE", help="Zenoh config file of this command's session: TLS, credentials, access control "
    "(the profiles in deploy/zenoh/).")]
WorkerZenohConfig = Annotated[Optional[str], run_setting("worker_zenoh_config", metavar="FILE")]
LocalWorkers = Annotated[Optional[int], run_setting("local_workers", metavar="N")]
Procs = Annotated[int, typer.Option("--procs", "-p", min=1, metavar="N", help="Worker processes on this machine (one core each).")]

# ---- the search: start (and evaluate, where it shares a setting's meaning)
Task = Annotated[Optional[str], run_setting("task", metavar="NAME")]
Algorithm = Annotated[Optional[str], run_setting("algorithm", "--algorithm", "-a", metavar="NAME")]
M = Annotated[Optional[int], run_setting("M", "-M", metavar="N")]
BatchSeconds = Annotated[Optional[float], run_setting("batch_seconds", metavar="S")]
L = Annotated[Optional[int], run_setting("L", "-L", metavar="N")]
Delta = Annotated[Optional[float], run_setting("delta", metavar="P")]
Seed = Annotated[Optional[int], run_setting("seed", metavar="N")]
def _threshold(text: str | None) -> float | None:
    """--bound-threshold X, or `none` (no threshold: run to --max-iterations), stored as 0."""
    if text is None:
        return None
    if text.strip().lower() == "none":
        return 0.0
    try:
        return float(text)
    except ValueError:
        raise typer.BadParameter(f"{text!r} is neither a number nor 'none'") from None


BoundThreshold = Annotated[Optional[float], run_setting("bound_threshold", metavar="X|none", parser=_threshold)]
CollisionThreshold = Annotated[Optional[float], run_setting("collision_threshold", metavar="P")]
MaxIterations = Annotated[Optional[int], run_setting("max_iterations", metavar="N")]
PipelineDepth = Annotated[Optional[int], run_setting("pipeline_depth", metavar="D")]
CertifySamples = Annotated[Optional[int], run_setting("certify_samples", metavar="K")]
RunId = Annotated[Optional[str], run_setting("run_id", metavar="ID")]
RunDirOpt = Annotated[Optional[str], run_setting("run_dir", metavar="DIR")]
CoordinatorThreads = Annotated[Optional[int], run_setting("coordinator_threads", metavar="N")]
CheckpointSeconds = Annotated[Optional[float], run_setting("checkpoint_seconds", metavar="S")]
ConfigFile = Annotated[Optional[Path], typer.Option(
    "--config", metavar="FILE", help="TOML file of settings (README, \"Commands\"); options given on the command line win.")]
Resume = Annotated[Optional[Path], typer.Option(
    "--resume", metavar="RUN_DIR", help="Continue the run in this directory from its last checkpoint; it keeps the settings that decide its result.")]
Display = Annotated[bool, typer.Option(
    help="Live progress table; --no-display prints one JSON progress line per iteration on stdout (and everything else on stderr).")]
TensorBoard = Annotated[Optional[Path], typer.Option(
    "--tensorboard", metavar="DIR", help="Write TensorBoard event files to DIR/<run id>: the progress as scalars "
    "(cost, bounds, collisions, mu, sigma, rollouts/s) and trajectory figures; needs pip install 'props-zenoh[tensorboard]'.")]
StateKey = Annotated[Optional[str], run_setting("state_key", metavar="FILE")]
CertifyUntil = Annotated[Optional[str], run_setting("certify_until", metavar="TARGET")]
FiguresEvery = Annotated[Optional[int], typer.Option(
    "--tensorboard-figures-every", min=0, metavar="K", help="With --tensorboard: the policy's rollouts as an image "
    "every K iterations and at the last one (0: never; default 10); tasks with positions only, drawn by a low-priority "
    "process. Kept with --tensorboard in the run directory: --resume goes on with both.")]

# ---- run directories: certify, plot, export
RunDir = Annotated[Path, typer.Argument(metavar="RUN_DIR", help="A run directory written by props-coord start (props-coord ls lists them).")]
Out = Annotated[Optional[Path], typer.Option("--out", metavar="DIR", help="Folder to write into (default: in the run directory).")]
Gains = Annotated[str, typer.Option(
    "--gains", metavar="mean|k1=..,k2=..", help="The gain vector certified beside the policy: its mean, or every gain by name.")]

# ---- observing: status, watch, ls
RunFilter = Annotated[str, typer.Option("--run", metavar="ID", help="Run id; default: every run on the bus (watch --run also exits when that run finishes).")]
Json = Annotated[bool, typer.Option("--json", help="Machine output: one JSON object per line on stdout (watch: each progress "
                                    "record, and the certified and run_finished events).")]


# ---- evaluate's own (its defaults: coordinator.evaluation.evaluate.EvalConfig, not imported for --help)
Trials = Annotated[Optional[int], typer.Option("--trials", metavar="T", help="Training trials T per algorithm (paper: 10).  [default: 10]")]
TestContexts = Annotated[Optional[int], typer.Option(
    "--test-contexts", "-K", metavar="K", help="Test contexts K each final policy runs on (paper: 1000).  [default: 1000]")]
Algorithms = Annotated[Optional[str], typer.Option(
    "--algorithms", metavar="A,B,..", help="The algorithms compared, a comma list; the first is Table I's reference.  "
    "[default: props,rwr,reps,pgpe,lsfd,cmaes]")]
TrainingIterations = Annotated[Optional[int], typer.Option(
    "--max-iterations", metavar="N", help="Batches per training run: with no bound threshold every run does exactly this "
    "many (the paper's figures: 100).  [default: 100]")]
EvalSeed = Annotated[Optional[int], typer.Option(
    "--seed", metavar="N", help="Trial t trains on seed root N + t, for every algorithm; the test contexts use N + 1000000.  [default: 0]")]
EvalDir = Annotated[Optional[Path], typer.Option(
    "--eval-dir", metavar="DIR", help="Evaluation directory (default runs/evaluate-<task>); an existing one is continued.")]
Hyperparameters = Annotated[Optional[Path], typer.Option(
    "--hyperparameters", metavar="FILE", help="TOML of the algorithms' hyperparameters: [<alg>] and [<task>.<alg>] tables "
    "(default: the tuned values shipped in coordinator/evaluation/tuned_hyperparameters.toml).")]
ReportOnly = Annotated[bool, typer.Option(help="Only recompute statistics, figures and report.md of a complete evaluation.")]
Prefix = Annotated[str, typer.Option("--prefix", metavar="EVAL_ID", help="Serve the runs whose id starts with this (an evaluation's id).")]


# Spellings renamed so that one name means one thing across commands and matches its config key:
# {command: {old: new}}. Still accepted, hidden from --help, with a note on stderr.
RENAMED = {
    "certify": {"--samples": "--certify-samples"},  # -K was also test contexts in evaluate; the key is certify_samples
    "evaluate": {"--iterations": "--max-iterations", "--algorithm-config": "--hyperparameters"},
    "dashboard": {"--listen": "--http", "-l": "--http"},  # --listen is a Zenoh endpoint everywhere else
}


def renamed(command: str) -> type[TyperCommand]:
    """The command class of `command`: it reads the old spellings of RENAMED as the new ones."""
    table = RENAMED[command]

    class Renamed(TyperCommand):
        def parse_args(self, ctx, args):
            out, rest = [], list(args)
            while rest:
                arg = rest.pop(0)
                if arg == "--":
                    out += [arg, *rest]
                    break
                name, eq, value = arg.partition("=")
                if name in table:
                    from .common import note

                    note(f"{name} is now {table[name]} (the old name still works, for now)")
                    arg = table[name] + eq + value
                out.append(arg)
            return super().parse_args(ctx, out)

    return Renamed
