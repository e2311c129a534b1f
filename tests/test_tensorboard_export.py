"""--tensorboard and props-coord export: what they write reads back, with tensorboard's own reader,
the csv module and pyarrow, as exactly what progress.jsonl, events.jsonl and the checkpoint hold."""
from __future__ import annotations

import csv
import importlib.util
import io
import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from coordinator import checkpoint as ckpt
from coordinator.cli import app
from coordinator.export import flatten_progress
from helpers import free_port

pytestmark = pytest.mark.timeout(240)
needs_tensorboard = pytest.mark.skipif(importlib.util.find_spec("tensorboard") is None,
                                       reason="the extra: pip install 'props-zenoh[tensorboard]'")
needs_pyarrow = pytest.mark.skipif(importlib.util.find_spec("pyarrow") is None, reason="the extra: pip install 'props-zenoh[export]'")
runner = CliRunner()
ITERATIONS, EVERY, M, L, K = 6, 4, 20, 2, 40
FIGURE_STEPS = [0, 4, 5]  # every EVERY iterations, and the last


def accumulator(path: Path):
    pytest.importorskip("tensorboard", reason="the extra: pip install 'props-zenoh[tensorboard]'")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(path), size_guidance={"scalars": 0, "images": 0, "tensors": 0, "histograms": 0})
    ea.Reload()
    return ea


def f32(x) -> float:
    return float(np.float32(x))  # TensorBoard keeps scalars as float32


def expected_scalars(rec: dict) -> dict[str, float | None]:
    """The tags named in the README, straight from the record (None: undefined, so no point)."""
    b, pol = rec["bound"], rec["policy"]
    out = {"cost/mean": rec["cost"]["mean"], "cost/std": rec["cost"]["std"], "cost/min": rec["cost"]["min"],
           "cost/max": rec["cost"]["max"], "collision/rate": rec["collision_rate"], "inrun_bound/cost": b["cost"],
           "inrun_bound/collision": b["collision"], "inrun_bound/cost_alpha": b["cost_alpha"],
           "inrun_bound/collision_alpha": b["collision_alpha"], "inrun_bound/predicted": rec["predicted_bound"],
           "run/rollouts_per_s": rec["rollouts_per_s"], "run/workers": rec["workers"],
           "inrun_bound/undefined": float(b["undefined_reason"] is not None or b["cost"] is None or b["collision"] is None)}
    for name, mu, sigma in zip(pol["gain_names"], pol["mu"], pol["factor"]):  # PROPS: a diagonal factor
        out[f"policy/mu/{name}"], out[f"policy/sigma/{name}"] = mu, sigma
    return out


@pytest.fixture(scope="module")
def car_run(tmp_path_factory):
    """A real short car run through `props-coord start --tensorboard` (one local worker, certified);
    without tensorboard installed, without --tensorboard (the export tests need none)."""
    tmp = tmp_path_factory.mktemp("tb")
    cfg = tmp / "run.toml"
    cfg.write_text(f'task = "car"\nM = {M}\nL = {L}\nmax_iterations = {ITERATIONS}\nlocal_workers = 1\ncertify_samples = {K}\n'
                   f'listen = ["tcp/127.0.0.1:{free_port()}"]\nrun_dir = "{tmp / "run"}"\nrun_id = "tb-car"\n'
                   f'[task_params]\nhorizon = 6.0\n')
    board = ["--tensorboard", str(tmp / "tb"), "--tensorboard-figures-every", str(EVERY)] if importlib.util.find_spec("tensorboard") else []
    p = subprocess.run([sys.executable, "-m", "coordinator.cli", "start", "--config", str(cfg), "--no-display", *board],
                       capture_output=True, text=True, timeout=200)
    assert p.returncode == 0, p.stderr[-3000:]
    return tmp / "run", tmp / "tb" / "tb-car"


@pytest.mark.slow
def test_tensorboard_scalars_figures_and_certificate_read_back_as_the_run_wrote_them(car_run):
    run_dir, board = car_run
    records = ckpt.read_progress(run_dir)
    assert [r["iteration"] for r in records] == list(range(ITERATIONS))
    ea = accumulator(board)
    tags = ea.Tags()
    for tag in expected_scalars(records[0]):
        want = {r["iteration"]: expected_scalars(r)[tag] for r in records}
        got = {e.step: e.value for e in ea.Scalars(tag)} if tag in tags["scalars"] else {}
        assert got == {i: f32(v) for i, v in want.items() if v is not None}, tag  # undefined: no point at all
    assert {e.step: e.value for e in ea.Scalars("inrun_bound/predicted")}.keys() == set(range(1, ITERATIONS))  # none at 0
    assert not [t for t in tags["scalars"] if t.startswith("bound/")]  # no tag reads the in-run bound as the guarantee
    # Each batch's costs: those the finished checkpoint holds are its files' exactly; the earlier
    # ones, read while the run went on, have the progress records' M, min, max and mean.
    manifest = ckpt.read_manifest(run_dir)
    histograms = {h.step: h.histogram_value for h in ea.Histograms("cost/batch")}
    kept = {e["iteration"]: np.load(run_dir / e["file"], allow_pickle=False)["costs"] for e in manifest["batches"]}
    assert set(kept) == set(range(ITERATIONS))  # the window and the batches a rewind may return to (all here)
    assert {ITERATIONS - 2, ITERATIONS - 1} <= set(histograms) <= set(range(ITERATIONS))
    for it, h in histograms.items():
        rec = records[it]
        assert (h.num, h.min, h.max) == (M, rec["cost"]["min"], rec["cost"]["max"]), it
        assert h.sum == pytest.approx(M * rec["cost"]["mean"], rel=1e-12), it
        if it in kept:
            assert (h.sum, h.sum_squares) == (float(kept[it].sum()), float(np.dot(kept[it], kept[it]))), it
    # The run's settings, an HParams session of its own event files, against the bounds as metrics.
    session = hparams_session(ea)
    config = json.loads((run_dir / ckpt.CONFIG).read_text())["config"]
    assert session["M"] == M and session["L"] == L and session["task"] == "car" and session["algorithm"] == config["algorithm"]
    assert session["task_params.horizon"] == 6.0 and session["lease.max_size"] == config["lease"]["max_size"]
    assert "run_dir" not in session and "listen" not in session
    # The trajectory figures: PNGs of the policy's rollouts every EVERY iterations and at the end.
    images = ea.Images("trajectories")
    assert [im.step for im in images] == FIGURE_STEPS
    from PIL import Image

    for im in images:
        with Image.open(io.BytesIO(im.encoded_image_string)) as png:
            assert png.size == (im.width, im.height) and im.width > 300
            assert len(np.unique(np.asarray(png.convert("RGB")).reshape(-1, 3), axis=0)) > 10  # a drawing, not a blank
    # The held-out certificate, at the last iteration.
    cert = json.loads((run_dir / "certificate.json").read_text())
    for t in cert["targets"]:
        for key in ("cost_mean", "cost_bound", "collision_rate", "collision_bound", "K"):
            got = [(e.step, e.value) for e in ea.Scalars(f"certificate/{t['target']}/{key}")]
            assert got == [(ITERATIONS - 1, f32(t[key]))], (t["target"], key)
        text = ea.Tensors(f"certificate/{t['target']}/text_summary")[0].tensor_proto.string_val[0].decode()
        assert text == t["text"]
    assert "run/config/text_summary" in tags["tensors"]


def hparams_session(ea) -> dict:
    """The hparams of a run's event files, as the HParams dashboard reads them; also checks that
    its metrics are the in-run bound and the certificate's, and that the session ended."""
    from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData

    content = ea.PluginTagToContent("hparams")
    data = {tag: HParamsPluginData.FromString(raw) for tag, raw in content.items()}
    metrics = [m.name.tag for m in data["_hparams_/experiment"].experiment.metric_infos]
    assert {"inrun_bound/cost", "inrun_bound/collision", "certificate/policy/cost_bound"} <= set(metrics), metrics
    assert "_hparams_/session_end_info" in data
    values = data["_hparams_/session_start_info"].session_start_info.hparams
    return {k: getattr(v, v.WhichOneof("kind")) for k, v in values.items()}


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def read_parquet(path: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(path).to_pylist()


def as_float(v):
    return None if v in ("", None) else float(v)


def as_bool(v) -> bool:
    return v if isinstance(v, bool) else {"true": True, "false": False}[v]


@pytest.mark.slow
@pytest.mark.parametrize("fmt, read", [("csv", read_csv), pytest.param("parquet", read_parquet, marks=needs_pyarrow)])
def test_export_tables_hold_exactly_the_progress_events_and_samples(car_run, tmp_path, fmt, read):
    run_dir, _ = car_run
    r = runner.invoke(app, ["export", str(run_dir), "--format", fmt, "--out", str(tmp_path)])
    assert r.exit_code == 0, r.output
    records = ckpt.read_progress(run_dir)
    events = [json.loads(line) for line in (run_dir / ckpt.EVENTS).read_text().splitlines()]
    manifest = ckpt.read_manifest(run_dir)
    batches = {e["iteration"]: np.load(run_dir / e["file"], allow_pickle=False) for e in manifest["batches"]}
    certified = np.load(run_dir / "certificate_batch.npz", allow_pickle=False)
    names = records[0]["policy"]["gain_names"]
    rows = {t: len(x) for t, x in (("progress", records), ("events", events))}
    rows["batches"], rows["certificate"] = len(batches) * M, 2 * K
    for table, n in rows.items():
        assert f"{tmp_path / table}.{fmt} ({n} rows)" in r.output.replace("\n", "")

    progress = read(tmp_path / f"progress.{fmt}")
    assert len(progress) == len(records)
    for row, rec in zip(progress, records):
        assert int(row["iteration"]) == rec["iteration"] and row["run"] == rec["run"]
        flat = flatten_progress(rec)
        for col in ("cost.mean", "cost.max", "collision_rate", "bound.cost", "bound.collision", "predicted_bound",
                    "rollouts_per_s", "time"):
            assert as_float(row[col]) == flat[col], col
        assert int(row["leases.issued"]) == rec["leases"]["issued"] and int(row["workers"]) == rec["workers"]
        for j, name in enumerate(names):
            assert float(row[f"policy.mu.{name}"]) == rec["policy"]["mu"][j]
            assert float(row[f"policy.sigma.{name}"]) == rec["policy"]["factor"][j]

    got_events = read(tmp_path / f"events.{fmt}")
    assert ([(e["event"], int(e["iteration"]), float(e["time"])) for e in got_events]
            == [(e["event"], e["iteration"], e["time"]) for e in events])
    assert [json.loads(e["detail"]) for e in got_events] == [e["detail"] for e in events]

    samples = read(tmp_path / f"batches.{fmt}")
    # Every batch the checkpoint lists: the window and the batches a rewind may return to (all here).
    assert sorted({int(s["iteration"]) for s in samples}) == sorted(batches) == list(range(ITERATIONS))
    for s in samples:
        b, j = batches[int(s["iteration"])], int(s["index"])
        assert [float(s[name]) for name in names] == b["xi"][j].tolist()
        assert float(s["cost"]) == b["costs"][j] and as_bool(s["collided"]) == bool(b["collided"][j])

    held_out = read(tmp_path / f"certificate.{fmt}")
    assert [s["target"] for s in held_out] == ["policy"] * K + ["controller"] * K
    for s in held_out:
        t, j = s["target"], int(s["index"])
        assert [float(s[name]) for name in names] == certified[f"{t}_gains"][j].tolist()
        assert int(s["seed"]) == int(certified[f"{t}_seeds"][j]) and float(s["cost"]) == certified[f"{t}_costs"][j]
        assert as_bool(s["collided"]) == bool(certified[f"{t}_collided"][j])


@pytest.mark.slow
@needs_tensorboard
def test_evaluate_writes_one_tensorboard_run_per_training_run(tmp_path):
    eval_dir, board = tmp_path / "ev", tmp_path / "tb"
    r = runner.invoke(app, ["evaluate", "--task", "quadratic", "--algorithms", "props,rwr", "--trials", "1", "--iterations", "3",
                            "-M", "20", "-L", "2", "--test-contexts", "20", "--eval-dir", str(eval_dir),
                            "--listen", f"tcp/127.0.0.1:{free_port()}", "--local-workers", "1", "--tensorboard", str(board)])
    assert r.exit_code == 0, r.output
    eval_id = json.loads((eval_dir / "evaluation.json").read_text())["config"]["eval_id"]
    assert sorted(p.name for p in board.iterdir()) == [f"{eval_id}-props-t0", f"{eval_id}-rwr-t0"]  # no test runs
    for alg in ("props", "rwr"):
        records = ckpt.read_progress(eval_dir / "runs" / f"{alg}-t0")
        ea = accumulator(board / f"{eval_id}-{alg}-t0")
        assert [(e.step, e.value) for e in ea.Scalars("cost/mean")] == [(r["iteration"], f32(r["cost"]["mean"])) for r in records]
        assert ea.Tags()["images"] == []  # the quadratic task has no positions to draw


def synthetic(it: int, cost_bound, reason=None) -> dict:
    """A props.progress/1 record (docs/protocol.md) with the fields the log reads."""
    return {"schema": "props.progress/1", "run": "synthetic", "iteration": it, "time": 1000.0 + it, "algorithm": "reps",
            "task": "car", "M": 300, "L": 20, "delta": 0.05, "b": 20.0,
            "cost": {"mean": 10.0 - it, "std": 1.0, "min": 5.0, "max": 20.0}, "collision_rate": 0.3,
            "bound": {"cost": cost_bound, "cost_alpha": None if cost_bound is None else 0.5,
                      "collision": None if cost_bound is None else 0.6, "collision_alpha": None if cost_bound is None else 0.5,
                      "undefined_reason": reason},
            "predicted_bound": None, "policy": {"mu": [1.0, 2.0], "factor": [0.5, 0.25], "gain_names": ["k1", "k2"]},
            "workers": 2, "tokens": 2, "audited": 0, "quarantined": [], "rollouts_per_s": 1000.0, "batch_wall_s": 0.3,
            "elapsed_s": float(it), "rejected": {"forged_gains": 2}, "leases": {"issued": 3}}


@needs_tensorboard
def test_an_undefined_bound_is_no_point_and_a_vacuous_one_is_written_as_published(tmp_path):
    from coordinator.tensorboard import TensorBoardLog

    reason = "sigma >= sqrt(2) min sigma_i: the Renyi divergence is infinite"
    records = [synthetic(0, 15.0), synthetic(1, 36000.0), synthetic(2, None, reason), synthetic(3, 12.0)]
    log = TensorBoardLog(tmp_path / "tb", run_dir_of=lambda run: tmp_path / "no-run-dir")
    for rec in records:
        log(rec)
    log.close()
    assert log.failed is None
    ea = accumulator(tmp_path / "tb" / "synthetic")
    assert [(e.step, e.value) for e in ea.Scalars("inrun_bound/cost")] == [(0, 15.0), (1, 36000.0), (3, 12.0)]
    assert [e.step for e in ea.Scalars("inrun_bound/collision")] == [0, 1, 3]
    assert [(e.step, e.value) for e in ea.Scalars("inrun_bound/undefined")] == [(0, 0.0), (1, 0.0), (2, 1.0), (3, 0.0)]
    assert "inrun_bound/predicted" not in ea.Tags()["scalars"]  # never defined: never written
    said = ea.Tensors("inrun_bound/undefined_reason/text_summary")
    assert [(t.step, t.tensor_proto.string_val[0].decode()) for t in said] == [(2, reason)]
    assert [(e.step, e.value, e.wall_time) for e in ea.Scalars("run/rejected")][:1] == [(0, 2.0, 1000.0)]
    assert ea.Tags()["images"] == []  # no run directory, so no task to draw


@needs_tensorboard
def test_a_resumed_run_hides_the_events_of_the_iterations_it_recomputes(tmp_path):
    from coordinator.tensorboard import TensorBoardLog

    for first, last, bound in ((0, 6, 15.0), (3, 8, 11.0)):  # killed after 5, resumed from the checkpoint of 3
        with TensorBoardLog(tmp_path / "tb", run_dir_of=lambda run: tmp_path) as log:
            for it in range(first, last):
                log(synthetic(it, bound))
    assert len(list((tmp_path / "tb" / "synthetic").iterdir())) == 2
    got = [(e.step, e.value) for e in accumulator(tmp_path / "tb" / "synthetic").Scalars("inrun_bound/cost")]
    assert got == [(0, 15.0), (1, 15.0), (2, 15.0)] + [(i, 11.0) for i in range(3, 8)]


@needs_tensorboard
def test_the_coordinators_cost_per_record_is_a_queue_put(tmp_path):
    """A call hands the record to the log's own thread and returns: the coordinator never waits for
    the writer, the disk or the run directory (how long a call takes: bench/bench_tensorboard.py)."""
    from coordinator.tensorboard import TensorBoardLog

    caller, held, asked_by = threading.current_thread(), threading.Event(), []

    def run_dir_of(run):
        asked_by.append(threading.current_thread())
        if threading.current_thread() is not caller:
            held.wait()  # the log's thread is stuck on its first record until the caller is done
        return tmp_path

    log = TensorBoardLog(tmp_path / "tb", run_dir_of=run_dir_of)
    for it in range(200):
        log(synthetic(it, 10.0))
    assert not (tmp_path / "tb").exists()  # all 200 calls returned with nothing written: they queued
    held.set()
    log.close()
    assert asked_by and caller not in asked_by and log.failed is None  # the log's threads asked, never the caller
    assert len(accumulator(tmp_path / "tb" / "synthetic").Scalars("cost/mean")) == 200


def synthetic_checkpoint(run_dir: Path, iterations: int, L: int) -> dict[int, np.ndarray]:
    """A run directory as the coordinator leaves it after `iterations` iterations: its config and a
    checkpoint holding the last L batches (M = 8 costs each); the costs of every batch drawn."""
    from coordinator.config import RunConfig
    from props.algorithms import make_algorithm
    from props.replay import Batch
    from props.sampling import draw_gains

    alg = make_algorithm("props", {"M": 8, "L": L})
    state = alg.init(np.zeros(2), 1.0)
    batches = {}
    for it in range(iterations):
        xi = draw_gains(alg.plan(state), 1, it, range(8))
        costs = np.clip(np.sum(xi**2, axis=1), 0, 20.0)
        batches[it] = Batch(alg.plan(state), xi, costs, costs > 4, 20.0)
    store = ckpt.PartStore()
    config = RunConfig(task="car", M=8, L=L, run_id="synthetic", run_dir=str(run_dir), task_params={"horizon": 6.0}).to_dict()
    ckpt.write_config(run_dir, store, {"config": config, "task_spec": {}})
    values, arrays = alg.state_to_data(state)
    ckpt.save_checkpoint(run_dir, store, ckpt.Checkpoint(
        run="synthetic", algorithm="props", iteration=iterations, finished=False, L=L,
        window={k: batches[k] for k in range(max(0, iterations - L), iterations)}, keep_history=False,
        state_values=values, state_arrays=arrays,
        run_state={"rejected": {}, "lease_counts": {}, "predicted": None, "alpha_hints": (None, None), "elapsed_s": 1.0}))
    return {it: b.costs for it, b in batches.items()}


def read_while_in_the_window(log, run: str, iterations) -> None:
    """Wait (no time limit but the module's: nothing here is timed) until the log's cost reader has
    read those batches."""
    import time

    while not set(iterations) <= log.costs.read.get(run, set()):
        time.sleep(0.01)


@needs_tensorboard
def test_each_batch_is_a_histogram_of_its_costs_even_after_it_left_the_checkpoint(tmp_path):
    from coordinator.tensorboard import TensorBoardLog

    run_dir = tmp_path / "run"
    costs = synthetic_checkpoint(run_dir, iterations=3, L=3)  # the checkpoint after iteration 2
    with TensorBoardLog(tmp_path / "tb", run_dir_of=lambda run: run_dir, figures_every=0) as log:
        for it in range(3):
            log(synthetic(it, 10.0))
        read_while_in_the_window(log, "synthetic", range(3))
        costs = synthetic_checkpoint(run_dir, iterations=6, L=3)  # batches 0-2 have left it
        for it in range(3, 6):
            log(synthetic(it, 10.0))
    assert log.failed is None
    ea = accumulator(tmp_path / "tb" / "synthetic")
    got = {h.step: (h.wall_time, h.histogram_value) for h in ea.Histograms("cost/batch")}
    assert sorted(got) == list(range(6))
    for it, (wall, h) in got.items():
        c = costs[it]
        assert (h.num, h.min, h.max, h.sum, h.sum_squares) == (8, c.min(), c.max(), c.sum(), float(np.dot(c, c))), it
        assert sum(h.bucket) == 8 and wall == 1000.0 + it  # at its record's time
    session = hparams_session(ea)
    assert session["M"] == 8 and session["L"] == 3 and session["task"] == "car" and session["task_params.horizon"] == 6.0
    assert session["lease.backup_factor"] == 1.5 and session["delta"] == 0.05 and "run_id" not in session


@needs_tensorboard
def test_a_batch_the_log_came_too_late_for_has_no_histogram_and_none_is_made_up(tmp_path):
    from coordinator.tensorboard import TensorBoardLog

    run_dir = tmp_path / "run"
    costs = synthetic_checkpoint(run_dir, iterations=6, L=3)  # batches 0-2 left before the log saw them
    with TensorBoardLog(tmp_path / "tb", run_dir_of=lambda run: run_dir, figures_every=0) as log:
        for it in range(6):
            log(synthetic(it, 10.0))
    got = {h.step: h.histogram_value for h in accumulator(tmp_path / "tb" / "synthetic").Histograms("cost/batch")}
    assert sorted(got) == [3, 4, 5] and all(got[it].sum == costs[it].sum() for it in got)


def test_hparams_flatten_the_settings_and_leave_out_where_the_run_lives():
    from coordinator.tensorboard import hparams

    got = hparams({"task": "car", "M": 300, "bound_threshold": None, "task_params": {"horizon": 6.0, "walls": {"n": 2}},
                   "listen": ["tcp/127.0.0.1:7447"], "certify_until": "", "flag": True, "algorithm_config": {"eta": [1, 2]},
                   "run_dir": "runs/x", "state_key": "k"})
    assert got == {"task": "car", "M": 300, "task_params.horizon": 6.0, "task_params.walls.n": 2, "certify_until": "",
                   "flag": "true", "algorithm_config.eta": "[1, 2]"}


def test_start_and_evaluate_refuse_tensorboard_when_it_is_not_installed(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # import tensorboard fails, find_spec says None
    for args in (["start", "--task", "quadratic", "--no-display", "--run-dir", str(tmp_path / "r")],
                 ["evaluate", "--task", "quadratic", "--eval-dir", str(tmp_path / "ev")]):
        r = runner.invoke(app, [*args, "--tensorboard", str(tmp_path / "tb")])
        assert r.exit_code == 2 and "pip install 'props-zenoh[tensorboard]'" in r.output, r.output
    assert not any(tmp_path.iterdir())  # refused before anything was written


def test_export_refuses_parquet_without_pyarrow_and_an_unknown_format(tmp_path, monkeypatch):
    (tmp_path / "config.json").write_text("{}")
    r = runner.invoke(app, ["export", str(tmp_path), "--format", "xlsx"])
    assert r.exit_code == 2 and "csv, parquet" in r.output, r.output
    monkeypatch.setitem(sys.modules, "pyarrow", None)
    r = runner.invoke(app, ["export", str(tmp_path), "--format", "parquet"])
    assert r.exit_code == 2 and "pip install 'props-zenoh[export]'" in r.output, r.output
    r = runner.invoke(app, ["export", str(tmp_path / "nothing")])
    assert r.exit_code == 2 and "not a run directory" in r.output, r.output


def test_a_full_factor_exports_each_gains_sigma_and_the_whole_factor():
    rec = synthetic(0, 1.0)
    rec["policy"]["factor"] = [[0.5, 0.0], [0.3, 0.4]]  # CMA-ES: lower-triangular Cholesky factor
    flat = flatten_progress(rec)
    assert flat["policy.sigma.k1"] == 0.5 and flat["policy.sigma.k2"] == pytest.approx(0.5, rel=1e-15)
    assert json.loads(flat["policy.factor"]) == rec["policy"]["factor"]
    assert flat["rejected.forged_gains"] == 2 and flat["bound.undefined_reason"] is None and flat["quarantined"] == "[]"


@pytest.mark.slow
def test_export_refuses_a_corrupt_batch_naming_it(car_run, tmp_path):
    import shutil

    run_dir = tmp_path / "run"
    shutil.copytree(car_run[0], run_dir)
    batch = run_dir / ckpt.read_manifest(run_dir)["batches"][-1]["file"]
    data = bytearray(batch.read_bytes())
    data[-100] ^= 1
    batch.write_bytes(bytes(data))
    r = runner.invoke(app, ["export", str(run_dir)], env={"COLUMNS": "300"})
    assert r.exit_code == ckpt.EXIT_DATAERR and batch.name in r.output, r.output
