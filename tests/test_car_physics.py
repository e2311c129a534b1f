"""Car physics: the single-track model against commonroad-vehicle-models' vehicle_dynamics_st, the
integrator's stability and order, low-speed behaviour, saturation and the wheel-force noise.

Adapter: CommonRoad's ST state is (x, y, delta, v, psi, psidot, beta) with inputs (steering velocity,
acceleration); ours is (px, py, v, psi, psidot, beta) with inputs (delta, u_p = m a). The test drives
both with the same smooth delta(t), a(t): CommonRoad gets delta'(t) and a(t) and is integrated by
scipy (Radau, rtol 1e-10); ours gets delta and m a sampled at each step's midpoint (zero-order hold).
"""
from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace as NS

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.stats import kstest

from rollout_worker.tasks import car_model as cm
from rollout_worker.tasks.car import CarParams, CarTask

vehiclemodels = pytest.importorskip("vehiclemodels")
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2  # noqa: E402
from vehiclemodels.vehicle_dynamics_st import vehicle_dynamics_st  # noqa: E402

QUIET = dict(noise_force=(0.0, 0.0, 0.0))


def f1tenth_equal_stiffness() -> CarParams:
    """Our defaults, with C_Sr = C_Sf: CommonRoad's ST derives one C_S for both axles from p_ky1/p_dy1."""
    return CarParams(cs_rear=CarParams().cs_front, **QUIET)


def bmw_320i() -> CarParams:
    """CommonRoad's vehicle 2 (BMW 320i) in our parametrisation."""
    v2 = parameters_vehicle2()
    c = -v2.tire.p_ky1 / v2.tire.p_dy1
    return CarParams(mass=v2.m, inertia_z=v2.I_z, lf=v2.a, lr=v2.b, cg_height=v2.h_s, cs_front=c, cs_rear=c,
                     friction=v2.tire.p_dy1, delta_max=v2.steering.max, force_max=3.0 * v2.m, v_max=40.0,
                     body_half=(2.25, 0.8, 0.7), **QUIET)


def commonroad_params(p: CarParams) -> NS:
    """CommonRoad's parameter structure for the same vehicle; its input constraints wide open, since
    ours saturate delta and u_p directly (tested separately)."""
    assert p.cs_front == p.cs_rear
    return NS(tire=NS(p_dy1=p.friction, p_ky1=-p.cs_front * p.friction), a=p.lf, b=p.lr, h_s=p.cg_height, m=p.mass,
              I_z=p.inertia_z, steering=NS(min=-p.delta_max, max=p.delta_max, v_min=-1e3, v_max=1e3),
              longitudinal=NS(v_min=-1e3, v_max=1e3, v_switch=1e9, a_max=1e9))


def compare(params: CarParams, dt: float, v0: float, horizon: float, d_amp: float, a_amp: float):
    """Max abs error per state over the trajectory, ours vs CommonRoad's, and the CommonRoad trajectory."""
    task = CarTask(dataclasses.replace(params, dt=dt, horizon=horizon))
    P, m = task.P, params.mass
    delta = lambda t: d_amp * math.sin(1.3 * t)  # noqa: E731
    ddelta = lambda t: 1.3 * d_amp * math.cos(1.3 * t)  # noqa: E731
    accel = lambda t: a_amp * math.cos(0.8 * t)  # noqa: E731
    crp = commonroad_params(params)
    psi0 = 0.3
    sol = solve_ivp(lambda t, x: vehicle_dynamics_st(x, [ddelta(t), accel(t)], crp), (0.0, horizon),
                    [0.0, 0.0, delta(0.0), v0, psi0, 0.0, 0.0], method="Radau", rtol=1e-10, atol=1e-10, dense_output=True)
    n = task.n_steps
    ts = np.arange(n + 1) * dt
    ours = np.zeros((n + 1, 6))
    ours[0] = (0.0, 0.0, v0, psi0, 0.0, 0.0)
    for k in range(n):
        tm = ts[k] + 0.5 * dt
        ours[k + 1] = cm.step(*ours[k], delta(tm), m * accel(tm), 0.0, 0.0, 0.0, P)
    theirs = sol.sol(ts).T[:, [0, 1, 3, 4, 5, 6]]
    return np.abs(ours - theirs).max(axis=0), theirs


def test_lateral_dynamics_equal_commonroad_st_right_hand_side():
    """Same state, same inputs: our (psidot', beta') and kinematics are CommonRoad's ST to rounding."""
    rng = np.random.default_rng(0)
    for params in (f1tenth_equal_stiffness(), bmw_320i()):
        P = CarTask(params).P
        crp = commonroad_params(params)
        for _ in range(200):
            v = rng.uniform(0.6, 15.0)
            psi, r, beta = rng.uniform(-3, 3), rng.uniform(-2, 2), rng.uniform(-0.3, 0.3)
            delta = rng.uniform(-params.delta_max, params.delta_max)
            a = rng.uniform(-3.0, 3.0)
            f = vehicle_dynamics_st([0.0, 0.0, delta, v, psi, r, beta], [0.0, a], crp)
            a11, a12, a21, a22, b1, b2 = cm.dynamic_lateral(v, a, delta, 0.0, 0.0, P)
            np.testing.assert_allclose([a11 * r + a12 * beta + b1, a21 * r + a22 * beta + b2], [f[5], f[6]],
                                       rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose([v * math.cos(psi + beta), v * math.sin(psi + beta), a], [f[0], f[1], f[3]],
                                       rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "name, params, v0, d_amp, a_amp, tol_pos, tol_psi",
    [
        # Stated tolerances at the task's dt = 0.02 s over 4 s (F1TENTH covers ~4.5 m, the BMW ~37 m).
        ("f1tenth", f1tenth_equal_stiffness(), 2.0, 0.3, 1.0, 0.02, 0.01),
        ("bmw320i", bmw_320i(), 8.0, 0.1, 2.0, 0.01, 0.002),
    ],
)
def test_trajectories_match_commonroad_st_within_stated_tolerance(name, params, v0, d_amp, a_amp, tol_pos, tol_psi):
    err, theirs = compare(params, 0.02, v0, 4.0, d_amp, a_amp)
    assert np.abs(theirs[:, 5]).max() > 0.03, "the manoeuvre must excite side slip"
    assert err[0] < tol_pos and err[1] < tol_pos, f"{name}: position error {err[:2]} m"
    assert err[3] < tol_psi, f"{name}: heading error {err[3]} rad"
    assert err[2] < 1e-4, f"{name}: speed error {err[2]} m/s"
    assert err[5] < 0.1 * np.abs(theirs[:, 5]).max(), f"{name}: slip error {err[5]} rad"


def test_integrator_converges_to_commonroad_at_second_order():
    """Halving dt cuts the error by ~3-4x, to < 2 mm at dt = 5 ms: the model is CommonRoad's, the
    remaining difference is our integrator's, and it is second order."""
    errs = [compare(f1tenth_equal_stiffness(), dt, 2.0, 4.0, 0.3, 1.0)[0][:2].max() for dt in (0.02, 0.01, 0.005)]
    assert errs[2] < 2e-3
    assert errs[0] / errs[1] > 2.8 and errs[1] / errs[2] > 2.8


def test_starting_from_rest_blends_kinematic_to_dynamic_like_commonroad():
    """From v = 0 (kinematic regime) through the blend to the dynamic model: CommonRoad switches
    at 0.1 m/s, we blend over [0.2, 0.5] m/s, and the two agree within 2 cm and 0.02 rad."""
    err, _ = compare(f1tenth_equal_stiffness(), 0.02, 0.0, 3.0, 0.3, 1.0)
    assert err[0] < 0.02 and err[1] < 0.02 and err[3] < 0.02


@pytest.mark.parametrize("dt", [0.02, 0.1])
def test_step_is_stable_and_reaches_the_steady_turn_at_every_speed(dt):
    """Constant steering and no drive (so v is constant): yaw rate and slip settle on the continuous
    system's steady state at every speed, through the stiff low-speed range, even at dt = 0.1 s."""
    p = dataclasses.replace(CarParams(), dt=dt, horizon=10.0, **QUIET)
    P = CarTask(p).P
    for v in (0.05, 0.3, 0.45, 0.6, 1.0, 2.0, 4.0):
        x = (0.0, 0.0, v, 0.0, 0.0, 0.0)
        for _ in range(int(20 / dt)):
            x = cm.step(*x, 0.2, 0.0, 0.0, 0.0, 0.0, P)
            assert all(math.isfinite(c) for c in x)
        a11, a12, a21, a22, b1, b2 = cm.blended_lateral(v, 0.0, 0.2, 0.0, 0.0, P)
        steady = np.linalg.solve([[a11, a12], [a21, a22]], [-b1, -b2])
        np.testing.assert_allclose(x[4:], steady, rtol=1e-6, atol=1e-9)
        assert x[2] == v


def test_low_speed_is_the_kinematic_model():
    """Below v_blend[0] yaw rate and slip are the kinematic single-track values."""
    p = dataclasses.replace(CarParams(), **QUIET)
    P = CarTask(p).P
    x = (0.0, 0.0, 0.15, 0.0, 0.0, 0.0)
    for _ in range(50):
        x = cm.step(*x, 0.3, 0.0, 0.0, 0.0, 0.0, P)
    wb = p.lf + p.lr
    beta_k = math.atan(p.lr * math.tan(0.3) / wb)
    assert x[5] == pytest.approx(beta_k, rel=1e-9)
    assert x[4] == pytest.approx(0.15 * math.cos(beta_k) * math.tan(0.3) / wb, rel=1e-9)


def test_speed_limits_and_input_saturation():
    p = dataclasses.replace(CarParams(), **QUIET)
    task = CarTask(p)
    P = task.P
    x = (0.0, 0.0, p.v_max - 0.01, 0.0, 0.0, 0.0)
    for _ in range(10):
        x = cm.step(*x, 0.0, p.force_max, 0.0, 0.0, 0.0, P)
    assert x[2] == p.v_max
    x = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    for _ in range(100):
        x = cm.step(*x, 0.0, -p.force_max, 0.0, 0.0, 0.0, P)
    assert x[2] == p.v_min
    # The controller's outputs are saturated whatever the gains and the error.
    none = np.full((1, 1), -1, np.int8)
    z = np.zeros((1, 1))
    for k1 in (0.1, 10.0, 1e6):
        for goal in ((100.0, 50.0), (-100.0, 0.0), (0.0, -3.0)):
            delta, up = cm.control(0.0, 0.0, 0.5, 0.0, goal[0], goal[1], k1, k1, 0.0, 0.0, none, z, z, z, z, z, z, z, 0, P)
            assert abs(delta) <= p.delta_max and abs(up) <= p.force_max
    delta, up = cm.control(0.0, 0.0, 0.5, 0.0, 0.0, 50.0, 1e3, 1e3, 0.0, 0.0, none, z, z, z, z, z, z, z, 0, P)
    assert delta == p.delta_max  # goal to the left, saturated
    delta, up = cm.control(0.0, 0.0, 0.5, 0.0, 50.0, 0.0, 1e3, 1e3, 0.0, 0.0, none, z, z, z, z, z, z, z, 0, P)
    assert up == p.force_max


def test_wheel_force_noise_is_standard_gaussian_scaled_and_counter_based():
    P = CarTask().P
    key = cm.noise_key(np.uint64(12345))
    draws = np.array([cm.wheel_noise(key, k, P) for k in range(20000)])
    std = np.asarray(CarParams().noise_force)
    assert np.all(np.abs(draws.mean(axis=0)) < 4 * std / math.sqrt(len(draws)))
    np.testing.assert_allclose(draws.std(axis=0), std, rtol=0.03)
    # Gaussian in shape, not only in its first two moments (the polar method's tail and its fallback).
    for k in range(3):
        assert kstest(draws[:, k] / std[k], "norm").pvalue > 1e-3
    assert abs(np.corrcoef(draws.T)[0, 1]) < 0.03 and abs(np.corrcoef(draws[:-1, 0], draws[1:, 0])[0, 1]) < 0.03
    # Step k's noise is a function of (seed, k) alone.
    assert cm.wheel_noise(key, 777, P) == tuple(draws[777])
    assert cm.wheel_noise(cm.noise_key(np.uint64(12346)), 777, P) != tuple(draws[777])


def test_step_batch_is_the_scalar_step_row_by_row():
    P = CarTask().P
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.normal(size=(50, 2)), rng.uniform(0, 3, 50), rng.normal(size=50), rng.normal(size=50) * 0.3,
                         rng.normal(size=50) * 0.05])
    u = np.column_stack([rng.uniform(-0.4, 0.4, 50), rng.uniform(-7, 7, 50)])
    w = rng.normal(size=(50, 3))
    out = cm.step_batch(x, u, w, P)
    for b in range(50):
        assert tuple(out[b]) == cm.step(*x[b], *u[b], *w[b], P)
