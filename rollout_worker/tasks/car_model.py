"""The car's compiled core: single-track physics with side slip, the backstepping-gyroscopic controller,
the planar mid phase of collision checking, the wheel-force noise, and the batched rollout kernel.

Pure functions of (state, params P, noise); P is a tuple of N_P floats (the layout below); no Python objects, so numba compiles them once
(cache=True) and every row of a batch runs the same scalar code: a row's result never depends on the
other rows or on the batch size. docs/vehicles.md gives the equations; car.py wraps this as a Task.

State x = (px, py, v, psi, r, beta) with r = psidot. Inputs u = (delta, u_p).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

# Layout of the parameter tuple P (built by car.CarTask from its frozen Params).
(M, IZ, LF, LR, H, CSF, CSR, MU, G, DMAX, UPMAX, VMIN, VMAX, VLO, VHI, TAU,
 SXR, SYF, SYR, DT, HL, HW, EPSV2, DMIN, RD, RF, BODYR, MARGIN) = range(28)
N_P = 28

# Rollout status codes.
RUNNING, PENDING, DONE, COLLIDED = 0, 1, 2, 3

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_NOISE_SALT = np.uint64(0x6361722D6E6F6973)  # "car-nois": keeps the noise stream apart from other uses of the seed
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TWO_M53 = 1.0 / 9007199254740992.0


@njit(cache=True, inline="always")
def _mix64(z):  # pragma: no cover - compiled
    """SplitMix64's finaliser: a bijective 64-bit hash."""
    z = (z ^ (z >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31)


@njit(cache=True, inline="always")
def noise_key(seed):  # pragma: no cover - compiled
    return _mix64(np.uint64(seed) ^ _NOISE_SALT)


@njit(cache=True, inline="always")
def normal_pair(key, counter):  # pragma: no cover - compiled
    """Two independent N(0, 1) for slot `counter` of the SplitMix64 stream of `key` (Marsaglia's polar
    method on draws 16*counter + 1 .. 16*counter + 16; Box-Muller on the last two in the ~5e-6 case
    that all eight tries miss the unit disc). Counter-based: step k's noise is the same however the
    rollout was scheduled."""
    key = np.uint64(key)  # a key returned to Python comes back as int: keep uint64 arithmetic
    c = np.uint64(counter) * np.uint64(16)
    z1 = z2 = np.uint64(0)
    for i in range(8):
        z1 = _mix64(key + (c + np.uint64(2 * i + 1)) * _GOLDEN)
        z2 = _mix64(key + (c + np.uint64(2 * i + 2)) * _GOLDEN)
        x = float(z1 >> _S11) * (2.0 * _TWO_M53) - 1.0
        y = float(z2 >> _S11) * (2.0 * _TWO_M53) - 1.0
        s = x * x + y * y
        if 0.0 < s < 1.0:
            f = math.sqrt(-2.0 * math.log(s) / s)
            return x * f, y * f
    rad = math.sqrt(-2.0 * math.log((float(z1 >> _S11) + 1.0) * _TWO_M53))
    ang = 2.0 * math.pi * float(z2 >> _S11) * _TWO_M53
    return rad * math.cos(ang), rad * math.sin(ang)


@njit(cache=True, inline="always")
def wheel_noise(key, k, P):  # pragma: no cover - compiled
    """(w_xr, w_yf, w_yr) in N for step k: rear drive force, front and rear lateral tire forces."""
    n0, n1 = normal_pair(key, np.uint64(2) * np.uint64(k))
    n2, _ = normal_pair(key, np.uint64(2) * np.uint64(k) + np.uint64(1))
    return P[SXR] * n0, P[SYF] * n1, P[SYR] * n2


@njit(cache=True, inline="always")
def dynamic_lateral(v, a, delta, wyf, wyr, P):  # pragma: no cover - compiled
    """CommonRoad single-track lateral dynamics (linear tires, load transfer) as s' = A s + b, s = (r, beta).

    Returns (a11, a12, a21, a22, b1, b2). v > 0 (the caller keeps it away from 0)."""
    m, iz, lf, lr, h = P[M], P[IZ], P[LF], P[LR], P[H]
    wb = lf + lr
    cf = P[MU] * P[CSF] * m * (P[G] * lr - a * h) / wb  # front cornering stiffness, N/rad (load Fzf)
    cr = P[MU] * P[CSR] * m * (P[G] * lf + a * h) / wb  # rear, load Fzr
    iv, iiz, imv = 1.0 / v, 1.0 / iz, 1.0 / (m * v)  # few divisions: they dominate this function's latency
    a11 = -(lf * lf * cf + lr * lr * cr) * iiz * iv
    a12 = (lr * cr - lf * cf) * iiz
    a21 = (lr * cr - lf * cf) * imv * iv - 1.0
    a22 = -(cf + cr) * imv
    b1 = (lf * (cf * delta + wyf) - lr * wyr) * iiz
    b2 = (cf * delta + wyf + wyr) * imv
    return a11, a12, a21, a22, b1, b2


@njit(cache=True, inline="always")
def kinematic_targets(v, delta, P):  # pragma: no cover - compiled
    """Yaw rate and slip of the kinematic single-track model (reference point: CoG)."""
    wb = P[LF] + P[LR]
    td = math.tan(delta)
    q = P[LR] * td / wb
    return v * td / (wb * math.sqrt(1.0 + q * q)), math.atan(q)  # cos(atan(q)) = 1 / sqrt(1 + q^2)


@njit(cache=True, inline="always")
def blended_lateral(v, a, delta, wyf, wyr, P):  # pragma: no cover - compiled
    """Lateral system blended from kinematic (v <= VLO) to dynamic (v >= VHI), smoothstep in v.

    Kinematic part: (r, beta) relax to the kinematic targets with time constant TAU; the system
    stays linear in s so the step below can integrate it implicitly. Reverse (v < 0) is always
    kinematic: the linear-tire model is unstable for v < 0 and reversing is a low-speed manoeuvre."""
    t = (v - P[VLO]) / (P[VHI] - P[VLO])
    t = min(max(t, 0.0), 1.0)
    w = t * t * (3.0 - 2.0 * t)
    d11, d12, d21, d22, e1, e2 = dynamic_lateral(max(v, P[VLO]), a, delta, wyf, wyr, P)
    if w == 1.0:
        return d11, d12, d21, d22, e1, e2
    rk, bk = kinematic_targets(v, delta, P)
    kk = (1.0 - w) / P[TAU]
    return (w * d11 - kk, w * d12, w * d21, w * d22 - kk, w * e1 + kk * rk, w * e2 + kk * bk)


@njit(cache=True, inline="always")
def _implicit_euler(s1, s2, hh, a11, a12, a21, a22, b1, b2):  # pragma: no cover - compiled
    m11, m12, m21, m22 = 1.0 - hh * a11, -hh * a12, -hh * a21, 1.0 - hh * a22
    r1, r2 = s1 + hh * b1, s2 + hh * b2
    idet = 1.0 / (m11 * m22 - m12 * m21)
    return (m22 * r1 - m12 * r2) * idet, (m11 * r2 - m21 * r1) * idet


@njit(cache=True, inline="always")
def step_cs(px, py, v, psi, r, beta, cb, sb, delta, up, wxr, wyf, wyr, P):  # pragma: no cover - compiled
    """step() given cb, sb = cos, sin(psi + beta); also returns them for the new state (the kernel
    carries them from step to step, saving two of the step's four trigonometric calls)."""
    dt = P[DT]
    v1 = v + dt * (up + wxr) / P[M]
    v1 = min(max(v1, P[VMIN]), P[VMAX])
    a = (v1 - v) / dt
    a11, a12, a21, a22, b1, b2 = blended_lateral(0.5 * (v + v1), a, delta, wyf, wyr, P)
    f1, f2 = _implicit_euler(r, beta, dt, a11, a12, a21, a22, b1, b2)
    h1, h2 = _implicit_euler(r, beta, 0.5 * dt, a11, a12, a21, a22, b1, b2)
    h1, h2 = _implicit_euler(h1, h2, 0.5 * dt, a11, a12, a21, a22, b1, b2)
    r1, beta1 = 2.0 * h1 - f1, 2.0 * h2 - f2
    psi1 = psi + 0.5 * dt * (r + r1)
    cb1, sb1 = math.cos(psi1 + beta1), math.sin(psi1 + beta1)
    px1 = px + 0.5 * dt * (v * cb + v1 * cb1)
    py1 = py + 0.5 * dt * (v * sb + v1 * sb1)
    return px1, py1, v1, psi1, r1, beta1, cb1, sb1


@njit(cache=True, inline="always")
def step(px, py, v, psi, r, beta, delta, up, wxr, wyf, wyr, P):  # pragma: no cover - compiled
    """One step of length DT with inputs and noise held (zero-order hold). Returns the next state.

    Speed: explicit, clipped to [VMIN, VMAX]; the effective acceleration drives the load transfer.
    (r, beta): the stiff part (eigenvalues ~ -100/v 1/s at F1TENTH scale), integrated by implicit
    Euler with one Richardson extrapolation (second order, L-stable) at the step's mid speed.
    psi, px, py: trapezoidal rule. Second order overall, stable at any speed."""
    out = step_cs(px, py, v, psi, r, beta, math.cos(psi + beta), math.sin(psi + beta), delta, up, wxr, wyf, wyr, P)
    return out[0], out[1], out[2], out[3], out[4], out[5]


@njit(cache=True, inline="always")
def surface_distance(px, py, kind, cx, cy, hx, hy, c, s):  # pragma: no cover - compiled
    """Signed planar distance from (px, py) to an obstacle's footprint and the unit vector towards
    its nearest point. kind 1 = box (half extents hx, hy, yaw cos/sin c, s); else a disc of radius hx."""
    dx, dy = cx - px, cy - py
    if kind == 1:
        lx, ly = -(c * dx + s * dy), -(-s * dx + c * dy)  # the point in the box frame
        qx, qy = abs(lx) - hx, abs(ly) - hy
        if qx > 0.0 or qy > 0.0:
            ux = min(max(lx, -hx), hx) - lx
            uy = min(max(ly, -hy), hy) - ly
            d = math.sqrt(ux * ux + uy * uy)
            return d, (c * ux - s * uy) / d, (s * ux + c * uy) / d
        dc = math.sqrt(dx * dx + dy * dy) + 1e-300
        return max(qx, qy), dx / dc, dy / dc
    dc = math.sqrt(dx * dx + dy * dy) + 1e-300
    return dc - hx, dx / dc, dy / dc


@njit(cache=True, inline="always")
def gyroscopic_rate(px, py, vx, vy, ko, kd, okind, ocx, ocy, ohx, ohy, ocos, osin, orad, b, P):  # pragma: no cover
    """w (1/s) of the gyroscopic term a_g = w J p' (J: +90 degrees), from the nearest obstacle that is
    detected (surface distance d < kd * its size, size = disc radius or box circumradius) and ahead
    (p' points towards its nearest point): w = -+ko / max(d, DMIN), turning p' away from it.
    a_g is perpendicular to p', so it does no work. Obstacles are row b of (B, K) arrays."""
    w = 0.0
    dbest = 1e300
    for j in range(okind.shape[1]):
        kind = okind[b, j]
        if kind < 0:
            continue
        # Surface distance >= centre distance - circumradius: skip what cannot be within kd * size.
        reach = (kd + 1.0) * orad[b, j]
        if (ocx[b, j] - px) ** 2 + (ocy[b, j] - py) ** 2 >= reach * reach:
            continue
        d, nx, ny = surface_distance(px, py, kind, ocx[b, j], ocy[b, j], ohx[b, j], ohy[b, j], ocos[b, j], osin[b, j])
        if d < kd * orad[b, j] and d < dbest and vx * nx + vy * ny > 0.0:
            # Clockwise (w < 0) when the obstacle lies to the left of the velocity.
            dbest = d
            w = (-ko if vx * ny - vy * nx >= 0.0 else ko) / max(d, P[DMIN])
    return w


@njit(cache=True, inline="always")
def control(px, py, v, psi, gx, gy, k1, k2, ko, kd, okind, ocx, ocy, ohx, ohy, ocos, osin, orad, b, P):  # pragma: no cover
    """The controller Phi(x, xi): saturated (delta, u_p). k1, k2, ko, kd >= 0 (the caller maps xi).

    Design model (the paper's, no slip): p' = v e, e = (cos psi, sin psi), so
    p'' = (u_p/m) e + (v^2 tan(delta)/L) e_perp. Backstepping to the goal with z1 = p - p_f,
    z2 = p' + k1 z1: a_bs = -(1 + k1 k2) z1 - (k1 + k2) p' gives V' = -k1|z1|^2 - k2|z2|^2 for
    V = (|z1|^2 + |z2|^2)/2. The desired a = a_bs + a_g is realised by u_p = m e.a and
    tan(delta) = L e_perp.a / max(v^2, EPSV2), then both are saturated."""
    c, s = math.cos(psi), math.sin(psi)
    vx, vy = v * c, v * s
    kp, kv = 1.0 + k1 * k2, k1 + k2
    w = gyroscopic_rate(px, py, vx, vy, ko, kd, okind, ocx, ocy, ohx, ohy, ocos, osin, orad, b, P)
    ax = -kp * (px - gx) - kv * vx - w * vy
    ay = -kp * (py - gy) - kv * vy + w * vx
    up = P[M] * (c * ax + s * ay)
    delta = math.atan((P[LF] + P[LR]) * (c * ay - s * ax) / max(v * v, P[EPSV2]))
    return min(max(delta, -P[DMAX]), P[DMAX]), min(max(up, -P[UPMAX]), P[UPMAX])


@njit(cache=True, inline="always")
def near_contact(px, py, cp, sp, kind, cx, cy, hx, hy, c, s, rad, P):  # pragma: no cover - compiled
    """Conservative planar test: may the car body (box HL x HW at the CoG, yaw psi with cp, sp =
    cos, sin psi, computed once per step by the caller) touch the obstacle?

    Never False where the exact shapes intersect (property-tested against fcl): bounding circles,
    then the body box against the obstacle's bounding circle, then (boxes) the obstacle box against
    the body's bounding circle, each with MARGIN to spare for fcl's tolerance."""
    reach = P[BODYR] + rad + P[MARGIN]
    dx, dy = cx - px, cy - py
    if dx * dx + dy * dy > reach * reach:
        return False
    qx = max(abs(cp * dx + sp * dy) - P[HL], 0.0)
    qy = max(abs(-sp * dx + cp * dy) - P[HW], 0.0)
    rr = rad + P[MARGIN]
    if qx * qx + qy * qy > rr * rr:
        return False
    if kind == 1:
        qx = max(abs(c * dx + s * dy) - hx, 0.0)
        qy = max(abs(-s * dx + c * dy) - hy, 0.0)
        rr = P[BODYR] + P[MARGIN]
        if qx * qx + qy * qy > rr * rr:
            return False
    return True


@njit(cache=True)
def step_batch(x, u, w, P):  # pragma: no cover - compiled
    """Pure batched step: x (B, 6), u (B, 2) = (delta, u_p) already saturated, w (B, 3) noise forces -> (B, 6)."""
    out = np.empty_like(x)
    for b in range(x.shape[0]):
        out[b, 0], out[b, 1], out[b, 2], out[b, 3], out[b, 4], out[b, 5] = step(
            x[b, 0], x[b, 1], x[b, 2], x[b, 3], x[b, 4], x[b, 5], u[b, 0], u[b, 1], w[b, 0], w[b, 1], w[b, 2], P)
    return out


@njit(cache=True)
def run_rollouts(x, k, status, skip, cost_u, gains, goal, okind, ocx, ocy, ohx, ohy, ocos, osin, orad,
                 keys, P, n_steps, traj, record, cand):  # pragma: no cover - compiled
    """Advance every RUNNING rollout until it ends (DONE) or reaches a pose near contact (PENDING).

    x (B, 6), k (B,) steps taken, status (B,), skip (B,) bool: the current pose was already cleared
    by the exact test, cost_u (B,) accumulated 1/2 ||u||_R^2 dt, gains (B, 4) already mapped to
    >= 0, goal (B, 2), obstacles (B, K) arrays, keys (B,) noise keys, traj (B, n_steps+1, 6) filled
    when `record`, cand (B, K) set to the obstacles near contact of PENDING rows.
    Returns the number of PENDING rows. The caller runs fcl on them, sets COLLIDED or (RUNNING,
    skip) and calls again: each row is a function of its own inputs only."""
    n_pending = 0
    dt = P[DT]
    for b in range(x.shape[0]):
        if status[b] != RUNNING:
            continue
        px, py, v, psi, r, beta = x[b, 0], x[b, 1], x[b, 2], x[b, 3], x[b, 4], x[b, 5]
        kb = k[b]
        cu = cost_u[b]
        k1, k2, ko, kd = gains[b, 0], gains[b, 1], gains[b, 2], gains[b, 3]
        cb, sb = math.cos(psi + beta), math.sin(psi + beta)
        while True:
            if not skip[b]:
                hit = False
                cp, sp = math.cos(psi), math.sin(psi)
                for j in range(okind.shape[1]):
                    if okind[b, j] >= 0 and near_contact(px, py, cp, sp, okind[b, j], ocx[b, j], ocy[b, j], ohx[b, j],
                                                          ohy[b, j], ocos[b, j], osin[b, j], orad[b, j], P):
                        cand[b, j] = True
                        hit = True
                if hit:
                    status[b] = PENDING
                    n_pending += 1
                    break
            skip[b] = False
            if kb >= n_steps:
                status[b] = DONE
                break
            delta, up = control(px, py, v, psi, goal[b, 0], goal[b, 1], k1, k2, ko, kd, okind, ocx, ocy,
                                ohx, ohy, ocos, osin, orad, b, P)
            wxr, wyf, wyr = wheel_noise(keys[b], kb, P)
            px, py, v, psi, r, beta, cb, sb = step_cs(px, py, v, psi, r, beta, cb, sb, delta, up, wxr, wyf, wyr, P)
            cu += 0.5 * dt * (P[RD] * delta * delta + P[RF] * up * up)
            kb += 1
            if record:
                traj[b, kb, 0], traj[b, kb, 1], traj[b, kb, 2] = px, py, v
                traj[b, kb, 3], traj[b, kb, 4], traj[b, kb, 5] = psi, r, beta
        x[b, 0], x[b, 1], x[b, 2], x[b, 3], x[b, 4], x[b, 5] = px, py, v, psi, r, beta
        k[b] = kb
        cost_u[b] = cu
    return n_pending
