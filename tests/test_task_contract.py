"""The task contract (rollout_worker/tasks/base.py) held for every task this project ships: specs that
round-trip and are refused when wrong, bounded costs, shapes, and bit-identical results whatever the
grouping. A plugin installed beside the project is checked by `props-coord check-task NAME` (its
author's tool, rollout_worker/tasks/conformance.py), not by this suite: the suite stays green
whatever else is installed (before, a plugin whose optional prepare was the default failed it)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from rollout_worker.tasks import Task, TaskSpecError, default_task, make_task, registry, task_names

B = 6
OURS = sorted(name for name, entry in registry().items() if entry.distribution == "props-zenoh")


@pytest.fixture(params=OURS)
def task(request) -> Task:
    return default_task(request.param)


def sample(task: Task, b: int = B, seed: int = 0):
    mu, sigma = task.default_policy()
    rng = np.random.default_rng(seed)
    return mu + sigma * rng.standard_normal((b, task.n)), rng.integers(0, 2**63, b, dtype=np.uint64)


def test_registry_knows_every_built_in_task():
    assert {"car", "quadrotor", "quadratic", "cartpole"} <= set(task_names())
    for name in OURS:
        assert default_task(name).name == name


def test_spec_is_json_and_round_trips_through_make_task(task):
    spec = json.loads(json.dumps(task.spec))
    again = make_task(spec)
    assert type(again) is type(task) and again.params == task.params and again.spec == task.spec


def test_declared_quantities_are_consistent(task):
    mu, sigma = task.default_policy()
    assert mu.shape == sigma.shape == (task.n,) == (len(task.gain_names),)
    assert np.all(np.isfinite(mu)) and np.all(sigma > 0)
    assert len(set(task.gain_names)) == task.n
    assert task.cost_bound > 0 and np.isfinite(task.cost_bound)
    assert isinstance(task.n_steps, int) and task.n_steps >= 1


def test_simulate_returns_bounded_costs_and_flags(task):
    gains, seeds = sample(task)
    res = task.simulate(gains, seeds)
    assert res.costs.shape == (B,) and res.costs.dtype == np.float64
    assert res.collided.shape == (B,) and res.collided.dtype == bool
    assert np.all(np.isfinite(res.costs)) and np.all((res.costs >= 0) & (res.costs <= task.cost_bound))
    # A collided rollout costs exactly b (the coordinator refuses any other: collision_below_b).
    assert np.all(res.costs[res.collided] == task.cost_bound)


def test_results_do_not_depend_on_grouping(task):
    gains, seeds = sample(task, seed=1)
    whole = task.simulate(gains, seeds)
    parts = [task.simulate(gains[a:b], seeds[a:b]) for a, b in ((0, 1), (1, 4), (4, B))]
    np.testing.assert_array_equal(np.concatenate([r.costs for r in parts]), whole.costs)
    np.testing.assert_array_equal(np.concatenate([r.collided for r in parts]), whole.collided)


def test_bad_inputs_are_refused_with_shapes_in_the_message(task):
    gains, seeds = sample(task)
    with pytest.raises(ValueError, match=r"gains must have shape"):
        task.simulate(gains[:, :-1], seeds)
    with pytest.raises(ValueError, match=r"seeds must have shape"):
        task.simulate(gains, seeds[:-1])
    bad = gains.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        task.simulate(bad, seeds)


def test_wrong_specs_are_refused(task):
    spec = json.loads(json.dumps(task.spec))
    with pytest.raises(TaskSpecError, match="version"):
        make_task({**spec, "version": spec["version"] + 1})
    with pytest.raises(TaskSpecError, match="unknown parameter"):
        make_task({**spec, "params": {**spec["params"], "bogus": 1.0}})
    name = sorted(spec["params"])[0]
    with pytest.raises(TaskSpecError, match="missing"):
        make_task({**spec, "params": {k: v for k, v in spec["params"].items() if k != name}})
    with pytest.raises(TaskSpecError, match=name):
        make_task({**spec, "params": {**spec["params"], name: {"not": "a value"}}})
    with pytest.raises(TaskSpecError, match="unknown top-level"):
        make_task({**spec, "extra": 1})
    with pytest.raises(TaskSpecError, match="mapping"):
        make_task([spec])


def test_prepared_simulation_equals_the_plain_one_bit_for_bit(task):
    """A worker prepares a lease's seed-only work (contexts, noise) before the policy is out; the
    result must be exactly that of simulate() from the seeds alone."""
    gains, seeds = sample(task)
    plain = task.simulate(gains, seeds)
    prepared = task.simulate(gains, seeds, prepared=task.prepare(seeds))
    assert np.array_equal(plain.costs, prepared.costs) and np.array_equal(plain.collided, prepared.collided)
    if type(task).prepare is not Task.prepare and task.name != "quadratic":  # prepare is optional; the quadratic has nothing to prepare
        assert task.prepare(seeds) is not None
