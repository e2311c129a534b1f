"""Many runs, one bus: a sequence of training and evaluation runs on one Zenoh session and one set of
workers (an evaluation, a hyperparameter sweep).

    with Campaign(bus_config, prefix="ev1a2b3c", local_workers=2) as c:
        final = c.run(run_config)          # skipped if done, resumed if interrupted

Each run is an ordinary coordinator run (coordinator.run.Coordinator) on the campaign's session
(an embedded router, or a client of --connect routers) with its own run id, so it keeps every
guarantee of a run: determinism, leases, checkpoints, progress on the bus. Workers follow the
campaign: a follower serves whichever coordinator whose run id starts with the prefix is alive,
leaves when that run says it finished (or its coordinator token disappears), then looks for the
next. Local followers are started once for the whole campaign, as every worker process is
(rollout_worker.worker.start_processes: a fresh interpreter each); on other hosts run
`props-coord follow --connect ROUTER --prefix PREFIX`.

Resumable, one run at a time: a run directory with final_policy.json and final_batch.npz is done
and not recomputed; one with an unfinished checkpoint is resumed from it; one whose checkpoint
says finished but whose final files are gone is recomputed from scratch (runs are deterministic,
so the result is the same).
"""
from __future__ import annotations

import dataclasses
import logging
import os
import shutil
import threading
from pathlib import Path
from typing import Callable

from protocol import bus, keys
from rollout_worker.worker import WorkerConfig, WorkerProcess, start_processes

from .. import checkpoint as ckpt
from ..app import local_worker_targets, open_session, session_config
from ..config import RunConfig
from ..run import Coordinator

log = logging.getLogger("props.campaign")


def run_done(run_dir: Path) -> bool:
    return (Path(run_dir) / ckpt.FINAL).is_file() and (Path(run_dir) / ckpt.FINAL_BATCH).is_file()


def run_state(run_dir: Path) -> str:
    """'done', 'partial' (an unfinished checkpoint to resume), 'stale' (finished, final files lost)
    or 'new'."""
    run_dir = Path(run_dir)
    if run_done(run_dir):
        return "done"
    if (run_dir / ckpt.CHECKPOINT).is_file():
        # A checkpoint refused as corrupt or edited (CheckpointError) stops the evaluation with its
        # name: a run directory is never deleted because of what someone wrote into it.
        finished = ckpt.load_checkpoint(run_dir).get("finished")
        return "stale" if finished else "partial"
    return "new"


# ---- followers (worker side) -------------------------------------------------------------------


def follower_config(config: WorkerConfig, prefix: str, poll_s: float = 0.1) -> WorkerConfig:
    """A worker of the campaign: unpinned, it serves the runs whose id starts with `prefix` one after
    another on one session (a zenoh router keeps memory of every client session it has seen carry
    traffic, about 16 MB per run of M = 300 in our measurements), leaving each when it finishes or
    its coordinator is gone, and skipping one whose task spec it cannot run."""
    return dataclasses.replace(config, run="", prefix=prefix, exit_when_done=False, discover_s=poll_s)


def start_followers(config: WorkerConfig, prefix: str, procs: int, log_level: int = logging.WARNING) -> list[WorkerProcess]:
    """`procs` follower processes, started as every worker process is (start_processes)."""
    return start_processes(follower_config(config, prefix), procs, log_level)


def stop_followers(procs: list[WorkerProcess], timeout: float = 10.0) -> None:
    for p in procs:
        if p.is_alive():
            p.terminate()  # SIGTERM: the follower finishes its submission attempt and leaves
    for p in procs:
        p.join(timeout)
        if p.is_alive():
            p.kill()
            p.join(5)


# ---- the campaign (coordinator side) -----------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class BusConfig:
    """Where the campaign's runs happen (the bus settings of RunConfig, same names and meaning)."""

    listen: tuple[str, ...] = (bus.DEFAULT_LISTEN,)
    connect: tuple[str, ...] = ()
    zenoh_config: str = ""
    worker_zenoh_config: str = ""  # the local workers' profile (their certificate, with a secure profile)
    local_workers: int = 2
    link_lease_ms: int = 3000

    @classmethod
    def from_options(cls, options: dict) -> "BusConfig":
        """From the command line's bus settings (None or empty: not given); local_workers -1 or
        None is one per core, as for a run."""
        given = {k: v for k, v in options.items() if v is not None and v != [] and v != ()}
        unknown = sorted(set(given) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown bus setting(s) {unknown}")
        for name in ("listen", "connect"):
            if name in given:
                given[name] = tuple(given[name])
        if given.get("local_workers", -1) < 0:
            given["local_workers"] = os.cpu_count() or 1
        return cls(**given)

    def apply(self, config: RunConfig) -> RunConfig:
        """A run's config placed on this bus (local workers are the campaign's, not the run's)."""
        return dataclasses.replace(
            config, listen=self.listen, connect=self.connect, zenoh_config=self.zenoh_config, local_workers=0, link_lease_ms=self.link_lease_ms
        )

    def worker_config(self, prefix: str, listening: list[str]) -> WorkerConfig:
        """The config of the campaign's local workers: the routers it joins, else the one it
        embeds (listening on `listening`), with the workers' own profile."""
        return WorkerConfig(connect=local_worker_targets(self.connect, listening, self.worker_zenoh_config),
                            worker_id="" if self.worker_zenoh_config else f"local-{prefix}",  # secure: the CN
                            zenoh_config=self.worker_zenoh_config, link_lease_ms=self.link_lease_ms)


class Campaign:
    def __init__(self, bus_config: BusConfig, prefix: str, stop: threading.Event | None = None, log_level: int = logging.WARNING):
        keys.check_id(prefix, "campaign prefix")
        self.bus_config = bus_config
        self.prefix = prefix
        self.stop = stop or threading.Event()
        self.log_level = log_level
        self.session = None
        self.followers: list[WorkerProcess] = []

    def __enter__(self) -> "Campaign":
        bc = self.bus_config
        conf = session_config(bc.apply(RunConfig(task="quadratic")))
        # Refused (a secure endpoint without the workers' profile) before the bus opens.
        wcfg = bc.worker_config(self.prefix, bus.endpoints(conf, "listen")) if bc.local_workers > 0 else None
        self.session = open_session(conf, stop=self.stop, on_wait=log.warning)
        if self.session is None:
            raise ConnectionError("stopped while waiting for a Zenoh router")
        if wcfg is not None:
            self.followers = start_followers(wcfg, self.prefix, bc.local_workers, self.log_level)
        return self

    def __exit__(self, *exc) -> None:
        try:
            stop_followers(self.followers)
        finally:
            if self.session is not None:
                self.session.close()
                self.session = None

    def run(self, config: RunConfig, on_progress: Callable[[dict], None] | None = None) -> dict | None:
        """Run one run to its stopping rule (or skip it if done); its final record, or None if the
        campaign was stopped meanwhile."""
        if not config.run_id.startswith(self.prefix):
            raise ValueError(f"run id {config.run_id!r} does not start with the campaign prefix {self.prefix!r}")
        run_dir = Path(config.run_dir)
        state = run_state(run_dir)
        if state == "done":
            return ckpt.read_json(run_dir / ckpt.FINAL)
        if state == "stale":
            log.warning("%s finished but its final files are gone: recomputing it", run_dir)
            shutil.rmtree(run_dir)
        coordinator = Coordinator(self.bus_config.apply(config), resume=state == "partial", on_progress=on_progress)
        result = coordinator.run(self.session, self.stop)
        if result.get("interrupted"):
            return None
        return result
