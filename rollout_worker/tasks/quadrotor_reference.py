"""A slow, plain-numpy reference of the quadrotor model and controller, one state at a time.

Written in the matrix form of the design (hat maps, a 6x6 Lyapunov equation solved by scipy, the
exponential map from scipy's Rotation, obstacle distances from fcl) rather than the scalarised form
of the kernels, so tests can step both side by side and catch an index or sign slip in either; it is
also the naive one-rollout-at-a-time loop that benchmarks compare the batched kernel against.
"""
from __future__ import annotations

import fcl
import numpy as np
from scipy.linalg import solve_continuous_lyapunov
from scipy.spatial.transform import Rotation

from . import quadrotor_model as qm
from .collision import fcl_geometry, rotation_z
from .contexts import BOX, ObstacleSet

E3 = np.array([0.0, 0.0, 1.0])


def hat(w) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def unpack(x):
    x = np.asarray(x, dtype=np.float64)
    return (x[qm.IP:qm.IP + 3], x[qm.IV:qm.IV + 3], x[qm.IR:qm.IR + 9].reshape(3, 3),
            x[qm.IW:qm.IW + 3], x[qm.IU], x[qm.IUD])


def lyapunov_P(kp, kv) -> np.ndarray:
    """(6, 6) P with (A - BK)^T P + P (A - BK) = -I for the outer loop e'' = -Kp e - Kv e'."""
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [-np.diag(kp), -np.diag(kv)]])
    return solve_continuous_lyapunov(A.T, -np.eye(6))


def obstacle_distance(q, obstacles: ObstacleSet, j: int):
    """(d, N) for a point q outside obstacle j: fcl distance and the unit vector toward its nearest point."""
    rot = rotation_z(obstacles.yaw[j]) if obstacles.kind[j] == BOX else np.eye(3)
    ob = fcl.CollisionObject(fcl_geometry(int(obstacles.kind[j]), obstacles.size[j]), fcl.Transform(rot, obstacles.center[j]))
    pt = fcl.CollisionObject(fcl.Sphere(1e-9), fcl.Transform(np.eye(3), np.asarray(q, dtype=np.float64)))
    req = fcl.DistanceRequest(enable_nearest_points=True)
    res = fcl.DistanceResult()
    d = fcl.distance(pt, ob, req, res)
    n = np.asarray(res.nearest_points[1]) - np.asarray(q)
    return d, n / np.linalg.norm(n)


def gyro_accel(x, ko, obstacles: ObstacleSet, p) -> np.ndarray:
    """a_o = ko sum_i max(0, 1/d_i - 1/r_det) max(0, N_i.v^) (s_i x v), s_i = unit(N_i x v) (+ the floor)."""
    q, v, *_ = unpack(x)
    speed = np.linalg.norm(v)
    rb = float(np.hypot(p.arm, 0.5 * p.body_height))
    # obstacles whose bounding sphere is beyond the detection radius cannot act: spare fcl the call
    far = np.linalg.norm(obstacles.center - q, axis=1) - obstacles.bounding_radius - rb >= p.detect_radius
    items = [obstacle_distance(q, obstacles, j) for j in range(len(obstacles)) if not far[j]]
    items.append((q[2] - p.floor_z, -E3))
    a = np.zeros(3)
    for d, n in items:
        d = d - rb
        if d >= p.detect_radius or speed < 1e-9:
            continue
        cos = n @ v / speed
        if cos <= 0:
            continue
        s = np.cross(n, v)
        s = s / np.linalg.norm(s)
        a += ko * (1.0 / max(d, p.min_clearance) - 1.0 / p.detect_radius) * cos * np.cross(s, v)
    return a


def control(x, gains, ao, p):
    """(u'', tau (3,), V, (z0, z1, z2)) of the backstepping law, with `gains` already mapped."""
    pos, v, R, w, u, ud = unpack(x)
    kp, kv, k1, k2 = gains[0:3], gains[3:6], gains[6], gains[7]
    m = p.mass
    J = np.diag(p.inertia)
    gam = np.array([0.0, 0.0, -p.gravity])
    e = pos - np.asarray(p.goal)
    g = u * R @ E3
    gdot = ud * R @ E3 + u * R @ hat(w) @ E3
    acc, jerk = g / m + gam, gdot / m
    gd = -m * gam - m * (kp * e + kv * v) + m * ao
    gd_dot = -m * (kp * v + kv * acc)
    gd_ddot = -m * (kp * acc + kv * jerk)
    P = lyapunov_P(kp, kv)
    B = np.vstack([np.zeros((3, 3)), np.eye(3) / m])
    z0, z0dot = np.concatenate([e, v]), np.concatenate([v, acc])
    z1, z1dot = g - gd, gdot - gd_dot
    alpha = gd_dot - B.T @ P @ z0 - k1 * z1
    z2 = gdot - alpha
    alpha_dot = gd_ddot - B.T @ P @ z0dot - k1 * z1dot
    bd = alpha_dot - z1 - k2 * z2
    c = R.T @ bd - u * hat(w) @ hat(w) @ E3 - 2.0 * ud * hat(w) @ E3
    wd = np.cross(E3, c) / max(u, p.thrust_min)
    wd[2] = -p.yaw_kp * np.arctan2(R[1, 0], R[0, 0]) - p.yaw_kd * w[2]
    tau = J @ wd - np.cross(J @ w, w)
    tau = np.clip(tau, -np.array([p.torque_max_xy, p.torque_max_xy, p.torque_max_z]),
                  np.array([p.torque_max_xy, p.torque_max_xy, p.torque_max_z]))
    V = 0.5 * z0 @ P @ z0 + 0.5 * z1 @ z1 + 0.5 * z2 @ z2
    return c[2], tau, V, (z0, z1, z2)


def dynamics(x, udd, tau, f, p) -> np.ndarray:
    pos, v, R, w, u, ud = unpack(x)
    J = np.diag(p.inertia)
    vn = v + p.dt * ((u * R @ E3 + f) / p.mass + np.array([0.0, 0.0, -p.gravity]))
    pn = pos + p.dt * vn
    # implicit midpoint for J w' = (J w) x w + tau, iterated to a fixed point
    wn = w.copy()
    for _ in range(100):
        mid = 0.5 * (w + wn)
        new = w + p.dt * np.linalg.solve(J, np.cross(J @ mid, mid) + tau)
        done = np.array_equal(new, wn)
        wn = new
        if done:
            break
    Rn = R @ Rotation.from_rotvec(p.dt * wn).as_matrix()
    udn = ud + p.dt * udd
    un = u + p.dt * udn
    if un > p.thrust_max:
        un, udn = p.thrust_max, min(udn, 0.0)
    elif un < p.thrust_min:
        un, udn = p.thrust_min, max(udn, 0.0)
    return np.concatenate([pn, vn, Rn.ravel(), wn, [un, udn]])


def rollout(x0, xi, obstacles: ObstacleSet, noise, p) -> np.ndarray:
    """(T+1, 20) one rollout, no collision handling (a naive loop for comparisons)."""
    gains = qm.map_gains(np.asarray(xi)[None])[0]
    xs = [np.asarray(x0, dtype=np.float64)]
    for f in noise:
        x = xs[-1]
        udd, tau, _, _ = control(x, gains, gyro_accel(x, gains[8], obstacles, p), p)
        xs.append(dynamics(x, udd, tau, f, p))
    return np.stack(xs)
