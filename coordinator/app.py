"""Start a run: open the bus (embedded router or client), start local workers, run, clean up."""
from __future__ import annotations

import logging
import re
import threading
import time
from typing import TYPE_CHECKING, Callable

from protocol import bus

from .config import ConfigError, RunConfig, check_endpoints

if TYPE_CHECKING:
    from rollout_worker.worker import WorkerConfig

    from .run import Coordinator

log = logging.getLogger("props.coordinator")


class LocalWorkersFailed(RuntimeError):
    """Every local worker process died and no other worker serves the run: it would wait forever."""


def local_endpoint(endpoint: str) -> str:
    """Where a worker on this machine reaches a listening endpoint (0.0.0.0 and [::] mean any)."""
    return re.sub(r"^(tcp|tls|udp|quic)/(0\.0\.0\.0|\[::\])(:\d+)$", r"\1/127.0.0.1\3", endpoint)


def session_config(config: RunConfig):
    """The zenoh config of the coordinator's session; a malformed endpoint is a ConfigError naming its option."""
    check_endpoints("--connect", config.connect)
    check_endpoints("--listen", config.listen)
    if config.connect:
        return bus.make_config(
            "client", connect=list(config.connect), config_file=config.zenoh_config or None, link_lease_ms=config.link_lease_ms
        )
    return bus.make_config(
        "router", listen=list(config.listen), config_file=config.zenoh_config or None, link_lease_ms=config.link_lease_ms
    )


# zenoh's errors end with the place in its Rust sources that raised them: " at /root/.cargo/.../tcp.rs:61."
_RUST_SOURCE = re.compile(r"\s*\bat \S+\.rs:\d+\.?")


def without_rust_sources(text: str) -> str:
    return _RUST_SOURCE.sub("", text)


def open_session(conf, *, stop=None, on_wait=None, give_up_s=None):
    """bus.open_session, its ConnectionError said as a person can act on it: a port in use names
    the two ways on (another port, or join the router that holds it); no Rust source paths."""
    try:
        return bus.open_session(conf, stop=stop, on_wait=on_wait or log.warning, give_up_s=give_up_s)
    except ConnectionError as e:
        raise ConnectionError(bus_error_text(str(e))) from None


def bus_error_text(text: str) -> str:
    text = without_rust_sources(text)
    m = re.search(r"bound to (?P<ep>(?P<proto>\w+)/(?P<host>\[[^\]\s]+\]|[^\s:\[\]]+):\d+)", text)
    if m and "Address already in use" in text:
        return (f"{m['ep']} is already in use by another process: choose another port with --listen "
                f"{m['proto']}/{m['host']}:PORT, or --connect {m['ep']} to join the Zenoh router already there")
    if m and "Cannot assign requested address" in text:
        return (f"{m['ep']} is not an address of this host: listen on one of its own, e.g. --listen "
                f"{m['proto']}/127.0.0.1:7447 (this host only) or --listen {m['proto']}/0.0.0.0:7447 (every interface)")
    return text


def local_worker_config(config: RunConfig, conf) -> WorkerConfig:
    """Local workers join the routers the coordinator joined, or the one it embeds."""
    from rollout_worker.worker import WorkerConfig

    return WorkerConfig(
        connect=local_worker_targets(config.connect, bus.endpoints(conf, "listen"), config.worker_zenoh_config),
        # With a worker profile (a certificate) the id is its certificate's CN: the secure router binds ids to it.
        run=config.run_id, worker_id="" if config.worker_zenoh_config else f"local-{config.run_id}",
        zenoh_config=config.worker_zenoh_config, exit_when_done=True, link_lease_ms=config.link_lease_ms,
        warm_up=config.task,
    )


def local_worker_targets(connect, listen, worker_zenoh_config: str) -> tuple[str, ...]:
    """Where workers on this machine join: the routers a coordinator joined (connect), else the one
    it embeds (its listen endpoints). Anything but plain TCP needs the workers' own profile."""
    targets = list(connect) or [local_endpoint(e) for e in listen]
    if any(not t.startswith("tcp/") for t in targets) and not worker_zenoh_config:
        raise ConfigError(
            f"local workers would connect to {targets}, which needs credentials: give them a worker profile with "
            "--worker-zenoh-config deploy/zenoh/worker-secure.json5, or run with --local-workers 0"
        )
    return tuple(targets)


def start(
    config: RunConfig,
    *,
    resume: bool = False,
    on_progress: Callable[[dict], None] | None = None,
    stop: threading.Event | None = None,
    attach: Callable[[Coordinator], None] | None = None,
    on_wait: Callable[[str], None] | None = None,
    certify_only: tuple[dict, list] | None = None,
    algorithm=None,
) -> dict:
    """Run to the stopping rule (or until `stop` is set); returns the final record.

    As a client (--connect) it waits for a router, saying so through on_wait (default: a logged
    warning); stopped meanwhile, it returns {"interrupted": True, ...} having written nothing. On
    every way out, local workers are stopped and the session closed. certify_only: (final record,
    targets) of a finished run, to certify it on the bus instead of running the search. algorithm:
    an object following props/algorithms/base.py's ask/tell contract, for a config whose algorithm
    is config.CUSTOM_ALGORITHM + its name (coordinator.api.run builds both)."""
    cfg = config.resolved()
    stop = stop or threading.Event()
    conf = session_config(cfg)
    wcfg = local_worker_config(cfg, conf) if cfg.local_workers > 0 else None  # refuse before writing anything
    # Local workers start first: their interpreters, imports and kernels load while the coordinator
    # opens the router and builds its task (they retry until it listens).
    from rollout_worker.worker import start_processes

    workers = start_processes(wcfg, cfg.local_workers, logging.WARNING) if wcfg is not None else []
    session, finished = None, False
    try:
        # Before the run directory is written: a port in use, or no router, leaves nothing behind.
        session = open_session(conf, stop=stop, on_wait=on_wait)
        if session is None:
            return {"interrupted": True, "iteration": None, "run_dir": cfg.run_dir, "nothing_written": True}
        # Imported after the spawn: its imports (scipy.optimize, numba: 0.5 s) then overlap the
        # workers' start instead of delaying it (measured: the first lease came 0.5 s sooner).
        from .run import Coordinator

        coordinator = Coordinator(cfg, resume=resume, on_progress=on_progress, certify_only=certify_only, algorithm=algorithm)
        if attach is not None:
            attach(coordinator)
        failed: list[str] = []
        if workers:
            _watch_local_workers(workers, coordinator, stop, failed)
        try:
            result = coordinator.run(session, stop)
        finally:
            finished = coordinator.phase == "finished"
        if failed and not finished:
            raise LocalWorkersFailed(failed[0])
    finally:
        try:
            _stop_workers(workers, finished=finished)
        finally:
            if session is not None:
                session.close()
    result["run_dir"] = cfg.run_dir
    return result


def _watch_local_workers(workers, coordinator: "Coordinator", stop: threading.Event, failed: list[str],
                         poll_s: float = 0.5) -> None:
    """Stop the run, with a reason, once every local worker has died (not left: a worker leaves with
    status 0 when the run finishes) while no other worker holds a token on the bus. Without it a run
    whose workers cannot start (an import error, a task they refuse) waited forever."""

    def watch():
        while not stop.is_set() and coordinator.phase != "finished":
            codes = [w.exitcode for w in workers]
            if all(c is not None for c in codes) and any(c != 0 for c in codes):
                with coordinator.lock:
                    others = len(coordinator.workers)
                if not others:
                    failed.append(f"all {len(workers)} local worker process(es) exited (status {sorted(set(codes))}) and no "
                                  "other worker serves the run: see their messages above; the run can be continued with --resume")
                    stop.set()
                    return
            time.sleep(poll_s)

    threading.Thread(target=watch, name="props-local-workers", daemon=True).start()


def _stop_workers(workers, finished: bool) -> None:
    """Local workers see "finished" and leave; give them a moment to undeclare, then insist."""
    for w in workers:
        w.join(timeout=10 if finished else 0.1)
    for w in workers:
        if w.is_alive():
            w.terminate()
            w.join(timeout=5)
