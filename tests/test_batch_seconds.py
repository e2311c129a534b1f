"""--batch-seconds S: M sized from the workers present, measured while iteration 0 is drawn. The
run is then bit for bit the run of -M <the M found>, the M is recorded and a resume keeps it."""
from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from coordinator.api import run
from coordinator.config import ConfigError, RunConfig
from coordinator.leases import LeaseBook, batch_size
from helpers import free_port, policies

# certify_samples left at its default, 10 M: of the M found, as the -M run's (the certificates must agree).
COMMON = dict(M=20, L=20, max_iterations=4, bound_threshold=1e-9, seed=5, local_workers=1)


def events(run_dir, kind):
    lines = (run_dir / "events.jsonl").read_text().splitlines()
    return [e for e in map(json.loads, lines) if e["event"] == kind]


def test_batch_size_is_seconds_times_rate_within_floor_and_cap():
    assert batch_size(2.0, 1000.0, floor=300, cap=100_000) == 2000
    assert batch_size(0.1, 1000.0, floor=300, cap=100_000) == 300  # never below -M
    assert batch_size(60.0, 1e6, floor=300, cap=100_000) == 100_000  # the protocol's MAX_SAMPLES
    assert batch_size(1.0, 301.0, floor=2, cap=100_000, even=True) == 302  # antithetic pairs
    assert batch_size(1.0, 1e9, floor=2, cap=99_999, even=True) == 99_998
    with pytest.raises(ValueError, match="rate must be finite"):
        batch_size(1.0, float("nan"), floor=2, cap=10)


def test_a_shrunk_book_keeps_what_it_has_below_M_and_voids_the_rest():
    book = LeaseBook(1000, 2)
    a = book.grant("a", 0.0, 2, 0.0)  # [0, 4): first leases are small
    book.accept(a, a.start, np.ones((4, 2)), np.arange(4.0), np.zeros(4, bool))
    across = book._issue("b", 4, 12, 100.0, 0.0)  # a lease across the new end
    beyond = book._issue("c", 20, 40, 100.0, 0.0)  # wholly beyond it
    book.shrink(8)
    assert book.M == 8 and book.n_filled == 4 and not book.complete
    assert not beyond.open and across.open and book.fully_leased
    accepted, dup = book.accept(across, 4, np.ones((8, 2)), np.full(8, 7.0), np.zeros(8, bool))
    assert (accepted, dup) == (4, 4)  # the part below M is kept, the rest counts as not needed
    assert book.complete and book.costs.tolist() == [0, 1, 2, 3, 7, 7, 7, 7]
    assert book.accept(beyond, 20, np.ones((20, 2)), np.zeros(20), np.zeros(20, bool)) == (0, 20)
    with pytest.raises(ValueError, match="shrink to M = 9"):
        book.shrink(9)


def test_bad_batch_seconds_are_refused_by_name():
    with pytest.raises(ConfigError, match=r"setting 'batch_seconds': must be 0 \(use -M\) or seconds in \[0.05, 3600\], got -1"):
        RunConfig(task="quadratic", batch_seconds=-1.0)
    with pytest.raises(ConfigError, match=r"setting 'batch_seconds'"):
        RunConfig(task="quadratic", batch_seconds=float("inf"))
    with pytest.raises(ConfigError, match=r"setting 'M': must be an integer in \[2, 100000\]"):
        RunConfig(task="quadratic", M=200_000)


@pytest.mark.slow
def test_a_sized_run_is_the_run_of_its_M_and_a_resume_keeps_it(tmp_path):
    # The car: rollouts cost real time, so 0.05 s of one worker is a batch of a few hundred.
    port = free_port()
    stop = threading.Event()
    settings = {**COMMON, "batch_seconds": 0.05, "listen": f"tcp/127.0.0.1:{port}", "run_dir": str(tmp_path / "sized")}
    first = run("car", "props", **settings, stop=stop, on_progress=lambda r: stop.set() if r["iteration"] >= 1 else None)
    assert first.interrupted
    sized = events(tmp_path / "sized", "batch_sized")
    assert len(sized) == 1
    M = sized[0]["detail"]["M"]
    rate = sized[0]["detail"]["rollouts_per_s"]
    assert M == batch_size(0.05, rate, floor=COMMON["M"], cap=100_000) and rate > 0
    assert len(sized[0]["detail"]["workers"]) == 1  # the one local worker, counted by its results
    saved = json.loads((tmp_path / "sized" / "config.json").read_text())["config"]
    assert saved["M"] == M and saved["batch_seconds"] == 0.05 and saved["certify_samples"] == min(10 * M, 100_000)
    assert {r["M"] for r in first.progress} == {M}

    resumed = run(resume=True, run_dir=str(tmp_path / "sized"), local_workers=1, listen=f"tcp/127.0.0.1:{port}")
    assert not resumed.interrupted
    assert len(events(tmp_path / "sized", "batch_sized")) == 1  # never sized again
    progress = [json.loads(line) for line in (tmp_path / "sized" / "progress.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in progress] == list(range(COMMON["max_iterations"]))
    assert {r["M"] for r in progress} == {M}

    plain = run("car", "props", **{**COMMON, "M": M, "listen": f"tcp/127.0.0.1:{free_port()}", "run_dir": str(tmp_path / "plain")})
    assert policies(progress) == policies(plain.progress)
    assert [r["bound"] for r in progress] == [r["bound"] for r in plain.progress]
    np.testing.assert_array_equal(resumed.mu, plain.mu)
    np.testing.assert_array_equal(resumed.factor, plain.factor)
    targets = lambda result: [{k: v for k, v in t.items() if k != "iteration"} for t in result.certificate["targets"]]  # noqa: E731
    assert targets(resumed) == targets(plain) and resumed.certificate["targets"][0]["K"] == min(10 * M, 100_000)


def test_a_run_stopped_while_it_sizes_its_batch_says_to_start_again(tmp_path):
    # No worker: the sizing waits for a first result until stopped, with the run directory written
    # but no checkpoint (M is not known yet, so there is nothing a resume could continue).
    stop = threading.Event()
    out = {}
    settings = {**COMMON, "local_workers": 0, "batch_seconds": 1.0, "listen": f"tcp/127.0.0.1:{free_port()}",
                "run_dir": str(tmp_path / "cut")}
    thread = threading.Thread(target=lambda: out.update(result=run("quadratic", "props", **settings, stop=stop)))
    thread.start()
    deadline = time.monotonic() + 30
    while not (tmp_path / "cut" / "config.json").is_file() and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.3)
    stop.set()
    thread.join(30)
    assert out["result"].interrupted and (tmp_path / "cut" / "config.json").is_file()
    assert not (tmp_path / "cut" / "checkpoint.json").exists()
    with pytest.raises(FileNotFoundError, match=r"stopped while it sized its batch .* start it again with props-coord start --run-dir"):
        run(resume=True, run_dir=str(tmp_path / "cut"), local_workers=0, listen=f"tcp/127.0.0.1:{free_port()}")
