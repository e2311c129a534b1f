"""The documentation does what it says: its reader snippets, run as written (endpoint and
certificate paths substituted), follow real runs on loopback; CI runs the README's test command.

docs/protocol.md's reader and deploy/README.md's observer are cut out of the Markdown and run in a
fresh interpreter against `props-coord start` (the quadratic task, a few iterations) and a
`props-worker` that starts only once the reader's subscribers are in place (a publisher of this
test sees them match), so the reader must print every progress record of the run and then stop.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import zenoh

from helpers import free_port

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL_MD = ROOT / "docs" / "protocol.md"
DEPLOY_MD = ROOT / "deploy" / "README.md"
ZENOH_DIR = ROOT / "deploy" / "zenoh"
MAKE_CERTS = ROOT / "deploy" / "certs" / "make-certs.sh"
CERT_DIR_IN_FILES = "/etc/props/certs"
ITERATIONS = 3
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def python_block(path: Path) -> str:
    """The one ```python block of a Markdown file."""
    blocks = re.findall(r"^```python\n(.*?)^```", path.read_text(), re.S | re.M)
    assert len(blocks) == 1, f"{path.relative_to(ROOT)} has {len(blocks)} python blocks, expected 1"
    return blocks[0]


def substitute(code: str, **replace: str) -> str:
    for old, new in replace.items():
        assert code.count(old) == 1, f"the snippet no longer names {old!r} exactly once"
        code = code.replace(old, new)
    return code


def profile(name: str, certs: Path, tmp: Path) -> Path:
    """deploy/zenoh/<name> with its certificate directory moved to `certs`."""
    text = (ZENOH_DIR / name).read_text()
    assert CERT_DIR_IN_FILES in text
    path = tmp / name
    path.write_text(text.replace(CERT_DIR_IN_FILES, str(certs)))
    return path


def open_when_listening(conf: zenoh.Config, coordinator: subprocess.Popen, timeout: float = 30) -> zenoh.Session:
    """A session of this test, once the router (the coordinator's, or one it joined) listens."""
    end = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            if coordinator.poll() is not None or time.monotonic() > end:
                if coordinator.poll() is None:
                    os.killpg(coordinator.pid, signal.SIGKILL)
                out, err = coordinator.communicate(timeout=10)
                pytest.fail(f"no router listened within {timeout}s; props-coord exited {coordinator.returncode}: {err[-3000:]}")
            time.sleep(0.05)


def client_config(endpoint: str, config_file: Path | None = None) -> zenoh.Config:
    conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def wait_until_subscribed(session: zenoh.Session, run_id: str, timeout: float = 20) -> None:
    """Until a subscriber (the reader's: nobody else subscribes) matches the run's progress and events."""
    pubs = [session.declare_publisher(f"props/{run_id}/{k}") for k in ("progress", "events")]
    end = time.monotonic() + timeout
    try:
        while not all(p.matching_status.matching for p in pubs):
            if time.monotonic() > end:
                pytest.fail("the reader's subscribers never appeared on the bus")
            time.sleep(0.02)
    finally:
        for p in pubs:
            p.undeclare()


class Processes:
    """The subprocesses of one test; whatever is still running at the end is killed (by its group)."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[subprocess.Popen] = []

    def start(self, argv: list[str], env: dict = ENV) -> subprocess.Popen:
        p = subprocess.Popen(argv, cwd=self.tmp, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
        self.procs.append(p)
        return p

    def coordinator(self, run_id: str, *where: str, iterations: int = ITERATIONS) -> subprocess.Popen:
        return self.start([
            sys.executable, "-m", "coordinator.cli", "start", "--task", "quadratic", "-M", "8", "-L", "2",
            "--max-iterations", str(iterations), "--seed", "5", "--run-id", run_id, "--run-dir", str(self.tmp / "run"),
            *where, "--local-workers", "0", "--no-display",
        ])

    def worker(self, run_id: str, *where: str) -> subprocess.Popen:
        return self.start([sys.executable, "-m", "rollout_worker.cli", *where, "--run", run_id, "--procs", "1",
                           "--exit-when-done"])

    def reader(self, code: str) -> subprocess.Popen:
        script = self.tmp / f"reader-{len(self.procs)}.py"
        script.write_text(code)
        # No code of this project on its path: the snippets say they need none.
        return self.start([sys.executable, "-u", str(script)], env={k: v for k, v in ENV.items() if k != "PYTHONPATH"})

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.communicate(timeout=10)


@pytest.fixture
def procs(tmp_path):
    p = Processes(tmp_path)
    yield p
    p.close()


def finish(proc: subprocess.Popen, what: str, timeout: float) -> str:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=10)
        pytest.fail(f"{what} did not stop within {timeout}s; it printed {out[-2000:]!r}, stderr {err[-2000:]!r}")
    assert proc.returncode == 0, f"{what} exited {proc.returncode}: {err[-3000:]}"
    return out


def progress_of(run_dir: Path) -> list[dict]:
    lines = (run_dir / "progress.jsonl").read_text().splitlines()
    return [json.loads(x) for x in lines]


# ---- docs/protocol.md: the reader ----------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_protocol_reader_prints_every_iteration_then_stops_when_the_run_finishes(procs, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = "doc-" + uuid.uuid4().hex[:6]
    reader_code = substitute(python_block(PROTOCOL_MD), **{"tcp/127.0.0.1:7447": endpoint})
    coord = procs.coordinator(run_id, "--listen", endpoint)
    reader = procs.reader(reader_code)  # at once: most likely before the router listens, which it must survive
    with open_when_listening(client_config(endpoint), coord) as session:
        wait_until_subscribed(session, run_id)
        worker = procs.worker(run_id, "--connect", endpoint)
        finish(coord, "props-coord start", 60)
        out = finish(reader, "the reader of docs/protocol.md", 20)
    finish(worker, "props-worker", 20)

    records = progress_of(tmp_path / "run")
    assert [r["iteration"] for r in records] == list(range(ITERATIONS))
    lines = out.splitlines()
    printed = [line.split() for line in lines[:-1]]
    assert [(w[0], int(w[1])) for w in printed] == [(run_id, r["iteration"]) for r in records], out
    for words, r in zip(printed, records):  # the bounds as published (None where undefined)
        assert words[2:] == [str(r["bound"]["cost"]), str(r["bound"]["collision"])]
    assert lines[-1].startswith(f"{run_id} finished: ") and "'max_iterations': True" in lines[-1]


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("router", ["coordinator", "standalone"])
def test_protocol_reader_stops_when_the_coordinator_is_killed(router, procs):
    """SIGKILL publishes no run_finished: the reader learns it from the token (a standalone router) or
    from losing its router (the coordinator's embedded one), as docs/protocol.md says."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = "doc-" + uuid.uuid4().hex[:6]
    reader_code = substitute(python_block(PROTOCOL_MD), **{"tcp/127.0.0.1:7447": endpoint})
    standalone = None
    if router == "standalone":
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("router"))
        conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        standalone = zenoh.open(conf)
    try:
        coord = procs.coordinator(run_id, "--listen" if standalone is None else "--connect", endpoint)
        reader = procs.reader(reader_code)
        with open_when_listening(client_config(endpoint), coord) as session:
            wait_until_subscribed(session, run_id)
            token = f"props/{run_id}/alive/coordinator"
            end = time.monotonic() + 30
            while not [r for r in session.liveliness().get(token, timeout=1) if r.ok is not None]:
                assert time.monotonic() < end, "the coordinator never declared its token"
            os.killpg(coord.pid, signal.SIGKILL)  # no worker: it was waiting for its first batch
            coord.communicate(timeout=10)
            out = finish(reader, "the reader of docs/protocol.md", 20)
    finally:
        if standalone is not None:
            standalone.close()
    gone = f"{token} went away before its run finished"
    # Through a standalone router the token's DELETE always arrives. When the coordinator was the
    # router, the reader may see its token go or only lose the router, whichever zenoh reports first.
    expected = [[gone]] if standalone is not None else [["the router went away"], [gone]]
    assert out.splitlines() in expected


# ---- deploy/README.md: the observer, on the secure profile ---------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_deploy_observer_prints_every_progress_record_through_the_secure_router(procs, tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make the certificates")
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(MAKE_CERTS), "--observer", str(certs)], check=True, capture_output=True, timeout=60)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    run_id = "doc-" + uuid.uuid4().hex[:6]
    observer_code = substitute(python_block(DEPLOY_MD), **{
        "deploy/zenoh/observer-secure.json5": str(profile("observer-secure.json5", certs, tmp_path)),
        "tls/router.lab.example.org:7447": endpoint,
    })
    # As in deploy/README.md 2.2: the coordinator is the secure router; a worker joins with its identity.
    coord = procs.coordinator(run_id, "--listen", endpoint, "--zenoh-config", str(profile("router-secure.json5", certs, tmp_path)))
    as_coordinator = client_config(endpoint, profile("coordinator-secure.json5", certs, tmp_path))
    with open_when_listening(as_coordinator, coord) as session:  # the snippet joins a router that runs
        observer = procs.reader(observer_code)
        wait_until_subscribed(session, run_id)
        worker = procs.worker(run_id, "--connect", endpoint, "--zenoh-config", str(profile("worker-secure.json5", certs, tmp_path)))
        finish(coord, "props-coord start", 60)
        out = finish(observer, "the observer of deploy/README.md", 20)
    finish(worker, "props-worker", 20)

    records = progress_of(tmp_path / "run")
    assert [r["iteration"] for r in records] == list(range(ITERATIONS))
    assert [json.loads(line) for line in out.splitlines()] == records  # every record, as published


# ---- the README's test command -------------------------------------------------------------------------------------


def test_the_run_directory_doc_names_every_field_verify_requires_of_a_certificate():
    """docs/run-directory.md's "Certificates" section is the file format: every field verify holds a
    certificate to (coordinator/verify.py) is named there, and the /1 schema's fate with it."""
    from coordinator import verify

    doc = (ROOT / "docs" / "run-directory.md").read_text()
    section = doc[doc.index("## Certificates: schema `props.certificate/2`"):doc.index("## Export")]
    missing = [f for f in (*verify.SELF_DESCRIBING, *verify.TARGET_FIELDS) if f not in ("schema", "run", "iteration", "target")
               and f"`{f}`" not in section]
    assert not missing, missing
    assert all(f"`{schema}` file is refused" in section for schema in verify.OLDER)


def test_ci_runs_the_readmes_test_command_verbatim():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"^Run the tests:\s*\n```sh\n(.*?)^```", readme, re.S | re.M)
    assert block, "README.md has no sh block after 'Run the tests:'"
    ci = ROOT / ".ci" / "run"
    # Never run a .ci/run that would ignore the flag: it would install into this checkout's .venv.
    assert "--print-command" in ci.read_text(), ".ci/run cannot print its command without running it"
    r = subprocess.run(["bash", str(ci), "--print-command"], capture_output=True, text=True, timeout=20)
    assert r.returncode == 0, r.stderr
    assert r.stdout == block.group(1)
    assert r.stdout.rstrip().endswith("pytest")  # bare pytest: what a reader of the README types


@pytest.mark.timeout(120)
def test_bare_pytest_collects_every_test_module():
    """`pytest` (not `python -m pytest`) does not put the repository root on sys.path: a test module
    that imports `tests.<module>` breaks the README's command; shared helpers are `helpers`."""
    pytest_bin = Path(sys.executable).with_name("pytest")
    if not pytest_bin.exists():
        pytest.skip(f"no pytest script beside {sys.executable}")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([str(pytest_bin), "--collect-only", "-q", "-p", "no:cacheprovider"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=110)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert re.search(r"^\d+ tests collected in ", r.stdout, re.M), r.stdout[-3000:]  # not "..., 1 error in"
