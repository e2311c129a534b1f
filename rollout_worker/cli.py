"""`props-worker`: serve rollouts to a PROPS coordinator over Zenoh."""
from __future__ import annotations

import logging
import signal
import time
from typing import Annotated, Optional

import typer

from .lifecycle import supervise
from .worker import EXIT_SPEC_REFUSED, WorkerConfig, run_then_exit, start_processes

# The same layout as props-coord's (coordinator/cli/common.py): plain help, metavars a person reads
# (EP, ID, N, FILE), no rich boxes and no <bool> for a flag.
app = typer.Typer(add_completion=False, rich_markup_mode=None, help=__doc__)


def task_table() -> str:
    """One line per task this host can run (the props.tasks entry points), or why one cannot load."""
    from .tasks import TaskSpecError, registry, task_class

    lines = []
    for name, entry in sorted(registry().items()):
        try:
            cls = task_class(name)
            what = f"version {cls.version}  {cls.description or cls.__doc__ or ''}".strip()
        except TaskSpecError as e:
            what = f"cannot load: {e}"
        lines.append(f"{name:<14} {entry.provider:<24} {what}")
    return "\n".join(lines) if lines else "no tasks registered: is props-zenoh installed (pip install -e .)?"


def _list_tasks(value: bool) -> None:
    if value:
        typer.echo(task_table())
        raise typer.Exit(0)


def _warm_cache(value: bool) -> None:
    if value:
        from .process import warm_cache

        raise typer.Exit(1 if warm_cache(say=typer.echo) else 0)


@app.command()
def serve(
    connect: Annotated[Optional[list[str]], typer.Option("--connect", "-c", metavar="EP", help="Router endpoint(s) to join, e.g. tcp/10.0.0.5:7447 (repeatable); default: the --zenoh-config file's, else tcp/127.0.0.1:7447.")] = None,
    run: Annotated[str, typer.Option("--run", metavar="ID", help="Run id to serve, waiting for its coordinator whatever happens (it may be resumed); default: the runs found on the bus, one after another (a run that finished, or whose coordinator is gone, is left for the next).")] = "",
    procs: Annotated[int, typer.Option("--procs", "-p", min=1, metavar="N", help="Simulation processes on this machine (each a fresh interpreter; one core each).")] = 1,
    worker_id: Annotated[str, typer.Option("--id", metavar="ID", help="Worker id prefix (unique on the bus); default: the CN of the --zenoh-config's certificate (the secure "
                                                                   "profile binds ids to it), else host-pid-random.")] = "",
    zenoh_config: Annotated[Optional[str], typer.Option("--zenoh-config", metavar="FILE", help="Zenoh config file of this worker's sessions: TLS, credentials (profiles in deploy/zenoh/, e.g. worker-secure.json5).")] = None,
    exit_when_done: Annotated[bool, typer.Option("--exit-when-done", help="Exit when the run finishes (or its coordinator is gone) instead of waiting for it to come back; with --procs, all processes leave once one has seen that. For an evaluation's many runs use props-coord follow.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log debug messages.")] = False,
    list_tasks: Annotated[bool, typer.Option("--list-tasks", is_eager=True, callback=_list_tasks, help="List the tasks this worker can run (the props.tasks entry points of the installed packages) and exit.")] = False,
    warm_cache: Annotated[bool, typer.Option("--warm-cache", is_eager=True, callback=_warm_cache, help="Compile every task's kernels into numba's cache and exit (1 if a task failed to simulate; tasks this host cannot load are skipped). Run once per host after installing or upgrading, as the workers' user and with their NUMBA_CACHE_DIR: a worker then reaches its first result in about a second instead of compiling first (5-10 s).")] = False,
) -> None:
    """Pull leases of sample indices, simulate them, and submit the costs until acknowledged.

    Stateless: start and stop workers at any time, on any host that reaches a router of the run.
    Until a router answers it says what it waits for. SIGINT/SIGTERM stops it within 2 s (leases in
    flight are reissued by the coordinator); its simulation processes leave if it is killed outright.
    """
    level = logging.DEBUG if verbose else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    config = WorkerConfig(connect=tuple(connect or ()), run=run, worker_id=worker_id, zenoh_config=zenoh_config or "", exit_when_done=exit_when_done)
    children = start_processes(config, procs, level)
    stopping: list[float] = []  # when the first SIGINT/SIGTERM came

    def forward(signum, _frame):
        stopping.append(time.monotonic())
        for c in children:
            if c.pid and c.is_alive():
                c.terminate()  # SIGTERM: each child leaves within STOP_GRACE_S (worker.leave_soon)

    signal.signal(signal.SIGINT, forward)
    signal.signal(signal.SIGTERM, forward)
    codes = supervise(children, stopping, leave_together=exit_when_done)
    if EXIT_SPEC_REFUSED in codes:
        raise typer.Exit(EXIT_SPEC_REFUSED)
    raise typer.Exit(0 if all(c in (0, -signal.SIGTERM) for c in codes) else 1)


def main() -> None:
    run_then_exit(app)


if __name__ == "__main__":
    main()
