"""Shared fixtures: real Zenoh sessions on loopback with multicast scouting off, free ports, runs."""
from __future__ import annotations

import socket
import threading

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
