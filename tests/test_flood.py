"""A lease flood from made-up ids, and a churn of their liveliness tokens, on a real bus: before the defences, 20,000 lease requests under
made-up ids got 1170 leases and no iteration completed during the flood's 108 s (iteration 0 took
116 s against 8.5 s). Now leases go only to ids with a live liveliness token and all ids on probation
share one lease budget: the flood gets no lease for an id off the bus, and the run goes on.

One flood, two claims: the attacker (tests/attackers.py flood) is a process of its own, as a real one
is (a thread here would share the interpreter lock of the run under test, and its Python work would
be counted against the defence), and sends 20,000 requests as fast as it can, 512 outstanding at a
time, each under a new id, one id in a hundred with a liveliness token.
"""
from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from helpers import RunInThread, free_port, stop_all

REQUESTS, TOKENS, IN_FLIGHT = 20_000, 200, 512
CHURN_TOKENS, CHURN_S = 3000, 10.0  # the churn declares and drops at least this many tokens of new ids, for at least this long
EVENTS_BYTES_PER_S = 4000  # the bound on events.jsonl's growth under any flood (coordinator/events.py)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


def under_attack(tmp_path_factory, attack: list[str], nice: int = 0) -> dict:
    """The honest worker's batch wall times before the attack (after probation and compiles) and of
    the batches that ran wholly within it, in the same run, the attacker's report, and the bytes
    events.jsonl grew by during it. The attack (tests/attackers.py) ends by itself (its report line
    says so); `nice`: the attacker's niceness (one that runs flat out on this machine's cores takes
    them from the run under test, which a real one, on its own host, does not)."""
    from rollout_worker.worker import WorkerConfig, start_processes

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # The car, whose simulation costs by the rollout as a vehicle's does: the ids with a token hold the
    # probation budget in some batches, and the honest worker's backup of it is one more lease, a round
    # trip. (On the quadratic task, whose `work` is a cost per simulate call, that second lease doubled
    # those batches' time: the median moved with how many of them the flood's token ids reached, 0.47
    # in one CI run.)
    cfg = RunConfig(task="car", M=256, L=2, max_iterations=10_000, bound_threshold=1e-9, certify_samples=0,
                    run_id="f-" + os.urandom(3).hex(), run_dir=str(tmp_path_factory.mktemp("flood") / "run"),
                    listen=(endpoint,), local_workers=0, lease=LeasePolicy(first_size=4, max_size=256), link_lease_ms=1000)
    run = RunInThread(cfg)
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    events = Path(cfg.run_dir) / "events.jsonl"

    def wait_records(count: int, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while len(run.records) < count and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(run.records) >= count, f"{len(run.records)} iterations, not {count}"

    attacker = None
    try:
        wait_records(3 + 6)
        honest = [r["batch_wall_s"] for r in run.records[3:9]]
        attacker = subprocess.Popen([sys.executable, str(Path(__file__).with_name("attackers.py")), attack[0], endpoint,
                                     cfg.run_id, *attack[1:]], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                    preexec_fn=(lambda: os.nice(nice)) if nice else None)
        assert json.loads(attacker.stdout.readline()) == {attack[0]: "started"}
        first, size0, t0 = len(run.records) + 1, events.stat().st_size, time.monotonic()  # (the batch under way is not wholly within it)
        report = json.loads(attacker.stdout.readline())  # the attack is over
        grown, elapsed = events.stat().st_size - size0, time.monotonic() - t0
        attacked = [r["batch_wall_s"] for r in run.records[first:len(run.records)]]
    finally:
        if attacker is not None and not attacker.stdin.closed:
            attacker.stdin.close()  # its tokens go and it leaves
        if attacker is not None:
            attacker.wait(30)
        run.stop.set()
        stop_all(procs)
        run.thread.join(15)
    print(f"{attack[0]}: {report}; honest batch {statistics.median(honest):.3f} s (median), {len(attacked)} batches "
          f"within the attack, median {statistics.median(attacked or [float('nan')]):.3f} s; events.jsonl "
          f"{grown / elapsed:.0f} B/s")
    return {"honest": honest, "flooded": attacked, "report": report, "events_bytes_per_s": grown / elapsed}


@pytest.fixture(scope="module")
def flood(tmp_path_factory) -> dict:
    return under_attack(tmp_path_factory, ["flood", str(REQUESTS), str(TOKENS), str(IN_FLIGHT)])


@pytest.fixture(scope="module")
def churn(tmp_path_factory) -> dict:
    # Flat out, the churn process alone kept a core busy (1060 tokens/s): at nice 19 it takes what the
    # run leaves (180-300 tokens/s), and the honest rate measures the coordinator, not the contention.
    return under_attack(tmp_path_factory, ["churn", str(CHURN_TOKENS), str(CHURN_S)], nice=19)


def test_a_lease_flood_from_made_up_ids_gets_no_lease_off_the_bus_and_does_not_freeze_the_run(flood):
    report = flood["report"]
    # The flood was real: every request sent and nearly all answered, by ids of both kinds.
    assert report["sent"] == REQUESTS and report["answered"] >= 0.9 * REQUESTS, report
    assert report["ids_with_token"] == TOKENS, report
    assert report["leases_without_token"] == 0, report  # no lease to an id that is not on the bus
    # Before, no iteration completed during the flood; now batches keep completing all through it.
    assert len(flood["flooded"]) >= 3, flood


# Before the Tarpit (coordinator/serving.py) this flood (512 outstanding: 20,000 requests in 5.7 s)
# cut the honest rate to 0.19 of the rate before it (0.16-0.49 with 64 outstanding over 6 runs on the
# quadratic task); now each "wait" the flood meets is answered after its retry_s, the flood runs at
# its in-flight count over that (20,000 in about 20 s) and the honest rate stayed at 0.88-1.0 (3 runs).
def test_a_lease_flood_from_made_up_ids_keeps_the_honest_rate_above_half(flood):
    """The honest rate: the median batch wall time of the batches before the flood against that of
    the batches wholly within it, in this same run."""
    honest, attacked = statistics.median(flood["honest"]), statistics.median(flood["flooded"])
    assert honest / attacked > 0.5, (honest, attacked, flood["report"])


def test_liveliness_token_churn_keeps_the_log_small_and_the_honest_rate_above_half(churn):
    """At least 3000 tokens of new ids declared and dropped 200 at a time over at least 10 s (the
    churn measured before: 14,000 tokens in 62 s wrote 28,001 events, 58 KB/s): joins and leaves
    beyond a few a second are counted in one summary a second, and the honest worker's batches go on."""
    report = churn["report"]
    assert report["tokens"] >= CHURN_TOKENS and report["seconds"] >= CHURN_S, report  # the churn was real
    assert churn["events_bytes_per_s"] < EVENTS_BYTES_PER_S, churn
    assert len(churn["flooded"]) >= 3, churn
    honest, attacked = statistics.median(churn["honest"]), statistics.median(churn["flooded"])
    assert honest / attacked > 0.5, (honest, attacked, churn["report"])
