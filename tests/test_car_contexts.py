"""Contexts: pure functions of the seed, collision-free starts, clear goals, shapes, static sets, and the
shared obstacle types and samplers (also used by the quadrotor)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rollout_worker.tasks.car import CarParams, CarTask
from rollout_worker.tasks.collision import check_poses, rotation_z
from rollout_worker.tasks.contexts import (
    BOX, CYLINDER, NONE, SPHERE, STATIC_SET_NAMES, ObstacleBatch, ObstacleSampler, ObstacleSet, bounding_radius,
    clear_of, generators, planar_radius, rejection_sample, static_obstacle_set,
)


def test_a_context_is_a_pure_function_of_its_seed_whatever_the_batch():
    task = CarTask()
    seeds = np.array([5, 2**63 + 11, 0, 77, 5], dtype=np.uint64)
    batch = task.contexts(seeds)
    for i, s in enumerate(seeds):
        alone = task.context(int(s))
        np.testing.assert_array_equal(alone.start, batch.start[i])
        for name in ("kind", "center", "size", "yaw"):
            np.testing.assert_array_equal(getattr(alone.obstacles, name), getattr(batch.obstacles[i], name))
    np.testing.assert_array_equal(batch.start[0], batch.start[4])
    assert not np.array_equal(batch.start[0], batch.start[2])
    # Made from np.random.default_rng(seed): obstacles first.
    u = np.random.default_rng(77).random((4, 10, 8))
    assert batch.obstacles[3].center[0, 0] == pytest.approx(2.0 + 6.5 * u[0, 0, 1])


def test_starts_are_collision_free_goal_clear_and_in_their_regions():
    task = CarTask()
    p = task.params
    seeds = np.arange(400, dtype=np.uint64)
    ctxs = task.contexts(seeds)
    s = ctxs.start
    pos = np.column_stack([s[:, :2], np.zeros(len(s))])
    hits = check_poses(task.body, pos, rotation_z(s[:, 3]), [ctxs.obstacles[i] for i in range(len(s))])
    assert not hits.any()
    x0, x1, y0, y1 = p.start_region
    assert np.all((s[:, 0] >= x0) & (s[:, 0] <= x1) & (s[:, 1] >= y0) & (s[:, 1] <= y1))
    assert np.all((s[:, 2] >= p.start_speed[0]) & (s[:, 2] <= p.start_speed[1]))
    to_goal = np.arctan2(p.goal[1] - s[:, 1], p.goal[0] - s[:, 0])
    assert np.all(np.abs(np.angle(np.exp(1j * (s[:, 3] - to_goal)))) <= p.start_heading_spread + 1e-12)
    np.testing.assert_array_equal(s[:, 4:], 0.0)
    ob = ctxs.obstacles
    assert ob.kind.shape == (400, p.n_obstacles)
    d_goal = np.hypot(ob.center[..., 0] - p.goal[0], ob.center[..., 1] - p.goal[1])
    assert np.all(d_goal > p.goal_clearance + ob.planar_radius)
    ox0, ox1, oy0, oy1 = p.obstacle_region
    assert np.all((ob.center[..., 0] >= ox0) & (ob.center[..., 0] <= ox1))
    assert np.all((ob.center[..., 1] >= oy0) & (ob.center[..., 1] <= oy1))
    # Both shapes, in about the stated proportion, with sizes in range.
    is_box = ob.kind == BOX
    assert set(np.unique(ob.kind)) == {BOX, CYLINDER}
    assert abs(is_box.mean() - p.box_fraction) < 0.05
    assert np.all((ob.size[~is_box][:, 0] >= p.disc_radius[0]) & (ob.size[~is_box][:, 0] <= p.disc_radius[1]))
    assert np.all((ob.size[is_box][:, :2] >= p.box_half_extent[0]) & (ob.size[is_box][:, :2] <= p.box_half_extent[1]))
    # Some starts needed the rejection step: the start region overlaps the obstacle region.
    assert np.any(s[:, 0] > ox0)


def test_static_obstacle_set_is_shared_and_starts_still_vary():
    assert "car-fig2" in STATIC_SET_NAMES
    task = CarTask().with_static_obstacles()
    assert task.params.obstacle_set == "car-fig2"
    ctxs = task.contexts(np.arange(20, dtype=np.uint64))
    fixed = static_obstacle_set("car-fig2")
    for i in range(20):
        np.testing.assert_array_equal(ctxs.obstacles[i].center, fixed.center)
    assert len(np.unique(ctxs.start[:, 0])) == 20
    assert set(np.unique(fixed.kind)) == {BOX, CYLINDER}
    with pytest.raises(KeyError, match="unknown static obstacle set"):
        static_obstacle_set("nope")


def test_obstacle_set_validates_its_arrays():
    ok = dict(kind=[SPHERE], center=[[0, 0, 0]], size=[[1, 1, 1]], yaw=[0])
    ObstacleSet(**ok)
    for bad, match in ((dict(kind=[7]), "kind"), (dict(center=[[0, np.nan, 0]]), "finite"), (dict(size=[[1, 0, 1]]), "> 0")):
        with pytest.raises(ValueError, match=match):
            ObstacleSet(**{**ok, **bad})
    s = ObstacleSet(**ok)
    with pytest.raises(ValueError):
        s.center[0, 0] = 1.0  # read-only: a context cannot be changed after the fact


def test_bounding_radii_contain_each_shape():
    kind = np.array([SPHERE, BOX, CYLINDER, NONE])
    size = np.array([[0.5, 0.5, 0.5], [1.0, 2.0, 2.0], [0.3, 0.3, 0.4], [1, 1, 1]])
    np.testing.assert_allclose(bounding_radius(kind, size), [0.5, 3.0, 0.5, 0.0])
    np.testing.assert_allclose(planar_radius(kind, size), [0.5, math.sqrt(5.0), 0.3, 0.0])


def test_obstacle_batch_stacks_and_unstacks_sets_of_different_sizes():
    a = ObstacleSet(np.array([SPHERE, BOX]), np.ones((2, 3)), np.ones((2, 3)), np.array([0.0, 0.3]))
    b = ObstacleSet(np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    batch = ObstacleBatch.stack([a, b, a])
    assert batch.kind.shape == (3, 2) and len(batch) == 3 and batch.max_count == 2
    assert len(batch[1]) == 0 and np.all(batch.kind[1] == NONE)
    np.testing.assert_array_equal(batch[2].yaw, a.yaw)
    rep = ObstacleBatch.repeat(a, 4)
    assert rep.center.shape == (4, 2, 3) and np.array_equal(rep[3].kind, a.kind)


def test_generic_3d_sampler_is_per_row_pure_and_keeps_points_clear():
    sampler = ObstacleSampler(region_lo=(0, 0, 0), region_hi=(4, 4, 4), kinds=(SPHERE, BOX, CYLINDER),
                              kind_probs=(1, 1, 1), radius=(0.2, 0.6), half_extent=(0.2, 0.5), half_height=(0.3, 1.0))
    keep = np.array([[2.0, 2.0, 2.0], [0.0, 0.0, 0.0]])
    seeds = np.arange(50)
    batch = sampler.sample_batch(generators(seeds), 12, keep, (1.0, 0.5))
    assert np.all(batch.kind != NONE) and set(np.unique(batch.kind)) == {SPHERE, BOX, CYLINDER}
    d0 = np.linalg.norm(batch.center - keep[0], axis=-1)
    d1 = np.linalg.norm(batch.center - keep[1], axis=-1)
    assert np.all(d0 > 1.0 + batch.bounding_radius) and np.all(d1 > 0.5 + batch.bounding_radius)
    sph = batch.kind == SPHERE
    np.testing.assert_array_equal(batch.size[sph][:, 0], batch.size[sph][:, 2])
    assert clear_of(keep[:1], 1.0, batch[3]).all() and not clear_of(batch[3].center[:1], 0.0, batch[3]).any()
    # Row 7 alone (and through sample()) is row 7 of the batch.
    alone = sampler.sample(np.random.default_rng(7), 12, keep, (1.0, 0.5))
    np.testing.assert_array_equal(alone.center, batch[7].center)
    np.testing.assert_array_equal(alone.size, batch[7].size)


def test_rejection_sample_gives_each_row_its_own_first_accepted_candidate():
    # Accept x > 0.9 only: most rows need several rounds.
    propose = lambda u: u[..., :1]  # noqa: E731
    accept = lambda c, rows: c[..., 0] > 0.9  # noqa: E731
    many = rejection_sample(generators(range(30)), propose, accept, 1, tries=2)
    for i in (0, 13, 29):
        alone = rejection_sample(generators([i]), propose, accept, 1, tries=2)
        assert alone[0, 0] == many[i, 0] > 0.9
    with pytest.raises(RuntimeError, match="no acceptable candidate"):
        rejection_sample(generators([1]), propose, lambda c, rows: c[..., 0] > 2.0, 1, tries=2, max_rounds=3)


def test_an_impossible_scene_is_reported_not_looped_on():
    task = CarTask(CarParams(n_obstacles=64, obstacle_region=(0.0, 2.5, -2.5, 2.5), disc_radius=(0.5, 0.5),
                             box_half_extent=(0.4, 0.4)))
    with pytest.raises(RuntimeError, match="rejection sampling"):
        task.contexts(np.array([1], np.uint64))
