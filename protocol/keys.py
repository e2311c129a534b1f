"""Key expressions of a run: the only place in the project that names them."""
from __future__ import annotations

import re

ROOT = "props"
_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_id(value: str, what: str) -> str:
    """Run and worker ids become key chunks: no '/', '*', '$', '?' or '#' may slip into a key."""
    if not isinstance(value, str) or not _ID.match(value):
        raise ValueError(f"{what} {value!r} is invalid: use 1-64 characters from A-Z a-z 0-9 _ -")
    return value


class RunKeys:
    """The keys of one run, props/<run>/...; see docs/protocol.md."""

    def __init__(self, run: str) -> None:
        self.run = check_id(run, "run id")
        base = f"{ROOT}/{run}"
        self.policy = f"{base}/policy"
        self.lease = f"{base}/lease"  # unkeyed: any id (plain profile only; see lease_of)
        self.submit = f"{base}/submit"
        # The coordinator's queryables of the per-worker keys: props/<run>/lease/<worker id>, ...
        self.leases = f"{base}/lease/*"
        self.submits = f"{base}/submit/*"
        self.progress = f"{base}/progress"
        self.events = f"{base}/events"
        self.status = f"{base}/status"
        self.certificate = f"{base}/certificate"
        self.stop = f"{base}/stop"  # queryable: ask the run to stop at its next iteration boundary
        self.alive_coordinator = f"{base}/alive/coordinator"
        self.alive_workers = f"{base}/alive/worker/*"

    def alive_worker(self, worker: str) -> str:
        return f"{ROOT}/{self.run}/alive/worker/{check_id(worker, 'worker id')}"

    def lease_of(self, worker: str) -> str:
        """Where worker `worker` asks for leases. On the secure profile the router lets only the
        certificate whose common name is that id query it (or CN `<CN>` for the ids `<CN>-p<k>` of
        its processes: deploy/zenoh/make-router-secure.py)."""
        return f"{ROOT}/{self.run}/lease/{check_id(worker, 'worker id')}"

    def submit_of(self, worker: str) -> str:
        """Where worker `worker` submits its results (bound to its certificate as lease_of)."""
        return f"{ROOT}/{self.run}/submit/{check_id(worker, 'worker id')}"

    @staticmethod
    def keyed_worker(key: str) -> str:
        """The worker id chunk of a query on a per-worker key (lease_of, submit_of): its last chunk,
        as sent, which may be no valid id at all (a wildcard); the coordinator compares it with the
        message's id and refuses a mismatch."""
        return key.rsplit("/", 1)[-1]

    def worker_of(self, alive_key: str) -> str | None:
        prefix = f"{ROOT}/{self.run}/alive/worker/"
        return alive_key[len(prefix):] if alive_key.startswith(prefix) else None


ALL_COORDINATORS = f"{ROOT}/*/alive/coordinator"
ALL_PROGRESS = f"{ROOT}/*/progress"
ALL_EVENTS = f"{ROOT}/*/events"
ALL_STATUS = f"{ROOT}/*/status"


def run_of(key: str) -> str | None:
    parts = key.split("/")
    return parts[1] if len(parts) >= 3 and parts[0] == ROOT else None
