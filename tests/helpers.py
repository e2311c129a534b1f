"""Helpers shared by the test modules: free ports, a run in a thread, waiting and stopping.

A plain module (not conftest.py) so that test modules import it by name, `from helpers import ...`,
whether pytest is started as `pytest` or `python -m pytest` (pyproject.toml puts tests/ on the path).
"""
from __future__ import annotations

import socket
import subprocess
import threading
import time


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RunInThread:
    """`coordinator.app.start` in a thread of the test process (its coordinator object inspectable)."""

    def __init__(self, config, resume=False):
        from coordinator import app

        self.records = []
        self.coordinator = None
        self.result = None
        self.error = None
        self.stop = threading.Event()

        def attach(c):
            self.coordinator = c

        def target():
            try:
                self.result = app.start(config, resume=resume, on_progress=self.records.append, stop=self.stop, attach=attach)
            except BaseException as e:  # surfaced by join()
                self.error = e

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()

    def join(self, timeout):
        self.thread.join(timeout)
        if self.thread.is_alive():
            self.stop.set()
            self.thread.join(10)
            raise TimeoutError(f"run did not finish within {timeout}s; last progress {self.records[-1:] or None}")
        if self.error is not None:
            raise self.error
        return self.result


def policies(records) -> list:
    """(iteration, mu, factor) of each progress record: what two runs must agree on."""
    return [(r["iteration"], r["policy"]["mu"], r["policy"]["factor"]) for r in records]


def wait_for_lease(run, worker: str, timeout: float = 60):
    """The iteration state in which `worker` holds an open lease (polled), or None after timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        c = run.coordinator
        cur = c.current if c else None
        if cur is not None and any(r.open and r.worker == worker for r in list(cur.book.leases.values())):
            return cur
        time.sleep(0.001)
    return None


def stop_all(procs, timeout=15) -> None:
    """Let workers leave on their own (the run told them it finished), then insist."""
    end = time.monotonic() + timeout
    for p in procs:
        p.join(max(0.0, end - time.monotonic()))
    for p in procs:  # e.g. one that started after the run ended waits for a coordinator, as designed
        if p.is_alive():
            p.terminate()  # SIGTERM: a worker leaves cleanly (exit code 0)
            p.join(10)
    for p in procs:
        if p.is_alive():
            p.kill()
            p.join(5)


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


def install_plugin(root, dist: str, version: str, module: str, entries: dict[str, str], source: str | None = None) -> None:
    """What `pip install` of a task plugin leaves on sys.path (root): the module and its dist-info with
    the `props.tasks` entry points; the task registry is re-read."""
    from rollout_worker import tasks

    if source is not None:
        (root / f"{module}.py").write_text(source)
    info = root / f"{dist.replace('-', '_')}-{version}.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n")
    lines = "".join(f"{name} = {target}\n" for name, target in entries.items())
    (info / "entry_points.txt").write_text(f"[props.tasks]\n{lines}")
    tasks.registry_changed()
