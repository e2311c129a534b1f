"""CarTask: the controller reaches the goal, the gyroscopic term does no work, collisions end rollouts,
costs are what the docs say, results are bit-identical whatever the grouping, bad specs are refused."""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from rollout_worker.tasks import TaskSpecError, make_task
from rollout_worker.tasks import car_model as cm
from rollout_worker.tasks.car import CarParams, CarTask
from rollout_worker.tasks.collision import check_poses, collide, rotation_z
from rollout_worker.tasks.contexts import BOX, CYLINDER, ContextBatch, ObstacleBatch, ObstacleSet

GOAL_SEEKER = np.array([0.5, 1.5, 0.0, 0.0])  # backstepping only
AVOIDER = np.array([0.72, 0.75, 7.0, 8.1])    # good avoidance on the default scenario (~5% collisions)


def empty() -> ObstacleSet:
    return ObstacleSet(np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))


def scene(task: CarTask, starts, obstacles: ObstacleSet) -> ContextBatch:
    starts = np.atleast_2d(np.asarray(starts, float))
    b = len(starts)
    goal = np.array([task.params.goal[0], task.params.goal[1], 0.0])
    return ContextBatch(starts, np.tile(goal, (b, 1)), ObstacleBatch.stack([obstacles] * b))


def quiet(**kw) -> CarTask:
    return CarTask(CarParams(noise_force=(0.0, 0.0, 0.0), **kw))


def obstacle_rows(obs: ObstacleSet):
    """The kernel's (1, K) obstacle rows for one set, as CarTask._run builds them."""
    okind = np.where(obs.kind == BOX, 1, 0).astype(np.int8)[None]
    hx, hy = obs.size[None, :, 0], obs.size[None, :, 1]
    rad = np.where(okind == 1, np.hypot(hx, hy), hx)
    return (okind, obs.center[None, :, 0].copy(), obs.center[None, :, 1].copy(), hx.copy(), hy.copy(),
            np.cos(obs.yaw)[None], np.sin(obs.yaw)[None], rad)


# -- physics sanity: no noise, no obstacles ---------------------------------------------------------

def test_controller_reaches_the_goal_from_several_starts():
    task = quiet(n_obstacles=0)
    starts = [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0],            # at rest, facing the goal
              [0.0, 0.0, 1.0, math.pi / 2, 0.0, 0.0],     # moving across
              [1.0, -2.5, 1.0, 0.8, 0.0, 0.0],            # a corner of the start region
              [12.0, 3.0, 1.0, 0.0, 0.0, 0.0],            # beyond the goal, moving away
              [5.0, -4.0, 2.0, -math.pi / 2, 0.0, 0.0]]   # fast, moving away sideways
    res = task.simulate(np.tile(GOAL_SEEKER, (5, 1)), np.arange(5, dtype=np.uint64), trajectories=True,
                        contexts=scene(task, starts, empty()))
    x = res.trajectories[:, -1]
    assert not res.collided.any()
    np.testing.assert_allclose(x[:, :2], np.tile(task.params.goal, (5, 1)), atol=0.05)
    assert np.abs(x[:, 2]).max() < 0.01
    assert np.all(res.costs < 2.0)


def test_design_model_realises_the_backstepping_acceleration_and_lyapunov_decrease():
    """Unsaturated: u_p/m e + v^2 tan(delta)/L e_perp is a_bs, and with it V' = -k1|z1|^2 - k2|z2|^2."""
    task = quiet(n_obstacles=0)
    p, P = task.params, task.P
    none = np.full((1, 1), -1, np.int8)
    z = np.zeros((1, 1))
    rng = np.random.default_rng(0)
    wb = p.lf + p.lr
    for _ in range(100):
        k1, k2 = rng.uniform(0.2, 2.0, 2)
        px, py = 10.0 + rng.normal(scale=0.1, size=2)
        v, psi = rng.uniform(0.5, 1.0), rng.uniform(-math.pi, math.pi)
        delta, up = cm.control(px, py, v, psi, 10.0, 0.0, k1, k2, 0.0, 0.0, none, z, z, z, z, z, z, z, 0, P)
        if abs(delta) >= p.delta_max or abs(up) >= p.force_max:
            continue
        e, en = np.array([math.cos(psi), math.sin(psi)]), np.array([-math.sin(psi), math.cos(psi)])
        acc = up / p.mass * e + v * v * math.tan(delta) / wb * en
        z1, pd = np.array([px - 10.0, py]), v * e
        np.testing.assert_allclose(acc, -(1 + k1 * k2) * z1 - (k1 + k2) * pd, rtol=1e-9, atol=1e-12)
        z2 = pd + k1 * z1
        vdot = z1 @ pd + z2 @ (acc + k1 * pd)
        assert vdot == pytest.approx(-k1 * z1 @ z1 - k2 * z2 @ z2, rel=1e-9, abs=1e-12)


def test_gyroscopic_term_is_perpendicular_to_the_velocity_and_does_no_work():
    """Integrate the design model under a_g alone: the speed stays constant (no work) while the
    heading turns away from the obstacle, and the obstacle is never reached."""
    P = CarTask().P
    obs = ObstacleSet(np.array([CYLINDER, BOX]), np.array([[3.0, 0.1, 0.0], [6.0, -0.5, 0.0]]),
                      np.array([[0.5, 0.5, 0.5], [0.4, 0.3, 0.5]]), np.array([0.0, 0.5]))
    rows = obstacle_rows(obs)
    ko, kd = 1.0, 3.0
    p, v = np.array([0.0, 0.0]), np.array([1.5, 0.0])
    dt, turned, dmin = 1e-3, 0.0, np.inf
    for _ in range(8000):
        w = cm.gyroscopic_rate(p[0], p[1], v[0], v[1], ko, kd, *rows, 0, P)
        a_g = w * np.array([-v[1], v[0]])
        assert abs(a_g @ v) <= 1e-12 * (1 + np.linalg.norm(a_g) * np.linalg.norm(v))
        turned = max(turned, abs(w))
        # Exact rotation of v by w dt: the flow of a gyroscopic force.
        c, s = math.cos(w * dt), math.sin(w * dt)
        p = p + v * dt
        v = np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])
        dmin = min(dmin, math.hypot(p[0] - 3.0, p[1] - 0.1) - 0.5)
    assert np.linalg.norm(v) == pytest.approx(1.5, rel=1e-12)
    assert turned > 0.5  # it acted
    assert dmin > 0.05   # and steered the point clear of the disc it was heading for


def test_gyroscopic_term_is_off_without_a_detected_obstacle_ahead():
    P = CarTask().P
    rows = obstacle_rows(ObstacleSet(np.array([CYLINDER]), np.array([[3.0, 0.0, 0.0]]), np.array([[0.5, 0.5, 0.5]]), np.zeros(1)))
    # Ahead but beyond kd * r (surface distance 2.5 > 2 * 0.5):
    assert cm.gyroscopic_rate(0.0, 0.0, 1.0, 0.0, 1.0, 2.0, *rows, 0, P) == 0.0
    # Within range but behind (moving away):
    assert cm.gyroscopic_rate(2.0, 0.0, -1.0, 0.0, 1.0, 2.0, *rows, 0, P) == 0.0
    # Within range and ahead, obstacle slightly to the left: turn right (w < 0), magnitude ko / d.
    w = cm.gyroscopic_rate(2.0, -0.01, 1.0, 0.0, 1.0, 2.0, *rows, 0, P)
    d = math.hypot(1.0, 0.01) - 0.5
    assert w == pytest.approx(-1.0 / d)


# -- the sampled xi and the gains -------------------------------------------------------------------

def test_gains_are_used_as_absolute_values_and_never_modified():
    task = CarTask()
    xi = np.array([[0.5, -1.0, 1.0, -2.0], [-0.3, 0.6, -0.7, 1.5]])
    kept = xi.copy()
    seeds = np.array([3, 4], dtype=np.uint64)
    a = task.simulate(xi, seeds, trajectories=True)
    b = task.simulate(np.abs(xi), seeds, trajectories=True)
    np.testing.assert_array_equal(xi, kept)
    np.testing.assert_array_equal(a.costs, b.costs)
    np.testing.assert_array_equal(a.trajectories, b.trajectories)


def test_extreme_gains_still_give_finite_states_and_bounded_costs():
    task = CarTask()
    xi = np.array([[1e200, 1e200, 1e200, 1e200], [-1e308, 1e308, -1e308, 1e308], [1e-300, 0.0, 0.0, 0.0],
                   [0.0, 0.0, 1e9, 1e9], [50.0, 50.0, 50.0, 50.0]])
    res = task.simulate(xi, np.arange(5, dtype=np.uint64), trajectories=True)
    assert np.isfinite(res.trajectories).all()
    assert np.all(np.isfinite(res.costs) & (res.costs >= 0) & (res.costs <= task.cost_bound))


# -- collisions and costs ---------------------------------------------------------------------------

def test_a_collision_ends_the_rollout_with_cost_b_and_a_frozen_state():
    task = quiet()
    wall = ObstacleSet(np.array([BOX]), np.array([[4.0, 0.0, 0.0]]), np.array([[0.3, 2.0, 0.5]]), np.zeros(1))
    res = task.simulate(GOAL_SEEKER[None], np.zeros(1, np.uint64), trajectories=True,
                        contexts=scene(task, [[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]], wall))
    assert res.collided[0] and res.costs[0] == task.cost_bound
    traj = res.trajectories[0]
    moved = np.flatnonzero(np.any(traj[1:] != traj[:-1], axis=1))
    k = moved[-1] + 1  # the first colliding state; everything after it is that state
    assert 0 < k < task.n_steps
    np.testing.assert_array_equal(traj[k:], np.broadcast_to(traj[k], traj[k:].shape))
    assert collide(task.body, [traj[k, 0], traj[k, 1], 0.0], rotation_z(traj[k, 3]), wall)
    assert not collide(task.body, [traj[k - 1, 0], traj[k - 1, 1], 0.0], rotation_z(traj[k - 1, 3]), wall)
    assert 3.4 < traj[k, 0] + 0.29 < 3.8  # the bumper at the wall's face (x = 3.7), not earlier


def test_collision_free_rollouts_never_touch_an_obstacle_and_collided_ones_do():
    """Every pose of every rollout checked with fcl: the event-driven broad phase missed nothing."""
    task = CarTask()
    mu, sigma = task.default_policy()
    rng = np.random.default_rng(5)
    gains = mu + sigma * rng.standard_normal((40, 4))
    seeds = np.arange(100, 140, dtype=np.uint64)
    res = task.simulate(gains, seeds, trajectories=True)
    assert 0 < res.collided.sum() < 40
    ctxs = task.contexts(seeds)
    for i in range(40):
        t = res.trajectories[i]
        pos = np.column_stack([t[:, :2], np.zeros(len(t))])
        hits = check_poses(task.body, pos, rotation_z(t[:, 3]), ctxs.obstacles[i])
        assert hits.any() == res.collided[i]
        if res.collided[i]:
            first = np.argmax(hits)
            assert hits[first:].all()  # frozen in contact from the first contact on


def test_costs_are_the_documented_sum_saturated_at_b():
    """J = 1/2 sum_k ||u_k||_R^2 dt + 1/2 ||x_N - x_f||_Qf^2, recomputed from the trajectory and the
    controller (noise-free so the inputs are a function of the states), min(J, b); collided: b."""
    task = quiet()
    p, P = task.params, task.P
    seeds = np.arange(30, dtype=np.uint64)
    gains = np.tile(AVOIDER, (30, 1))
    res = task.simulate(gains, seeds, trajectories=True)
    ctxs = task.contexts(seeds)
    assert (~res.collided).sum() > 20
    assert np.all((res.costs >= 0) & (res.costs <= task.cost_bound))
    np.testing.assert_array_equal(res.costs[res.collided], task.cost_bound)
    for i in np.flatnonzero(~res.collided):
        rows = obstacle_rows(ctxs.obstacles[i])
        run = 0.0
        for x in res.trajectories[i, :-1]:
            delta, up = cm.control(x[0], x[1], x[2], x[3], p.goal[0], p.goal[1], *AVOIDER, *rows, 0, P)
            run += 0.5 * p.dt * (p.r_input[0] * delta**2 + p.r_input[1] * up**2)
        xn = res.trajectories[i, -1]
        err = xn - np.array([p.goal[0], p.goal[1], 0.0, p.goal_heading, 0.0, 0.0])
        err[3] = math.remainder(err[3], 2 * math.pi)
        term = 0.5 * np.sum(np.asarray(p.qf) * err**2)
        assert res.costs[i] == pytest.approx(min(run + term, p.cost_bound), rel=1e-9)


def test_a_failing_policy_saturates_at_b():
    task = CarTask(CarParams(n_obstacles=0, cost_bound=1.0))
    res = task.simulate(np.zeros((3, 4)), np.arange(3, dtype=np.uint64))  # undamped: oscillates about the goal
    np.testing.assert_array_equal(res.costs, 1.0)
    assert not res.collided.any()


def test_default_policy_leaves_learning_something_to_do():
    task = CarTask()
    mu, sigma = task.default_policy()
    assert mu.shape == sigma.shape == (4,) and np.all(sigma > 0)
    rng = np.random.default_rng(0)
    seeds = np.arange(300, dtype=np.uint64)
    start = task.simulate(mu + sigma * rng.standard_normal((300, 4)), seeds)
    good = task.simulate(np.tile(AVOIDER, (300, 1)), seeds)
    assert 0.5 < start.collided.mean() < 0.9
    assert good.collided.mean() < 0.15 and good.costs.mean() < 0.5 * start.costs.mean()


# -- determinism ------------------------------------------------------------------------------------

def test_results_are_bit_identical_whatever_the_batch_grouping():
    task = CarTask()
    mu, sigma = task.default_policy()
    rng = np.random.default_rng(11)
    gains = mu + sigma * rng.standard_normal((45, 4))
    seeds = rng.integers(0, 2**63, 45, dtype=np.uint64)
    whole = task.simulate(gains, seeds, trajectories=True)
    for groups in ([1] * 5 + [40], [7, 13, 25], [45]):
        edges = np.cumsum([0] + groups)
        parts = [task.simulate(gains[a:b], seeds[a:b], trajectories=True) for a, b in zip(edges[:-1], edges[1:])]
        np.testing.assert_array_equal(np.concatenate([r.costs for r in parts]), whole.costs)
        np.testing.assert_array_equal(np.concatenate([r.collided for r in parts]), whole.collided)
        np.testing.assert_array_equal(np.concatenate([r.trajectories for r in parts]), whole.trajectories)
    perm = rng.permutation(45)
    shuffled = task.simulate(gains[perm], seeds[perm])
    np.testing.assert_array_equal(shuffled.costs, whole.costs[perm])
    # trajectories=False changes nothing but the output
    np.testing.assert_array_equal(task.simulate(gains, seeds).costs, whole.costs)
    # a rebuilt task (what a worker does from the spec) simulates exactly the same
    np.testing.assert_array_equal(make_task(json.loads(json.dumps(task.spec))).simulate(gains, seeds).costs, whole.costs)


def test_noise_makes_rollouts_of_the_same_context_differ_only_through_the_seed():
    task = CarTask()
    ctx = task.contexts(np.array([9], np.uint64))
    both = ContextBatch(np.repeat(ctx.start, 2, 0), np.repeat(ctx.goal, 2, 0),
                        ObstacleBatch.stack([ctx.obstacles[0]] * 2))
    res = task.simulate(np.tile(AVOIDER, (2, 1)), np.array([9, 10], np.uint64), trajectories=True, contexts=both)
    assert not np.array_equal(res.trajectories[0], res.trajectories[1])
    quiet_res = quiet().simulate(np.tile(AVOIDER, (2, 1)), np.array([9, 10], np.uint64), trajectories=True, contexts=both)
    np.testing.assert_array_equal(quiet_res.trajectories[0], quiet_res.trajectories[1])


# -- specs ------------------------------------------------------------------------------------------

def test_spec_is_complete_json_and_round_trips():
    task = CarTask(CarParams(n_obstacles=7, horizon=8.0, obstacle_set="car-fig2"))
    spec = json.loads(json.dumps(task.spec))
    assert spec["name"] == "car" and spec["version"] == 1
    assert set(spec["params"]) == {f.name for f in dataclasses.fields(CarParams)}
    again = make_task(spec)
    assert isinstance(again, CarTask) and again.params == task.params and again.n_steps == 400


def _spec(**changes):
    spec = json.loads(json.dumps(CarTask().spec))
    spec["params"].update(changes)
    return spec


@pytest.mark.parametrize(
    "spec, words",
    [
        ({**_spec(), "version": 2}, ["version 2", "runs version 1"]),
        ({**_spec(), "name": "truck"}, ["task 'truck' is not installed on this worker"]),
        (_spec(turbo=True), ["unknown parameter", "turbo"]),
        ({**_spec(), "params": {k: v for k, v in _spec()["params"].items() if k != "mass"}}, ["missing", "mass"]),
        (_spec(mass="heavy"), ["mass", "expected float"]),
        (_spec(n_obstacles=3.5), ["n_obstacles", "expected int"]),
        (_spec(goal=[1.0, 2.0, 3.0]), ["goal", "length 2"]),
        (_spec(dt=float("nan")), ["dt", "finite"]),
        (_spec(dt=-0.02), ["dt must be > 0"]),
        (_spec(dt=0.03), ["whole number of steps"]),
        (_spec(v_min=-10.0), ["v_min"]),
        (_spec(v_blend=[0.5, 0.2]), ["v_blend"]),
        (_spec(box_fraction=1.5), ["box_fraction"]),
        (_spec(obstacle_set="moon"), ["obstacle_set", "moon"]),
        (_spec(force_max=100.0), ["force_max", "unload"]),
        (_spec(cost_bound=0.0), ["cost_bound"]),
        (_spec(noise_force=[1.0, -1.0, 0.0]), ["noise_force"]),
    ],
)
def test_bad_specs_are_refused_with_a_clear_error(spec, words):
    with pytest.raises(TaskSpecError) as err:
        make_task(spec)
    for w in words:
        assert w in str(err.value), str(err.value)


def test_params_refuse_out_of_range_values_directly():
    with pytest.raises(ValueError, match="horizon"):
        CarParams(horizon=0.0)
    with pytest.raises(ValueError, match="start_speed"):
        CarParams(start_speed=(0.0, 10.0))
