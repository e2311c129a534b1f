"""Process lifecycle: every command does its job or says what it waits for, stops on Ctrl-C and
SIGTERM within 2 s, and leaves no process behind; an unpinned worker moves on to the next run.

Real commands (the console scripts) in their own process groups, on real Zenoh sessions on
loopback. A process counts as left behind when it still runs with the test's tag in its
environment (every child inherits it, whoever reparents it), so nothing escapes the check.
"""
from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from protocol import bus
from helpers import free_port

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
TAG = "PROPS_LIFECYCLE_TEST"
WAITING = "waiting for a Zenoh router at {}"
STOP_S = 2.0  # Ctrl-C and SIGTERM stop any process within this


def command(name: str) -> list[str]:
    script = BIN / name
    if script.exists():
        return [str(script)]
    module = {"props-coord": "coordinator.cli", "props-worker": "rollout_worker.cli"}[name]
    return [sys.executable, "-m", module]


def running(pid: int) -> bool:
    """Alive and not a zombie (a zombie has left; it waits only to be reaped)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


class Command:
    """A console script in its own process group, tagged, its output read as it comes."""

    def __init__(self, name: str, *args: str) -> None:
        self.tag = uuid.uuid4().hex
        self.lines: list[tuple[float, str]] = []
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(
            command(name) + list(args), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env={**os.environ, TAG: self.tag, "COLUMNS": "200"}, start_new_session=True,
        )
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.monotonic() - self.t0, line.rstrip("\n")))

    @property
    def output(self) -> str:
        return "\n".join(line for _, line in self.lines)

    def wait_for(self, pattern: str, timeout: float) -> float:
        """Seconds from the start until a line matched `pattern` (a regex); fails after timeout."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, line in list(self.lines):
                if re.search(pattern, line):
                    return t
            if self.proc.poll() is not None and not self.reader.is_alive():
                break
            time.sleep(0.02)
        raise AssertionError(f"no line matching {pattern!r} within {timeout}s (rc {self.proc.poll()}):\n{self.output[-3000:]}")

    def stop_with(self, sig: int, within: float) -> float:
        """Send `sig` to the command (not its group: as `kill` would); seconds until it exited."""
        t = time.monotonic()
        self.proc.send_signal(sig)
        try:
            self.proc.wait(within + 8)
        except subprocess.TimeoutExpired:
            pass
        took = time.monotonic() - t
        assert self.proc.poll() is not None and took <= within, (
            f"still running {took:.1f}s after signal {sig} (allowed {within}s):\n{self.output[-3000:]}")
        return took

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"did not finish within {timeout}s:\n{self.output[-3000:]}") from None

    def survivors(self) -> list[int]:
        """Running processes that carry this command's tag: itself or anything it started."""
        found = []
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit():
                continue
            try:
                env = (entry / "environ").read_bytes()
            except OSError:
                continue
            if f"{TAG}={self.tag}".encode() in env.split(b"\0") and running(int(entry.name)):
                found.append(int(entry.name))
        return found

    def assert_nothing_left(self, within: float = 3.0) -> None:
        end = time.monotonic() + within
        while self.survivors() and time.monotonic() < end:
            time.sleep(0.05)
        left = self.survivors()
        assert not left, f"left behind: {[Path(f'/proc/{p}/cmdline').read_bytes() for p in left if running(p)]}"

    def kill(self) -> None:
        """Teardown: SIGKILL every process of this command still running, by pid."""
        for pid in self.survivors():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if self.proc.poll() is None:
            self.proc.wait(5)


@pytest.fixture
def commands():
    started: list[Command] = []

    def start(name: str, *args: str) -> Command:
        c = Command(name, *args)
        started.append(c)
        return c

    yield start
    for c in started:
        c.kill()


def nobody_listens() -> str:
    """An endpoint on which nothing listens (a free port, left closed)."""
    return f"tcp/127.0.0.1:{free_port()}"


# ---- no router: say so, and stop when asked ---------------------------------------------------------


@pytest.mark.slow
def test_status_without_a_router_gives_up_after_its_timeout_naming_the_endpoint(commands):
    endpoint = nobody_listens()
    c = commands("props-coord", "status", "--connect", endpoint, "--timeout", "2")
    rc = c.wait(2 + STOP_S + 3)  # (the interpreter's start, on a loaded machine)
    took = time.monotonic() - c.t0
    assert rc == 1, c.output
    assert endpoint in c.output and "no Zenoh router answered" in c.output, c.output
    assert took <= 2 + STOP_S + 1.5, f"status took {took:.1f}s with --timeout 2"
    assert c.lines and c.lines[0][0] <= 4.0, f"silent for {c.lines[0][0] if c.lines else took:.1f}s"
    c.assert_nothing_left()


WAITERS = {
    "watch": ("props-coord", "watch", "--connect", "{ep}"),
    "start --connect": ("props-coord", "start", "--task", "quadratic", "--connect", "{ep}", "--local-workers", "1",
                        "--no-display", "--run-dir", "{tmp}/run"),
    "props-worker": ("props-worker", "--connect", "{ep}", "--procs", "2"),
}


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("what", list(WAITERS))
def test_a_command_waiting_for_a_router_says_so_and_stops_on_a_signal(what, sig, commands, tmp_path):
    endpoint = nobody_listens()
    c = commands(*(a.format(ep=endpoint, tmp=tmp_path) for a in WAITERS[what]))
    said = c.wait_for(re.escape(WAITING.format(endpoint)), timeout=6.0)
    assert said <= 4.0, f"{what} said what it waits for only after {said:.1f}s"
    assert "Ctrl-C" in c.output
    time.sleep(0.5)  # its processes are all in their waits now
    if what == "props-worker":
        assert len([p for p in children(c.proc.pid) if running(p)]) >= 2, "its two simulation processes"
    c.stop_with(sig, within=STOP_S)
    c.assert_nothing_left(within=1.0)
    if what == "start --connect":
        assert not (tmp_path / "run").exists(), "nothing is written before the coordinator has a session"
        if sig == signal.SIGINT:  # and it says so, instead of a --resume hint to a directory that does not exist
            assert "nothing was written" in c.output and "--resume" not in c.output, c.output


# ---- no orphans -------------------------------------------------------------------------------------


@pytest.mark.slow
def test_simulation_processes_leave_when_their_worker_is_killed_outright(commands):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with bus.open_session(bus.make_config("router", listen=[endpoint])):
        c = commands("props-worker", "--connect", endpoint, "--procs", "2", "--id", "orphan-" + uuid.uuid4().hex[:6])
        # Both simulation processes are on the bus (connected, looking for a run) before the kill.
        end = time.monotonic() + 30
        while time.monotonic() < end and c.output.count("no coordinator on the bus") < 2:
            time.sleep(0.05)
        assert c.output.count("no coordinator on the bus") == 2, c.output
        kids = [p for p in children(c.proc.pid) if running(p)]
        assert len(kids) >= 2, kids
        os.kill(c.proc.pid, signal.SIGKILL)
        c.proc.wait(5)
        end = time.monotonic() + 3.0
        while time.monotonic() < end and any(running(p) for p in kids):
            time.sleep(0.05)
        assert not [p for p in kids if running(p)], "simulation processes outlived their worker by 3 s"
        c.assert_nothing_left(within=1.0)


@pytest.mark.slow
def test_start_on_a_port_in_use_fails_at_once_leaving_no_process_and_no_run_directory(commands, tmp_path):
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        endpoint = f"tcp/127.0.0.1:{holder.getsockname()[1]}"
        c = commands("props-coord", "start", "--task", "quadratic", "--listen", endpoint, "--local-workers", "2",
                     "--no-display", "--run-dir", str(tmp_path / "run"))
        rc = c.wait(15)
        took = time.monotonic() - c.t0
    assert rc != 0 and "already in use" in c.output and "--listen" in c.output, c.output
    assert took <= 8, f"took {took:.1f}s to refuse a port in use"
    c.assert_nothing_left(within=1.0)
    assert not (tmp_path / "run").exists()


# ---- an unpinned worker follows the bus -------------------------------------------------------------


def run_args(endpoint: str, run_dir: Path, run_id: str) -> tuple[str, ...]:
    return ("start", "--task", "quadratic", "-M", "20", "-L", "2", "--max-iterations", "3", "--bound-threshold", "1e-9",
            "--local-workers", "0", "--listen", endpoint, "--run-id", run_id, "--run-dir", str(run_dir), "--no-display")


@pytest.mark.slow
def test_an_unpinned_worker_waits_for_a_router_then_serves_one_run_after_another(commands, tmp_path):
    """Started before any router, the worker says it waits; it serves run A; when A ends, A's router
    goes with it, and the same session reconnects to run B's router on the same endpoint and serves B."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    worker = commands("props-worker", "--connect", endpoint, "--id", "roamer")
    worker.wait_for(re.escape(WAITING.format(endpoint)), timeout=6.0)
    tag = uuid.uuid4().hex[:6]
    for name in ("a", "b"):
        run = commands("props-coord", *run_args(endpoint, tmp_path / name, f"life{name}-{tag}"))
        assert run.wait(90) == 0, run.output[-3000:]
        assert (tmp_path / name / "final_policy.json").is_file(), run.output[-3000:]
        run.assert_nothing_left()
    assert worker.proc.poll() is None, "the worker serves on, waiting for the next run"
    assert f"run lifea-{tag} finished; looking for the next run" in worker.output, worker.output[-3000:]
    worker.stop_with(signal.SIGTERM, within=STOP_S)
    assert worker.proc.returncode == 0, worker.output[-3000:]
    worker.assert_nothing_left(within=1.0)


# ---- --exit-when-done: the processes of one worker leave together ------------------------------------


@pytest.mark.slow
def test_exit_when_done_stops_the_sibling_that_never_reached_the_coordinator(endpoint, run_in_thread, tmp_path):
    """props-worker --procs N --exit-when-done: once one process has seen its run finish, the others
    (pinned to that same run) are stopped, even one that never reached the coordinator and would
    wait for it forever. CI saw it: a run of two iterations, the coordinator the router, ended before
    the second process connected, and `props-worker` never exited."""
    from coordinator.config import LeasePolicy, RunConfig
    from rollout_worker.lifecycle import supervise
    from rollout_worker.worker import WorkerConfig, WorkerProcess

    cfg = RunConfig(task="quadratic", M=8, L=2, max_iterations=2, seed=3, certify_samples=0, run_id="lt-" + uuid.uuid4().hex[:6],
                    run_dir=str(tmp_path / "run"), listen=(endpoint,), local_workers=0, link_lease_ms=1000,
                    lease=LeasePolicy(min_deadline_s=3.0))
    run = run_in_thread(cfg)
    served = WorkerProcess(WorkerConfig(connect=(endpoint,), run=cfg.run_id, worker_id="w-p0", exit_when_done=True, link_lease_ms=1000), 20)
    # The sibling as it was: pinned to the run, no router reached (here: none ever listens where it looks).
    stranded = WorkerProcess(WorkerConfig(connect=(nobody_listens(),), run=cfg.run_id, worker_id="w-p1", exit_when_done=True), 20)
    codes: list = []
    waiter = threading.Thread(target=lambda: codes.extend(supervise([served, stranded], [], leave_together=True)), daemon=True)
    waiter.start()
    try:
        run.join(60)
        assert [r["iteration"] for r in run.records] == [0, 1]
        waiter.join(30)
        assert not waiter.is_alive(), "props-worker's processes did not all leave after the run finished"
        assert codes == [0, 0], codes  # the stranded one left on SIGTERM, as it leaves on Ctrl-C
    finally:
        for c in (served, stranded):
            c.kill()
