"""Offline verification (coordinator/verify.py) of a real run's certificates, with nothing but the files
and the task: it passes on a genuine certificate and fails, with a line that says why, on each of an
edited bound, an edited sample, a swapped task version, reused training seeds and a samples file from
another run, whether or not the forger also rewrote the hashes."""
from __future__ import annotations

import io
import json
import os
import shutil

import numpy as np
import pytest

from coordinator import checkpoint as ckpt
from coordinator import verify
from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from props.sampling import context_seeds

from helpers import RunInThread, free_port

pytestmark = pytest.mark.timeout(300)
CERT, NPZ = "certificates/0001.json", "certificates/0001.npz"


def _run(run_dir, run_id: str) -> None:
    cfg = RunConfig(task="quadratic", task_params={"noise": 1.0, "bound": 8.0}, M=20, L=2, seed=5, max_iterations=3,
                    bound_threshold=1e-9, certify_samples=400, run_id=run_id, run_dir=str(run_dir),
                    listen=(f"tcp/127.0.0.1:{free_port()}",), local_workers=1, lease=LeasePolicy(min_deadline_s=3.0),
                    link_lease_ms=1000)
    RunInThread(cfg).join(180)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two finished, certified runs of the same settings and seed (different run ids)."""
    base = tmp_path_factory.mktemp("verify")
    _run(base / "a", "va-" + os.urandom(3).hex())
    _run(base / "b", "vb-" + os.urandom(3).hex())
    return base


@pytest.fixture
def copy(runs, tmp_path):
    """A fresh copy of run a to tamper with."""
    return shutil.copytree(runs / "a", tmp_path / "a")


def failures(path, n=20) -> list[str]:
    return verify.verify(path, n).failures


def edit_json(path, change) -> None:
    d = json.loads(path.read_text())
    change(d)
    path.write_text(json.dumps(d, indent=2))


def edit_samples(run, change, rehash: bool) -> None:
    """Rewrite the samples file with `change(arrays)`; rehash: also rewrite its SHA-256 in the
    certificate (a forger who knows the format)."""
    p = run / NPZ
    arrays = ckpt.read_npz(p, p.read_bytes())
    change(arrays)
    data = ckpt.npz_bytes(arrays)
    p.write_bytes(data)
    if rehash:
        edit_json(run / CERT, lambda d: d["samples"].update(sha256=ckpt.sha256(data)))


@pytest.mark.slow
def test_a_genuine_certificate_verifies_with_nothing_but_its_files(runs):
    out = io.StringIO()
    assert verify.main(runs / "a", 50, out=out) == 0, out.getvalue()
    assert out.getvalue().startswith("ok: ") and "50 samples re-simulated" not in out.getvalue()  # 50 per target
    assert "100 samples re-simulated with quadratic version 2" in out.getvalue()
    for path in (runs / "a" / CERT, runs / "a" / "certificate.json", runs / "a" / "certificates"):
        assert failures(path) == [], path


@pytest.mark.slow
def test_a_certificate_that_does_not_say_what_it_certifies_fails_naming_what_it_lacks(copy):
    def strip(d):
        del d["cost_definition"], d["task"]["distribution"], d["targets"][1]["certified"]
    edit_json(copy / CERT, strip)
    (got,) = failures(copy / CERT)
    assert "lacks cost_definition, task.distribution, targets[1].certified: not a self-describing" in got, got
    # A method named but not described is not self-describing either.
    edit_json(copy / "certificate.json", lambda d: d["methods"].pop("clopper-pearson"))
    assert any("names method(s) ['clopper-pearson'] its `methods` does not describe" in f for f in failures(copy / "certificate.json"))


@pytest.mark.slow
def test_a_props_certificate_1_file_is_refused_by_name_and_certifying_again_gives_a_2_that_verifies(copy):
    """docs/run-directory.md, "Certificates": /1 named several shapes, so verify checks none of them and
    says how to get a current certificate; that way (props-coord certify) gives one that verifies."""
    from typer.testing import CliRunner

    from coordinator.cli import app

    assert json.loads((copy / CERT).read_text())["schema"] == "props.certificate/2"
    edit_json(copy / CERT, lambda d: d.update(schema="props.certificate/1"))
    (got,) = failures(copy / CERT)
    assert got.startswith(f"{copy / CERT}: schema props.certificate/1: an older schema (it may lack the task spec"), got
    assert f"get a props.certificate/2 certificate by certifying the run again: props-coord certify {copy} " in got, got
    out = io.StringIO()
    assert verify.main(copy / CERT, 0, out=out) == verify.EXIT_FAILED and out.getvalue() == f"FAILED {got}\n"
    # A label this verify does not know is refused too, never read as if it were the current one.
    edit_json(copy / "certificate.json", lambda d: d.update(schema="props.certificate/9"))
    assert "schema 'props.certificate/9' is not a certificate schema this verify checks" in failures(copy / "certificate.json")[0]
    r = CliRunner().invoke(app, ["certify", str(copy), "--certify-samples", "100", "--local-workers", "1",
                                 "--listen", f"tcp/127.0.0.1:{free_port()}"])
    assert r.exit_code == 0, r.output
    again = copy / "certificates" / "0002.json"
    assert json.loads(again.read_text())["schema"] == "props.certificate/2"
    assert failures(again) == []


@pytest.mark.slow
def test_an_edited_bound_fails(copy):
    edit_json(copy / CERT, lambda d: d["targets"][0].update(cost_bound=d["targets"][0]["cost_bound"] * 0.9))
    alone = failures(copy / CERT)
    assert any("policy: cost bound" in f and "recomputed from the samples" in f for f in alone), alone
    # The run directory also sees the file is not the one its ledger recorded.
    assert any("is not the ledger's for claim 1" in f for f in failures(copy)), failures(copy)
    edit_json(copy / CERT, lambda d: d["targets"][1].update(collision_bound=0.001))
    assert any("controller: collision bound 0.001 stated" in f for f in failures(copy / CERT))


@pytest.mark.slow
@pytest.mark.parametrize("rehash", [False, True])
def test_an_edited_sample_fails(copy, rehash):
    def lower(a):
        j = int(np.flatnonzero(a["policy_costs"] > 1.0)[0])
        a["policy_costs"][j] = 0.0
        a["policy_collided"][j] = False
    edit_samples(copy, lower, rehash)
    got = failures(copy / CERT, 400)
    if not rehash:
        assert any("SHA-256" in f and "is not the certificate's" in f for f in got), got
    assert any("policy: collisions" in f or "policy: cost bound" in f or "re-simulated samples differ" in f for f in got), got


@pytest.mark.slow
def test_a_swapped_task_version_fails(copy):
    edit_json(copy / CERT, lambda d: d["task"].update(version=d["task"]["version"] + 1))
    got = failures(copy / CERT)
    assert any(f.endswith("") and "task: task 'quadratic' version 3 is not supported" in f for f in got), got


@pytest.mark.slow
def test_reused_training_seeds_fail(copy):
    cert = json.loads((copy / CERT).read_text())
    final = cert["iteration"]
    # The training batches' seeds (iterations 0 .. final and the look-ahead final + 1, M = 20 each) in
    # place of the first certification samples'.
    train = np.concatenate([context_seeds(5, i, np.arange(20), "train") for i in range(final + 2)])

    def training(a):
        a["policy_seeds"][: train.size] = train
    edit_samples(copy, training, rehash=True)
    got = failures(copy / CERT)
    assert any("policy: the context seeds of block" in f for f in got), got
    assert any(f"policy: {train.size} context seed(s) are the run's training seeds" in f for f in got), got


@pytest.mark.slow
@pytest.mark.parametrize("rehash", [False, True])
def test_a_samples_file_from_another_run_fails(runs, copy, rehash):
    other = (runs / "b" / NPZ).read_bytes()
    (copy / NPZ).write_bytes(other)
    if rehash:
        edit_json(copy / CERT, lambda d: d["samples"].update(sha256=ckpt.sha256(other)))
    got = failures(copy / CERT)
    run_b = json.loads((runs / "b" / CERT).read_text())["run"]
    assert any(f"is of run {run_b!r}" in f for f in got), got
    assert rehash or any("SHA-256" in f for f in got), got


@pytest.mark.slow
def test_each_failure_is_one_line_and_the_exit_code_says_it(copy):
    edit_json(copy / CERT, lambda d: d.update(delta_claim=0.05))
    out = io.StringIO()
    assert verify.main(copy / CERT, 0, out=out) == verify.EXIT_FAILED
    lines = out.getvalue().splitlines()
    assert lines and all(line.startswith("FAILED ") for line in lines) and any("delta_claim 0.05" in x for x in lines), lines
    assert verify.main(copy / "nothing-here", 0, out=io.StringIO()) == verify.EXIT_FAILED


@pytest.mark.slow
def test_props_coord_verify_exits_0_on_a_genuine_certificate_and_1_on_an_edited_one(copy):
    """The command an auditor types: no bus, no coordinator; exit status as verify.main's."""
    from typer.testing import CliRunner

    from coordinator.cli import app

    good = CliRunner().invoke(app, ["verify", str(copy), "--resimulate", "5"])
    assert good.exit_code == 0, good.output
    cert = copy / "certificate.json"
    body = json.loads(cert.read_text())
    body["targets"][0]["cost_bound"] = body["targets"][0]["cost_bound"] * 0.5
    cert.write_text(json.dumps(body))
    bad = CliRunner().invoke(app, ["verify", str(cert), "--resimulate", "0"])
    assert bad.exit_code == 1 and "Traceback" not in bad.output, bad.output


def test_a_claim_number_that_is_no_number_is_malformed_before_any_file_is_read(copy):
    """The claim's number is read first: a certificate whose claim is not a number is malformed, said
    in one line, whatever its samples file is (here: gone), not reported as a missing file."""
    cert = copy / CERT
    edit_json(cert, lambda d: d.update(claim="x"))
    (copy / NPZ).unlink()
    got = verify.verify_certificate(cert).failures
    assert len(got) == 1 and "malformed certificate (ValueError" in got[0], got
