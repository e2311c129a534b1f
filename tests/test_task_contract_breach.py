"""A task that breaks its own cost contract (a cost above b) stops the run at once with a message
naming the task, the sample and the contract. Before, every submission was refused
(`cost_out_of_bound`) and the run sat at iteration 0 forever."""
from __future__ import annotations

import os
import sys

import pytest

from coordinator.audit import TaskContractError
from coordinator.config import RunConfig
from coordinator.leases import LeasePolicy
from rollout_worker import tasks

pytestmark = pytest.mark.timeout(120)

PLUGIN = '''
import numpy as np
from dataclasses import dataclass
from rollout_worker.tasks.base import SimResult, Task


@dataclass(frozen=True)
class OvershootParams:
    over: float = 0.5


class OvershootTask(Task):
    """Costs 1 + over for every rollout while declaring b = 1: a broken task."""
    name = "overshoot"
    version = 1
    gain_names = ("g",)
    Params = OvershootParams
    description = "a task that breaks its cost contract, for the tests"
    default_bound_threshold = 0.5

    @property
    def cost_bound(self):
        return 1.0

    @property
    def n_steps(self):
        return 1

    def default_policy(self):
        return np.zeros(1), np.ones(1)

    def simulate(self, gains, seeds, *, trajectories=False, prepared=None):
        gains, seeds = self.check_inputs(gains, seeds)
        return SimResult(costs=np.full(seeds.shape, 1.0 + self.params.over), collided=np.zeros(seeds.shape, bool))
'''


@pytest.fixture
def overshoot(tmp_path, monkeypatch):
    """The broken task installed as a plugin (module and dist-info on sys.path), for this process and
    the worker processes it starts."""
    from helpers import install_plugin

    site = tmp_path / "site"
    site.mkdir()
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(site), *sys.path]))
    install_plugin(site, "overshoot-tasks", "0.1", "overshoot_plugin", {"overshoot": "overshoot_plugin:OvershootTask"}, PLUGIN)
    yield
    tasks.registry_changed()
    sys.modules.pop("overshoot_plugin", None)


@pytest.mark.slow
def test_a_task_returning_costs_above_b_stops_the_run_naming_task_sample_and_contract(tmp_path, endpoint, overshoot):
    from helpers import RunInThread, stop_all
    from rollout_worker.worker import WorkerConfig, start_processes

    cfg = RunConfig(task="overshoot", M=8, L=2, max_iterations=3, certify_samples=0, run_id="breach",
                    run_dir=str(tmp_path / "run"), listen=(endpoint,), local_workers=0,
                    lease=LeasePolicy(first_size=4, max_size=8), link_lease_ms=1000)
    run = RunInThread(cfg)
    procs = start_processes(WorkerConfig(connect=(endpoint,), run=cfg.run_id, exit_when_done=True, link_lease_ms=1000), 1)
    try:
        with pytest.raises(TaskContractError) as caught:
            run.join(60)
    finally:
        stop_all(procs)
    message = str(caught.value)
    assert "task 'overshoot' (version 1)" in message and "sample 0 of iteration 0" in message
    assert "cost 1.5 outside [0, b = 1.0]" in message and "docs/tasks.md" in message
    assert not run.records  # no batch was ever taken as if the costs were fine
