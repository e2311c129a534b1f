"""What every props-coord command shares: the app, where text goes, how a command fails, SIGTERM,
a client session, and the options given on a command line as the settings a config class merges."""
from __future__ import annotations

import logging
import signal
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.markup import escape

from ..app import without_rust_sources

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    # Plain help, the same layout as props-worker's: metavars a person reads (N, FILE, EP) and
    # "[default: ...]", not rich's <bool> boxes cut at 80 columns.
    rich_markup_mode=None,
    help="PROPS: PAC Robust Policy Search on a Zenoh bus. `props-coord start` runs the car scenario "
    "to its stopping rule with an embedded router and one local worker per core.",
)
console = Console()
# What a person reads when stdout carries machine output (--no-display, --json): errors, notes, closing text.
err_console = Console(stderr=True, soft_wrap=True)  # no hard wraps: a path or a command stays copyable


@app.callback()
def _options(verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug messages.")] = False) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")


def fail(message: str, code: int = 2):
    """End the command: one line on stderr naming the cause (and the fix), no traceback, no path
    into zenoh's Rust sources; exit 2 for a refused input unless told otherwise."""
    err_console.print(f"[bold red]error:[/] {escape(without_rust_sources(str(message)))}")
    raise typer.Exit(code)


def note(message: str, say: Console | None = None) -> None:
    (say or err_console).print(f"[yellow]note:[/] {escape(message)}", soft_wrap=True)


def given(values: dict, *names: str) -> dict:
    """The command line's settings among `values` (a command's locals): each of `names`, None
    where not given (an empty repeatable option is not given either); lists become tuples."""
    out = {}
    for name in names:
        v = values[name]
        out[name] = tuple(v) if isinstance(v, list) and v else (None if isinstance(v, list) else v)
    return out


CONFIG = "config.json"  # what makes a directory a run's (coordinator.checkpoint.CONFIG; not imported here: --help stays light)


def is_run_dir(path: Path) -> bool:
    return (Path(path) / CONFIG).is_file()


def need_run_dir(path: Path) -> None:
    """A directory that is not a run's ends the command, saying which directories are."""
    if not Path(path).is_dir():
        fail(f"{path}: no such directory; give a run directory (props-coord ls lists them)")
    if not is_run_dir(path):
        fail(f"{path} is not a run directory (no {CONFIG}): give one that props-coord start wrote, e.g. runs/<run id> "
             f"(props-coord ls {path} lists the runs in it)")


@contextmanager
def stop_on_sigterm(stop: threading.Event, sigint: bool = False):
    """SIGTERM sets `stop` (the run checkpoints and leaves) while the command runs, and the previous
    handler is back afterwards: a process that ran a command in-process (a test runner) must still
    die of SIGTERM. sigint (props-coord start): the first Ctrl-C does the same, so that the run
    saves what its skipped checkpoints held (checkpoint_seconds) at an iteration boundary; a second
    one interrupts at once (KeyboardInterrupt), losing at most that much work, as a kill does."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    previous_int = signal.getsignal(signal.SIGINT)

    def first_ctrl_c(*_):
        signal.signal(signal.SIGINT, previous_int)
        err_console.print("[yellow]stopping at the next iteration boundary (checkpointed); Ctrl-C again to stop at once[/]",
                          soft_wrap=True)
        stop.set()

    if sigint:
        signal.signal(signal.SIGINT, first_ctrl_c)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
        if sigint:
            signal.signal(signal.SIGINT, previous_int)


@contextmanager
def refusals():
    """Inside: the errors a run or an evaluation ends with when its input is at fault, said in one
    line with their exit status (docs/run-directory.md): 65 a refused checkpoint, 75 a failed write,
    2 a refused setting or endpoint, a port in use, no router."""
    from ..app import LocalWorkersFailed
    from ..checkpoint import CheckpointError, CheckpointWriteError

    try:
        yield
    except CheckpointWriteError as e:  # the last good checkpoint is kept: free space and --resume
        fail(str(e), CheckpointWriteError.exit_code)
    except CheckpointError as e:  # refused, never loaded: a service must not restart into it
        fail(str(e), CheckpointError.exit_code)
    except (ValueError, FileExistsError, FileNotFoundError, ConnectionError, LocalWorkersFailed) as e:
        fail(str(e))


def client(connect: list[str] | None, zenoh_config: str | None = None, *, give_up_s: float | None = None):
    """A client session of an observer. No router within give_up_s ends the command (exit 1, naming
    the endpoints); without give_up_s it waits, saying so on stderr; Ctrl-C while it waits exits 130."""
    from protocol import bus

    from ..app import open_session
    from ..config import ConfigError, check_endpoints

    try:
        check_endpoints("--connect", connect or ())
        conf = bus.make_config("client", connect=list(connect or ()), config_file=zenoh_config)
    except (ConfigError, ValueError, FileNotFoundError) as e:
        fail(str(e))
    try:
        return open_session(conf, on_wait=lambda message: typer.echo(message, err=True), give_up_s=give_up_s)
    except ConnectionError as e:
        fail(str(e), 1)
    except KeyboardInterrupt:
        raise typer.Exit(130) from None


def need_tensorboard(log_dir: Path | None) -> None:
    """--tensorboard without the tensorboard package: refused (exit 2) before anything is written."""
    if log_dir is not None:
        from ..tensorboard import TensorBoardMissing, require

        try:
            require()
        except TensorBoardMissing as e:
            fail(str(e))


def tensorboard_log(log_dir: Path | None, figures_every: int, run_dir_of):
    """The TensorBoard progress consumer (coordinator/tensorboard.py), or None without --tensorboard."""
    if log_dir is None:
        return None
    from ..tensorboard import TensorBoardLog

    return TensorBoardLog(log_dir, run_dir_of=run_dir_of, figures_every=figures_every)
