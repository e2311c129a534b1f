"""Per-worker keys (issue 22): a worker asks for leases on props/<run>/lease/<id> and submits on
props/<run>/submit/<id>, and the coordinator refuses a message whose worker id is not the key's
(`id_mismatch`). On the secure profile the router lets only the certificate of that id use those keys
(tests/test_secure_bus.py); on the plain profile ids stay free, and the unkeyed keys still serve
any id. Here: a real run on a plain loopback bus, a raw client in the worker's place."""
from __future__ import annotations

import time

import numpy as np
import pytest

from coordinator.config import LeasePolicy, RunConfig
from props.sampling import SamplingPlan, draw_gains
from protocol import Ack, Lease, LeaseRequest, Policy, Reject, RunKeys, Submit, Wait, bus, decode

pytestmark = pytest.mark.timeout(90)


def test_per_worker_keys_name_the_worker_and_only_it():
    k = RunKeys("r1")
    assert (k.lease_of("w-1"), k.submit_of("w-1")) == ("props/r1/lease/w-1", "props/r1/submit/w-1")
    assert (k.leases, k.submits) == ("props/r1/lease/*", "props/r1/submit/*")
    assert RunKeys.keyed_worker("props/r1/lease/w-1-p0") == "w-1-p0"
    assert RunKeys.keyed_worker("props/*/submit/w$*") == "w$*"  # as sent: no id, so never a message's
    for bad in ("*", "a/b", "w$*", ""):
        with pytest.raises(ValueError, match="worker id"):
            k.lease_of(bad)


class RawWorker:
    """A client in a worker's place: its token, lease requests and submissions on any key it likes."""

    def __init__(self, session, run: str, worker: str) -> None:
        self.session, self.keys, self.run, self.worker = session, RunKeys(run), run, worker
        self.token = bus.token(session, self.keys.alive_worker(worker))

    def ask(self, key: str, payload: bytes, timeout: float = 10.0):
        """(ok, payload) of the first reply, or None when nobody answered."""
        return bus.request(self.session, key, payload, timeout)

    def lease(self, key: str, worker: str | None = None, timeout: float = 10.0):
        got = self.ask(key, LeaseRequest(run=self.run, it=0, worker=worker or self.worker, rate=1e6).encode(), timeout)
        if got is None:
            return None
        return decode(got[1], Lease, Wait) if got[0] else decode(got[1], Reject)

    def policy(self) -> Policy:
        got = self.ask(self.keys.policy, b"")
        assert got is not None and got[0], got
        return decode(got[1], Policy)

    def submission(self, lease: Lease, worker: str | None = None) -> Submit:
        """The lease's results with the right gains (costs made up: the run under test audits nothing)."""
        policy = self.policy()
        n = lease.stop - lease.start
        xi = draw_gains(SamplingPlan(policy.mu, policy.factor, policy.antithetic), policy.seed, lease.it, range(lease.start, lease.stop))
        return Submit(run=self.run, it=lease.it, lease=lease.lease, worker=worker or self.worker, start=lease.start, stop=lease.stop,
                      xi=xi, costs=np.full(n, 1.0), collided=np.zeros(n, bool), sim_s=0.01, key=lease.key)

    def submit(self, key: str, sub: Submit, timeout: float = 10.0):
        got = self.ask(key, sub.encode(), timeout)
        if got is None:
            return None
        return decode(got[1], Ack) if got[0] else decode(got[1], Reject)

    def first_lease(self, key: str, timeout: float = 30.0) -> Lease:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = self.lease(key)
            if isinstance(got, Lease):
                return got
            time.sleep(0.05)
        raise AssertionError(f"no lease for {self.worker} on {key} within {timeout}s (last answer: {got})")


def quadratic(tmp_path, endpoint, **kw) -> RunConfig:
    # No audit: the raw client reports made-up costs. No certification: two batches are the whole run.
    base = dict(task="quadratic", M=8, L=2, max_iterations=2, bound_threshold=1e-9, certify_samples=0, audit_fraction=0.0,
                run_id="keys-" + str(time.monotonic_ns())[-8:], run_dir=str(tmp_path / "run"), listen=(endpoint,), local_workers=0,
                lease=LeasePolicy(first_size=8, max_size=8, min_deadline_s=5.0), link_lease_ms=1000)
    return RunConfig(**{**base, **kw})


def test_the_coordinator_refuses_a_message_naming_another_id_than_its_key_and_serves_the_keys_own(tmp_path, endpoint, run_in_thread, client):
    cfg = quadratic(tmp_path, endpoint)
    run = run_in_thread(cfg)
    raw = RawWorker(client(), cfg.run_id, "raw")
    keys = raw.keys
    lease = raw.first_lease(keys.lease_of("raw"))
    assert (lease.it, lease.start, lease.stop) == (0, 0, 8)
    # Sent on the key of another id (on the secure profile: its own certificate's key, claiming another id).
    refused = raw.lease(keys.lease_of("someone-else"))
    assert isinstance(refused, Reject) and refused.code == "id_mismatch"
    assert "'raw'" in refused.reason and "'someone-else'" in refused.reason
    assert raw.lease(keys.lease_of("raw"), worker="someone-else").code == "id_mismatch"
    sub = raw.submission(lease)
    wrong = raw.submit(keys.submit_of("someone-else"), sub)
    assert isinstance(wrong, Reject) and wrong.code == "id_mismatch"
    ack = raw.submit(keys.submit_of("raw"), sub)
    assert isinstance(ack, Ack) and ack.accepted == 8
    # The plain profile's unkeyed keys take any id: the second batch goes through them.
    second = raw.first_lease(keys.lease)
    assert second.it == 1
    assert raw.submit(keys.submit, raw.submission(second)).accepted == 8
    final = run.join(30)
    assert final["iteration"] == 1
    assert run.records[-1]["rejected"].get("id_mismatch") == 3


def test_a_worker_with_a_certificate_takes_its_cn_as_its_id_and_asks_on_its_own_keys(tmp_path):
    """The secure profile binds a worker's id to its certificate's CN: props-worker takes that CN as
    its default id (its processes <CN>-p<k>), and asks on props/<run>/lease/<id>; without a
    certificate, host-pid-random and the run's keys, as before."""
    import shutil
    import subprocess
    from pathlib import Path

    from protocol.endpoints.worker import WorkerEndpoint
    from protocol.identity import CertificateError, common_name
    from rollout_worker.config import WorkerConfig, default_worker_id

    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make the certificates")
    root = Path(__file__).resolve().parents[1]
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(root / "deploy" / "certs" / "make-certs.sh"), "--workers", "2", str(certs)], check=True,
                   capture_output=True, timeout=60)
    assert common_name((certs / "worker-2.pem").read_bytes()) == "worker-2"
    assert common_name((certs / "ca.pem").read_bytes()) == "PROPS CA"
    with pytest.raises(CertificateError):
        common_name(b"no certificate here")
    profile = tmp_path / "worker-2.json5"
    profile.write_text((root / "deploy" / "zenoh" / "worker-secure.json5").read_text()
                       .replace("/etc/props/certs/worker.pem", str(certs / "worker-2.pem"))
                       .replace("/etc/props/certs/worker-key.pem", str(certs / "worker-2-key.pem"))
                       .replace("/etc/props/certs", str(certs)))
    assert default_worker_id(str(profile)) == "worker-2"
    assert WorkerConfig(zenoh_config=str(profile)).worker_id == ""  # resolved when the worker starts, not in the config
    plain = default_worker_id(str(root / "deploy" / "zenoh" / "worker.json5"))
    assert plain != "worker-2" and plain.count("-") >= 2  # host-pid-random
    assert WorkerEndpoint(config_file=str(profile)).own_keys is True
    assert WorkerEndpoint(config_file=str(root / "deploy" / "zenoh" / "worker.json5")).own_keys is False
