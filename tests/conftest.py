"""Shared fixtures: real Zenoh sessions on loopback with multicast scouting off, free ports, runs."""
from __future__ import annotations

import os
import shutil
import socket
import subprocess
import threading
import time
import uuid

import pytest

from protocol import bus


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def client(endpoint):
    """A factory of client sessions to `endpoint`, all closed at teardown."""
    sessions = []

    def make():
        s = bus.open_session(bus.make_config("client", connect=[endpoint]))
        sessions.append(s)
        return s

    yield make
    for s in sessions:
        s.close()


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


@pytest.fixture
def run_in_thread():
    runs = []

    def start(config, resume=False):
        r = RunInThread(config, resume)
        runs.append(r)
        return r

    yield start
    for r in runs:
        r.stop.set()
        r.thread.join(15)


def policies(records) -> list:
    """(iteration, mu, factor) of each progress record: what two runs must agree on."""
    return [(r["iteration"], r["policy"]["mu"], r["policy"]["factor"]) for r in records]


def wait_for_lease(run, worker: str, timeout: float = 60):
    """The iteration state in which `worker` holds an open lease (polled), or None after timeout."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        c = run.coordinator
        cur = getattr(c, "current", None) if c else None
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


@pytest.fixture
def two_hosts():
    """Two network namespaces joined by a veth pair: (coordinator ns, worker ns, coordinator address,
    the worker side's link). Only namespaces this fixture made are touched, and they are removed after."""
    if shutil.which("ip") is None:
        pytest.skip("the 'ip' command (iproute2) is not installed: cannot make network namespaces")
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    tag = uuid.uuid4().hex[:6]
    ns_c, ns_w = f"props-c-{tag}", f"props-w-{tag}"
    veth_c, veth_w = f"pc{tag}", f"pw{tag}"
    # A /30 from the benchmarking-reserved 198.18.0.0/15 range: never routed, only inside our namespaces.
    octet = int(tag[:2], 16) % 250
    addr_c, addr_w = f"198.18.{octet}.1", f"198.18.{octet}.2"
    made = []
    try:
        for ns in (ns_c, ns_w):
            r = _ip("netns", "add", ns, check=False)
            if r.returncode != 0:
                pytest.skip(f"cannot make network namespaces here: {r.stderr.strip()}")
            made.append(ns)
        _ip("link", "add", veth_c, "type", "veth", "peer", "name", veth_w)
        _ip("link", "set", veth_c, "netns", ns_c)
        _ip("link", "set", veth_w, "netns", ns_w)
        for ns, dev, addr in ((ns_c, veth_c, addr_c), (ns_w, veth_w, addr_w)):
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield ns_c, ns_w, addr_c, veth_w
    finally:
        for ns in made:
            _ip("netns", "del", ns, check=False)
