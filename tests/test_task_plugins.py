"""Tasks as plugins: found by name through the `props.tasks` entry points, nothing hard-coded in
coordinator/, and a worker that lacks a task says which package to install.

A plugin is "installed" here the way pip leaves it: a module and a *.dist-info folder (METADATA,
entry_points.txt) on sys.path, which importlib.metadata reads. The MuJoCo example's test
(test_plugin_mujoco.py) installs a real package with pip.
"""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from coordinator.config import ConfigError, RunConfig
from rollout_worker import tasks
from rollout_worker.tasks import TaskSpecError, make_task, published_spec
from helpers import install_plugin

PLUGIN = '''
import numpy as np
from dataclasses import dataclass
from rollout_worker.tasks.base import SimResult, Task


@dataclass(frozen=True)
class CoinParams:
    p: float = 0.25


class CoinTask(Task):
    """A biased coin: collide with probability p (cost b), else cost 0."""
    name = "{name}"
    version = 3
    gain_names = ("g",)
    Params = CoinParams
    description = "a coin for the plugin tests"
    default_bound_threshold = {threshold}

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
        u = np.array([np.random.default_rng(int(s)).random() for s in seeds])
        collided = u < self.params.p
        return SimResult(costs=collided.astype(float), collided=collided)
'''


install = install_plugin  # the name these tests use


@pytest.fixture
def site(tmp_path, monkeypatch):
    """A folder on sys.path for plugins; the registry is re-read before and after."""
    monkeypatch.syspath_prepend(str(tmp_path))
    tasks.registry_changed()
    yield tmp_path
    tasks.registry_changed()
    for name in [m for m in sys.modules if m.startswith("coin_plugin")]:
        del sys.modules[name]


def test_built_in_tasks_register_through_the_entry_points():
    reg = tasks.registry()
    for name in ("car", "quadrotor", "quadratic", "cartpole"):
        assert reg[name].distribution == "props-zenoh" and ":" in reg[name].target
    # What a coordinator publishes names the distribution that provides the task.
    spec = published_spec(tasks.default_task("car"))
    assert spec["distribution"]["name"] == "props-zenoh" and make_task(spec).spec == tasks.default_task("car").spec


def test_an_installed_plugin_is_found_by_name_and_declares_what_the_coordinator_needs(site):
    install(site, "coin-tasks", "1.2.0", "coin_plugin", {"coin": "coin_plugin:CoinTask"},
            PLUGIN.format(name="coin", threshold="0.5"))
    assert "coin" in tasks.task_names()
    task = tasks.default_task("coin")
    assert published_spec(task)["distribution"] == {"name": "coin-tasks", "version": "1.2.0"}
    # Nothing about tasks is hard-coded in coordinator/: the default threshold is the task's own.
    cfg = RunConfig(task="coin", local_workers=0).resolved()
    assert cfg.bound_threshold == 0.5
    assert make_task(published_spec(task)).params == task.params


def test_a_task_without_a_default_threshold_runs_to_max_iterations(site):
    install(site, "coin-tasks", "1.2.0", "coin_plugin", {"coin": "coin_plugin:CoinTask"},
            PLUGIN.format(name="coin", threshold="None"))
    assert RunConfig(task="coin", local_workers=0).resolved().bound_threshold is None


def test_a_worker_without_the_task_names_the_package_to_install(site):
    spec = {"name": "mujoco-reach", "version": 1, "params": {}, "distribution": {"name": "props-mujoco-reach", "version": "0.1.0"}}
    with pytest.raises(TaskSpecError, match=r"pip install 'props-mujoco-reach==0\.1\.0'"):
        make_task(spec)
    # Another version of a task it has: which version, from which package, and what to install.
    install(site, "coin-tasks", "1.2.0", "coin_plugin", {"coin": "coin_plugin:CoinTask"},
            PLUGIN.format(name="coin", threshold="0.5"))
    spec = {**published_spec(tasks.default_task("coin")), "version": 4, "distribution": {"name": "coin-tasks", "version": "2.0.0"}}
    with pytest.raises(TaskSpecError, match=r"version 4 .*it runs version 3, from coin-tasks 1\.2\.0.*pip install 'coin-tasks==2\.0\.0'"):
        make_task(spec)


def test_an_unknown_task_is_refused_before_anything_starts_naming_what_is_installed():
    with pytest.raises(ConfigError, match=r"setting 'task': unknown task 'my-robot'; this host runs car, cartpole, .*quadrotor"):
        RunConfig(task="my-robot")


def test_a_broken_plugin_breaks_only_itself(site):
    install(site, "broken-tasks", "0.1", "coin_plugin_broken", {"broken": "coin_plugin_broken:Nope"}, "raise ImportError('no libfoo')\n")
    install(site, "liar-tasks", "0.1", "coin_plugin_liar", {"liar": "coin_plugin_liar:CoinTask"}, PLUGIN.format(name="coin", threshold="1.0"))
    with pytest.raises(TaskSpecError, match=r"task 'broken' \(coin_plugin_broken:Nope, from broken-tasks 0\.1\) failed to import: ImportError: no libfoo"):
        tasks.task_class("broken")
    with pytest.raises(TaskSpecError, match=r"not a Task subclass with name = 'liar'"):
        tasks.task_class("liar")
    assert tasks.default_task("car").name == "car"


def test_two_distributions_claiming_one_name_are_refused_naming_both(site):
    source = PLUGIN.format(name="coin", threshold="0.5")
    install(site, "coin-tasks", "1.0", "coin_plugin", {"coin": "coin_plugin:CoinTask"}, source)
    install(site, "other-coins", "2.0", "coin_plugin_b", {"coin": "coin_plugin_b:CoinTask"}, source)
    with pytest.raises(TaskSpecError, match=r"registered by several distributions \(coin-tasks 1\.0: .*other-coins 2\.0: .*uninstall all but one"):
        tasks.task_class("coin")


def test_props_worker_lists_the_tasks_it_can_run(tmp_path):
    install(tmp_path, "coin-tasks", "1.2.0", "coin_plugin", {"coin": "coin_plugin:CoinTask"},
            PLUGIN.format(name="coin", threshold="0.5"))
    out = subprocess.run([sys.executable, "-c", "from rollout_worker.cli import main; main()", "--list-tasks"],
                         capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert out.returncode == 0, out.stderr
    lines = {line.split()[0]: line for line in out.stdout.splitlines()}
    assert {"car", "quadrotor", "quadratic", "cartpole", "coin"} <= set(lines)
    assert "coin-tasks 1.2.0" in lines["coin"] and "version 3" in lines["coin"] and "a coin for the plugin tests" in lines["coin"]
    assert "props-zenoh 0.1.0" in lines["car"]


@pytest.mark.slow
def test_the_suite_stays_green_with_a_users_plugin_installed_beside_it(tmp_path):
    """A user's own task (prepare left to the default, as docs/tasks.md allows) installed beside the
    project: the task-contract tests still pass (before: `assert task.prepare(seeds) is not None`
    failed for it), for they check the tasks this project ships; check-task checks the plugin."""
    site = tmp_path / "site"
    site.mkdir()
    install_plugin(site, "user-coins", "0.1", "coin_plugin_user", {"usercoin": "coin_plugin_user:CoinTask"},
                   PLUGIN.format(name="usercoin", threshold="0.5"))
    tasks.registry_changed()  # this process does not see the site: only the suite below does
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), *sys.path])}
    found = subprocess.run([sys.executable, "-c", "from rollout_worker import tasks; print(tasks.task_names())"],
                           capture_output=True, text=True, env=env, cwd=root)
    assert "usercoin" in found.stdout, found.stderr  # the plugin is really installed for the suite below
    got = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_task_contract.py"],
                         capture_output=True, text=True, env=env, cwd=root, timeout=300)
    assert got.returncode == 0, got.stdout[-3000:]
