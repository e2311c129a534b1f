"""The Python API (coordinator/api.py): a run from a script without a main guard, from `python -c`
and from stdin finishes (or refuses at once) and never hangs; a custom algorithm object runs; a
run whose local workers cannot run its task ends with a reason instead of waiting forever.

Scripts run as real processes under a timeout, with real local workers on a real embedded router.
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from coordinator.api import Result, run
from coordinator.config import ConfigError
from helpers import free_port
from props.algorithms import RWR

pytestmark = pytest.mark.slow

SCRIPT = """\
from coordinator.api import run
r = run("quadratic", M=40, max_iterations=3, certify_samples=200, local_workers=1,
        listen="tcp/127.0.0.1:{port}", run_dir={run_dir!r})
print("RESULT", r.iteration, r.interrupted, len(r.progress), r.certificate["schema"])
"""


def _python(args, tmp_path, stdin=None, timeout=120, env=None):
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, *args], input=stdin, capture_output=True, text=True, timeout=timeout,
                         cwd=tmp_path, env={**os.environ, **(env or {})})
    return out, time.monotonic() - t0


@pytest.mark.parametrize("how", ["script", "-c", "stdin"])
def test_a_run_without_a_main_guard_finishes(tmp_path, how):
    code = SCRIPT.format(port=free_port(), run_dir=str(tmp_path / "run"))
    if how == "script":
        (tmp_path / "tune.py").write_text(code)  # no `if __name__ == "__main__":` on purpose
        out, _ = _python(["tune.py"], tmp_path)
    elif how == "-c":
        out, _ = _python(["-c", code], tmp_path)
    else:
        out, _ = _python(["-"], tmp_path, stdin=code)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "RESULT 2 False 3 props.certificate/2" in out.stdout


def test_workers_that_cannot_run_the_task_end_the_run_with_the_reason(tmp_path):
    # The coordinator has a plugin its local workers lack (it is on this script's sys.path only):
    # they refuse the spec and exit; the run must say so, not wait for workers that never come.
    plugin = tmp_path / "plugins"
    plugin.mkdir()
    from test_task_plugins import PLUGIN, install

    install(plugin, "coin-tasks", "1.2.0", "coin_plugin", {"coin": "coin_plugin:CoinTask"},
            PLUGIN.format(name="coin", threshold="0.01"))
    code = textwrap.dedent(f"""\
        import sys
        sys.path.insert(0, {str(plugin)!r})
        from coordinator.api import LocalWorkersFailed, run
        try:
            run("coin", M=20, local_workers=1, listen="tcp/127.0.0.1:{free_port()}", run_dir={str(tmp_path / 'run')!r})
        except LocalWorkersFailed as e:
            print("FAILED", e)
        """)
    out, wall = _python(["-c", code], tmp_path, timeout=90)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "FAILED all 1 local worker process(es) exited (status [3])" in out.stdout
    assert "pip install 'coin-tasks==1.2.0'" in out.stderr  # the worker's own message names the package
    assert wall < 40


class Halving(RWR):
    """A custom algorithm: RWR's update with a different name (anything with the ask/tell contract)."""

    name = "rwr-mine"


def test_a_custom_algorithm_object_runs_and_only_it_resumes_its_run(tmp_path):
    port = free_port()
    common = dict(M=30, max_iterations=4, local_workers=1, listen=f"tcp/127.0.0.1:{port}", certify_samples=0)
    ref = run("quadratic", "rwr", run_dir=str(tmp_path / "ref"), **common)
    # Stopped after two batches (as Ctrl-C would), then resumed: only with the same object.
    stop = threading.Event()
    first = run("quadratic", Halving({"M": 30}), run_dir=str(tmp_path / "run"), stop=stop,
                on_progress=lambda r: stop.set() if r["iteration"] >= 1 else None, **common)
    assert isinstance(first, Result) and first.interrupted and first.mu is None and len(first.progress) >= 2
    with pytest.raises(ConfigError, match=r"uses the algorithm object 'custom:rwr-mine': only coordinator.api.run"):
        run(resume=True, run_dir=str(tmp_path / "run"), local_workers=0, listen=f"tcp/127.0.0.1:{port}")
    result = run(algorithm=Halving({"M": 30}), resume=True, run_dir=str(tmp_path / "run"), local_workers=1,
                 listen=f"tcp/127.0.0.1:{port}")
    assert not result.interrupted and result.iteration == ref.iteration == 3
    assert result.final["algorithm"] == "custom:rwr-mine" and result.mu.shape == (4,) and np.all(result.sigma > 0)
    # The object really ran: RWR's update on the same samples, interrupted and resumed or not.
    assert np.array_equal(result.mu, ref.mu) and np.array_equal(result.factor, ref.factor)


def test_bad_settings_and_objects_are_refused_at_once():
    with pytest.raises(ConfigError, match=r"unknown .*'iterations'"):
        run("quadratic", iterations=3)
    with pytest.raises(TypeError, match=r"lacks \['needs_history', 'init', 'plan', 'tell'.*subclass props.algorithms.Algorithm"):
        run("quadratic", type("Half", (), {"name": "half"})())
    with pytest.raises(ConfigError, match=r"resume=True needs run_dir"):
        run(resume=True)
    with pytest.raises(ConfigError, match="unknown task 'no-such-task'"):
        run("no-such-task")


def test_the_readme_snippet_runs(tmp_path):
    """README's "From Python" block, as printed but for a free port and a run directory of the test's."""
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = re.search(r"From Python.*?```python\n(.*?)```", readme, re.S).group(1)
    assert 'run("car", ' in block
    code = block.replace('run("car", ', f'run("car", listen="tcp/127.0.0.1:{free_port()}", run_dir={str(tmp_path / "run")!r}, ', 1)
    out, _ = _python(["-c", code], tmp_path, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert "held-out" in out.stdout and "controller with gains" in out.stdout
