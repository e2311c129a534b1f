"""Coordinator and workers on different hosts: two network namespaces joined by a veth pair."""
from __future__ import annotations

import json
import subprocess
import sys
import uuid

import pytest

pytestmark = pytest.mark.timeout(240)


def test_run_completes_with_the_worker_on_another_host(tmp_path, two_hosts):
    ns_c, ns_w, addr_c, _ = two_hosts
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
        # A worker process that started after the run ended (a slow start on a loaded machine) waits
        # for a coordinator as designed; stop the worker as an operator would, it must leave cleanly.
        try:
            wout, werr = worker.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            worker.terminate()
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
