"""The export of a sequential certification (--certify-until): each held-out sample's block, its batch
and its index within the block, so that a reader of certificate.csv alone can see where each target
stopped and re-derive every sample's context seed from the stated seed stream."""
from __future__ import annotations

import csv
import dataclasses
import json
import os

import numpy as np
import pytest

from coordinator import app, certification, export
from coordinator.certification import Until
from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from props.sampling import context_seeds

from helpers import free_port

pytestmark = pytest.mark.timeout(300)
PARAMS = {"n": 4, "target": 1.0, "noise": 1.0, "bound": 4.0, "collision_radius": 1.5, "work": 0}
MU, SIGMA = [1.55] * 4, 0.4  # the policy collides in 29.9% of contexts, its mean gains never
BLOCK, K_MAX = 300, 3000


@pytest.mark.slow
def test_the_certificate_table_gives_each_samples_block_so_the_stopping_time_can_be_read_back(tmp_path):
    cfg = RunConfig(task="quadratic", task_params=PARAMS, algorithm="fixed", algorithm_config={"mu": MU, "factor": [SIGMA] * 4},
                    M=20, L=2, seed=3, max_iterations=2, bound_threshold=1e-9, certify_samples=0, run_id="xc-" + os.urandom(3).hex(),
                    run_dir=str(tmp_path / "run"), listen=(f"tcp/127.0.0.1:{free_port()}",), local_workers=1,
                    lease=LeasePolicy(min_deadline_s=5.0), link_lease_ms=1000)
    app.start(cfg)
    final = json.loads((tmp_path / "run" / "final_policy.json").read_text())
    # P(collision) <= 40% is proven for the policy after some blocks, for its mean gains sooner.
    app.start(dataclasses.replace(cfg, certify_samples=K_MAX),
              certify_only=(final, certification.targets(final, until=Until(collision=0.4, block=BLOCK))))
    cert = json.loads((tmp_path / "run" / "certificate.json").read_text())
    pol, ctl = cert["targets"]
    assert pol["K"] > ctl["K"] and len(pol["blocks"]) >= 2  # two stopping times, one of several blocks

    written = dict((p.name, rows) for p, rows in export.export(tmp_path / "run", tmp_path / "out", "csv"))
    with open(tmp_path / "out" / "certificate.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert written["certificate.csv"] == len(table) == pol["K"] + ctl["K"]
    first, root = cert["seeds"]["first_iteration"], cert["seeds"]["root"]
    for t in cert["targets"]:
        rows = [r for r in table if r["target"] == t["target"]]
        # Its stopping time: the blocks it drew, in order, each complete, and no sample beyond them.
        assert len(rows) == t["K"] == t["sequential"]["stopped_at"]
        its = [int(r["iteration"]) for r in rows]
        assert list(dict.fromkeys(its)) == [b["iteration"] for b in t["blocks"]]
        assert [int(r["block"]) for r in rows] == [i - first for i in its]
        for b in t["blocks"]:
            index = [int(r["index"]) for r in rows if int(r["iteration"]) == b["iteration"]]
            assert index == list(range(b["K"])) and b["K"] == BLOCK
        # Every row's context seed is the certification stream's at (root, its batch, its index).
        seeds = np.array([int(r["seed"]) for r in rows], dtype=np.uint64)
        expected = np.concatenate([context_seeds(root, b["iteration"], np.arange(b["K"]), "certify") for b in t["blocks"]])
        np.testing.assert_array_equal(seeds, expected)
        assert {r["recomputed"] for r in rows} <= {"true", "false"}
