"""`props-coord router` (coordinator/router.py): a standalone Zenoh router from the Python package.

It routes clients with any profile (plain, and router-secure.json5's TLS and access control); with
it, the coordinator is SIGKILLed and started again with --resume while a worker process stays
connected to the router the whole time and serves the resumed run to its end, which is the
undisturbed run's result. Until the CLI has the command, the processes run
`python -m coordinator.router`, which calls the same function (serve_router) as the command will.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from helpers import free_port
from protocol import bus

pytestmark = pytest.mark.timeout(60)

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def wait_for(what: str, predicate, timeout: float, every: float = 0.05):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


def test_serve_router_routes_clients_until_stopped():
    from coordinator.router import serve_router

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    said, stop = [], threading.Event()
    thread = threading.Thread(target=serve_router, args=([endpoint],), kwargs={"stop": stop, "on_ready": said.append}, daemon=True)
    thread.start()
    wait_for("the router", lambda: said, 10)
    assert said == [f"Zenoh router listening on {endpoint}: coordinators and workers join it with --connect (Ctrl-C or SIGTERM to stop)"]
    a = bus.open_session(bus.make_config("client", connect=[endpoint]), give_up_s=5)
    b = bus.open_session(bus.make_config("client", connect=[endpoint]), give_up_s=5)
    try:
        got = []
        sub = b.declare_subscriber("props/r/progress", lambda s: got.append(s.payload.to_bytes()))
        pub = bus.publisher(a, "props/r/progress", bus.JSON)
        wait_for("a put routed from one client to the other", lambda: pub.put(b"{}") or got, 10, every=0.2)
        sub.undeclare()
        stop.set()
        thread.join(10)
        assert not thread.is_alive()
        wait_for("the clients to lose their router", lambda: not bus.has_router(a) and not bus.has_router(b), 10)
    finally:
        a.close()
        b.close()


def test_a_bad_endpoint_or_a_port_in_use_is_said_plainly():
    from coordinator.router import open_router, serve_router

    with pytest.raises(ValueError, match="'garbage' is not a Zenoh endpoint"):
        serve_router(["garbage"], stop=threading.Event())
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    first, _ = open_router([endpoint])
    try:
        with pytest.raises(ConnectionError, match=f"{endpoint} is already in use by another process") as e:
            open_router([endpoint])
        assert ".rs:" not in str(e.value)
    finally:
        first.close()


def test_python_m_coordinator_router_stops_on_sigterm():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    p = subprocess.Popen([sys.executable, "-m", "coordinator.router", "--listen", endpoint], cwd=ROOT, env=ENV,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().startswith(f"Zenoh router listening on {endpoint}")
        s = bus.open_session(bus.make_config("client", connect=[endpoint]), give_up_s=5)
        s.close()
        p.send_signal(signal.SIGTERM)
        assert p.wait(10) == 0
    finally:
        if p.poll() is None:
            p.kill()
        p.communicate(timeout=10)


# ---- the coordinator killed and resumed, the worker never restarted -----------------------------------


class Procs:
    """Subprocesses of one test, each in its own process group, all ended at teardown."""

    def __init__(self, tmp: Path) -> None:
        self.tmp, self.procs = tmp, []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen:
        with open(self.tmp / f"{name}.out", "w") as out, open(self.tmp / f"{name}.err", "w") as err:
            p = subprocess.Popen(argv, cwd=self.tmp, env=ENV, stdout=out, stderr=err, text=True, start_new_session=True)
        self.procs.append(p)
        return p

    def text(self, name: str, which: str = "err") -> str:
        path = self.tmp / f"{name}.{which}"
        return path.read_text()[-3000:] if path.exists() else ""

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)


@pytest.fixture
def procs(tmp_path):
    ps = Procs(tmp_path)
    yield ps
    ps.close()


ITERATIONS = 10
RUN_ARGS = ["--task", "quadratic", "-M", "20", "-L", "2", "--max-iterations", str(ITERATIONS), "--bound-threshold", "1e-9",
            "--seed", "13", "--certify-samples", "60"]


def jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def secure_profiles(tmp: Path) -> dict[str, str]:
    """deploy/zenoh/*-secure.json5 with certificates that make-certs.sh made (the default worker CN)."""
    certs = tmp / "certs"
    subprocess.run(["bash", str(ROOT / "deploy" / "certs" / "make-certs.sh"), str(certs)], check=True, capture_output=True, timeout=60)
    out = {}
    for role in ("router", "coordinator", "worker"):
        path = tmp / f"{role}-secure.json5"
        path.write_text((ROOT / "deploy" / "zenoh" / f"{role}-secure.json5").read_text().replace("/etc/props/certs", str(certs)))
        out[role] = str(path)
    return out


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("profile", ["plain", "secure"])
def test_the_coordinator_is_killed_and_resumed_while_the_worker_stays_connected_to_the_router(profile, procs, tmp_path):
    if profile == "secure" and shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make the certificates")
    scheme = "tls" if profile == "secure" else "tcp"
    endpoint = f"{scheme}/127.0.0.1:{free_port()}"
    files = secure_profiles(tmp_path) if profile == "secure" else {}
    zc = lambda role: ["--zenoh-config", files[role]] if files else []  # noqa: E731
    run_id = "router-" + uuid.uuid4().hex[:6]
    run_dir = tmp_path / "run"
    slow = tmp_path / "slow.toml"
    slow.write_text("[task_params]\nwork = 6000\n")  # ~50 rollouts/s: the kill lands mid-run

    router = procs.start("router", [sys.executable, "-m", "coordinator.router", "--listen", endpoint, *zc("router")])
    wait_for("the router", lambda: "Zenoh router listening on" in procs.text("router", "out") or router.poll() is not None, 30)
    assert router.poll() is None, procs.text("router")
    # Pinned and without --exit-when-done: a worker that waits for its coordinator whatever happens
    # (--exit-when-done leaves a run whose coordinator is gone, which a kill is: a race in this test).
    worker = procs.start("worker", [sys.executable, "-m", "rollout_worker.cli", "--connect", endpoint, "--run", run_id, "--procs", "1",
                                    *zc("worker")])
    start = [sys.executable, "-m", "coordinator.cli", "start", "--connect", endpoint, "--local-workers", "0", "--no-display", *zc("coordinator")]
    first = procs.start("first", [*start, *RUN_ARGS, "--config", str(slow), "--run-id", run_id, "--run-dir", str(run_dir)])
    progress = run_dir / "progress.jsonl"
    wait_for("3 iterations before the kill", lambda: len(jsonl(progress)) >= 3 or first.poll() is not None, 120)
    assert first.poll() is None, procs.text("first")
    os.killpg(first.pid, signal.SIGKILL)  # no goodbye: its token goes with its link to the router
    first.wait(10)
    before = len(jsonl(progress))
    assert before < ITERATIONS
    time.sleep(1.0)
    assert worker.poll() is None and router.poll() is None  # nothing else went down
    resumed = procs.start("resumed", [*start, "--resume", str(run_dir)])
    assert resumed.wait(150) == 0, procs.text("resumed")
    assert worker.poll() is None and router.poll() is None, procs.text("worker")  # the one worker process, from start to end
    worker.send_signal(signal.SIGTERM)
    assert worker.wait(30) == 0, procs.text("worker")  # and it leaves cleanly when told to
    final = json.loads((run_dir / "final_policy.json").read_text())
    records = jsonl(progress)
    assert final["iteration"] == ITERATIONS - 1 and final["stopped_by"]["max_iterations"] is True
    assert [r["iteration"] for r in records][-1] == ITERATIONS - 1
    assert all(r["workers"] >= 1 for r in records)  # every batch, before and after the kill, was that worker's (no other)
    assert len(records) > before
    assert (run_dir / "certificate.json").is_file()

    # The undisturbed run of the same settings, on the same router, reaches the same final policy.
    ref_dir = tmp_path / "ref"
    ref_worker = procs.start("ref-worker", [sys.executable, "-m", "rollout_worker.cli", "--connect", endpoint, "--run", run_id + "r",
                                            "--procs", "1", "--exit-when-done", *zc("worker")])
    ref = procs.start("ref", [*start, *RUN_ARGS, "--run-id", run_id + "r", "--run-dir", str(ref_dir)])
    assert ref.wait(150) == 0, procs.text("ref")
    ref_worker.wait(30)
    expected = json.loads((ref_dir / "final_policy.json").read_text())
    assert (final["mu"], final["factor"]) == (expected["mu"], expected["factor"])
