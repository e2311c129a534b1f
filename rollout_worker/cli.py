"""`props-worker`: serve rollouts to a PROPS coordinator over Zenoh."""
from __future__ import annotations

import logging
import signal
from typing import Annotated, Optional

import typer

from .worker import EXIT_SPEC_REFUSED, WorkerConfig, run_then_exit, start_processes

app = typer.Typer(add_completion=False, help=__doc__)


@app.command()
def serve(
    connect: Annotated[Optional[list[str]], typer.Option("--connect", "-c", help="Router endpoint(s) to join, e.g. tcp/10.0.0.5:7447 (repeatable); default: the --zenoh-config file's, else tcp/127.0.0.1:7447.")] = None,
    run: Annotated[str, typer.Option("--run", help="Run id to serve; default: the first coordinator found on the bus.")] = "",
    procs: Annotated[int, typer.Option("--procs", "-p", min=1, help="Simulation processes on this machine (spawned; one core each).")] = 1,
    worker_id: Annotated[str, typer.Option("--id", help="Worker id prefix (unique on the bus); default host-pid-random.")] = "",
    zenoh_config: Annotated[Optional[str], typer.Option("--zenoh-config", help="Zenoh config file (TLS, credentials; see deploy/).")] = None,
    exit_when_done: Annotated[bool, typer.Option("--exit-when-done", help="Exit when the run finishes (or its coordinator is gone) instead of waiting for it to come back; for an evaluation's many runs use props-coord follow.")] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False,
) -> None:
    """Pull leases of sample indices, simulate them, and submit the costs until acknowledged.

    Stateless: start and stop workers at any time, on any host that reaches a router of the run.
    SIGINT/SIGTERM stops cleanly (leases in flight are reissued by the coordinator).
    """
    level = logging.DEBUG if verbose else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    config = WorkerConfig(connect=tuple(connect or ()), run=run, worker_id=worker_id, zenoh_config=zenoh_config or "", exit_when_done=exit_when_done)
    children = start_processes(config, procs, level)

    def forward(signum, _frame):
        for c in children:
            if c.pid and c.is_alive():
                c.terminate()  # SIGTERM: each child finishes its submission attempt and leaves

    signal.signal(signal.SIGINT, forward)
    signal.signal(signal.SIGTERM, forward)
    codes = []
    for c in children:
        c.join()
        codes.append(c.exitcode)
    if EXIT_SPEC_REFUSED in codes:
        raise typer.Exit(EXIT_SPEC_REFUSED)
    raise typer.Exit(0 if all(c in (0, -signal.SIGTERM) for c in codes) else 1)


def main() -> None:
    run_then_exit(app)


if __name__ == "__main__":
    main()
