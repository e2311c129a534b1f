"""The Python API: a whole run from a script, a notebook or an interactive session.

    from coordinator.api import run

    result = run("car", M=300, max_iterations=50, on_progress=lambda r: print(r["iteration"], r["bound"]["cost"]))
    result.mu, result.sigma          # the final policy
    result.certificate               # the held-out certificate (certificate.json), or None
    result.progress                  # every progress record (docs/protocol.md)

It is `props-coord start` without the command line: the same settings (RunConfig's fields, by
name), the same embedded router and local worker processes, the same run directory. Local workers
are fresh interpreters started as `python -m rollout_worker.process`, never a re-import of the
caller's __main__, so no `if __name__ == "__main__":` guard is needed (with multiprocessing's spawn
a script without it started its workers again in every worker, they died and the run hung). A run
whose local workers all die, with nobody else serving it, ends with LocalWorkersFailed instead of
waiting forever.

`algorithm` is a name ("props", "rwr", ...) or an object following the ask/tell contract of
props/algorithms/base.py (subclass props.algorithms.Algorithm): the run's config then names it
"custom:<its name>", and only the same object can resume that run.
"""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from . import checkpoint as ckpt
from .app import LocalWorkersFailed, start
from .config import CUSTOM_ALGORITHM, ConfigError, RunConfig, read_saved_config
from .certification import CERTIFICATE

log = logging.getLogger("props.api")

# What an algorithm object must have (props/algorithms/base.py): the run calls these and nothing else
# (inrun_bound: the in-run bound each progress record reports, on the run's window at its delta).
ALGORITHM_CONTRACT = ("name", "needs_history", "init", "plan", "tell", "policy", "inrun_bound", "state_to_data",
                      "state_from_data")


@dataclass(frozen=True)
class Result:
    """A finished (or interrupted) run. mu, sigma: the final Gaussian over the gains (sigma the
    standard deviations; factor the Cholesky-type factor the algorithm keeps)."""

    run_dir: Path
    run_id: str
    interrupted: bool
    iteration: int | None = None
    gain_names: tuple[str, ...] = ()
    mu: np.ndarray | None = None
    factor: np.ndarray | None = None
    bound: dict | None = None  # the paper's in-run bound of the final policy (cost, collision, ...)
    stopped_by: dict | None = None
    certificate: dict | None = None  # certificate.json: the held-out claims (docs/protocol.md)
    progress: list[dict] = field(default_factory=list)
    final: dict | None = None  # final_policy.json as written

    @property
    def sigma(self) -> np.ndarray | None:
        if self.factor is None:
            return None
        f = np.asarray(self.factor)
        return f.copy() if f.ndim == 1 else np.sqrt(np.sum(f * f, axis=1))


def check_algorithm(obj) -> str:
    """The run's algorithm name for an object, or TypeError naming what the contract misses."""
    missing = [name for name in ALGORITHM_CONTRACT if not hasattr(obj, name)]
    if missing:
        raise TypeError(f"algorithm object {obj!r} lacks {missing} of the ask/tell contract "
                        "(props/algorithms/base.py; subclass props.algorithms.Algorithm)")
    name = obj.name
    if not isinstance(name, str) or not name:
        raise TypeError(f"algorithm object {obj!r}: name must be a non-empty str, got {name!r}")
    return CUSTOM_ALGORITHM + name


def run(
    task: str | None = None,
    algorithm: Any = None,
    *,
    on_progress: Callable[[dict], None] | None = None,
    resume: bool = False,
    stop: threading.Event | None = None,
    **settings,
) -> Result:
    """Run `algorithm` (default PROPS) on `task` (default the car) to its stopping rule, then
    certify the final policy and its mean gains on held-out rollouts.

    settings: any setting of `props-coord start`, by its RunConfig name (M, L, delta, seed,
    max_iterations, bound_threshold, task_params, algorithm_config, local_workers, connect,
    listen, certify_samples, run_dir, ...); an unknown name is refused with the list.
    resume=True continues the run in run_dir from its checkpoint, keeping its settings (as
    `props-coord start --resume`). on_progress(record) is called after every batch, in this
    thread. stop: an Event another thread may set to end the run early (resume it later); Ctrl-C
    does the same. Raises ConfigError for a bad setting, LocalWorkersFailed when the workers cannot
    run (their messages are on stderr)."""
    options = dict(settings)
    if task is not None:
        options["task"] = task
    obj = None
    if algorithm is not None and not isinstance(algorithm, str):
        obj, algorithm = algorithm, check_algorithm(algorithm)
    if algorithm is not None:
        options["algorithm"] = algorithm
    for name in ("listen", "connect"):  # one endpoint may be given as a string
        if isinstance(options.get(name), str):
            options[name] = [options[name]]
    if resume:
        if not options.get("run_dir"):
            raise ConfigError("resume=True needs run_dir=<the run's directory>")
        cfg, notes = RunConfig.from_sources(options, resumed=read_saved_config(options["run_dir"]), resume_dir=options["run_dir"])
    else:
        cfg, notes = RunConfig.from_sources(options)
    for note in notes:
        log.info("%s", note)
    cfg = cfg.resolved()
    records: list[dict] = []

    def progress(record: dict) -> None:
        records.append(record)
        if on_progress is not None:
            on_progress(record)

    stop = stop or threading.Event()
    try:
        out = start(cfg, resume=resume, on_progress=progress, stop=stop, algorithm=obj)
    except KeyboardInterrupt:
        stop.set()
        out = {"interrupted": True}
    run_dir = Path(cfg.run_dir)
    final = _read(run_dir / ckpt.FINAL)
    return Result(
        run_dir=run_dir, run_id=cfg.run_id, interrupted=bool(out.get("interrupted")) or final is None,
        iteration=(final or {}).get("iteration", records[-1]["iteration"] if records else None),
        gain_names=tuple((final or {}).get("gain_names", ())),
        mu=np.asarray(final["mu"]) if final else None, factor=np.asarray(final["factor"]) if final else None,
        bound=(final or {}).get("bound"), stopped_by=(final or {}).get("stopped_by"),
        certificate=_read(run_dir / CERTIFICATE), progress=records, final=final,
    )


def _read(path: Path) -> dict | None:
    return ckpt.read_json(path) if path.is_file() else None


__all__ = ["run", "Result", "LocalWorkersFailed", "ConfigError", "ALGORITHM_CONTRACT"]
