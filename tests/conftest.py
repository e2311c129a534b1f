"""Shared fixtures: real Zenoh sessions on loopback with multicast scouting off, free ports, runs.

Only fixtures live here; what test modules import by name is in helpers.py (a conftest is pytest's
plugin, not a module to import).
"""
from __future__ import annotations

import os
import shutil
import signal
import uuid

import pytest

from helpers import RunInThread, _ip, free_port
from protocol import bus

# A test run started as a background job of a non-interactive shell (`.ci/run &`) inherits SIGINT
# ignored, and so would every command the tests start: Python then installs no Ctrl-C handler, and
# the tests that stop a command with SIGINT failed (measured: 3 of them). A handler here is reset
# to the default at each exec, so the commands start as from a terminal.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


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


# `pytest -m "not slow"` is the fast part a developer runs while working (the README's command and CI
# run everything). Slow: every test that opens a bus endpoint or starts a run, a worker, a router or
# a browser, found by the fixtures it asks for and, for the modules that start those themselves
# (subprocesses of props-coord or props-worker), by module; plus the tests marked slow by hand.
SLOW_FIXTURES = {"endpoint", "run_in_thread", "two_hosts", "client", "live", "reference", "interrupted", "car_run",
                 "undisturbed", "overshoot", "dashboard", "browser"}
SLOW_MODULES = {"test_api", "test_batch_seconds", "test_certification", "test_certification_coverage", "test_checkpoint",
                "test_cli", "test_cli_output", "test_conformance", "test_dashboard", "test_deploy", "test_evaluate",
                "test_faults", "test_first_hour", "test_gymnasium_task", "test_inrun_bound_interface", "test_lifecycle",
                "test_multihost", "test_pipeline", "test_plugin_mujoco", "test_resume_damaged", "test_router",
                "test_runtime", "test_secure_bus", "test_stop", "test_sybil_certificate", "test_tensorboard_export",
                "test_worker_hostile", "test_worker_keys", "test_worker_reports", "test_worker_start"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module else ""
        if module in SLOW_MODULES or SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
