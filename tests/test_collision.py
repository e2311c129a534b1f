"""Collision checking: fcl on hand-built configurations, and broad / mid phases that never miss a contact."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rollout_worker.tasks import car_model as cm
from rollout_worker.tasks.car import CarTask
from rollout_worker.tasks.collision import Shape, broad_phase, check_poses, collide, rotation_z
from rollout_worker.tasks.contexts import BOX, CYLINDER, SPHERE, ObstacleSet

CAR = Shape(BOX, (0.29, 0.155, 0.1))  # the car body: half length, width, height
EPS = 1e-3


def one(kind, center, size, yaw=0.0) -> ObstacleSet:
    return ObstacleSet(np.array([kind]), np.array([center], float), np.array([size], float), np.array([yaw]))


def hit(body, pos, yaw, obstacles) -> bool:
    return collide(body, np.asarray(pos, float), rotation_z(yaw), obstacles)


# -- fcl on hand-built configurations ---------------------------------------------------------------

@pytest.mark.parametrize("gap, expected", [(EPS, False), (-EPS, True), (-0.2, True)])
def test_car_front_against_a_disc(gap, expected):
    # Disc (cylinder r = 0.4) ahead on the x axis; the car's front face at x = 0.29.
    disc = one(CYLINDER, (0.29 + 0.4 + gap, 0.0, 0.0), (0.4, 0.4, 0.5))
    assert hit(CAR, (0, 0, 0), 0.0, disc) is expected


@pytest.mark.parametrize("gap, expected", [(EPS, False), (-EPS, True)])
def test_rotated_car_corner_against_a_disc(gap, expected):
    # Car yawed 90 degrees: its long side now spans y; the disc touches its +y face.
    disc = one(CYLINDER, (0.0, 0.29 + 0.3 + gap, 0.0), (0.3, 0.3, 0.5))
    assert hit(CAR, (0, 0, 0), math.pi / 2, disc) is expected
    # The diagonal: a car corner is at distance hypot(0.29, 0.155) from the centre.
    corner = math.hypot(0.29, 0.155)
    ang = math.atan2(0.155, 0.29)
    c = (corner + 0.2 + gap) * np.array([math.cos(ang), math.sin(ang), 0.0])
    assert hit(CAR, (0, 0, 0), 0.0, one(CYLINDER, c, (0.2, 0.2, 0.5))) is expected


@pytest.mark.parametrize("gap, expected", [(EPS, False), (-EPS, True)])
def test_car_against_a_box_face_to_face_and_rotated(gap, expected):
    box = one(BOX, (0.29 + 0.25 + gap, 0.0, 0.0), (0.25, 0.3, 0.5))
    assert hit(CAR, (0, 0, 0), 0.0, box) is expected
    # Obstacle box yawed 45 degrees: its corner points at the car's front face.
    h = 0.2
    box45 = one(BOX, (0.29 + h * math.sqrt(2) + gap, 0.0, 0.0), (h, h, 0.5), math.pi / 4)
    assert hit(CAR, (0, 0, 0), 0.0, box45) is expected


def test_car_inside_a_large_obstacle_collides():
    assert hit(CAR, (0, 0, 0), 0.3, one(BOX, (0.1, 0.0, 0.0), (2.0, 2.0, 0.5)))
    assert hit(CAR, (0, 0, 0), 0.3, one(CYLINDER, (0.0, 0.1, 0.0), (3.0, 3.0, 0.5)))


@pytest.mark.parametrize("gap, expected", [(EPS, False), (-EPS, True)])
def test_sphere_against_box_and_cylinder_in_3d(gap, expected):
    ball = Shape(SPHERE, (0.2, 0.2, 0.2))
    # Above the top face of a box (hz = 0.5), and above a cylinder's cap.
    assert hit(ball, (0, 0, 0.5 + 0.2 + gap), 0.0, one(BOX, (0, 0, 0), (1.0, 1.0, 0.5))) is expected
    assert hit(ball, (0.3, 0, 1.0 + 0.2 + gap), 0.0, one(CYLINDER, (0, 0, 0), (0.5, 0.5, 1.0))) is expected
    assert hit(ball, (0, 0.6 + 0.2 + gap, 0), 0.0, one(SPHERE, (0, 0, 0), (0.6, 0.6, 0.6))) is expected


def test_flying_over_a_short_obstacle_is_not_a_collision():
    body = Shape(CYLINDER, (0.17, 0.17, 0.025))  # a flat quadrotor-like disc
    short = one(CYLINDER, (0, 0, 0), (0.5, 0.5, 0.5))
    assert not hit(body, (0, 0, 0.5 + 0.025 + EPS), 0.0, short)
    assert hit(body, (0, 0, 0.5 + 0.025 - EPS), 0.0, short)


def test_collide_only_tests_the_candidates_and_counts_fcl_calls():
    obs = ObstacleSet(np.array([CYLINDER, BOX]), np.array([[0.5, 0, 0], [5.0, 0, 0]]),
                      np.array([[0.4, 0.4, 0.5], [0.3, 0.3, 0.5]]), np.zeros(2))
    stats: dict = {}
    assert collide(CAR, np.zeros(3), np.eye(3), obs, stats=stats)
    assert not collide(CAR, np.zeros(3), np.eye(3), obs, candidates=[1], stats=stats)
    assert stats["fcl_calls"] == 2


def test_check_poses_batch_matches_single_queries():
    rng = np.random.default_rng(0)
    obs = ObstacleSet(np.array([CYLINDER, BOX, CYLINDER]), np.array([[1.0, 0, 0], [-1.0, 0.5, 0], [0, -1.2, 0]]),
                      np.array([[0.4, 0.4, 0.5], [0.3, 0.2, 0.5], [0.2, 0.2, 0.5]]), np.array([0.0, 0.7, 0.0]))
    pos = np.column_stack([rng.uniform(-2, 2, (200, 2)), np.zeros(200)])
    yaw = rng.uniform(-math.pi, math.pi, 200)
    rot = rotation_z(yaw)
    expected = np.array([collide(CAR, pos[i], rot[i], obs) for i in range(200)])
    stats: dict = {}
    assert 20 < expected.sum() < 180
    np.testing.assert_array_equal(check_poses(CAR, pos, rot, obs, stats=stats), expected)
    assert stats["fcl_calls"] < 3 * 200  # the broad phase removed far pairs
    np.testing.assert_array_equal(check_poses(CAR, pos, rot, [obs] * 200), expected)


def test_rotation_z_is_a_rotation():
    r = rotation_z(np.linspace(-4, 4, 9))
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(r), 1.0)
    np.testing.assert_array_equal(rotation_z(0.7), rotation_z(np.array([0.7]))[0])  # scalar fast path


# -- the broad phases never miss what fcl catches ----------------------------------------------------

unit = st.floats(-1.0, 1.0, allow_nan=False)
kinds = st.sampled_from([SPHERE, BOX, CYLINDER])
sizes = st.tuples(st.floats(0.02, 1.0), st.floats(0.02, 1.0), st.floats(0.02, 1.0))


def _shape_size(kind, size):
    return (size[0], size[0], size[0]) if kind == SPHERE else (size[0], size[0], size[2]) if kind == CYLINDER else size


def _random_rotation(q):
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q) if np.linalg.norm(q) > 1e-6 else np.array([1.0, 0, 0, 0])
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@settings(max_examples=300, deadline=None)
@given(bk=kinds, bs=sizes, pos=st.tuples(unit, unit, unit), quat=st.tuples(unit, unit, unit, unit),
       ok=kinds, os_=sizes, oc=st.tuples(unit, unit, unit), oyaw=st.floats(-3.2, 3.2), scale=st.floats(0.3, 2.5))
def test_bounding_sphere_broad_phase_never_misses_an_fcl_contact(bk, bs, pos, quat, ok, os_, oc, oyaw, scale):
    body = Shape(bk, _shape_size(bk, bs))
    obs = one(ok, scale * np.array(oc), _shape_size(ok, os_), oyaw)
    p = np.array(pos) * scale
    if collide(body, p, _random_rotation(quat), obs):
        assert broad_phase(p, body.bounding_radius, obs.center, obs.bounding_radius)[0, 0]


@settings(max_examples=400, deadline=None)
@given(px=unit, py=unit, yaw=st.floats(-3.2, 3.2), is_box=st.booleans(), hx=st.floats(0.05, 0.6),
       hy=st.floats(0.05, 0.6), cx=unit, cy=unit, oyaw=st.floats(-3.2, 3.2))
def test_car_mid_phase_never_misses_an_fcl_contact(px, py, yaw, is_box, hx, hy, cx, cy, oyaw):
    """The car kernel's planar test (car box vs obstacle bounding circle, obstacle box vs car circle)
    is conservative: whenever fcl finds contact it said 'near contact'."""
    P = CarTask().P
    hy = hy if is_box else hx
    oyaw = oyaw if is_box else 0.0
    obs = one(BOX if is_box else CYLINDER, (cx, cy, 0.0), (hx, hy, 0.5), oyaw)
    rad = math.hypot(hx, hy) if is_box else hx
    near = cm.near_contact(px, py, math.cos(yaw), math.sin(yaw), 1 if is_box else 0, cx, cy, hx, hy,
                           math.cos(oyaw), math.sin(oyaw), rad, P)
    exact = hit(CAR, (px, py, 0.0), yaw, obs)
    if exact:
        assert near
    if not is_box:  # for discs the mid phase is exact up to its margin: fcl runs only at contact
        grown = one(CYLINDER, (cx, cy, 0.0), (hx + 2 * P[cm.MARGIN], hx + 2 * P[cm.MARGIN], 0.5))
        if near:
            assert hit(CAR, (px, py, 0.0), yaw, grown)


def test_surface_distance_matches_fcl_distance():
    import fcl

    from rollout_worker.tasks.collision import fcl_geometry

    rng = np.random.default_rng(1)
    for _ in range(200):
        is_box = rng.random() < 0.5
        hx, hy = rng.uniform(0.1, 0.6, 2)
        hy = hy if is_box else hx
        yaw = rng.uniform(-3, 3) if is_box else 0.0
        px, py = rng.uniform(-2, 2, 2)
        d, nx, ny = cm.surface_distance(px, py, 1 if is_box else 0, 0.0, 0.0, hx, hy, math.cos(yaw), math.sin(yaw))
        if d <= 0:
            continue
        obj = fcl.CollisionObject(fcl_geometry(BOX if is_box else CYLINDER, (hx, hy, 0.5)), fcl.Transform(rotation_z(yaw), np.zeros(3)))
        point = fcl.CollisionObject(fcl.Sphere(1e-9), fcl.Transform(np.array([px, py, 0.0])))
        res = fcl.DistanceResult()
        dist = fcl.distance(point, obj, fcl.DistanceRequest(enable_nearest_points=True), res)
        assert d == pytest.approx(dist, abs=1e-6)
        assert math.hypot(nx, ny) == pytest.approx(1.0)
        # n points from the car towards the nearest point of the obstacle.
        q = np.array([px, py]) + d * np.array([nx, ny])
        qd, _, _ = cm.surface_distance(q[0], q[1], 1 if is_box else 0, 0.0, 0.0, hx, hy, math.cos(yaw), math.sin(yaw))
        assert abs(qd) < 1e-9
