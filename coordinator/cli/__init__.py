"""`props-coord`: run PROPS (or a baseline) over Zenoh, and watch, list or query runs.

One module per kind of command, each a few lines that build a config and call one function:
search (start, certify), observe (status, watch, dashboard), disk (ls, plot, export), tasks
(check-task), evaluation (evaluate, follow). Every option is declared once, in options.py, and
docs/cli.md tables them. Importing this package loads typer, rich and the config module, nothing
heavier: `--help` and a refused option never import numba, scipy, matplotlib or a task's kernels.
"""
from __future__ import annotations

import sys

# Each module registers its commands on app; --help lists them in this order.
from . import search  # noqa: I001  start, certify
from . import observe  # status, watch, dashboard
from . import disk  # ls, plot, export
from . import tasks  # check-task
from . import evaluation  # evaluate, follow
from .common import app
from .search import closing_text

# Loaded by a command that did real work (a run): its exit skips the interpreter's teardown (a closed
# zenoh session alone costs nothing measurable at exit).
_HEAVY = ("numba", "scipy", "torch", "matplotlib")


def main() -> None:
    """The console script: the typer app, then the exit. After real work the exit is immediate
    (rollout_worker.worker.exit_process: the teardown took 0.15-0.3 s with numba, scipy and zenoh
    loaded); after --help or a refusal there is nothing to skip, and nothing more is imported."""
    try:
        app()
        code = 0
    except SystemExit as e:
        code = e.code
    if any(m in sys.modules for m in _HEAVY):
        from rollout_worker.worker import exit_process

        exit_process(code)
    raise SystemExit(code)


__all__ = ["app", "main", "closing_text"]
