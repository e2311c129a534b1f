"""Coordinator and workers on different hosts: two network namespaces joined by a veth pair."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid

import pytest

pytestmark = pytest.mark.timeout(240)


def _ip(*args, check=True):
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check)


@pytest.fixture
def two_hosts():
    """(coordinator ns, worker ns, coordinator address); only namespaces this test made, removed after."""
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
        yield ns_c, ns_w, addr_c
    finally:
        for ns in made:
            _ip("netns", "del", ns, check=False)


def test_run_completes_with_the_worker_on_another_host(tmp_path, two_hosts):
    ns_c, ns_w, addr_c = two_hosts
    run_id = "mh-" + uuid.uuid4().hex[:6]
    run_dir = tmp_path / "run"
    coord = subprocess.Popen(
        ["ip", "netns", "exec", ns_c, sys.executable, "-m", "coordinator.cli", "start", "--task", "quadratic",
         "-M", "24", "-L", "3", "--max-iterations", "3", "--seed", "5", "--run-id", run_id, "--run-dir", str(run_dir),
         "--listen", f"tcp/{addr_c}:7447", "--local-workers", "0", "--no-display"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    worker = subprocess.Popen(
        ["ip", "netns", "exec", ns_w, sys.executable, "-m", "rollout_worker.cli", "--connect", f"tcp/{addr_c}:7447",
         "--run", run_id, "--procs", "2", "--exit-when-done"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        out, err = coord.communicate(timeout=180)
        assert coord.returncode == 0, err[-3000:]
        wout, werr = worker.communicate(timeout=30)
        assert worker.returncode == 0, werr[-3000:]
    finally:
        for p in (coord, worker):
            if p.poll() is None:
                p.kill()
    lines = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    assert [r["iteration"] for r in lines] == [0, 1, 2]
    assert all(r["workers"] >= 1 for r in lines)
    final = json.loads((run_dir / "final_policy.json").read_text())
    assert final["stopped_by"]["max_iterations"] is True
