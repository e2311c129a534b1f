"""The secure profile in deploy/: mutual TLS and the router's access control, on real loopback sessions.

Certificates are made by deploy/certs/make-certs.sh into a temporary directory; the router is a
zenoh session opened from deploy/zenoh/router-secure.json5 itself (only the certificate directory
and the port are changed), or, for several worker identities, from the router-secure.json5 that
deploy/make-secure.py writes for them; every client is built by protocol.bus.make_config from the
deploy/ client profiles, as props-coord and props-worker build theirs.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from protocol import Ack, Lease, LeaseRequest, Reject, RunKeys, Wait, bus, decode

pytestmark = pytest.mark.timeout(30)

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
MAKE_CERTS = ROOT / "deploy" / "certs" / "make-certs.sh"
MAKE_SECURE = ROOT / "deploy" / "make-secure.py"
CERT_DIR_IN_FILES = "/etc/props/certs"  # where the deploy/ profiles expect the certificates
QUIET_S = 0.5  # how long a denied message is given to (not) arrive after an allowed one did

if shutil.which("openssl") is None:
    pytest.skip("openssl is not installed: cannot make the certificates", allow_module_level=True)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_certs(out: Path, *args: str) -> Path:
    subprocess.run(["bash", str(MAKE_CERTS), *args, str(out)], check=True, capture_output=True, text=True, timeout=30)
    return out


def profile(name: str, certs: Path, tmp: Path, source: Path = ZENOH_DIR) -> Path:
    """deploy/zenoh/<name> (or source/<name>) with its certificate directory moved to `certs` (the
    file is otherwise as shipped)."""
    text = (source / name).read_text()
    if CERT_DIR_IN_FILES not in text:
        raise AssertionError(f"{name} does not name its certificates under {CERT_DIR_IN_FILES}")
    path = tmp / f"{certs.name}-{source.name}-{name}"
    path.write_text(text.replace(CERT_DIR_IN_FILES, str(certs)))
    return path


def as_identity(cn: str, certs: Path, tmp: Path) -> Path:
    """worker-secure.json5 as a host of worker CN `cn` installs it: its own certificate as worker.pem."""
    text = profile("worker-secure.json5", certs, tmp).read_text()
    path = tmp / f"{certs.name}-as-{cn}.json5"
    path.write_text(text.replace(f"{certs}/worker.pem", f"{certs}/{cn}.pem").replace(f"{certs}/worker-key.pem", f"{certs}/{cn}-key.pem"))
    return path


def strict_client(endpoint: str, **tls: str) -> zenoh.Config:
    """A client that gives up at once when it cannot open a session (zenoh's client default)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for key, value in tls.items():
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    return conf


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """Our CA with router, coordinator, the workers "worker" (the one deploy/ ships), worker-1 and
    worker-2, observer, operator and an unlisted "intruder" identity; and a rogue CA."""
    root = tmp_path_factory.mktemp("pki")
    certs = make_certs(root / "certs", "--observer", "--operator", "--worker", "worker", "--worker", "intruder", "--workers", "2")
    rogue = make_certs(root / "rogue")  # same file names and CNs, signed by another CA
    # The router's rules for workers worker-1 and worker-2, as a site with two worker hosts writes them.
    fleet = root / "fleet"
    subprocess.run([sys.executable, str(MAKE_SECURE), "--workers", "2", "--out", str(fleet)], check=True, capture_output=True, timeout=30)
    return {"certs": certs, "rogue": rogue, "tmp": root, "fleet": fleet / "zenoh"}


def open_router(path: Path):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    conf = zenoh.Config.from_file(str(path))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf), endpoint


@pytest.fixture(scope="module")
def secure_router(pki):
    """The router of router-secure.json5 on a free loopback port: (session, tls endpoint)."""
    router, endpoint = open_router(profile("router-secure.json5", pki["certs"], pki["tmp"]))
    with router:
        yield router, endpoint


@pytest.fixture(scope="module")
def fleet_router(pki):
    """The router of the router-secure.json5 that deploy/make-secure.py --workers 2 writes."""
    router, endpoint = open_router(profile("router-secure.json5", pki["certs"], pki["tmp"], source=pki["fleet"]))
    with router:
        yield router, endpoint


@pytest.fixture
def held(open_as):
    """Declared subscribers, queryables and tokens: zenoh undeclares what Python garbage-collects."""
    entities: list = []
    yield entities
    entities.clear()  # before open_as closes the sessions


IDENTITY_PROFILES = {"coordinator": "coordinator-secure.json5", "worker": "worker-secure.json5", "observer": "observer-secure.json5",
                     "operator": "operator-secure.json5"}


def identity_profile(identity: str, pki) -> Path:
    """The client profile of `identity`: its own for coordinator, worker, observer and operator; for
    any other CN (worker-1, worker-2, intruder) worker-secure.json5 with that CN's certificate."""
    if identity in IDENTITY_PROFILES:
        return profile(IDENTITY_PROFILES[identity], pki["certs"], pki["tmp"])
    return as_identity(identity, pki["certs"], pki["tmp"])


@pytest.fixture
def open_as(pki, secure_router):
    """open_as("coordinator" | "worker" | "observer" | "operator" | "intruder" | "worker-1" | ...,
    endpoint=the shipped router's): a session of that identity, closed after."""
    with ExitStack() as stack:

        def open_as(identity: str, endpoint: str | None = None) -> zenoh.Session:
            conf = bus.make_config("client", connect=[endpoint or secure_router[1]], config_file=identity_profile(identity, pki))
            return stack.enter_context(bus.open_session(conf))

        yield open_as


def run_keys() -> RunKeys:
    return RunKeys("sec-" + uuid.uuid4().hex[:8])


def collect(held: list, session: zenoh.Session, key: str) -> list[bytes]:
    """A callback subscriber (kept in `held`): the list of payloads it receives."""
    got: list[bytes] = []
    held.append(session.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes())))
    return got


def serve(session: zenoh.Session, key: str, answer: bytes, asked: list | None = None):
    """A queryable answering `answer`, on the key asked when `key` has wildcards (as bus.serve does)."""
    def on_query(query):
        with query:
            if asked is not None:
                asked.append(query.payload.to_bytes() if query.payload is not None else b"")
            query.reply(str(query.key_expr) if "*" in key else key, answer)

    return session.declare_queryable(key, on_query, complete=True)


def replies(session: zenoh.Session, key: str, timeout: float = 1.5) -> list[bytes]:
    """Every ok reply to one query (target ALL, consolidation NONE, as the protocol asks)."""
    got = session.get(
        key, payload=b"q", target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout
    )
    return [r.ok.payload.to_bytes() for r in got if r.ok is not None]


def tokens(session: zenoh.Session, key: str) -> list[str]:
    return sorted(str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=1.5) if r.ok is not None)


def wait_for(predicate, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def put_blocking(session: zenoh.Session, key: str, payload: bytes) -> None:
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    pub.put(payload)
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
    pub.undeclare()


# ---- (a) no credentials, no session --------------------------------------------------------------


def test_client_without_a_certificate_cannot_open_a_session(pki, secure_router):
    _, endpoint = secure_router
    ca = str(pki["certs"] / "ca.pem")
    with pytest.raises(zenoh.ZError):
        zenoh.open(strict_client(endpoint, root_ca_certificate=ca))
    with pytest.raises(zenoh.ZError):  # nor over plain tcp on the same port
        zenoh.open(strict_client(endpoint.replace("tls/", "tcp/")))


def test_certificate_of_another_ca_is_refused_even_with_the_coordinator_cn(pki, secure_router):
    _, endpoint = secure_router
    rogue = pki["rogue"]
    with pytest.raises(zenoh.ZError):
        zenoh.open(strict_client(
            endpoint, root_ca_certificate=str(pki["certs"] / "ca.pem"), enable_mtls="true",
            connect_certificate=str(rogue / "coordinator.pem"), connect_private_key=str(rogue / "coordinator-key.pem"),
        ))


def test_worker_profile_without_credentials_never_gets_a_session(secure_router):
    """props-worker keeps retrying its router: without a certificate its session never opens."""
    _, endpoint = secure_router
    code = (
        "import zenoh; from protocol import bus\n"
        f"conf = bus.make_config('client', connect=[{endpoint!r}])\n"
        "print('OPENING', flush=True)\n"
        "bus.open_session(conf, on_wait=print)\n"
        "print('OPENED', flush=True)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == "OPENING\n"
        time.sleep(2.0)  # a session to loopback opens in milliseconds when it is allowed to
        assert proc.poll() is None, f"the client exited (rc {proc.returncode}) instead of waiting"
    finally:
        proc.kill()
        out, _ = proc.communicate(timeout=10)
    assert "OPENED" not in out


# ---- (b) what an authenticated worker may do ----------------------------------------------------


def test_authenticated_worker_queries_the_coordinator_and_declares_its_token(open_as, secure_router, held):
    router, _ = secure_router
    k = run_keys()
    coord, worker = open_as("coordinator"), open_as("worker")
    asked: list[bytes] = []
    held.append(serve(coord, k.leases, b"lease", asked))
    held.append(serve(coord, k.policy, b"policy"))
    held.append(coord.liveliness().declare_token(k.alive_coordinator))
    joined: list[str] = []
    held.append(coord.liveliness().declare_subscriber(k.alive_workers, lambda s: joined.append(str(s.key_expr)), history=True))
    assert wait_for(lambda: tokens(worker, "props/*/alive/coordinator") == [k.alive_coordinator])

    # Its own keys: its CN, and <CN>-p<k> for each of its processes (props-worker --procs N).
    assert replies(worker, k.lease_of("worker")) == [b"lease"] and asked == [b"q"]
    assert replies(worker, k.lease_of("worker-p3")) == [b"lease"]
    assert replies(worker, k.policy) == [b"policy"]
    held.append(worker.liveliness().declare_token(k.alive_worker("worker-p0")))
    assert wait_for(lambda: joined == [k.alive_worker("worker-p0")])
    assert tokens(router, f"props/{k.run}/alive/**") == sorted([k.alive_coordinator, k.alive_worker("worker-p0")])
    # Not the unkeyed key (any id) nor another id's.
    assert replies(worker, k.lease) == [] and replies(worker, k.lease_of("w1")) == [] and len(asked) == 2


# ---- (c) a worker cannot publish ------------------------------------------------------------------


def test_authenticated_worker_cannot_publish_a_policy(open_as, secure_router, held):
    router, _ = secure_router
    k = run_keys()
    coord, worker, observer = open_as("coordinator"), open_as("worker"), open_as("observer")
    at_router = collect(held, router, k.policy)  # the router's own subscriber: sees all that gets in
    at_observer = collect(held, observer, k.policy)
    time.sleep(0.3)  # subscriptions reach the clients
    put_blocking(worker, k.policy, b"forged policy")
    put_blocking(coord, k.policy, b"policy")
    assert wait_for(lambda: b"policy" in at_router and b"policy" in at_observer)
    time.sleep(QUIET_S)
    assert at_router == [b"policy", b"policy"] and at_observer == [b"policy", b"policy"]
    assert replies(worker, k.lease) == []  # the worker session is alive all along: it just has no one to ask


def test_authenticated_worker_cannot_publish_progress_or_events(open_as, held):
    k = run_keys()
    coord, worker, observer = open_as("coordinator"), open_as("worker"), open_as("observer")
    progress = collect(held, observer, k.progress)
    events = collect(held, observer, k.events)
    time.sleep(0.3)
    put_blocking(worker, k.progress, b"forged")
    put_blocking(worker, k.events, b"forged")
    put_blocking(coord, k.progress, b"progress")
    put_blocking(coord, k.events, b"event")
    assert wait_for(lambda: progress and events)
    time.sleep(QUIET_S)
    assert set(progress) == {b"progress"} and set(events) == {b"event"}


# ---- (d) a worker cannot serve ----------------------------------------------------------------------


def test_authenticated_worker_cannot_answer_submissions(open_as, secure_router, held):
    router, _ = secure_router
    k = run_keys()
    coord, evil, honest = open_as("coordinator"), open_as("worker"), open_as("worker")
    stolen: list[bytes] = []
    for key in (k.submit, k.lease, k.submits, k.leases):
        held.append(serve(evil, key, b"forged", stolen))
    time.sleep(0.3)
    # With no coordinator serving, nobody answers: the worker's queryables are unreachable.
    mine = k.submit_of("worker")
    assert replies(honest, mine) == [] and replies(honest, k.lease_of("worker")) == []
    assert replies(router, k.submit) == [] and replies(router, mine) == []  # not even the router itself can reach them
    held.append(serve(coord, k.submits, b"ack"))
    assert wait_for(lambda: replies(honest, mine, timeout=0.5) == [b"ack"])
    assert replies(honest, mine) == [b"ack"]
    assert stolen == []


def test_worker_cannot_pose_as_the_coordinator(open_as, secure_router, held):
    router, _ = secure_router
    k = run_keys()
    worker, observer = open_as("worker"), open_as("observer")
    held.append(worker.liveliness().declare_token(k.alive_coordinator))
    held.append(worker.liveliness().declare_token(k.alive_worker("worker")))
    assert wait_for(lambda: tokens(observer, f"props/{k.run}/alive/**") == [k.alive_worker("worker")])
    assert tokens(router, k.alive_coordinator) == []


# ---- other identities --------------------------------------------------------------------------------


def test_certificate_with_an_unlisted_cn_is_denied_everything(open_as, secure_router, held):
    router, _ = secure_router
    k = run_keys()
    coord, intruder, observer = open_as("coordinator"), open_as("intruder"), open_as("observer")
    held.append(serve(coord, k.leases, b"lease"))
    held.append(serve(coord, k.status, b"status"))
    held.append(coord.liveliness().declare_token(k.alive_coordinator))
    at_observer = collect(held, observer, k.policy)
    at_intruder = collect(held, intruder, k.policy)
    time.sleep(0.3)
    put_blocking(intruder, k.policy, b"forged policy")
    held.append(intruder.liveliness().declare_token(k.alive_worker("intruder")))
    put_blocking(coord, k.policy, b"policy")
    assert wait_for(lambda: b"policy" in at_observer)
    time.sleep(QUIET_S)
    assert set(at_observer) == {b"policy"}
    assert b"policy" not in at_intruder  # its own put comes back to it locally, nothing from the router
    assert replies(intruder, k.lease_of("intruder")) == [] and replies(intruder, k.status) == []
    assert k.alive_coordinator not in tokens(intruder, f"props/{k.run}/alive/**")
    assert tokens(router, f"props/{k.run}/alive/**") == [k.alive_coordinator]


def test_observer_reads_progress_and_status_but_cannot_ask_for_work(open_as, secure_router, held):
    router, _ = secure_router
    k = run_keys()
    coord, observer = open_as("coordinator"), open_as("observer")
    at_router = collect(held, router, k.progress)
    held.append(serve(coord, k.status, b"status"))
    asked: list[bytes] = []
    held.append(serve(coord, k.leases, b"lease", asked))
    progress = collect(held, observer, k.progress)
    time.sleep(0.3)
    put_blocking(coord, k.progress, b"progress")
    assert wait_for(lambda: progress)
    assert replies(observer, k.status) == [b"status"]
    assert b"status" in replies(observer, "props/*/status")  # how `props-coord status` finds every run
    assert replies(observer, k.lease_of("observer")) == [] and asked == []
    put_blocking(observer, k.progress, b"forged")
    time.sleep(QUIET_S)
    assert set(at_router) == {b"progress"}  # (its own subscriber hears the observer's put locally)


def test_a_late_observer_gets_what_the_coordinator_kept_and_nothing_a_worker_kept(open_as, held):
    # props-coord watch and the dashboard read a run from iteration 0 (bus.subscribe(history=True)):
    # the kept samples answer from under <key>/@adv/..., which the keys' own rules do not reach.
    k = run_keys()
    coord, worker = open_as("coordinator"), open_as("worker")
    kept = bus.publisher(coord, k.progress, bus.JSON, kept=10)
    forged = bus.publisher(worker, k.progress, bus.JSON, kept=10)  # a worker posing as a publisher with history
    held += [kept, forged]
    for i in range(3):
        kept.put(f"progress {i}".encode())
        forged.put(f"forged {i}".encode())
    got: list[bytes] = []
    observer = open_as("observer")
    held.append(bus.subscribe(observer, k.progress, lambda key, payload: got.append(payload), history=True))
    assert wait_for(lambda: len(got) >= 3), got  # none arrived before the ACL let the history through
    kept.put(b"progress 3")  # and then the live ones, after the history
    assert wait_for(lambda: len(got) >= 4), got
    time.sleep(QUIET_S)
    assert got == [b"progress 0", b"progress 1", b"progress 2", b"progress 3"]


# ---- the real worker through the secure router --------------------------------------------------------


def test_props_worker_serves_a_run_through_the_secure_router(open_as, pki, secure_router, held):
    """rollout_worker.Worker with worker-secure.json5: takes its certificate's CN as its id, finds the
    run, holds its token, asks for a lease on its own key."""
    from rollout_worker.worker import Worker, WorkerConfig

    _, endpoint = secure_router
    k = run_keys()
    coord = open_as("coordinator")
    requests: list[bytes] = []
    finished = Wait(run=k.run, it=0, retry_s=0.1, reason="run finished", finished=True).encode()
    held.append(serve(coord, k.leases, finished, requests))
    held.append(coord.liveliness().declare_token(k.alive_coordinator))
    joined: list[tuple[str, str]] = []
    held.append(coord.liveliness().declare_subscriber(
        k.alive_workers, lambda s: joined.append((str(s.kind), str(s.key_expr))), history=True
    ))

    config = WorkerConfig(
        connect=(endpoint,), run=k.run, exit_when_done=True, zenoh_config=str(profile("worker-secure.json5", pki["certs"], pki["tmp"])),
    )
    worker = Worker(config)
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(worker.run()), daemon=True)
    thread.start()
    thread.join(20)
    if thread.is_alive():
        worker.stop.set()
        thread.join(10)
        pytest.fail("the worker did not finish through the secure router")
    assert result == [0]
    token = k.alive_worker("worker")  # the CN of worker.pem
    assert wait_for(lambda: len(joined) == 2)  # the worker held its token, and took it away on leaving
    assert joined == [(str(zenoh.SampleKind.PUT), token), (str(zenoh.SampleKind.DELETE), token)]
    request = decode(requests[0], LeaseRequest)
    assert (request.run, request.worker) == (k.run, "worker")


@pytest.mark.slow
@pytest.mark.timeout(120)
@pytest.mark.parametrize("router", ["zenohd", "coordinator"])
def test_props_coord_and_props_worker_finish_a_run_securely(router, pki, secure_router, tmp_path):
    """The real CLIs as in deploy/README.md, all secure: through the router of router-secure.json5
    (here the test's router session, as zenohd would run it), or with the coordinator as that router.
    The run goes on until both processes of the one worker identity have joined (a run of a fixed two
    iterations could end before the second one connected: CI saw it), then the operator stops it
    with props-coord stop, and props-worker --exit-when-done leaves with it."""
    tmp = pki["tmp"]
    if router == "zenohd":
        _, endpoint = secure_router
        where = ["--connect", endpoint, "--zenoh-config", str(profile("coordinator-secure.json5", pki["certs"], tmp))]
    else:
        endpoint = f"tls/127.0.0.1:{free_port()}"
        where = ["--listen", endpoint, "--zenoh-config", str(profile("router-secure.json5", pki["certs"], tmp))]
    run_id = "sec-" + uuid.uuid4().hex[:6]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    events = tmp_path / "run" / "events.jsonl"
    coord = subprocess.Popen(
        [sys.executable, "-m", "coordinator.cli", "start", "--task", "quadratic", "-M", "16", "-L", "2",
         "--max-iterations", "100000", "--bound-threshold", "none", "--seed", "3", "--run-id", run_id,
         "--run-dir", str(tmp_path / "run"), *where, "--local-workers", "0", "--no-display"],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    # Two processes of the one worker identity: ids worker-p0 and worker-p1, both its certificate's.
    worker = subprocess.Popen(
        [sys.executable, "-m", "rollout_worker.cli", "--connect", endpoint, "--run", run_id, "--procs", "2",
         "--exit-when-done", "--zenoh-config", str(profile("worker-secure.json5", pki["certs"], tmp))],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )

    def joined() -> set[str]:
        whole = events.read_text().split("\n")[:-1] if events.exists() else []  # (after the last newline: a line half written)
        return {r["detail"]["worker"] for r in map(json.loads, whole) if r["event"] == "worker_joined"}

    try:
        deadline = time.monotonic() + 60
        while joined() != {"worker-p0", "worker-p1"} and time.monotonic() < deadline and coord.poll() is None:
            time.sleep(0.2)
        if joined() != {"worker-p0", "worker-p1"}:
            os.killpg(worker.pid, signal.SIGKILL)
            pytest.fail(f"joined: {joined()}, coordinator exit {coord.poll()}; props-worker said:\n{worker.communicate(timeout=10)[1][-4000:]}")
        stop = subprocess.run(
            [sys.executable, "-m", "coordinator.cli", "stop", run_id, "--connect", endpoint, "--reason", "test",
             "--zenoh-config", str(profile("operator-secure.json5", pki["certs"], tmp))],
            cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
        assert stop.returncode == 0, stop.stdout + stop.stderr
        out, err = coord.communicate(timeout=60)
        assert coord.returncode == 0, err[-3000:]
        _, werr = worker.communicate(timeout=25)
        assert worker.returncode == 0, werr[-3000:]
    finally:
        if coord.poll() is None:
            coord.kill()
            coord.communicate(timeout=10)
        if worker.poll() is None:  # props-worker and the simulation process it spawned
            os.killpg(worker.pid, signal.SIGKILL)
            worker.communicate(timeout=10)
    lines = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    assert [r["iteration"] for r in lines] == list(range(len(lines))) and lines
    assert all(r["workers"] >= 1 for r in lines)
    # Nothing refused: no id mismatch, no denied key. "stale" alone may appear: on a loaded machine a
    # backup copy of the worker's other process may arrive after its batch was complete (CI saw one).
    assert all(set(r["rejected"]) <= {"stale"} for r in lines), [r["rejected"] for r in lines]
    finished = [json.loads(x) for x in events.read_text().splitlines() if json.loads(x)["event"] == "run_finished"]
    assert finished and finished[-1]["detail"]["reasons"].get("stop_requested"), finished


# ---- a worker's id is its certificate's ------------------------------------------------------------


def secure_run(pki, endpoint: str, tmp: Path, **kw):
    """A RunConfig of a real coordinator joining `endpoint` with the coordinator's certificate."""
    from coordinator.config import LeasePolicy, RunConfig

    base = dict(task="quadratic", M=8, L=2, max_iterations=2, bound_threshold=1e-9, certify_samples=0, audit_fraction=0.0,
                run_id="sec-" + uuid.uuid4().hex[:8], run_dir=str(tmp / "run"), connect=(endpoint,), local_workers=0,
                zenoh_config=str(profile("coordinator-secure.json5", pki["certs"], pki["tmp"])),
                lease=LeasePolicy(first_size=4, max_size=4, min_deadline_s=10.0), link_lease_ms=1000)
    return RunConfig(**{**base, **kw})


@pytest.mark.timeout(90)
def test_a_worker_cannot_take_a_lease_or_submit_under_another_certificates_id(open_as, pki, fleet_router, run_in_thread, tmp_path):
    """The router of `make-secure.py --workers 2`, a real coordinator: the holder of worker-1's
    certificate gets no lease and lands no submission as worker-2, by any key (worker-2's, its own
    naming worker-2, the unkeyed one, a wildcard), even holding worker-2's lease and its key; it cannot
    show worker-2's token either. As itself it is served, and so is worker-2: the run completes."""
    from test_worker_keys import RawWorker

    router, endpoint = fleet_router
    cfg = secure_run(pki, endpoint, tmp_path)
    run = run_in_thread(cfg)
    k = RunKeys(cfg.run_id)
    honest = RawWorker(open_as("worker-2", endpoint), cfg.run_id, "worker-2")
    evil = RawWorker(open_as("worker-1", endpoint), cfg.run_id, "worker-1")
    forged_token = evil.session.liveliness().declare_token(k.alive_worker("worker-2-p0"))  # noqa: F841
    mine = honest.first_lease(k.lease_of("worker-2"))
    # Leases under worker-2's id: the router drops the query, or the coordinator refuses the claim.
    assert evil.lease(k.lease_of("worker-2"), worker="worker-2", timeout=1.5) is None
    assert evil.lease(k.lease, worker="worker-2", timeout=1.5) is None
    assert evil.lease(f"props/{cfg.run_id}/lease/*", worker="worker-2", timeout=1.5) is None
    assert evil.lease(f"props/{cfg.run_id}/lease/worker-$*", worker="worker-2", timeout=1.5) is None
    claim = evil.lease(k.lease_of("worker-1"), worker="worker-2")
    assert isinstance(claim, Reject) and claim.code == "id_mismatch"
    # worker-2's results, with its lease and key in hand (the worst case): never taken from worker-1.
    stolen = honest.submission(mine)
    assert evil.submit(k.submit_of("worker-2"), stolen, timeout=1.5) is None
    assert evil.submit(k.submit, stolen, timeout=1.5) is None
    assert evil.submit(f"props/{cfg.run_id}/submit/*", stolen, timeout=1.5) is None
    assert evil.submit(k.submit_of("worker-1"), stolen).code == "id_mismatch"
    assert run.coordinator.current.book.n_filled == 0
    # Each as itself: worker-2's results count, and worker-1 is given work of its own.
    ack = honest.submit(k.submit_of("worker-2"), stolen)
    assert isinstance(ack, Ack) and ack.accepted == mine.stop - mine.start
    own = evil.first_lease(k.lease_of("worker-1"))
    assert isinstance(own, Lease) and own.it == mine.it
    assert evil.submit(k.submit_of("worker-1"), evil.submission(own)).accepted == own.stop - own.start
    # Only the certificates' own ids were ever on the bus.
    seen = json.loads(bus.request(honest.session, k.status, b"", 5.0)[1])["workers"]
    assert set(seen) == {"worker-1", "worker-2"}
    for worker in (honest, evil):  # the rest of the run: both serve it
        threading.Thread(target=serve_raw, args=(worker,), daemon=True).start()
    final = run.join(60)
    assert final["iteration"] == 1
    assert run.records[-1]["rejected"].get("id_mismatch") == 2
    forged_token.undeclare()


def serve_raw(worker) -> None:
    """A raw worker serving the run on its own keys until it finishes."""
    k = worker.keys
    while True:
        got = worker.lease(k.lease_of(worker.worker), timeout=5)
        if isinstance(got, Wait) and got.finished or got is None or isinstance(got, Reject):
            return
        if isinstance(got, Lease):
            worker.submit(k.submit_of(worker.worker), worker.submission(got))
        else:
            time.sleep(0.05)


# ---- stopping a run: the operator only ---------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_only_the_operator_may_stop_a_run(open_as, pki, secure_router, run_in_thread, tmp_path):
    """stop_run through router-secure.json5: the observer's and a worker's requests never reach the
    coordinator (StopRefused, and the run goes on); the operator's ends it at an iteration boundary."""
    from coordinator.control import StopRefused, request_stop, stop_run
    from rollout_worker.worker import Worker, WorkerConfig

    _, endpoint = secure_router
    cfg = secure_run(pki, endpoint, tmp_path, max_iterations=10_000, certify_samples=32, audit_fraction=0.02)
    run = run_in_thread(cfg)
    worker = Worker(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000,
                                 zenoh_config=str(profile("worker-secure.json5", pki["certs"], pki["tmp"]))))
    thread = threading.Thread(target=worker.run, daemon=True)
    thread.start()
    try:
        assert wait_for(lambda: len(run.records) >= 2, 60), "the run did not start"
        for identity in ("observer", "worker"):
            session = open_as(identity)
            with pytest.raises(StopRefused, match="did not answer a stop request"):
                stop_run(session, cfg.run_id, by=identity, timeout=1.5)
            # What props-coord stop and the dashboard say: the run is there, the request was dropped.
            with pytest.raises(StopRefused, match=rf"^access denied: run '{cfg.run_id}' is on the bus .* only the operator identity"):
                request_stop(session, cfg.run_id, by=identity, timeout=1.5)
        seen = len(run.records)
        assert wait_for(lambda: len(run.records) >= seen + 2, 30)  # it goes on
        assert run.coordinator.state.stop_requested is None
        status = request_stop(open_as("operator"), cfg.run_id, by="operator", reason="enough")
        assert status["stop_requested"] == {"by": "operator", "reason": "enough"}
        final = run.join(60)
    finally:
        worker.stop.set()
        thread.join(15)
    assert final["stopped_by"]["stop_requested"] is True and final["iteration"] == run.records[-1]["iteration"]
    events = [json.loads(x) for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    assert [e["detail"]["by"] for e in events if e["event"] == "stop_requested"] == ["operator"]
