"""`props-coord check-task`: a task against the task contract (docs/tasks.md)."""
from __future__ import annotations

from typing import Annotated

import typer

from .common import app, console, fail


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

    from ..leases import LeasePolicy

    try:
        task = default_task(name)
    except TaskSpecError as e:
        fail(str(e))
    except Exception as e:  # the plugin's own code (its Params defaults, its __init__)
        fail(f"task {name!r} cannot be built with its default parameters: {type(e).__name__}: {e}", 1)
    lease = LeasePolicy()  # a first lease (first_size samples) must be in before min_deadline_s
    report = run_checks(task, samples=samples, seed=seed, max_rollout_s=lease.min_deadline_s / lease.first_size)
    console.print(report.text(), markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(0 if report.passed else 1)
