"""One bad file does not lose a run: --resume of a run whose newest checkpoint is damaged resumes from
the last whole generation, says which file it skipped and why, and reaches the undisturbed result
(the run is deterministic, so resuming an iteration earlier changes nothing)."""
from __future__ import annotations

import logging
import uuid
from pathlib import Path

import pytest

from coordinator import checkpoint as ckpt
from coordinator.config import RunConfig
from helpers import RunInThread, free_port, policies

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]
ITERATIONS = 6


def config(run_dir: Path, run_id: str) -> RunConfig:
    return RunConfig(task="quadratic", M=16, L=2, seed=5, max_iterations=ITERATIONS, bound_threshold=1e-9, certify_samples=0,
                     run_id=run_id, run_dir=str(run_dir), listen=(f"tcp/127.0.0.1:{free_port()}",), local_workers=1,
                     link_lease_ms=1000)


def stopped_after(run_dir: Path, run_id: str, iteration: int) -> None:
    """A run stopped once it reported `iteration` (its checkpoint is of a later one)."""
    run = RunInThread(config(run_dir, run_id))
    while not any(r["iteration"] >= iteration for r in run.records):
        run.thread.join(0.02)
        assert run.thread.is_alive(), run.error
    run.stop.set()
    run.join(60)


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def newest_batch_and_copy(run_dir: Path) -> list[Path]:
    manifest = ckpt.read_json(run_dir / ckpt.CHECKPOINT)
    name = manifest["batches"][-1]["file"]
    return [run_dir / name, run_dir / ckpt.copy_file(name)]


@pytest.fixture(scope="module")
def undisturbed(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("undisturbed") / "run"
    run = RunInThread(config(run_dir, "undisturbed"))
    final = run.join(120)
    return final, policies(ckpt.read_progress(run_dir))


@pytest.mark.parametrize("damage", ["truncated manifest", "newest batch and its copy edited"])
def test_a_damaged_newest_checkpoint_resumes_from_the_one_before_to_the_same_result(damage, tmp_path, undisturbed, caplog):
    final, progress = undisturbed
    run_dir, run_id = tmp_path / "run", "undisturbed"  # the same settings: the same run
    stopped_after(run_dir, run_id, 2)
    assert (run_dir / ckpt.CHECKPOINT).is_file() and (run_dir / "checkpoint.prev.json").is_file()
    if damage == "truncated manifest":
        truncate(run_dir / ckpt.CHECKPOINT)
        blamed = ckpt.CHECKPOINT
    else:
        for path in newest_batch_and_copy(run_dir):
            data = bytearray(path.read_bytes())
            data[len(data) // 2] ^= 0xFF
            path.write_bytes(bytes(data))
        blamed = Path(newest_batch_and_copy(run_dir)[0]).name
    with caplog.at_level(logging.WARNING, logger="props.coordinator"):
        resumed = RunInThread(config(run_dir, run_id), resume=True).join(120)
    said = caplog.text
    assert blamed in said and "checkpoint.prev.json" in said, said  # which file it skipped, and what it used
    assert resumed["mu"] == final["mu"] and resumed["factor"] == final["factor"]
    assert policies(ckpt.read_progress(run_dir)) == progress  # every iteration as if it had never stopped


def test_a_real_run_signs_its_checkpoints_and_a_resealed_one_is_refused_by_name(tmp_path):
    """`props-coord start` makes the run's state key (mode 0600) and signs every manifest with it: a
    checkpoint an attacker rewrote and re-hashed without the key (both generations, every SHA-256
    recomputed) is refused on --resume, naming the manifest and its signature."""
    import json

    run_dir = tmp_path / "run"
    stopped_after(run_dir, "sealed", 1)
    assert (run_dir / ckpt.STATE_KEY).is_file() and (run_dir / ckpt.STATE_KEY).stat().st_mode & 0o077 == 0
    for name in ckpt.GENERATIONS:
        body = json.loads((run_dir / name).read_text())
        body["run_state"]["rejected"] = {"forged": 1}
        body["sha256"] = ckpt._body_hash(body)  # resealed: the hash checks out, the signature cannot
        (run_dir / name).write_text(json.dumps(body))
    with pytest.raises(ckpt.CheckpointError, match=r"checkpoint\.json.*signature does not match"):
        RunInThread(config(run_dir, "sealed"), resume=True).join(60)


def test_doctor_names_the_damaged_file_and_the_generation_resume_would_use(tmp_path):
    from typer.testing import CliRunner

    from coordinator.cli import app

    run_dir = tmp_path / "run"
    stopped_after(run_dir, "doctored", 1)
    healthy = CliRunner().invoke(app, ["doctor", str(run_dir)])
    assert healthy.exit_code == 0, healthy.output
    truncate(run_dir / ckpt.CHECKPOINT)
    sick = CliRunner().invoke(app, ["doctor", str(run_dir)])
    assert sick.exit_code == 1, sick.output  # damaged, but resumable
    assert ckpt.CHECKPOINT in sick.output and "checkpoint.prev.json" in sick.output
    assert CliRunner().invoke(app, ["doctor", str(tmp_path)]).exit_code == 2  # not a run directory
