"""The Gymnasium adapter (rollout_worker/tasks/gymnasium_adapter.py) and its worked example, CartPole-v1:
one episode per row from reset(seed), bit-identical whatever the grouping, the documented return -> cost
map and failure rule, specs refused when wrong, and PROPS reaching the task's default threshold."""
from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from props.algorithms import make_algorithm
from props.bound import inrun_bound
from props.replay import Batch, Replay
from props.sampling import context_seeds, draw_gains
from rollout_worker.tasks import TaskSpecError, make_task
from rollout_worker.tasks.cartpole import CartPoleParams, CartPoleTask
from rollout_worker.tasks.conformance import check_task
from rollout_worker.tasks.gymnasium_adapter import GymnasiumParams, GymnasiumTask

ROOT = Path(__file__).resolve().parents[1]
BALANCING = np.array([1.0, 1.6, 18.0, 3.0])  # an LQR-like direction: balances from every CartPole start
B = 8


@pytest.fixture(scope="module")
def task() -> CartPoleTask:
    return CartPoleTask()


def batch(task, b: int = B, seed: int = 0):
    """Gains of the default policy, two of them balancing (so episodes of every length mix), and seeds."""
    mu, sigma = task.default_policy()
    rng = np.random.default_rng(seed)
    gains = mu + sigma * rng.standard_normal((b, task.n))
    gains[1] = BALANCING
    gains[b - 2] = BALANCING * 0.7
    return gains, rng.integers(0, 2**64 - 1, b, dtype=np.uint64, endpoint=True)


def reference_episode(gains: np.ndarray, seed: int, T: int = 500):
    """One CartPole-v1 episode played by hand through gymnasium.make: what row i is documented to be."""
    env = gym.make("CartPole-v1", max_episode_steps=T)
    obs, _ = env.reset(seed=seed)
    ret, path, terminated = 0.0, [obs.astype(np.float64)], False
    for _ in range(T):
        push = float(np.sum(gains * obs.astype(np.float64))) > 0
        obs, r, terminated, truncated, _ = env.step(int(push))
        ret += r
        path.append(obs.astype(np.float64))
        if terminated or truncated:
            break
    return ret, terminated, np.array(path)


# -- the episodes --------------------------------------------------------------------------------

def test_each_row_is_the_episode_gymnasium_make_plays_from_its_seed(task):
    gains, seeds = batch(task)
    ep = task.run_episodes(gains, seeds, trajectories=True)
    for i in range(B):
        ret, terminated, path = reference_episode(gains[i], int(seeds[i]))
        assert ep.returns[i] == ret and ep.lengths[i] == len(path) - 1 and ep.terminated[i] == terminated
        np.testing.assert_allclose(ep.trajectories[i, : len(path)], path, rtol=0, atol=1e-6)  # float32 obs
        assert np.all(ep.trajectories[i, len(path):] == ep.trajectories[i, len(path) - 1])  # held after the end
    assert ep.lengths.min() < 500 and ep.lengths.max() == 500  # both kinds of episode were in the batch


def test_native_vector_engine_equals_one_env_per_row_bit_for_bit(task):
    gains, seeds = batch(task, 12, seed=3)
    native = task.run_episodes(gains, seeds, trajectories=True, native=True)
    pooled = task.run_episodes(gains, seeds, trajectories=True, native=False)
    for field in ("returns", "lengths", "terminated", "truncated", "trajectories"):
        assert np.array_equal(getattr(native, field), getattr(pooled, field)), field


@pytest.mark.parametrize("native", [True, False], ids=["native", "pool"])
def test_costs_are_bit_identical_across_batch_groupings(native):
    task = CartPoleTask()
    task.max_envs = 3  # the pool engine then also runs in chunks
    gains, seeds = batch(task)

    def run(rows):
        ep = task.run_episodes(gains[rows], seeds[rows], native=native)
        res = task.simulate(gains[rows], seeds[rows]) if native else None
        return ep, res

    whole_ep, whole = run(np.arange(B))
    parts = [run(np.arange(a, b)) for a, b in ((0, 1), (1, 3), (3, B))]
    order = np.arange(B)[::-1]
    rev_ep, rev = run(order)
    for field in ("returns", "lengths", "terminated"):
        full = getattr(whole_ep, field)
        assert np.array_equal(np.concatenate([getattr(p[0], field) for p in parts]), full), field
        assert np.array_equal(getattr(rev_ep, field), full[order]), field
    if native:  # simulate runs the native engine: its costs and flags, to the bit
        assert np.array_equal(np.concatenate([p[1].costs for p in parts]), whole.costs)
        assert np.array_equal(np.concatenate([p[1].collided for p in parts]), whole.collided)
        assert np.array_equal(rev.costs, whole.costs[order]) and np.array_equal(rev.collided, whole.collided[order])


def test_prepared_contexts_are_the_reset_states_and_change_nothing(task):
    gains, seeds = batch(task)
    states = task.prepare(seeds)
    env = gym.make("CartPole-v1")
    for i in (0, B - 1):
        env.reset(seed=int(seeds[i]))
        assert np.array_equal(states[i], env.unwrapped.state)
    assert np.all(np.abs(states) <= 0.05)
    plain, prepared = task.simulate(gains, seeds), task.simulate(gains, seeds, prepared=states)
    assert np.array_equal(plain.costs, prepared.costs) and np.array_equal(plain.collided, prepared.collided)
    with pytest.raises(ValueError, match="prepared"):
        task.simulate(gains, seeds, prepared=states[:-1])


# -- costs and failures ----------------------------------------------------------------------------

def test_costs_lie_in_0_b_and_every_failure_costs_exactly_b(task):
    gains, seeds = batch(task, 64, seed=5)
    res = task.simulate(gains, seeds)
    ep = task.run_episodes(gains, seeds)
    b = task.cost_bound
    assert res.costs.dtype == np.float64 and res.collided.dtype == bool
    assert np.all((res.costs >= 0) & (res.costs <= b))
    assert res.collided.any() and not res.collided.all()
    assert np.all(res.costs[res.collided] == b)
    # CartPole pays 1 a step: an episode that did not fail lasted 500 steps, R = R_max, cost 0.
    assert np.array_equal(res.collided, ep.terminated)
    assert np.all(ep.returns[~res.collided] == 500) and np.all(res.costs[~res.collided] == 0)


def test_stabilising_gains_cost_nothing_and_bad_gains_always_fail(task):
    seeds = np.arange(20, dtype=np.uint64) * np.uint64(2**59 + 7)
    good = task.simulate(np.tile(BALANCING, (20, 1)), seeds)
    assert not good.collided.any() and np.all(good.costs == 0)
    away = task.run_episodes(np.tile([0.0, 0.0, -1.0, 0.0], (20, 1)), seeds)  # pushes the way the pole leans away
    assert away.terminated.all() and away.lengths.max() < 50
    bad = task.simulate(np.tile([0.0, 0.0, -1.0, 0.0], (20, 1)), seeds)
    assert bad.collided.all() and np.all(bad.costs == task.cost_bound)
    # mu_0 as a fixed gain drops the pole every time (the module docstring says so); samples around it sometimes balance.
    mu0 = task.simulate(np.tile(task.default_policy()[0], (20, 1)), seeds)
    assert mu0.collided.all()


def test_failure_none_grades_by_the_documented_return_map():
    task = CartPoleTask(CartPoleParams(failure="none"))
    gains, seeds = batch(task, 16)
    res, ep = task.simulate(gains, seeds), task.run_episodes(gains, seeds)
    assert not res.collided.any()
    np.testing.assert_array_equal(res.costs, 10.0 * np.clip((500.0 - ep.returns) / 500.0, 0, 1))
    assert 0 < res.costs.max() < 10 and res.costs.min() == 0


def test_return_map_is_linear_saturated_and_nonfinite_returns_cost_b(task):
    t = CartPoleTask(CartPoleParams(return_range=(-100.0, 300.0), cost_bound=4.0))
    R = np.array([300.0, 1e9, -100.0, -1e9, 100.0, 200.0, np.nan, np.inf, -np.inf])
    assert t.return_to_cost(R).tolist() == [0.0, 0.0, 4.0, 4.0, 2.0, 1.0, 4.0, 0.0, 4.0]


# -- the adapter on another environment: a Box action, no native engine -----------------------------

@dataclass(frozen=True)
class PendulumParams(GymnasiumParams):
    max_episode_steps: int = 40
    return_range: tuple[float, float] = (-16.2736044 * 40, 0.0)
    cost_bound: float = 5.0
    failure: Literal["terminated", "none"] = "none"


class PendulumTask(GymnasiumTask):
    name, version, env_id = "pendulum-test", 1, "Pendulum-v1"
    gain_names = ("k_cos", "k_sin", "k_dot")
    Params = PendulumParams
    description = "Pendulum-v1 with a linear torque law (a test of the adapter)"
    max_envs = 4

    def controller(self, obs, gains):
        torque = gains[:, 0] * obs[:, 0] + gains[:, 1] * obs[:, 1] + gains[:, 2] * obs[:, 2]
        return np.where(gains[:, 0] > 50, np.nan, torque)[:, None]  # k_cos > 50: a controller that cannot act

    def default_policy(self):
        return np.zeros(3), np.ones(3)


def test_adapter_runs_a_box_action_env_deterministically_and_saturates_actions():
    task = PendulumTask()
    rng = np.random.default_rng(7)
    gains = 3.0 * rng.standard_normal((9, 3))
    gains[0] = (0.0, 0.0, 1e6)  # a huge torque: clipped to the action space's [-2, 2]
    gains[4, 0] = 100.0         # a non-finite action: the episode ends there, as terminated, and costs b
    seeds = rng.integers(0, 2**63, 9, dtype=np.uint64)
    whole = task.simulate(gains, seeds)
    parts = [task.simulate(gains[a:b], seeds[a:b]) for a, b in ((0, 1), (1, 3), (3, 9))]
    assert np.array_equal(np.concatenate([p.costs for p in parts]), whole.costs)
    assert np.all((whole.costs >= 0) & (whole.costs <= 5.0)) and not whole.collided.any()
    ep = task.run_episodes(gains, seeds)
    assert ep.lengths[4] == 0 and ep.terminated[4] and whole.costs[4] == 5.0
    assert np.all(ep.lengths[np.arange(9) != 4] == 40) and np.all(ep.truncated[np.arange(9) != 4])
    env = gym.make("Pendulum-v1", max_episode_steps=40)  # row 0 by hand: full torque, clipped
    obs, _ = env.reset(seed=int(seeds[0]))
    ret = 0.0
    for _ in range(40):
        obs, r, *_ = env.step(np.clip([1e6 * obs[2]], -2.0, 2.0).astype(np.float32))
        ret += r
    assert ep.returns[0] == ret


def test_a_controller_returning_an_impossible_discrete_action_is_a_bug_not_a_sample():
    class Broken(CartPoleTask):
        def controller(self, obs, gains):
            return np.full(obs.shape[0], 2)

    gains, seeds = batch(CartPoleTask(), 2)
    with pytest.raises(ValueError, match=r"integer in \[0, 2\)"):
        Broken().run_episodes(gains, seeds, native=False)


# -- specs -------------------------------------------------------------------------------------

def test_spec_round_trips_and_names_every_knob(task):
    spec = json.loads(json.dumps(task.spec))
    assert spec == {"name": "cartpole", "version": 1, "params": {
        "max_episode_steps": 500, "return_range": [0.0, 500.0], "cost_bound": 10.0, "failure": "terminated"}}
    again = CartPoleTask.from_spec(spec)
    assert again.params == task.params and again.spec == task.spec
    other = {**spec, "params": {**spec["params"], "max_episode_steps": 200, "failure": "none"}}
    built = make_task(other)
    assert type(built) is CartPoleTask and built.n_steps == 200 and built.params.failure == "none"
    gains, seeds = batch(task)
    assert np.array_equal(built.simulate(gains, seeds).costs, CartPoleTask.from_spec(other).simulate(gains, seeds).costs)


@pytest.mark.parametrize("change, match", [
    ({"max_episode_steps": 0}, "max_episode_steps must be in"),
    ({"max_episode_steps": 2.5}, "max_episode_steps: expected int"),
    ({"max_episode_steps": "500"}, "max_episode_steps: expected int"),
    ({"return_range": [500.0, 0.0]}, "R_min < R_max"),
    ({"return_range": [0.0]}, "return_range"),
    ({"cost_bound": 0.0}, "cost_bound must be finite and > 0"),
    ({"cost_bound": True}, "cost_bound: expected float"),
    ({"failure": "sometimes"}, "failure"),
    ({"bogus": 1}, "unknown parameter"),
])
def test_bad_params_are_refused_with_the_field_named(task, change, match):
    spec = json.loads(json.dumps(task.spec))
    with pytest.raises(TaskSpecError, match=match):
        CartPoleTask.from_spec({**spec, "params": {**spec["params"], **change}})


def test_a_spec_missing_a_param_is_refused(task):
    spec = json.loads(json.dumps(task.spec))
    del spec["params"]["failure"]
    with pytest.raises(TaskSpecError, match="missing parameter"):
        make_task(spec)


def test_declared_attributes(task):
    assert task.name == "cartpole" and task.version == 1 and task.env_id == "CartPole-v1"
    assert task.n == 4 and task.cost_bound == 10.0 and task.n_steps == 500 and task.work_per_rollout == 500
    assert task.description and "\n" not in task.description
    assert task.default_bound_threshold == 1.0 and task.position_axes is None
    mu, sigma = task.default_policy()
    assert mu.tolist() == [0, 0, 1, 0] and sigma.tolist() == [0.5] * 4


# -- without gymnasium -------------------------------------------------------------------------

def test_without_gymnasium_modules_import_and_construction_says_what_to_install():
    code = (
        "import sys; sys.modules['gymnasium'] = None\n"  # import gymnasium now raises ImportError
        "import rollout_worker.tasks.cartpole as c, rollout_worker.tasks.gymnasium_adapter\n"
        "from rollout_worker.tasks import TaskSpecError, task_names\n"
        "assert 'cartpole' in task_names()\n"
        "try:\n    c.CartPoleTask()\nexcept TaskSpecError as e:\n    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], check=False, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "task 'cartpole' needs gymnasium: pip install 'props-zenoh[gym]'"


def test_importing_the_adapter_does_not_import_gymnasium():
    code = "import sys, rollout_worker.tasks.cartpole; print('gymnasium' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], check=False, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "False", out.stderr


# -- the default threshold is reachable --------------------------------------------------------

@pytest.mark.slow
def test_props_reaches_the_default_bound_threshold_in_21_iterations_at_M_300():
    """The coordinator's loop without the bus (plan, draw, simulate, push, bound the policy that drew
    the batch, tell): measured over 8 seeds the bound first falls below 1.0 at the 21st batch, once
    the initial batch (86% failures) leaves the L = 20 window (docs/tasks.md)."""
    task = CartPoleTask()
    alg = make_algorithm("props", {"M": 300, "L": 20})
    state = alg.init(*task.default_policy())
    replay, bounds, rates = Replay(20), [], []
    for it in range(21):
        plan = alg.plan(state)
        xi = draw_gains(plan, 0, it, range(300))
        res = task.simulate(xi, context_seeds(0, it, range(300)))
        replay = replay.push(Batch(plan, xi, res.costs, res.collided, task.cost_bound))
        bounds.append(inrun_bound(alg.policy(state), replay.window(20), alg.config.delta)[0].value)
        rates.append(res.collided.mean())
        state, _ = alg.tell(state, replay)
    assert rates[0] > 0.7 and rates[-1] < 0.05
    assert all(b > task.default_bound_threshold for b in bounds[:-1]) and bounds[-1] <= task.default_bound_threshold
    assert math.isfinite(bounds[-1])


# -- docs/tasks.md's plugin example --------------------------------------------------------------

def doc_plugin() -> str:
    """The one python block of docs/tasks.md's section "### A plugin of your own"."""
    text = (ROOT / "docs" / "tasks.md").read_text()
    section = re.search(r"^### A plugin of your own\n(.*?)(?=^##|\Z)", text, re.DOTALL | re.MULTILINE)
    assert section, "docs/tasks.md lost its section '### A plugin of your own'"
    blocks = re.findall(r"^```python\n(.*?)^```", section.group(1), re.DOTALL | re.MULTILINE)
    assert len(blocks) == 1
    return blocks[0]


def test_the_documented_gymnasium_plugin_passes_the_conformance_checks(monkeypatch):
    module = types.ModuleType("my_gym_tasks_doc")
    monkeypatch.setitem(sys.modules, module.__name__, module)  # dataclasses and type hints look it up
    exec(compile(doc_plugin(), "docs/tasks.md", "exec"), module.__dict__)  # noqa: S102 (our own docs)
    task = module.PendulumTask(module.PendulumParams(max_episode_steps=50))
    report = check_task(task, samples=16)
    assert report.passed, report.text()
    assert module.PendulumTask.from_spec(task.spec).params == task.params
