"""The compiled draws (streams.py, the *_streams samplers of contexts.py) give numpy's numbers, bit for bit.

Contexts and the quadrotor's noise are pure functions of np.random.default_rng(seed); a worker now
draws them in compiled code. Every number must stay what the Generator gives (the task version stays
1, audits compare re-simulations exactly), so these tests compare both on thousands of seeds: the
streams with numpy itself, the tasks' contexts with their Generator-based reference (the code they
had before), and, pinned below, digests of what that code produced before the compiled path existed.
"""
from __future__ import annotations

import hashlib

import numpy as np
import pytest

from rollout_worker.tasks import contexts as C
from rollout_worker.tasks import streams as S
from rollout_worker.tasks.car import CarParams, CarTask
from rollout_worker.tasks.quadrotor import QuadrotorParams, QuadrotorTask, force_noise, make_contexts, \
    make_contexts_reference

EDGE_SEEDS = np.array([0, 1, 2**32 - 1, 2**32, 2**63, 2**64 - 1], dtype=np.uint64)


def seeds_for(n: int, salt: int) -> np.ndarray:
    return np.random.default_rng(salt).integers(0, 2**64 - 1, n, dtype=np.uint64, endpoint=True)


def mixed_seeds(n: int, salt: int) -> np.ndarray:
    """Small seeds (one entropy word), seeds below 2**32, and full 64-bit ones (two words)."""
    rng = np.random.default_rng(salt)
    return np.concatenate([EDGE_SEEDS, np.arange(n // 4, dtype=np.uint64), rng.integers(0, 2**32, n // 4, dtype=np.uint64),
                           seeds_for(n - 2 * (n // 4), salt)]).astype(np.uint64)


def assert_same_contexts(a, b) -> None:
    assert a.start.dtype == b.start.dtype and a.start.shape == b.start.shape
    np.testing.assert_array_equal(a.start, b.start, strict=True)
    np.testing.assert_array_equal(a.goal, b.goal, strict=True)
    for name in ("kind", "center", "size", "yaw"):
        np.testing.assert_array_equal(getattr(a.obstacles, name), getattr(b.obstacles, name), err_msg=name, strict=True)


# ---- the streams against numpy ---------------------------------------------------------------------
@pytest.mark.parametrize("extra", [(), (0x51,), (0, 2**40, 7), (2**64 - 1,) * 3])
def test_seed_states_are_the_pcg64_states_numpy_seeds(extra):
    seeds = mixed_seeds(600, 1)
    states = S.seed_states(seeds, extra)
    for s, st in zip(seeds, states):
        ref = np.random.PCG64(np.random.SeedSequence([int(s), *extra]) if extra else int(s)).state["state"]
        assert (int(st[0]) << 64 | int(st[1]), int(st[2]) << 64 | int(st[3])) == (ref["state"], ref["inc"]), int(s)


@pytest.mark.parametrize("extra", [(), (0x51,), (0, 2**40, 7, 2**64 - 1)])
def test_small_batches_seed_through_numpy_and_large_ones_vectorised_to_the_same_states(extra):
    seeds = mixed_seeds(200, 11)
    small = np.concatenate([S.seed_states(seeds[i:i + S.SMALL_BATCH], extra) for i in range(0, len(seeds), S.SMALL_BATCH)])
    np.testing.assert_array_equal(S.seed_states(seeds, extra), small, strict=True)


def test_uniforms_are_generator_random_bit_for_bit():
    seeds = mixed_seeds(800, 2)
    np.testing.assert_array_equal(S.uniforms(seeds, (9, 8)), np.stack([np.random.default_rng(int(s)).random((9, 8)) for s in seeds]))


def test_standard_normals_are_numpys_ziggurat_bit_for_bit_slow_paths_included():
    # 1.2 M normals: about 8000 take the wedge test against exp() and a few hundred the tail (log1p).
    seeds = mixed_seeds(400, 3)
    got = S.standard_normals(seeds, (0x51,), (1000, 3), 0.37)
    ref = np.stack([0.37 * np.random.default_rng([int(s), 0x51]).standard_normal((1000, 3)) for s in seeds])
    np.testing.assert_array_equal(got, ref)
    assert np.sum(np.abs(ref) > 0.37 * 3.6542) > 100  # the tail beyond the ziggurat's last layer (r = 3.6542) was drawn


@pytest.mark.parametrize("lo,hi", [(6, 12), (0, 0), (3, 3), (0, 1), (0, 2**31), (5, 5 + 3_000_000_000), (0, 2**32 - 2)])
def test_first_integers_are_generator_integers_and_leave_the_stream_where_numpy_does(lo, hi):
    seeds = mixed_seeds(300, 4)
    states = C.seeded_states(seeds)
    got = C.first_integers(states, lo, hi)
    after = np.zeros((len(seeds), 5))
    S.uniform_rows(states, after)  # the draws that follow come from the same place in the stream
    for s, v, u in zip(seeds, got, after):
        rng = np.random.default_rng(int(s))
        assert int(v) == int(rng.integers(lo, hi + 1)), (int(s), lo, hi)
        np.testing.assert_array_equal(u, rng.random(5))


def test_first_integers_refuses_a_range_numpy_draws_another_way():
    with pytest.raises(ValueError, match="hi - lo"):
        C.first_integers(C.seeded_states([1]), 0, 2**32 - 1)


# ---- the tasks' contexts against their Generator-based reference ---------------------------------------
CAR_CASES = {
    "default": {}, "static": {"obstacle_set": "car-fig2"}, "no_obstacles": {"n_obstacles": 0},
    "discs": {"box_fraction": 0.0}, "boxes": {"box_fraction": 1.0},
    # Obstacle slots rejected near the goal for several rounds; starts rejected among many obstacles.
    "crowded": {"n_obstacles": 64, "obstacle_region": (6.0, 11.0, -2.0, 2.0), "goal_clearance": 1.5},
    "tight_start": {"start_region": (1.5, 4.0, -3.0, 3.0), "start_clearance": 0.3, "n_obstacles": 14},
}
QUAD_CASES = {
    "default": {}, "static": {"obstacle_set": "quadrotor-fig4"}, "fixed_count": {"obstacles_min": 9, "obstacles_max": 9},
    "maybe_none": {"obstacles_min": 0, "obstacles_max": 3}, "spheres": {"shape_probs": (1.0, 0.0, 0.0)},
    "boxes": {"shape_probs": (0.0, 1.0, 0.0)}, "cylinders": {"shape_probs": (0.0, 0.0, 1.0)},
    "crowded": {"obstacles_min": 40, "obstacles_max": 64, "obstacle_lo": (7.0, -2.0, 1.0), "obstacle_hi": (12.0, 2.0, 3.0),
                "goal_clearance": 2.0},
    "tight_start": {"start_lo": (1.0, -2.0, 1.0), "start_hi": (4.0, 2.0, 3.0), "obstacle_lo": (1.0, -3.0, 0.5),
                    "start_clearance": 0.6},
}


@pytest.mark.parametrize("case", sorted(CAR_CASES))
def test_car_contexts_are_the_reference_contexts_bit_for_bit(case):
    task = CarTask(CarParams(**CAR_CASES[case]))
    seeds = mixed_seeds(1500, 5)
    assert_same_contexts(task.contexts(seeds), task.contexts_reference(seeds))


@pytest.mark.parametrize("case", sorted(QUAD_CASES))
def test_quadrotor_contexts_are_the_reference_contexts_bit_for_bit(case):
    p = QuadrotorParams(**QUAD_CASES[case])
    seeds = mixed_seeds(1000, 6)
    assert_same_contexts(make_contexts(p, seeds), make_contexts_reference(p, seeds))


def test_quadrotor_noise_is_force_noise_bit_for_bit():
    task = QuadrotorTask(QuadrotorParams(force_noise=0.7))
    seeds = mixed_seeds(120, 7)
    _, noise = task.prepare(seeds)
    np.testing.assert_array_equal(noise, np.stack([force_noise(task.params, int(s)) for s in seeds]), strict=True)
    assert task.prepare(seeds[:0])[1].shape == (0, task.n_steps, 3)


def test_empty_batches_have_the_reference_shapes():
    for task in (CarTask(), CarTask(CarParams(obstacle_set="car-fig2"))):
        assert_same_contexts(task.contexts([]), task.contexts_reference([]))
    assert_same_contexts(make_contexts(QuadrotorParams(), []), make_contexts_reference(QuadrotorParams(), []))


def test_a_row_is_the_same_alone_and_in_any_batch():
    task, seeds = CarTask(), seeds_for(40, 8)
    batch = task.contexts(seeds)
    for i in (0, 17, 39):
        assert_same_contexts(task.contexts(seeds[i:i + 1]), task.contexts_reference(seeds[i:i + 1]))
        np.testing.assert_array_equal(task.context(int(seeds[i])).start, batch.start[i])


def test_rows_the_compiled_sampler_cannot_decide_come_from_the_reference(monkeypatch):
    """A clearance test within streams.TIE of its threshold marks the row unsure; its context is then the
    reference's. Forced here on every third row (the real case is rarer than 1e-10 per test)."""
    import rollout_worker.tasks.car as car_module
    import rollout_worker.tasks.quadrotor as quad_module

    real = C.rejection_sample_streams

    def unsure_every_third(*a, **kw):
        u, sure = real(*a, **kw)
        u[::3] = 0.5  # a wrong start, which the reference must replace
        sure[::3] = False
        return u, sure

    monkeypatch.setattr(car_module, "rejection_sample_streams", unsure_every_third)
    monkeypatch.setattr(quad_module, "rejection_sample_streams", unsure_every_third)
    seeds = seeds_for(90, 9)
    for task in (CarTask(), CarTask(CarParams(obstacle_set="car-fig2"))):
        assert_same_contexts(task.contexts(seeds), task.contexts_reference(seeds))
    for p in (QuadrotorParams(), QuadrotorParams(obstacle_set="quadrotor-fig4")):
        assert_same_contexts(make_contexts(p, seeds), make_contexts_reference(p, seeds))


def test_unsure_normal_rows_are_drawn_by_numpy(monkeypatch):
    real = S.normal_rows

    def unsure_first(states, scale, out):
        sure = real(states, scale, out)
        out[0] = 0.0
        sure[0] = False
        return sure

    monkeypatch.setattr(S, "normal_rows", unsure_first)
    seeds = seeds_for(3, 10)
    np.testing.assert_array_equal(S.standard_normals(seeds, (0x51,), (50, 3)),
                                  np.stack([np.random.default_rng([int(s), 0x51]).standard_normal((50, 3)) for s in seeds]))


def test_unplaceable_obstacles_and_starts_fail_as_the_reference_does():
    no_room = CarTask(CarParams(goal_clearance=50.0))
    with pytest.raises(RuntimeError, match="could not place 10 obstacles") as a:
        no_room.contexts([1, 2])
    with pytest.raises(RuntimeError) as b:
        no_room.contexts_reference([1, 2])
    assert str(a.value) == str(b.value)
    boxed_in = CarTask(CarParams(start_region=(3.0, 8.0, -2.0, 2.0), start_clearance=3.0, n_obstacles=20))
    with pytest.raises(RuntimeError, match="no acceptable candidate in 4096 tries") as a:
        boxed_in.contexts([3])
    with pytest.raises(RuntimeError) as b:
        boxed_in.contexts_reference([3])
    assert str(a.value) == str(b.value)


# ---- pinned: what the code produced before the compiled path (commit 4bd80a3) ----------------------------
def digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


# The exactly computed parts (numpy may vectorise arctan2, cos and sin differently on another CPU):
# obstacles, and the start columns that need no transcendental function.
CAR_COLS = [0, 1, 2, 4, 5]  # px, py, v, psidot, beta
QUAD_COLS = [0, 1, 2, 3, 4, 5, 18, 19]  # p, v, u, u'
BEFORE = {
    "car/default": "71260e1a0208bcc1", "car/static": "bd49c701646a04b5", "car/crowded": "1f17e80cb16579bf",
    "quadrotor/default": "d934871a8939bd1d", "quadrotor/static": "2529a78302757732", "quadrotor/crowded": "b98da8e9df79be18",
    "quadrotor/noise": "fe121957fcd09993",
}


@pytest.mark.parametrize("name", sorted(BEFORE))
def test_contexts_and_noise_are_what_the_code_before_the_compiled_path_produced(name):
    task_name, case = name.split("/")
    if task_name == "car":
        ctx = CarTask(CarParams(**CAR_CASES[case])).contexts(seeds_for(2000, 1))
        got = digest(ctx.obstacles.kind, ctx.obstacles.center, ctx.obstacles.size, ctx.obstacles.yaw, ctx.start[:, CAR_COLS])
    elif case == "noise":
        got = digest(QuadrotorTask().prepare(seeds_for(100, 3))[1])
    else:
        ctx = QuadrotorTask(QuadrotorParams(**QUAD_CASES[case])).contexts(seeds_for(1000, 2))
        got = digest(ctx.obstacles.kind, ctx.obstacles.center, ctx.obstacles.size, ctx.obstacles.yaw, ctx.start[:, QUAD_COLS])
    assert got == BEFORE[name]


def test_quadratic_noise_is_one_generator_per_seed_bit_for_bit():
    # The quadratic task's definition (version 2): cost noise = default_rng(seed).standard_normal().
    from rollout_worker.tasks.quadratic import QuadraticParams, QuadraticTask
    task = QuadraticTask(QuadraticParams(noise=0.3, collision_radius=1e9, bound=1e9))
    seeds = mixed_seeds(800, 8)
    gains = np.random.default_rng(1).normal(1.0, 0.5, size=(seeds.size, 4))
    noise = np.array([np.random.default_rng(int(s)).standard_normal() for s in seeds])
    want = np.clip(np.sum((gains - 1.0) ** 2, axis=1) + 0.3 * noise, 0.0, 1e9)
    np.testing.assert_array_equal(task.simulate(gains, seeds).costs, want, strict=True)
