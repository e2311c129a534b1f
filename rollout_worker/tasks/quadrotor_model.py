"""Quadrotor rigid body and its backstepping + gyroscopic controller, as pure batched numba kernels.

Everything here is a pure function of arrays (state, mapped gains, obstacles, noise, constants) over
the leading axis (B rollouts); the task (quadrotor.py) owns contexts, seeds, fcl and costs.

Model (the standard rigid body of ../shared/reference/vehicles.md section 2, world z up):
    p' = v,   m v' = u R e3 + m gamma + f,      gamma = (0, 0, -g0), f ~ N(0, noise^2 I) per step
    R' = R hat(w),   J w' = (J w) x w + tau
with thrust u along the body axis e3 and body torques tau. The thrust is dynamically extended:
u and u' are states and the controller commands u'' (Kobilarov's design), so u is continuous and
its bound [u_min, u_max] is enforced on the state (with anti-windup on u'). Torques are clipped to
|tau_x|, |tau_y| <= tau_max_xy and |tau_z| <= tau_max_z.

Integration, step k -> k+1 (dt): control from x_k, held over the step; semi-implicit Euler for
(v, p); the implicit midpoint rule for Euler's equations (exact conservation of the free body's
energy and |J w|); the rotation by the exponential map R_{k+1} = R_k exp(dt hat(w_{k+1}))
(Rodrigues), which keeps R in SO(3) to rounding (pinned by a test over 10^5 tumbling steps);
u' and u by explicit Euler, then saturated.

Controller (backstepping with dynamic extension, derivation in docs/vehicles.md "Quadrotor"):
    e = p - p_f,  z0 = (e, v);  g = u R e3 (thrust vector)
    g_d = -m gamma - m (Kp e + Kv v) + m a_o            (a_o: gyroscopic obstacle term)
    z1 = g - g_d;   alpha_d = g_d' - B^T P z0 - k1 z1;   z2 = g' - alpha_d
    b_d = alpha_d' - z1 - k2 z2                          (the commanded g'')
    c = R^T b_d - u hat(w)^2 e3 - 2 u' hat(w) e3;   u'' = c_3,   w'_perp = e3 x c / u
    w'_3 = -k_yaw psi - k_yaw_d w_3 (heading PD, fixed gains);  tau = J w' - (J w) x w
with B = [0; I/m] and P = blockdiag per axis solving (A-BK)^T P + P (A-BK) = -I in closed form.
Without obstacles or saturation V = z0^T P z0/2 + |z1|^2/2 + |z2|^2/2 has
V' = -|z0|^2/2 - k1 |z1|^2 - k2 |z2|^2. The time derivatives of a_o are neglected in g_d' and
g_d'' (the inner levels treat the obstacle term as slowly varying): that is the only departure from
the exact design, and it only acts near obstacles.

Gyroscopic term (Chang & Marsden; gcop's GavoidController): for each obstacle i at clearance
d_i (distance from the body's bounding sphere to the obstacle) with unit direction N_i toward it,
    a_o = ko sum_i  max(0, 1/d_i - 1/r_det) max(0, N_i . v^) (s_i x v),   s_i = unit(N_i x v)
s_i x v = -|v| unit(N_i - (N_i.v^) v^): a turn of the velocity away from the obstacle, of size |v|,
always perpendicular to v, so it does no work. The two ramps make it continuous where an obstacle
enters the detection radius r_det or passes abeam. The floor (z = floor_z) counts as an obstacle.

Determinism: no fastmath (no reassociation, no FMA contraction), one row at a time, so a row's
arithmetic is the same whatever the batch it is in.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# ---- state layout: x (20,) = p(3), v(3), R(9, row-major), w(3), u, u'
IP, IV, IR, IW, IU, IUD = 0, 3, 6, 15, 18, 19
NX = 20

# ---- obstacle rows: (17,) = kind, center(3), rotation(9, row-major, local -> world), dims(3), bounding radius
# sphere: dims = (radius, ., .); box: dims = half extents; cylinder (axis = local z): (radius, ., half height)
# (the size convention of contexts.ObstacleSet)
SPHERE, BOX, CYLINDER = 0, 1, 2
OBS_W = 17

# ---- constants vector layout (built by quadrotor.py from its Params)
C_M, C_J1, C_J2, C_J3, C_G0, C_DT = 0, 1, 2, 3, 4, 5
C_UMIN, C_UMAX, C_TXY, C_TZ = 6, 7, 8, 9
C_KYAW, C_KYAWD, C_RDET, C_DMIN = 10, 11, 12, 13
C_GX, C_GY, C_GZ = 14, 15, 16
C_RBODY, C_HBODY, C_RBOUND, C_FLOOR = 17, 18, 19, 20
C_RU, C_RTAU, C_QP, C_QV = 21, 22, 23, 24
NC = 25

# ---- kernel status per row
RUNNING, MAYBE, DONE, COLLIDED = 0, 1, 2, 3

# ---- gains: xi (9,) -> valid gains, clip(|xi|, lo, hi) (sampled xi is recorded unchanged)
GAIN_NAMES = ("kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z", "k1", "k2", "ko")
GAIN_LO = np.array([0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.0])
GAIN_HI = np.array([20.0, 20.0, 20.0, 20.0, 20.0, 20.0, 30.0, 30.0, 30.0])


def map_gains(xi: np.ndarray) -> np.ndarray:
    """xi: (B, 9) sampled -> (B, 9) valid controller gains clip(|xi|, GAIN_LO, GAIN_HI)."""
    return np.clip(np.abs(np.asarray(xi, dtype=np.float64)), GAIN_LO, GAIN_HI)


# ------------------------------------------------------------------------------------------------
# geometry


@njit(cache=True)
def signed_distance(q0, q1, q2, ob):
    """Signed distance from point q to obstacle row ob, and the unit direction from q toward its
    closest point (outside) or toward the nearest surface point's outward normal (inside)."""
    kind = int(ob[0])
    c0, c1, c2 = ob[1], ob[2], ob[3]
    r0 = q0 - c0
    r1 = q1 - c1
    r2 = q2 - c2
    if kind == SPHERE:
        n = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        if n < 1e-12:
            return -ob[13], 0.0, 0.0, -1.0
        return n - ob[13], -r0 / n, -r1 / n, -r2 / n
    # local coordinates l = Rob^T (q - c)
    l0 = ob[4] * r0 + ob[7] * r1 + ob[10] * r2
    l1 = ob[5] * r0 + ob[8] * r1 + ob[11] * r2
    l2 = ob[6] * r0 + ob[9] * r1 + ob[12] * r2
    if kind == BOX:
        h0, h1, h2 = ob[13], ob[14], ob[15]
        a0 = abs(l0) - h0
        a1 = abs(l1) - h1
        a2 = abs(l2) - h2
        if a0 <= 0.0 and a1 <= 0.0 and a2 <= 0.0:
            # inside: nearest face
            d0, d1, d2 = 0.0, 0.0, 0.0
            if a0 >= a1 and a0 >= a2:
                d = a0
                d0 = -1.0 if l0 >= 0.0 else 1.0
            elif a1 >= a2:
                d = a1
                d1 = -1.0 if l1 >= 0.0 else 1.0
            else:
                d = a2
                d2 = -1.0 if l2 >= 0.0 else 1.0
        else:
            k0 = min(max(l0, -h0), h0) - l0
            k1 = min(max(l1, -h1), h1) - l1
            k2 = min(max(l2, -h2), h2) - l2
            d = math.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
            d0, d1, d2 = k0 / d, k1 / d, k2 / d
    else:  # CYLINDER, axis local z
        rad, hh = ob[13], ob[15]
        rho = math.sqrt(l0 * l0 + l1 * l1)
        ar = rho - rad
        az = abs(l2) - hh
        ux, uy = (l0 / rho, l1 / rho) if rho > 1e-12 else (1.0, 0.0)
        sz = 1.0 if l2 >= 0.0 else -1.0
        if ar <= 0.0 and az <= 0.0:
            if ar >= az:
                d, d0, d1, d2 = ar, ux, uy, 0.0
            else:
                d, d0, d1, d2 = az, 0.0, 0.0, sz
            d0, d1, d2 = -d0, -d1, -d2  # toward the obstacle = against the outward normal
        else:
            kr = -ar if ar > 0.0 else 0.0  # radial step toward the cylinder
            kz = -az if az > 0.0 else 0.0
            k0, k1, k2 = kr * ux, kr * uy, kz * sz
            d = math.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
            d0, d1, d2 = k0 / d, k1 / d, k2 / d
    # back to world
    w0 = ob[4] * d0 + ob[5] * d1 + ob[6] * d2
    w1 = ob[7] * d0 + ob[8] * d1 + ob[9] * d2
    w2 = ob[10] * d0 + ob[11] * d1 + ob[12] * d2
    return d, w0, w1, w2


@njit(cache=True)
def floor_clearance(x, c):
    """Height of the body's lowest point (a flat cylinder, axis R e3) above the floor."""
    b3z = x[IR + 8]
    s = 1.0 - b3z * b3z
    s = math.sqrt(s) if s > 0.0 else 0.0
    return x[IP + 2] - (c[C_RBODY] * s + 0.5 * c[C_HBODY] * abs(b3z)) - c[C_FLOOR]


@njit(cache=True)
def _gyro_add(acc, ko, d, n0, n1, n2, v0, v1, v2, speed, c):
    """acc += ko * ramp(d) * max(0, N.v^) * (s x v) for one obstacle; returns nothing."""
    rdet = c[C_RDET]
    if d >= rdet or speed < 1e-9:
        return
    dd = d if d > c[C_DMIN] else c[C_DMIN]
    ramp = 1.0 / dd - 1.0 / rdet
    vh0, vh1, vh2 = v0 / speed, v1 / speed, v2 / speed
    cos = n0 * vh0 + n1 * vh1 + n2 * vh2
    if cos <= 0.0:
        return
    # N_perp = N - (N.v^) v^ ; s x v = -|v| unit(N_perp)
    p0 = n0 - cos * vh0
    p1 = n1 - cos * vh1
    p2 = n2 - cos * vh2
    pn = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
    if pn < 1e-9:
        # head-on: turn about a fixed rule (v^ x e3, else v^ x e1) so the choice is deterministic
        p0, p1, p2 = vh1, -vh0, 0.0
        pn = math.sqrt(p0 * p0 + p1 * p1)
        if pn < 1e-9:
            p0, p1, p2 = 0.0, vh2, -vh1
            pn = math.sqrt(p1 * p1 + p2 * p2)
    s = ko * ramp * cos * speed / pn
    acc[0] -= s * p0
    acc[1] -= s * p1
    acc[2] -= s * p2


@njit(cache=True)
def obstacle_pass(x, ko, obs, n_obs, c, acc, maybe):
    """One pass over obs[:n_obs] (and the floor) at state x: a_o (3,) into acc and, unless maybe is
    empty, the broad phase into maybe[:n_obs] (True: the body's bounding sphere reaches obstacle i,
    i.e. its exact signed distance <= the bounding radius, so only fcl can decide). Returns any."""
    acc[0] = 0.0
    acc[1] = 0.0
    acc[2] = 0.0
    v0, v1, v2 = x[IV], x[IV + 1], x[IV + 2]
    speed = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    rb = c[C_RBOUND]
    flag = maybe.shape[0] > 0
    hit = False
    q0, q1, q2 = x[IP], x[IP + 1], x[IP + 2]
    for i in range(n_obs):
        ob = obs[i]
        # far from the obstacle's bounding sphere: neither contact nor avoidance (same result, cheaper)
        far = c[C_RDET] + rb + ob[16]
        r0, r1, r2 = q0 - ob[1], q1 - ob[2], q2 - ob[3]
        if r0 * r0 + r1 * r1 + r2 * r2 > far * far:
            continue
        d, n0, n1, n2 = signed_distance(q0, q1, q2, ob)
        if flag:
            near = d <= rb
            maybe[i] = near
            hit = hit or near
        _gyro_add(acc, ko, d - rb, n0, n1, n2, v0, v1, v2, speed, c)
    _gyro_add(acc, ko, x[IP + 2] - c[C_FLOOR] - rb, 0.0, 0.0, -1.0, v0, v1, v2, speed, c)
    return hit


# ------------------------------------------------------------------------------------------------
# controller and one step


@njit(cache=True)
def _axis(e, v, b3, rw, u, ud, kp, kv, k1, k2, ao, grav, m):
    """One world axis of the backstepping levels: returns (b_d, this axis's share of V)."""
    g = u * b3
    gdot = ud * b3 + u * rw
    acc = g / m + grav
    jerk = gdot / m
    gd = -m * grav - m * (kp * e + kv * v) + m * ao
    gd_dot = -m * (kp * v + kv * acc)
    gd_ddot = -m * (kp * acc + kv * jerk)
    # P of (A - BK)^T P + P (A - BK) = -I for A - BK = [[0, 1], [-kp, -kv]]
    p12 = 0.5 / kp
    p22 = (1.0 + kp) / (2.0 * kp * kv)
    p11 = (1.0 + kp) / (2.0 * kv) + kv / (2.0 * kp)
    btpz = (p12 * e + p22 * v) / m
    btpz_dot = (p12 * v + p22 * acc) / m
    z1 = g - gd
    z1_dot = gdot - gd_dot
    alpha = gd_dot - btpz - k1 * z1
    z2 = gdot - alpha
    alpha_dot = gd_ddot - btpz_dot - k1 * z1_dot
    bd = alpha_dot - z1 - k2 * z2
    V = 0.5 * (p11 * e * e + 2.0 * p12 * e * v + p22 * v * v) + 0.5 * (z1 * z1 + z2 * z2)
    return bd, V


@njit(cache=True)
def control(x, k, ao, c, out):
    """Backstepping law at state x (20,) with mapped gains k (9,) and obstacle term ao (3,).

    out (4,) <- (u'', tau_x, tau_y, tau_z), torques saturated. Returns V (the Lyapunov function).
    """
    m, g0 = c[C_M], c[C_G0]
    J1, J2, J3 = c[C_J1], c[C_J2], c[C_J3]
    R = x[IR:IR + 9]
    w0, w1, w2 = x[IW], x[IW + 1], x[IW + 2]
    u, ud = x[IU], x[IUD]
    ueff = u if u > c[C_UMIN] else c[C_UMIN]
    # R (w x e3) = w1 R[:,0] - w0 R[:,1], row i
    bd0, V0 = _axis(x[IP] - c[C_GX], x[IV], R[2], w1 * R[0] - w0 * R[1], u, ud,
                    k[0], k[3], k[6], k[7], ao[0], 0.0, m)
    bd1, V1 = _axis(x[IP + 1] - c[C_GY], x[IV + 1], R[5], w1 * R[3] - w0 * R[4], u, ud,
                    k[1], k[4], k[6], k[7], ao[1], 0.0, m)
    bd2, V2 = _axis(x[IP + 2] - c[C_GZ], x[IV + 2], R[8], w1 * R[6] - w0 * R[7], u, ud,
                    k[2], k[5], k[6], k[7], ao[2], -g0, m)
    V = V0 + V1 + V2
    # c = R^T b_d - u hat(w)^2 e3 - 2 u' hat(w) e3
    cb0 = R[0] * bd0 + R[3] * bd1 + R[6] * bd2
    cb1 = R[1] * bd0 + R[4] * bd1 + R[7] * bd2
    cb2 = R[2] * bd0 + R[5] * bd1 + R[8] * bd2
    cc0 = cb0 - u * w2 * w0 - 2.0 * ud * w1
    cc1 = cb1 - u * w2 * w1 + 2.0 * ud * w0
    cc2 = cb2 + u * (w0 * w0 + w1 * w1)
    wd0 = -cc1 / ueff
    wd1 = cc0 / ueff
    psi = math.atan2(R[3], R[0])
    wd2 = -c[C_KYAW] * psi - c[C_KYAWD] * w2
    # tau = J w' - (J w) x w
    jw0, jw1, jw2 = J1 * w0, J2 * w1, J3 * w2
    t0 = J1 * wd0 - (jw1 * w2 - jw2 * w1)
    t1 = J2 * wd1 - (jw2 * w0 - jw0 * w2)
    t2 = J3 * wd2 - (jw0 * w1 - jw1 * w0)
    txy, tz = c[C_TXY], c[C_TZ]
    out[0] = cc2
    out[1] = min(max(t0, -txy), txy)
    out[2] = min(max(t1, -txy), txy)
    out[3] = min(max(t2, -tz), tz)
    return V


@njit(cache=True)
def dynamics(x, ctrl, f, c, xn):
    """One step of the rigid body: x (20,), ctrl (4,) = (u'', tau), f (3,) external force -> xn."""
    m, g0, dt = c[C_M], c[C_G0], c[C_DT]
    J1, J2, J3 = c[C_J1], c[C_J2], c[C_J3]
    u, ud = x[IU], x[IUD]
    for i in range(3):
        a = (u * x[IR + 3 * i + 2] + f[i]) / m - (g0 if i == 2 else 0.0)
        xn[IV + i] = x[IV + i] + dt * a
        xn[IP + i] = x[IP + i] + dt * xn[IV + i]
    # Euler's equations by the implicit midpoint rule (torque held over the step): it conserves the
    # kinetic energy and |J w| of the free body exactly, where explicit Euler lets a precessing
    # body spiral out. Solved by fixed-point iteration from the explicit guess, to rounding.
    w0, w1, w2 = x[IW], x[IW + 1], x[IW + 2]
    t0, t1, t2 = ctrl[1], ctrl[2], ctrl[3]
    jw0, jw1, jw2 = J1 * w0, J2 * w1, J3 * w2
    n0 = w0 + dt * ((jw1 * w2 - jw2 * w1) + t0) / J1
    n1 = w1 + dt * ((jw2 * w0 - jw0 * w2) + t1) / J2
    n2 = w2 + dt * ((jw0 * w1 - jw1 * w0) + t2) / J3
    for _ in range(60):
        m0, m1, m2 = 0.5 * (w0 + n0), 0.5 * (w1 + n1), 0.5 * (w2 + n2)
        jm0, jm1, jm2 = J1 * m0, J2 * m1, J3 * m2
        a0 = w0 + dt * ((jm1 * m2 - jm2 * m1) + t0) / J1
        a1 = w1 + dt * ((jm2 * m0 - jm0 * m2) + t1) / J2
        a2 = w2 + dt * ((jm0 * m1 - jm1 * m0) + t2) / J3
        change = max(abs(a0 - n0), abs(a1 - n1), abs(a2 - n2))
        n0, n1, n2 = a0, a1, a2
        if change <= 1e-15 * (1.0 + abs(n0) + abs(n1) + abs(n2)):
            break
    xn[IW], xn[IW + 1], xn[IW + 2] = n0, n1, n2
    # R_{k+1} = R_k exp(hat(phi)), phi = dt w_{k+1}; Rodrigues: I + A K + B K^2
    p0, p1, p2 = dt * n0, dt * n1, dt * n2
    th2 = p0 * p0 + p1 * p1 + p2 * p2
    if th2 < 1e-12:
        A = 1.0 - th2 / 6.0
        Bc = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        A = math.sin(th) / th
        Bc = (1.0 - math.cos(th)) / th2
    # E = exp(hat(phi)) entries
    e00 = 1.0 - Bc * (p1 * p1 + p2 * p2)
    e11 = 1.0 - Bc * (p0 * p0 + p2 * p2)
    e22 = 1.0 - Bc * (p0 * p0 + p1 * p1)
    e01 = -A * p2 + Bc * p0 * p1
    e10 = A * p2 + Bc * p0 * p1
    e02 = A * p1 + Bc * p0 * p2
    e20 = -A * p1 + Bc * p0 * p2
    e12 = -A * p0 + Bc * p1 * p2
    e21 = A * p0 + Bc * p1 * p2
    for i in range(3):
        r0, r1, r2 = x[IR + 3 * i], x[IR + 3 * i + 1], x[IR + 3 * i + 2]
        xn[IR + 3 * i] = r0 * e00 + r1 * e10 + r2 * e20
        xn[IR + 3 * i + 1] = r0 * e01 + r1 * e11 + r2 * e21
        xn[IR + 3 * i + 2] = r0 * e02 + r1 * e12 + r2 * e22
    # dynamic extension of the thrust, saturated with anti-windup
    udn = ud + dt * ctrl[0]
    un = u + dt * udn
    if un > c[C_UMAX]:
        un = c[C_UMAX]
        if udn > 0.0:
            udn = 0.0
    elif un < c[C_UMIN]:
        un = c[C_UMIN]
        if udn < 0.0:
            udn = 0.0
    xn[IU], xn[IUD] = un, udn


@njit(cache=True)
def step_batch(X, K, OBS, NOBS, F, c):
    """Pure batched step: X (B, 20), K (B, 9) mapped gains, OBS (B, n, OBS_W), NOBS (B,), F (B, 3)
    -> (X_next (B, 20), U (B, 4) applied (u'', tau), V (B,) Lyapunov value at X)."""
    B = X.shape[0]
    Xn = np.empty_like(X)
    U = np.empty((B, 4))
    V = np.empty(B)
    ao = np.empty(3)
    none = np.empty(0, dtype=np.bool_)
    for b in range(B):
        obstacle_pass(X[b], K[b, 8], OBS[b], NOBS[b], c, ao, none)
        V[b] = control(X[b], K[b], ao, c, U[b])
        dynamics(X[b], U[b], F[b], c, Xn[b])
    return Xn, U, V


@njit(cache=True)
def run_batch(X, K, OBS, NOBS, NOISE, c, status, kstep, cleared, runcost, maybe, traj, record):
    """Advance every RUNNING row from its step kstep[b] to the horizon T = NOISE.shape[1].

    A row stops early with status MAYBE when the broad phase (body bounding sphere against the
    analytic signed distance) cannot rule out contact at its current state and that step is not
    already cleared (cleared[b] == kstep[b]); maybe[b, i] then flags the obstacles to hand to fcl.
    Floor contact is exact here (analytic) and sets COLLIDED. X, status, kstep, runcost, traj are
    updated in place; the caller resolves MAYBE rows and calls again.
    """
    B = X.shape[0]
    T = NOISE.shape[1]
    nmax = OBS.shape[1]
    ao = np.empty(3)
    u = np.empty(4)
    xn = np.empty(NX)
    dt = c[C_DT]
    ru, rt, mg = c[C_RU], c[C_RTAU], c[C_M] * c[C_G0]
    none = np.empty(0, dtype=np.bool_)
    for b in range(B):
        if status[b] != RUNNING:
            continue
        x = X[b]
        obs = OBS[b]
        n = NOBS[b]
        k = kstep[b]
        while True:
            if record:
                for j in range(NX):
                    traj[b, k, j] = x[j]
            # collision at x_k: floor exactly, obstacles by broad phase -> fcl
            if floor_clearance(x, c) <= 0.0:
                status[b] = COLLIDED
                break
            if cleared[b] != k:
                mrow = maybe[b]
                for i in range(nmax):
                    mrow[i] = False
                if obstacle_pass(x, K[b, 8], obs, n, c, ao, mrow):
                    status[b] = MAYBE
                    break
            else:
                obstacle_pass(x, K[b, 8], obs, n, c, ao, none)
            if k == T:
                status[b] = DONE
                break
            control(x, K[b], ao, c, u)
            dynamics(x, u, NOISE[b, k], c, xn)
            du = x[IU] - mg
            runcost[b] += 0.5 * dt * (ru * du * du + rt * (u[1] * u[1] + u[2] * u[2] + u[3] * u[3]))
            for j in range(NX):
                x[j] = xn[j]
            k += 1
        kstep[b] = k
