"""`props-coord stop` over the bus: a run asked to stop ends cleanly at its next iteration boundary
(final policy written, certified, run_finished), and says who asked; a finished run refuses."""
from __future__ import annotations

import json
import os
import time

import pytest

from coordinator.config import RunConfig
from coordinator.control import StopRefused, stop_run

pytestmark = pytest.mark.timeout(120)


@pytest.mark.slow
def test_a_run_asked_to_stop_ends_at_the_next_iteration_boundary_and_says_who_asked(tmp_path, endpoint, run_in_thread, client):
    cfg = RunConfig(task="quadratic", M=16, L=2, max_iterations=10_000, bound_threshold=1e-9, certify_samples=32,
                    run_id="stop-" + os.urandom(3).hex(), run_dir=str(tmp_path / "run"), listen=(endpoint,),
                    local_workers=1, link_lease_ms=1000)
    run = run_in_thread(cfg)
    deadline = time.monotonic() + 60
    while len(run.records) < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    session = client()
    status = stop_run(session, cfg.run_id, by="alice", reason="enough for today")
    assert status["stop_requested"] == {"by": "alice", "reason": "enough for today"}
    final = run.join(60)
    assert final["stopped_by"]["stop_requested"] is True and final["iteration"] < 10_000
    assert final["iteration"] == run.records[-1]["iteration"]  # at a boundary: the last reported batch
    assert final["certificate"]["targets"]  # finished as at any stopping rule
    events = [json.loads(x) for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    kinds = [e["event"] for e in events]
    assert kinds.index("stop_requested") < kinds.index("certified") < kinds.index("run_finished")
    assert next(e for e in events if e["event"] == "stop_requested")["detail"]["by"] == "alice"


def test_nobody_answering_a_stop_request_is_said_plainly(endpoint, client):
    from protocol import bus

    conf = bus.make_config("router", listen=[endpoint])
    router = bus.open_session(conf)
    try:
        with pytest.raises(StopRefused, match=r"did not answer a stop request.*secure profile only the operator"):
            stop_run(client(), "no-such-run", timeout=0.5)
    finally:
        router.close()


@pytest.mark.slow
def test_props_coord_stop_ends_a_live_run_and_says_when(tmp_path, endpoint, run_in_thread):
    from typer.testing import CliRunner

    from coordinator.cli import app

    cfg = RunConfig(task="quadratic", M=16, L=2, max_iterations=10_000, bound_threshold=1e-9, certify_samples=0,
                    run_id="stop-" + os.urandom(3).hex(), run_dir=str(tmp_path / "run"), listen=(endpoint,),
                    local_workers=1, link_lease_ms=1000)
    run = run_in_thread(cfg)
    deadline = time.monotonic() + 60
    while not run.records and time.monotonic() < deadline:
        time.sleep(0.02)
    out = CliRunner().invoke(app, ["stop", cfg.run_id, "--connect", endpoint, "--reason", "from the CLI"])
    assert out.exit_code == 0, out.output
    assert f"run {cfg.run_id} stops after iteration" in out.output
    final = run.join(60)
    assert final["stopped_by"]["stop_requested"] is True
    again = CliRunner().invoke(app, ["stop", cfg.run_id, "--connect", endpoint, "--timeout", "0.5"])  # the run is over
    assert again.exit_code == 1 and "Traceback" not in again.output and len(again.output.strip().splitlines()) == 1
