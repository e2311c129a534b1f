"""A worker's configuration: where it connects, what it serves, and its caps on one lease."""
from __future__ import annotations

import os
import socket
import uuid
from dataclasses import dataclass

from .report import REPORT_EVERY_S


@dataclass(frozen=True)
class WorkerConfig:
    connect: tuple[str, ...] = ()  # routers (or the coordinator's embedded one); () : the zenoh config's, else tcp/127.0.0.1:7447
    run: str = ""  # run id to serve; '' : the runs found on the bus, one after another (see Worker.run)
    worker_id: str = ""  # '' : the CN of zenoh_config's certificate (secure profile), else host-pid-random (unique on the bus)
    zenoh_config: str = ""  # a zenoh config file (TLS credentials, see deploy/)
    exit_when_done: bool = False  # exit when the run finishes (local workers) instead of waiting for the next
    request_timeout_s: float = 5.0
    link_lease_ms: int = 3000
    prepare_ahead: bool = True  # told to wait, prepare the seed-only work of the lease expected next
    warm_up: str = ""  # a task name: load its kernels and measure a rate before the first lease (local workers)
    prefix: str = ""  # unpinned: serve only runs whose id starts with this (an evaluation's id)
    discover_s: float = 0.5  # unpinned: seconds between two looks for a run on the bus
    # Caps on what one lease may cost, whatever a responder claims (see lease_cap). A lease larger
    # than they allow is simulated up to them and submitted as such: the coordinator takes a
    # submission of a lease's first part and leases the rest again.
    max_lease_samples: int = 16_384  # samples simulated per lease (16 x the coordinator's default max lease)
    max_lease_rollout_steps: int = 4_000_000  # task.work_per_rollout x samples per lease: its time (a quadrotor lease of 1024 is 1.5 M)
    max_lease_bytes: int = 256 << 20  # task.bytes_per_rollout x samples per lease: its memory
    report_s: float = REPORT_EVERY_S  # seconds between two INFO lines of what the worker did (leases, rollouts/s); 0: none


def default_worker_id(zenoh_config: str = "") -> str:
    """The common name of the client certificate `zenoh_config` presents: on the secure profile the
    router binds a worker's id to it (deploy/make-secure.py). Else (or a CN that is no worker id,
    or a file that cannot be read: opening the session will say why) host-pid-random."""
    if zenoh_config:
        from protocol import bus, identity, keys

        try:
            return keys.check_id(identity.certificate_name(bus.make_config("client", config_file=zenoh_config)) or "", "worker id")
        except (OSError, ValueError):
            pass
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname())[:24] or "host"
    return f"{host}-{os.getpid()}-{uuid.uuid4().hex[:6]}"
