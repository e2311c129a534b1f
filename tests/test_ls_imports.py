"""`props-coord ls` reads run directories without the heavy libraries: no scipy, numba or matplotlib,
no task's kernels (rollout_worker), so that listing runs takes no second of imports."""
from __future__ import annotations

import json
import subprocess
import sys

from coordinator import checkpoint as ckpt
from coordinator.config import RunConfig
from coordinator.run import Coordinator

HEAVY = ("scipy", "numba", "matplotlib", "torch", "rollout_worker")

# props-coord's own entry point, then what the process holds: the command exits through SystemExit.
LS_THEN_MODULES = f"""
import json, sys
from coordinator.cli import main
sys.argv = ["props-coord", "ls", sys.argv[1], "--json"]
try:
    main()
except SystemExit as e:
    assert not e.code, e.code
print(json.dumps(sorted({{m.split(".")[0] for m in sys.modules}} & set({HEAVY!r}))))
"""


def test_ls_lists_a_run_without_importing_scipy_numba_matplotlib_or_the_tasks(tmp_path):
    # A real run directory with its first checkpoint (what a run killed during iteration 0 leaves).
    cfg = RunConfig(task="quadratic", M=8, L=2, run_id="light", run_dir=str(tmp_path / "runs" / "light"))
    Coordinator(cfg).writer.close()
    assert ckpt.read_manifest(tmp_path / "runs" / "light")["iteration"] == 0
    p = subprocess.run([sys.executable, "-c", LS_THEN_MODULES, str(tmp_path / "runs")], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    row, heavy = (json.loads(line) for line in p.stdout.splitlines())
    assert row["run"] == "light" and row["task"] == "quadratic" and row["status"] == "resumable", row
    assert heavy == [], f"props-coord ls imported {heavy}"
