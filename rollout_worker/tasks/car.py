"""The car with side slip (paper IV-D) as a Task: contexts, the compiled rollout kernel, fcl, costs.

Physics: CommonRoad single-track model (linear tires with load transfer), F1TENTH-scale parameters,
rear drive force and steering angle as inputs, blended to the kinematic model at low speed, Gaussian
wheel-force noise. Controller: backstepping on the paper's simplified model plus gyroscopic obstacle
avoidance, gains xi = (k1, k2, ko, kd), used as |xi|. Every choice is listed in docs/vehicles.md.

    task = CarTask()                        # or make_task({"name": "car", "version": 1, "params": {...}})
    res = task.simulate(gains (B, 4), seeds (B,) uint64, trajectories=False)
    res.costs (B,) in [0, b], res.collided (B,) bool, res.trajectories (B, n_steps+1, 6) or None
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from . import car_model as cm
from .base import SimResult, Task
from .collision import Shape, collide, rotation_z
from .contexts import BOX, CYLINDER, STATIC_SET_NAMES, Context, ContextBatch, ObstacleBatch, ObstacleSampler, \
    ObstacleSet, generators, rejection_sample, rejection_sample_streams, seeded_states, static_obstacle_set
from .streams import frozen

STATE_NAMES = ("px", "py", "v", "psi", "psidot", "beta")


@dataclass(frozen=True)
class CarParams:
    """Everything the car simulation depends on; the spec carries all of it (no hidden defaults)."""

    # Vehicle: F1TENTH in CommonRoad's ST parametrisation (FOUND, ../shared/reference/vehicles.md).
    mass: float = 3.74                  # m, kg
    inertia_z: float = 0.04712          # Iz, kg m^2
    lf: float = 0.15875                 # CoG to front axle, m
    lr: float = 0.17145                 # CoG to rear axle, m
    cg_height: float = 0.074            # h, CoG height for load transfer, m
    cs_front: float = 4.718             # C_Sf, cornering stiffness per unit load, 1/rad
    cs_rear: float = 5.4562             # C_Sr, 1/rad
    friction: float = 1.0489            # mu
    gravity: float = 9.81               # g, m/s^2
    delta_max: float = 0.4189           # |delta| <= delta_max, rad
    force_max: float = 7.5              # |u_p| <= force_max, N (CHOICE: 2 m/s^2 at full force)
    v_min: float = -1.0                 # reverse limit, m/s (CHOICE: reverse is kinematic, a slow manoeuvre)
    v_max: float = 4.0                  # m/s (CHOICE)
    v_blend: tuple[float, float] = (0.2, 0.5)  # kinematic below v_blend[0], dynamic above v_blend[1], m/s
    kinematic_tau: float = 0.02         # relaxation of (psidot, beta) to the kinematic values, s
    body_half: tuple[float, float, float] = (0.29, 0.155, 0.1)  # car box half length, width, height, m (centred at the CoG)
    # Noise: std of Gaussian forces on the wheels, held over each step (N): rear drive, front / rear lateral.
    noise_force: tuple[float, float, float] = (1.0, 2.0, 2.0)
    # Controller numerics.
    eps_v2: float = 0.01                # floor of v^2 when turning a lateral acceleration into steering
    d_min: float = 0.05                 # floor of the obstacle distance in ko / d, m
    # Scenario.
    horizon: float = 10.0               # s
    dt: float = 0.02                    # s (control and integration step)
    goal: tuple[float, float] = (10.0, 0.0)  # m
    goal_heading: float = 0.0           # rad, only used when qf weights psi
    n_obstacles: int = 10               # per context (random sets)
    obstacle_set: str = "random"        # "random", or a named static set (contexts.STATIC_SET_NAMES)
    obstacle_region: tuple[float, float, float, float] = (2.0, 8.5, -3.0, 3.0)  # x_lo, x_hi, y_lo, y_hi of obstacle centres, m
    box_fraction: float = 0.5           # probability that an obstacle is a box (else a disc)
    disc_radius: tuple[float, float] = (0.2, 0.5)  # m
    box_half_extent: tuple[float, float] = (0.15, 0.4)  # each of hx, hy, m
    goal_clearance: float = 0.8         # obstacle bounding circles keep this far from the goal, m
    start_region: tuple[float, float, float, float] = (0.0, 2.5, -2.5, 2.5)  # x_lo, x_hi, y_lo, y_hi, m
    start_heading_spread: float = 0.8   # heading uniform within +- this of the direction to the goal, rad
    start_speed: tuple[float, float] = (0.0, 1.0)  # m/s
    start_clearance: float = 0.2        # extra margin between the car's and obstacles' bounding circles, m
    # Cost (paper IV-A).
    r_input: tuple[float, float] = (0.1, 0.01)  # R = diag for (delta, u_p)
    qf: tuple[float, float, float, float, float, float] = (1.0, 1.0, 0.5, 0.0, 0.0, 0.0)  # Qf = diag over (px, py, v, psi, psidot, beta)
    cost_bound: float = 20.0            # b; collided rollouts cost b, all costs saturate at b

    def __post_init__(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(msg)

        for name in ("mass", "inertia_z", "lf", "lr", "cg_height", "cs_front", "cs_rear", "friction", "gravity",
                     "delta_max", "force_max", "v_max", "kinematic_tau", "eps_v2", "d_min", "horizon", "dt",
                     "cost_bound"):
            need(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        need(self.delta_max < 1.5, f"delta_max must be < 1.5 rad, got {self.delta_max}")
        need(0 < self.v_blend[0] < self.v_blend[1], f"v_blend must be 0 < lo < hi, got {self.v_blend}")
        need(-self.v_max <= self.v_min <= 0, f"v_min must be in [-v_max, 0], got {self.v_min}")
        need(self.v_max > self.v_blend[1], f"v_max must exceed v_blend[1], got {self.v_max}")
        amax = self.force_max / self.mass
        need(amax * self.cg_height < self.gravity * min(self.lf, self.lr),
             f"force_max {self.force_max} N would unload an axle (a h >= g min(lf, lr))")
        need(all(s > 0 for s in self.body_half), f"body_half must be > 0, got {self.body_half}")
        need(all(s >= 0 for s in self.noise_force), f"noise_force must be >= 0, got {self.noise_force}")
        need(self.dt <= 0.1, f"dt must be <= 0.1 s, got {self.dt}")
        steps = self.horizon / self.dt
        need(abs(steps - round(steps)) < 1e-9 * max(1.0, steps) and 1 <= round(steps) <= 100_000,
             f"horizon / dt must be a whole number of steps in [1, 100000], got {steps}")
        need(0 <= self.n_obstacles <= 64, f"n_obstacles must be in [0, 64], got {self.n_obstacles}")
        need(self.obstacle_set == "random" or self.obstacle_set in STATIC_SET_NAMES,
             f"obstacle_set must be 'random' or one of {list(STATIC_SET_NAMES)}, got {self.obstacle_set!r}")
        for name in ("obstacle_region", "start_region"):
            x0, x1, y0, y1 = getattr(self, name)
            need(x0 <= x1 and y0 <= y1, f"{name} must be (x_lo <= x_hi, y_lo <= y_hi), got {getattr(self, name)}")
        need(0 <= self.box_fraction <= 1, f"box_fraction must be in [0, 1], got {self.box_fraction}")
        for name in ("disc_radius", "box_half_extent", "start_speed"):
            lo, hi = getattr(self, name)
            need(0 <= lo <= hi, f"{name} must be 0 <= lo <= hi, got {getattr(self, name)}")
        need(self.disc_radius[0] > 0 and self.box_half_extent[0] > 0, "obstacle sizes must be > 0")
        need(self.start_speed[1] <= self.v_max, f"start_speed must not exceed v_max, got {self.start_speed}")
        need(self.goal_clearance >= 0 and self.start_clearance >= 0, "clearances must be >= 0")
        need(0 <= self.start_heading_spread <= math.pi, f"start_heading_spread must be in [0, pi], got {self.start_heading_spread}")
        need(all(r >= 0 for r in self.r_input) and all(q >= 0 for q in self.qf), "r_input and qf must be >= 0")


class CarTask(Task):
    """The car with side slip among random disc and box obstacles; gains xi = (k1, k2, ko, kd)."""

    name = "car"
    version = 1
    gain_names = ("k1", "k2", "ko", "kd")
    Params = CarParams
    description = "the car with side slip among random discs and boxes (paper, section IV-A)"
    # The paper does not say where its runs stopped: the default policy starts at 17.4 (M = 300) and
    # PROPS reaches 4.5 in about 50 iterations, well under two minutes on 2 cores (README "Choices").
    default_bound_threshold = 4.5
    position_axes = (0, 1)  # trajectory columns of the position (figures)

    def __init__(self, params: CarParams | None = None) -> None:
        super().__init__(params)
        p = self.params
        hl, hw, hz = p.body_half
        self.body = Shape(BOX, (hl, hw, hz))
        self._n_steps = int(round(p.horizon / p.dt))
        self._static = None if p.obstacle_set == "random" else static_obstacle_set(p.obstacle_set)
        self._sampler = ObstacleSampler(
            region_lo=(p.obstacle_region[0], p.obstacle_region[2], 0.0),
            region_hi=(p.obstacle_region[1], p.obstacle_region[3], 0.0),
            kinds=(CYLINDER, BOX), kind_probs=(1.0 - p.box_fraction, p.box_fraction),
            radius=p.disc_radius, half_extent=p.box_half_extent, half_height=(0.5, 0.5), random_yaw=True,
        )
        P = np.zeros(cm.N_P)
        P[cm.M], P[cm.IZ], P[cm.LF], P[cm.LR], P[cm.H] = p.mass, p.inertia_z, p.lf, p.lr, p.cg_height
        P[cm.CSF], P[cm.CSR], P[cm.MU], P[cm.G] = p.cs_front, p.cs_rear, p.friction, p.gravity
        P[cm.DMAX], P[cm.UPMAX], P[cm.VMIN], P[cm.VMAX] = p.delta_max, p.force_max, p.v_min, p.v_max
        P[cm.VLO], P[cm.VHI], P[cm.TAU] = p.v_blend[0], p.v_blend[1], p.kinematic_tau
        P[cm.SXR], P[cm.SYF], P[cm.SYR] = p.noise_force
        P[cm.DT], P[cm.HL], P[cm.HW] = p.dt, hl, hw
        P[cm.EPSV2], P[cm.DMIN], P[cm.RD], P[cm.RF] = p.eps_v2, p.d_min, p.r_input[0], p.r_input[1]
        P[cm.BODYR], P[cm.MARGIN] = math.hypot(hl, hw), 1e-3
        # A tuple, not an array: numba passes it by value, so the inlined helpers cost no reference
        # counting per call (an array argument costs two atomic operations per inlined use).
        self.P = tuple(float(v) for v in P)

    # -- the contract ---------------------------------------------------------------------------
    @property
    def cost_bound(self) -> float:
        return self.params.cost_bound

    @property
    def n_steps(self) -> int:
        return self._n_steps

    def default_policy(self):
        """mu_0, sigma_0: goal-seeking with weak, short-sighted avoidance. About 73% of its rollouts
        collide on random contexts (the paper's iteration 1: 75.7%); gains near (0.72, 0.75, 7.0, 8.1)
        collide in about 6% (1000 contexts), so learning has somewhere to get (docs/vehicles.md)."""
        return np.array([0.5, 1.0, 1.0, 2.0]), np.array([0.3, 0.5, 1.0, 1.5])

    GAIN_MAX = 1e6  # beyond this every input saturates anyway; the cap keeps k1 * k2 finite

    @staticmethod
    def controller_gains(xi: np.ndarray) -> np.ndarray:
        """The map from sampled xi (recorded unchanged) to the controller's valid gains: min(|xi|, 1e6)."""
        return np.minimum(np.abs(np.asarray(xi, dtype=np.float64)), CarTask.GAIN_MAX)

    def with_static_obstacles(self, name: str = "car-fig2") -> "CarTask":
        """The same task on a named static obstacle set (figures); starts stay random per seed."""
        return CarTask(dataclasses.replace(self.params, obstacle_set=name))

    # -- contexts ------------------------------------------------------------------------------
    def contexts(self, seeds) -> ContextBatch:
        """Start states (B, 6), goals (B, 3), obstacles: row b a pure function of seeds[b] alone
        (np.random.default_rng(seeds[b]): obstacles first, then the start, by rejection sampling).
        Drawn in compiled code (contexts.py, streams.py), bit for bit contexts_reference."""
        p = self.params
        seeds = np.asarray(seeds, dtype=np.uint64).reshape(-1)
        b = len(seeds)
        states = seeded_states(seeds)
        goal = np.array([p.goal[0], p.goal[1], 0.0])
        sure = np.ones(b, dtype=bool)
        if self._static is not None:
            obstacles = ObstacleBatch.repeat(self._static, b)
        else:
            obstacles, sure = self._sampler.sample_streams(states, p.n_obstacles, goal[None], (p.goal_clearance,), planar=True)
        start = np.zeros((0, 6))
        if b:
            x0, x1, y0, y1 = p.start_region
            u, sure_start = rejection_sample_streams(states, (x0, y0), (x1 - x0, y1 - y0), obstacles.center,
                                                     self._start_reach(obstacles), 4)
            start = self._propose_starts(u)
            sure &= sure_start
        if not sure.all():  # a clearance test too close to call in compiled code: the reference decides
            rows = np.flatnonzero(~sure)
            ref = self.contexts_reference(seeds[rows])
            start[rows] = ref.start
            if self._static is None:
                for name in ("kind", "center", "size", "yaw"):
                    getattr(obstacles, name)[rows] = getattr(ref.obstacles, name)
                obstacles = ObstacleBatch(obstacles.kind, obstacles.center, obstacles.size, obstacles.yaw)  # no stale radii
        return ContextBatch(start=start, goal=np.broadcast_to(goal, (b, 3)), obstacles=obstacles)

    def _start_reach(self, obstacles: ObstacleBatch) -> np.ndarray:
        """(B, K): how far a start's centre must stay from each obstacle's: the car's bounding circle, the
        clearance and the obstacle's bounding circle (conservative, so an accepted start is
        collision-free for the exact shapes)."""
        p = self.params
        return math.hypot(p.body_half[0], p.body_half[1]) + p.start_clearance + obstacles.planar_radius

    def contexts_reference(self, seeds) -> ContextBatch:
        """contexts() through numpy Generators (the definition the compiled draws reproduce; tests
        compare both, and contexts() falls back on it for a row it cannot decide exactly)."""
        p = self.params
        rngs = generators(seeds)
        b = len(rngs)
        goal = np.array([p.goal[0], p.goal[1], 0.0])
        if self._static is not None:
            obstacles = ObstacleBatch.repeat(self._static, b)
        else:
            obstacles = self._sampler.sample_batch(rngs, p.n_obstacles, goal[None], (p.goal_clearance,), planar=True)
        reach = self._start_reach(obstacles)  # (B, K)

        def accept(c: np.ndarray, rows: np.ndarray) -> np.ndarray:
            # Car bounding circle + clearance vs obstacle bounding circles: conservative, so an
            # accepted start is collision-free for the exact shapes.
            oc = obstacles.center[rows]
            d2 = (c[:, :, None, 0] - oc[:, None, :, 0]) ** 2 + (c[:, :, None, 1] - oc[:, None, :, 1]) ** 2
            return np.all(d2 > reach[rows][:, None, :] ** 2, axis=2)

        start = rejection_sample(rngs, self._propose_starts, accept, 4) if b else np.zeros((0, 6))
        return ContextBatch(start=start, goal=np.broadcast_to(goal, (b, 3)), obstacles=obstacles)

    def context(self, seed: int) -> Context:
        """The context of one seed: exactly row 0 of contexts([seed])."""
        return self.contexts([seed])[0]

    def _propose_starts(self, u: np.ndarray) -> np.ndarray:
        """Candidate start states (..., 6) from uniforms u (..., 4): uniform in the start region,
        heading towards the goal +- start_heading_spread, speed uniform, no yaw rate or slip."""
        p = self.params
        x0, x1, y0, y1 = p.start_region
        s0, s1 = p.start_speed
        c = np.zeros(u.shape[:-1] + (6,))
        c[..., 0] = x0 + (x1 - x0) * u[..., 0]
        c[..., 1] = y0 + (y1 - y0) * u[..., 1]
        c[..., 2] = s0 + (s1 - s0) * u[..., 3]
        c[..., 3] = np.arctan2(p.goal[1] - c[..., 1], p.goal[0] - c[..., 0]) + p.start_heading_spread * (2.0 * u[..., 2] - 1.0)
        return c

    # -- simulation ----------------------------------------------------------------------------
    def compile_parts(self):
        """The rollout kernel (on contexts drawn by the numpy reference, which compiles nothing) and
        the contexts' kernels: about 3 s and 2 s to compile on this project's machine, side by side."""
        seeds = np.zeros(1, dtype=np.uint64)
        mu = np.asarray(self.default_policy()[0], dtype=np.float64)[None, :]
        return (("rollouts", lambda: self.simulate(mu, seeds, contexts=self.contexts_reference(seeds))),
                ("contexts", lambda: self.contexts(seeds)))

    def prepare(self, seeds) -> ContextBatch:
        """The seeded contexts (start, goal, obstacles): the seed-only part of a rollout worth doing ahead."""
        return self.contexts(np.asarray(seeds, dtype=np.uint64))

    def simulate(self, gains, seeds, *, trajectories: bool = False, contexts: ContextBatch | None = None,
                 prepared: ContextBatch | None = None) -> SimResult:
        """gains (B, 4) as sampled, seeds (B,) uint64 -> SimResult. The seed gives the context and the
        noise; `contexts` (tests, hand-built scenes) replaces the seeded contexts, the seed still the
        noise; `prepared` is prepare(seeds), the seeded contexts computed ahead."""
        gains, seeds = self.check_inputs(gains, seeds)
        if contexts is None:
            contexts = prepared
        ctxs = self.contexts(seeds) if contexts is None else contexts
        if len(ctxs) != len(seeds):
            raise ValueError(f"car: {len(seeds)} seeds but {len(ctxs)} contexts")
        res, _ = self._run(gains, seeds, ctxs, trajectories)
        return res

    def _run(self, gains, seeds, ctxs: ContextBatch, trajectories: bool, stats: dict | None = None):
        p, P, n = self.params, self.P, self._n_steps
        b = gains.shape[0]
        ob = ctxs.obstacles
        if ob.max_count == 0:  # the kernel wants K >= 1: one padding slot
            ob = ObstacleBatch(np.full((b, 1), -1, np.int8), np.zeros((b, 1, 3)), np.ones((b, 1, 3)), np.zeros((b, 1)))
        # Planar kernel codes: 1 = box footprint, 0 = disc footprint (cylinders, spheres), -1 = padding.
        okind = np.where(ob.kind == BOX, 1, np.where(ob.kind < 0, -1, 0)).astype(np.int8)
        cx, cy = np.ascontiguousarray(ob.center[..., 0]), np.ascontiguousarray(ob.center[..., 1])
        hx, hy = np.ascontiguousarray(ob.size[..., 0]), np.ascontiguousarray(ob.size[..., 1])
        yaw = np.ascontiguousarray(ob.yaw)
        ocos, osin = np.cos(yaw), np.sin(yaw)
        orad = np.where(okind == 1, np.hypot(hx, hy), hx)
        x = np.array(ctxs.start, dtype=np.float64).reshape(b, 6)
        goal = np.ascontiguousarray(ctxs.goal[:, :2], dtype=np.float64).reshape(b, 2)
        k = np.zeros(b, dtype=np.int64)
        status = np.full(b, cm.RUNNING, dtype=np.int8)
        skip = np.zeros(b, dtype=np.bool_)
        cost_u = np.zeros(b)
        keys = np.array([cm.noise_key(np.uint64(s)) for s in seeds], dtype=np.uint64)
        cand = np.zeros(okind.shape, dtype=np.bool_)
        traj = np.empty((b, n + 1, 6)) if trajectories else np.empty((1, 1, 6))
        if trajectories:
            traj[:, 0] = x
        kg = self.controller_gains(gains)
        kg, goal, okind, cx, cy, hx, hy, ocos, osin, orad, keys = frozen(kg, goal, okind, cx, cy, hx, hy, ocos, osin, orad, keys)
        collided = np.zeros(b, dtype=bool)
        while cm.run_rollouts(x, k, status, skip, cost_u, kg, goal, okind, cx, cy, hx, hy, ocos, osin, orad,
                              keys, P, n, traj, trajectories, cand):
            for i in np.flatnonzero(status == cm.PENDING):
                idx = np.flatnonzero(cand[i])
                cand[i] = False
                pos = np.array([x[i, 0], x[i, 1], 0.0])
                row = ObstacleSet.unchecked(ob.kind[i], ob.center[i], ob.size[i], ob.yaw[i])  # padded: same indices as cand
                if collide(self.body, pos, rotation_z(x[i, 3]), row, idx, stats):
                    status[i] = cm.COLLIDED
                    collided[i] = True
                else:
                    status[i] = cm.RUNNING
                    skip[i] = True
        if trajectories:
            for i in np.flatnonzero(collided):  # a collision ends the rollout: the state stays frozen
                traj[i, k[i] + 1:] = x[i]
        costs = cost_u + self.terminal_cost(x, goal)
        # Saturate at b; a collision costs b. (Non-finite cannot arise from finite gains with the cap
        # above, but the bound must never see it: it would count as b too.)
        costs = np.where(collided | ~np.isfinite(costs), p.cost_bound, np.minimum(costs, p.cost_bound))
        return SimResult(costs=costs, collided=collided, trajectories=traj if trajectories else None), k

    def terminal_cost(self, x: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """1/2 ||x_N - x_f||_Qf^2 with x_f = (goal, 0 speed, goal_heading, 0, 0); x (B, 6), goal (B, 2)."""
        p = self.params
        e = x - np.concatenate([goal, np.zeros((len(x), 4))], axis=1)
        e[:, 3] = np.angle(np.exp(1j * (x[:, 3] - p.goal_heading)))
        return 0.5 * np.sum(np.asarray(p.qf) * e * e, axis=1)


__all__ = ["CarTask", "CarParams", "STATE_NAMES"]
