"""Quadrotor task: rigid-body invariants, the backstepping controller, collisions, determinism, specs."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from rollout_worker.tasks import TaskSpecError, make_task
from rollout_worker.tasks import quadrotor as Q
from rollout_worker.tasks import quadrotor_model as qm
from rollout_worker.tasks import quadrotor_reference as ref
from rollout_worker.tasks.collision import collide
from rollout_worker.tasks.contexts import BOX, CYLINDER, SPHERE, ObstacleSet

GOOD = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 6.0, 6.0, 0.0])  # critically damped goal seeker, no avoidance


def quiet_task(**kw) -> Q.QuadrotorTask:
    """No noise, no random obstacles (the physics-sanity setting)."""
    return Q.QuadrotorTask(Q.QuadrotorParams(force_noise=0.0, obstacles_min=0, obstacles_max=0, **kw))


def empty() -> ObstacleSet:
    return ObstacleSet(np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))


def one(kind, center, size, yaw=0.0) -> ObstacleSet:
    return ObstacleSet(np.array([kind]), np.array([center], float), np.array([size], float), np.array([yaw]))


def fly(task, xi, starts, obstacles=None, steps=None, trajectories=True):
    starts = np.atleast_2d(starts)
    n = len(starts)
    steps = steps or task.n_steps
    obstacles = obstacles if obstacles is not None else [empty()] * n
    return task.rollout(np.tile(xi, (n, 1)), starts, obstacles, np.zeros((n, steps, 3)), trajectories=trajectories)


# -- physics sanity ---------------------------------------------------------------------------------


def test_controller_reaches_the_goal_and_hovers_there_from_several_starts():
    task = quiet_task()
    p = task.params
    starts = np.stack([
        Q.hover_state(p, (0.0, 0.0, 1.5)),
        Q.hover_state(p, (-1.0, 2.0, 3.0), velocity=(0.5, -0.5, 0.3), yaw=0.5),
        Q.hover_state(p, (1.0, -2.0, 1.0), velocity=(-0.5, 0.5, -0.3), yaw=-0.5),
        Q.hover_state(p, (12.0, 3.0, 4.0), velocity=(1.0, 1.0, 0.0)),  # beyond the goal, moving away
    ])
    res = fly(task, GOOD, starts)
    x = res.trajectories[:, -1]
    assert not res.collided.any()
    np.testing.assert_allclose(x[:, qm.IP:qm.IP + 3], np.tile(p.goal, (4, 1)), atol=1e-3)
    assert np.abs(x[:, qm.IV:qm.IV + 3]).max() < 1e-3
    assert np.abs(x[:, qm.IW:qm.IW + 3]).max() < 1e-3
    np.testing.assert_allclose(x[:, qm.IR + 8], 1.0, atol=1e-6)  # level: body e3 up
    np.testing.assert_allclose(x[:, qm.IU], p.mass * p.gravity, rtol=1e-4)  # hover thrust
    assert np.all(res.costs < 0.5) and np.all(res.costs > 0)


def test_rotation_stays_orthonormal_over_a_long_tumbling_flight():
    p = Q.QuadrotorParams()
    c = Q.constants(p)
    x = Q.hover_state(p, (0.0, 0.0, 100.0))
    x[qm.IW:qm.IW + 3] = (7.0, -3.0, 11.0)  # J1 = J2 != J3: the free body precesses
    xn = np.empty_like(x)
    ctrl = np.zeros(4)
    f = np.zeros(3)
    worst = 0.0
    J = np.array(p.inertia)
    energy0, momentum0 = x[qm.IW:qm.IW + 3] ** 2 @ J, np.linalg.norm(J * x[qm.IW:qm.IW + 3])
    for k in range(100_000):
        qm.dynamics(x, ctrl, f, c, xn)
        x, xn = xn, x
        if k % 1000 == 999:
            R = x[qm.IR:qm.IR + 9].reshape(3, 3)
            assert np.all(np.isfinite(R))
            worst = max(worst, np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0))
    assert worst < 1e-9
    w = x[qm.IW:qm.IW + 3]
    assert w ** 2 @ J == pytest.approx(energy0, rel=1e-9)  # free body: kinetic energy and |J w| conserved
    assert np.linalg.norm(J * w) == pytest.approx(momentum0, rel=1e-9)
    # a closed-loop, noisy rollout of the task: every state's R in SO(3)
    task = Q.QuadrotorTask()
    res = task.simulate(np.tile(task.default_policy()[0], (4, 1)), np.arange(4, dtype=np.uint64), trajectories=True)
    R = res.trajectories[..., qm.IR:qm.IR + 9].reshape(-1, 3, 3)
    assert np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max() < 1e-9
    assert np.abs(np.linalg.det(R) - 1.0).max() < 1e-9


def test_free_body_conserves_angular_momentum_direction_and_spins_at_constant_rate_about_e3():
    p = Q.QuadrotorParams()
    c = Q.constants(p)
    x = Q.hover_state(p, (0.0, 0.0, 100.0))
    x[qm.IW:qm.IW + 3] = (0.0, 0.0, 5.0)
    xn = np.empty_like(x)
    for _ in range(1000):
        qm.dynamics(x, np.zeros(4), np.zeros(3), c, xn)
        x, xn = xn, x
    np.testing.assert_allclose(x[qm.IW:qm.IW + 3], (0.0, 0.0, 5.0), atol=1e-12)
    psi = np.arctan2(x[qm.IR + 3], x[qm.IR])
    assert psi == pytest.approx(np.angle(np.exp(1j * 5.0 * 1000 * p.dt)), abs=1e-9)


def test_lyapunov_function_decreases_in_a_noise_free_approach():
    task = quiet_task()
    p = task.params
    x = Q.hover_state(p, (7.0, 1.0, 1.0))[None]
    Vs = []
    for _ in range(1500):
        x, u, V = task.step(x, GOOD[None], np.zeros((1, 3)))
        Vs.append(V[0])
    Vs = np.array(Vs)
    assert Vs[0] > 10.0 and Vs[-1] < 1e-6 * Vs[0]
    assert np.all(np.diff(Vs) < 0)  # monotone, step after step


def test_lyapunov_rate_matches_the_design_rate():
    """V' = -|z0|^2/2 - k1 |z1|^2 - k2 |z2|^2 (unsaturated, obstacle-free): the backstepping is exact."""
    p = Q.QuadrotorParams(dt=1e-5, horizon=1e-3)
    c = Q.constants(p)
    gains = qm.map_gains(np.array([[1.5, 0.7, 2.0, 2.0, 3.0, 1.2, 4.0, 5.0, 0.0]]))
    x = Q.hover_state(p, (6.0, -2.0, 1.0), velocity=(0.5, 0.2, -0.1), yaw=0.2)
    x[qm.IW:qm.IW + 3] = (0.3, -0.2, 0.1)
    x[qm.IUD] = 0.4
    OBS, N = Q.pack_obstacles([empty()])
    xb = x[None]
    xn, _, V0 = qm.step_batch(xb, gains, OBS, N, np.zeros((1, 3)), c)
    _, _, V1 = qm.step_batch(xn, gains, OBS, N, np.zeros((1, 3)), c)
    _, _, Vr, (z0, z1, z2) = ref.control(x, gains[0], np.zeros(3), p)
    assert V0[0] == pytest.approx(Vr, rel=1e-12)
    design = -0.5 * z0 @ z0 - gains[0, 6] * z1 @ z1 - gains[0, 7] * z2 @ z2
    assert (V1[0] - V0[0]) / p.dt == pytest.approx(design, rel=2e-3)


def test_kernel_matches_the_matrix_form_reference():
    task = Q.QuadrotorTask()
    p = task.params
    rng = np.random.default_rng(7)
    obstacles = ObstacleSet(np.array([SPHERE, BOX, CYLINDER]), np.array([[4.0, 0.0, 2.0], [5.0, 1.5, 2.0], [5.0, -1.5, 2.0]]),
                            np.array([[0.5, 0.5, 0.5], [0.4, 0.3, 0.6], [0.4, 0.4, 0.8]]), np.array([0.0, 0.7, 0.0]))
    OBS, N = Q.pack_obstacles([obstacles])
    xi = np.array([[1.3, -0.9, 1.6, 2.2, 2.6, -1.7, 5.0, 6.0, 8.0]])  # negative xi: the map takes |xi|
    K = qm.map_gains(xi)
    checked_avoidance = 0
    for _ in range(40):
        x = Q.hover_state(p, rng.uniform((2.5, -2.5, 1.0), (6.5, 2.5, 3.0)), rng.normal(0, 2, 3), rng.uniform(-1, 1))
        x[qm.IW:qm.IW + 3] = rng.normal(0, 1, 3)
        x[qm.IU] = rng.uniform(3, 8)
        x[qm.IUD] = rng.normal()
        d = [ref.obstacle_distance(x[:3], obstacles, j)[0] for j in range(3)]
        if min(d) < p.bounding_radius + 0.05:
            continue
        f = rng.normal(0, 1, 3)
        xn, U, V = qm.step_batch(x[None], K, OBS, N, f[None], task._c)
        ao = ref.gyro_accel(x, K[0, 8], obstacles, p)
        udd, tau, Vr, _ = ref.control(x, K[0], ao, p)
        checked_avoidance += np.linalg.norm(ao) > 0.1
        np.testing.assert_allclose(U[0], np.r_[udd, tau], rtol=1e-5, atol=1e-5 * (1 + abs(udd)))
        assert V[0] == pytest.approx(Vr, rel=1e-5)
        np.testing.assert_allclose(xn[0], ref.dynamics(x, U[0, 0], U[0, 1:], f, p), rtol=0, atol=1e-12)
    assert checked_avoidance >= 5


def test_gyroscopic_term_does_no_work_and_acts_only_when_approaching():
    p = Q.QuadrotorParams()
    c = Q.constants(p)
    rng = np.random.default_rng(3)
    ob = one(SPHERE, (0.0, 0.0, 5.0), (0.6, 0.6, 0.6))
    OBS, N = Q.pack_obstacles([ob])
    acc = np.empty(3)
    none = np.empty(0, dtype=bool)
    active = 0
    for _ in range(500):
        direction = rng.normal(size=3)
        x = Q.hover_state(p, np.array([0.0, 0.0, 5.0]) + rng.uniform(0.8, 2.9) * direction / np.linalg.norm(direction),
                          rng.normal(0, 2, 3))
        qm.obstacle_pass(x, 10.0, OBS[0], 1, c, acc, none)
        v = x[qm.IV:qm.IV + 3]
        assert abs(acc @ v) <= 1e-12 * np.linalg.norm(acc) * np.linalg.norm(v) + 1e-300
        toward = (np.array([0.0, 0.0, 5.0]) - x[:3]) @ v > 0
        if np.linalg.norm(acc) > 0:
            active += 1
            assert toward and (np.array([0.0, 0.0, 5.0]) - x[:3]) @ acc < 0  # turns away from it
    assert active > 50
    # head-on: a deterministic turn, still perpendicular to v
    x = Q.hover_state(p, (0.0, 0.0, 3.5), (0.0, 0.0, 1.0))
    qm.obstacle_pass(x, 10.0, OBS[0], 1, c, acc, none)
    assert np.linalg.norm(acc) > 0 and abs(acc[2]) < 1e-12


def test_gyroscopic_avoidance_steers_around_a_sphere_that_the_plain_controller_hits():
    task = quiet_task()
    p = task.params
    ball = one(SPHERE, (5.0, 0.05, 2.0), (0.5, 0.5, 0.5))
    start = Q.hover_state(p, (0.0, 0.0, 2.0))
    hit = fly(task, GOOD, start, [ball])
    avoid = fly(task, np.r_[GOOD[:8], 10.0], start, [ball])
    assert hit.collided[0] and hit.costs[0] == p.cost_bound
    assert not avoid.collided[0]
    pos = avoid.trajectories[0, :, :3]
    assert np.linalg.norm(pos - ball.center[0], axis=1).min() > 0.5 + p.bounding_radius
    np.testing.assert_allclose(pos[-1], p.goal, atol=1e-2)


def test_costs_are_the_documented_sum_saturated_at_b():
    """J = 1/2 sum_k (r_thrust (u_k - m g0)^2 + r_torque |tau_k|^2) dt + 1/2 (qf_p |p_N - p_f|^2 + qf_v |v_N|^2),
    recomputed from the trajectory and the controller (noise-free, so each step's inputs are a
    function of its state), then min(J, b); a collided rollout costs b."""
    ball = one(SPHERE, (5.0, 0.0, 2.0), (0.5, 0.5, 0.5))
    xi = np.r_[GOOD[:8], 6.0]  # some avoidance, so the gyroscopic term is in the inputs too
    for b in (50.0, 0.1):
        task = quiet_task(cost_bound=b)
        p = task.params
        starts = np.stack([Q.hover_state(p, (0.0, 1.0, 2.0)), Q.hover_state(p, (1.0, -2.0, 1.5), (0.5, 0.0, 0.2), 0.4),
                           Q.hover_state(p, (0.0, 0.0, 2.0)), Q.hover_state(p, (3.0, 0.0, 2.0), (3.0, 0.0, 0.0))])
        res = fly(task, xi, starts, [ball] * 4)
        assert res.collided.any() and not res.collided.all()
        np.testing.assert_array_equal(res.costs[res.collided], b)
        T = task.n_steps
        for i in np.flatnonzero(~res.collided):
            x = res.trajectories[i]
            _, inputs, _ = task.step(x[:-1], np.tile(xi, (T, 1)), np.zeros((T, 3)), [ball] * T)
            thrust = x[:-1, qm.IU] - p.mass * p.gravity
            run = 0.5 * p.dt * np.sum(p.r_thrust * thrust**2 + p.r_torque * np.sum(inputs[:, 1:] ** 2, axis=1))
            e, v = x[-1, qm.IP:qm.IP + 3] - np.asarray(p.goal), x[-1, qm.IV:qm.IV + 3]
            terminal = 0.5 * (p.qf_position * e @ e + p.qf_velocity * v @ v)
            assert run > 0 and terminal > 0
            assert res.costs[i] == pytest.approx(min(run + terminal, b), rel=1e-9)


# -- collisions ------------------------------------------------------------------------------------


@pytest.mark.parametrize("obstacle", [
    one(SPHERE, (5.0, 0.0, 2.0), (0.5, 0.5, 0.5)),
    one(BOX, (5.0, 0.0, 2.0), (0.3, 0.6, 0.4), yaw=0.6),
    one(CYLINDER, (5.0, 0.0, 2.0), (0.4, 0.4, 0.7)),
])
def test_flying_straight_into_an_obstacle_is_detected_and_freezes_the_state(obstacle):
    task = quiet_task()
    p = task.params
    res = fly(task, GOOD, Q.hover_state(p, (0.0, 0.0, 2.0)), [obstacle])
    assert res.collided[0] and res.costs[0] == p.cost_bound
    traj = res.trajectories[0]
    moved = np.flatnonzero(np.any(traj[1:] != traj[:-1], axis=1))
    k = moved[-1] + 1  # the first state in contact; everything after it is that state
    assert np.all(traj[k:] == traj[k])
    pose = lambda x: (x[:3], x[qm.IR:qm.IR + 9].reshape(3, 3))
    assert collide(task.body, *pose(traj[k]), obstacle)
    assert not collide(task.body, *pose(traj[k - 1]), obstacle)
    assert 3.5 < traj[k, 0] < 5.0


def test_passing_beside_an_obstacle_is_not_a_collision():
    task = quiet_task()
    p = task.params
    # the straight path at z = 2 passes 15 cm over the sphere: inside the body's bounding sphere
    # (0.173 m), so the broad phase hands the pass to fcl, which sees the flat body clear it
    ball = one(SPHERE, (5.0, 0.0, 2.0 - 0.5 - 0.15), (0.5, 0.5, 0.5))
    task.stats.clear()
    res = fly(task, GOOD, Q.hover_state(p, (0.0, 0.0, 2.0)), [ball])
    assert not res.collided[0]
    assert task.stats["fcl_calls"] > 0
    gap = np.linalg.norm(res.trajectories[0, :, :3] - ball.center[0], axis=1).min() - 0.5
    assert 0.14 < gap < p.bounding_radius


def test_the_floor_is_an_obstacle():
    task = quiet_task()
    p = task.params
    res = fly(task, GOOD, Q.hover_state(p, (0.0, 0.0, 1.0), velocity=(0.0, 0.0, -8.0)))
    assert res.collided[0]
    last = res.trajectories[0, -1]
    assert last[2] < p.bounding_radius + 1e-9


def test_broad_phase_distance_is_exact_and_conservative_against_fcl():
    p = Q.QuadrotorParams()
    body = Q.QuadrotorTask(p).body
    rng = np.random.default_rng(11)
    obstacles = ObstacleSet(np.array([SPHERE, BOX, CYLINDER, BOX]),
                            np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0], [2.0, 2.0, 0.5]]),
                            np.array([[0.5, 0.5, 0.5], [0.4, 0.2, 0.3], [0.3, 0.3, 0.6], [0.5, 0.1, 0.2]]),
                            np.array([0.0, 0.9, 0.0, 2.5]))
    OBS, _ = Q.pack_obstacles([obstacles])
    for j in range(len(obstacles)):
        n_contact = 0
        for _ in range(150):
            q = obstacles.center[j] + rng.uniform(-1.0, 1.0, 3)
            d, *n = qm.signed_distance(q[0], q[1], q[2], OBS[0, j])
            if d > 1e-3:
                dr, nr = ref.obstacle_distance(q, obstacles, j)
                assert d == pytest.approx(dr, abs=1e-6)
                np.testing.assert_allclose(n, nr, atol=1e-4)
            R = qm_rotation(rng)
            if collide(body, q, R, obstacles, [j]):
                n_contact += 1
                assert d <= p.bounding_radius
        assert n_contact > 5


def qm_rotation(rng) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rng.normal(0, 1, 3)).as_matrix()


# -- the task contract ----------------------------------------------------------------------------


def test_results_are_bit_identical_whatever_the_batch_grouping():
    task = Q.QuadrotorTask()
    mu, sigma = task.default_policy()
    rng = np.random.default_rng(5)
    gains = mu + sigma * rng.standard_normal((12, 9))
    seeds = rng.integers(0, 2**63, 12, dtype=np.uint64)
    whole = task.simulate(gains, seeds, trajectories=True)
    parts = [task.simulate(gains[a:b], seeds[a:b], trajectories=True) for a, b in ((0, 1), (1, 6), (6, 12))]
    perm = rng.permutation(12)
    shuffled = Q.QuadrotorTask(make_task(task.spec).params).simulate(gains[perm], seeds[perm], trajectories=True)
    assert whole.collided.any() and not whole.collided.all()
    for name in ("costs", "collided", "trajectories"):
        a = getattr(whole, name)
        assert np.array_equal(a, np.concatenate([getattr(r, name) for r in parts]))
        assert np.array_equal(a[perm], getattr(shuffled, name))
    no_traj = task.simulate(gains, seeds)
    assert np.array_equal(no_traj.costs, whole.costs) and no_traj.trajectories is None


def test_costs_are_bounded_and_the_gain_map_keeps_xi_as_sampled():
    task = Q.QuadrotorTask()
    b = task.cost_bound
    seeds = np.arange(8, dtype=np.uint64)
    wild = np.array([[50.0, -0.0, 3.0, -40.0, 1e-9, 2.0, 100.0, -100.0, 1e3]] * 8)
    res = task.simulate(wild, seeds)
    assert np.all((res.costs >= 0) & (res.costs <= b)) and np.all(np.isfinite(res.costs))
    g = np.tile(task.default_policy()[0], (8, 1))
    assert np.array_equal(task.simulate(g, seeds).costs, task.simulate(-g, seeds).costs)
    with pytest.raises(ValueError, match=r"shape \(B, 9\)"):
        task.simulate(np.zeros((3, 4)), seeds[:3])
    with pytest.raises(ValueError, match="finite"):
        task.simulate(np.full((1, 9), np.nan), seeds[:1])


def test_default_policy_is_sensible_but_not_solved():
    task = Q.QuadrotorTask()
    mu, sigma = task.default_policy()
    assert mu.shape == sigma.shape == (9,) and np.all(sigma > 0)
    assert task.gain_names == ("kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z", "k1", "k2", "ko")
    res = task.simulate(np.tile(mu, (60, 1)), np.arange(60, dtype=np.uint64))
    assert 0.15 < res.collided.mean() < 0.75
    ok = res.costs[~res.collided]
    assert np.median(ok) < 1.0  # when it does not hit anything it reaches the goal


def test_contexts_are_pure_functions_of_the_seed_with_clear_starts():
    task = Q.QuadrotorTask()
    p = task.params
    for seed in (0, 1, 2**40 + 3, 2**64 - 1):
        a, b = task.context(seed), task.context(seed)
        assert np.array_equal(a.start, b.start) and np.array_equal(a.obstacles.center, b.obstacles.center)
        assert np.array_equal(a.obstacles.kind, b.obstacles.kind) and np.array_equal(a.obstacles.size, b.obstacles.size)
        assert np.array_equal(Q.force_noise(p, seed), Q.force_noise(p, seed))
    kinds = set()
    for seed in range(40):
        ctx = task.context(seed)
        o = ctx.obstacles
        assert p.obstacles_min <= len(o) <= p.obstacles_max
        kinds |= set(o.kind.tolist())
        x = ctx.start
        assert np.all(np.asarray(p.start_lo) <= x[:3]) and np.all(x[:3] <= np.asarray(p.start_hi))
        assert not collide(task.body, x[:3], x[qm.IR:qm.IR + 9].reshape(3, 3), o)
        d = np.linalg.norm(o.center - x[:3], axis=1) - o.bounding_radius
        assert d.min() > p.bounding_radius + p.start_clearance
        assert np.all(np.linalg.norm(o.center - np.asarray(p.goal), axis=1) - o.bounding_radius > p.goal_clearance)
    assert kinds == {SPHERE, BOX, CYLINDER}
    assert not np.array_equal(task.context(1).start, task.context(2).start)
    # a row of a batch is the context of its seed alone, whatever else is in the batch
    seeds = np.array([9, 3, 2**50, 3, 77], dtype=np.uint64)
    batch = task.contexts(seeds)
    counts = set()
    for i, seed in enumerate(seeds):
        one_ctx = task.context(int(seed))
        assert np.array_equal(batch[i].start, one_ctx.start)
        for name in ("kind", "center", "size", "yaw"):
            assert np.array_equal(getattr(batch[i].obstacles, name), getattr(one_ctx.obstacles, name))
        counts.add(len(one_ctx.obstacles))
    assert len(counts) > 1


def test_the_static_obstacle_set_is_fixed_and_starts_stay_random():
    task = Q.QuadrotorTask().with_static_obstacles()
    assert task.params.obstacle_set == Q.STATIC_SET_NAME
    a, b = task.context(1), task.context(2)
    assert np.array_equal(a.obstacles.center, Q.static_obstacle_set().center)
    assert np.array_equal(a.obstacles.center, b.obstacles.center)
    assert not np.array_equal(a.start, b.start)
    assert make_task(task.spec).params.obstacle_set == Q.STATIC_SET_NAME


def test_spec_round_trips_and_bad_specs_are_refused_with_clear_errors():
    task = Q.QuadrotorTask()
    spec = task.spec
    assert make_task(spec).params == task.params
    assert make_task(json.loads(json.dumps(spec))).params == task.params  # what travels is plain JSON-able data
    assert task.n_steps == 1500

    def bad(match, **change):
        s = {**spec, "params": {**spec["params"], **change}}
        with pytest.raises(TaskSpecError, match=match):
            make_task(s)

    bad("mass must be > 0", mass=-0.5)
    bad("thrust_max", thrust_max=3.0)  # below hover
    bad("inertia: expected tuple of length 3", inertia=[1e-3, 1e-3])
    bad("horizon / dt must be an integer", horizon=15.005)
    bad("dt must be <= 0.05", dt=0.1, horizon=15.0)
    bad("obstacle_set", obstacle_set="forest")
    bad("obstacles_min <= obstacles_max", obstacles_min=5, obstacles_max=2)
    bad("expected float", force_noise="loud")
    bad("expected int", obstacles_max=3.5)
    bad("shape_probs", shape_probs=[0.0, 0.0, 0.0])
    bad("radius_range", radius_range=[0.5, 0.1])
    bad("start_lo z", start_lo=[-1.0, -2.0, 0.1])
    with pytest.raises(TaskSpecError, match="unknown parameter"):
        make_task({**spec, "params": {**spec["params"], "wind": 3.0}})
    missing = dict(spec["params"])
    del missing["dt"]
    with pytest.raises(TaskSpecError, match="missing parameter"):
        make_task({**spec, "params": missing})
    with pytest.raises(TaskSpecError, match="version"):
        make_task({**spec, "version": 99})
    with pytest.raises(ValueError):
        dataclasses.replace(task.params, cost_bound=0.0)
