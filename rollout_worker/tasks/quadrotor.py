"""The quadrotor scenario (paper IV-E): fly from a random start to a static goal through random 3D obstacles.

Model and controller live in quadrotor_model.py (pure numba kernels); this module is the task:
its spec (QuadrotorParams), contexts (pure functions of a seed), the fcl narrow phase, and costs.

Gains xi (9,) = (kp_x, kp_y, kp_z, kv_x, kv_y, kv_z, k1, k2, ko): position and velocity gains of the
outer loop, the two backstepping gains of the thrust-vector levels, and the gyroscopic obstacle gain.
The controller uses clip(|xi|, GAIN_LO, GAIN_HI) (see quadrotor_model.map_gains); xi itself is what
the policy sampled and is never altered.

Cost (paper IV-A), per rollout:
    J = 1/2 sum_k (r_thrust (u_k - m g0)^2 + r_torque |tau_k|^2) dt
      + 1/2 (qf_position |p_N - p_f|^2 + qf_velocity |v_N|^2)
saturated at b = cost_bound. The thrust is measured from hover so that hovering at the goal costs
nothing; attitude, rates and the thrust states carry no terminal weight (x_f fixes p and v only).
Collision: the rollout ends at the first state in contact (state frozen there, trajectory padded
with it) and its cost is b, the worst cost the bound allows; `collided` flags it (the paper's
safety cost 1{collision}). A rollout that starts in contact cannot happen: starts are
rejection-sampled clear.

Contact: the body is a flat cylinder (radius = arm, height body_height, axis = body e3) tested
exactly by fcl against the context's spheres, yaw-rotated boxes and vertical cylinders
(collision.collide); a numba broad phase (the exact signed distance of the body centre to each
obstacle against the body's bounding-sphere radius) calls fcl only where contact is possible.
The floor z = floor_z is a half-space tested exactly and analytically in the kernel.

Randomness: the context of seed s (obstacles, then start) comes from np.random.default_rng(s) alone,
the force noise (T, 3) from np.random.default_rng([s, NOISE_STREAM]); a row of simulate() depends on
(gains[b], seeds[b]) only, bit for bit, whatever the batch. Both are drawn in compiled code that
reproduces those Generators' numbers exactly (streams.py; make_contexts_reference and force_noise
are the Generator-based definitions, compared in tests/test_contexts_compiled.py).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from . import quadrotor_model as qm
from .base import SimResult, Task
from .collision import Shape, collide, rotation_z
from .contexts import BOX, CYLINDER, NONE, SPHERE, Context, ContextBatch, ObstacleBatch, ObstacleSampler, ObstacleSet, \
    bounding_radius, first_integers, generators, rejection_sample, rejection_sample_streams, seeded_states
from .streams import standard_normals

STATIC_SET_NAME = "quadrotor-fig4"  # the named static obstacle set for figures (paper Fig. 4)
NOISE_STREAM = 0x51  # second entropy word of the noise generator (the context uses the seed alone)

STATE_FIELDS = (
    "px", "py", "pz", "vx", "vy", "vz",
    "r00", "r01", "r02", "r10", "r11", "r12", "r20", "r21", "r22",
    "wx", "wy", "wz", "u", "u_dot",
)
"""Layout of a state row (and of trajectories[..., :]): R row-major, w in the body frame."""


@dataclass(frozen=True)
class QuadrotorParams:
    """Everything that determines a quadrotor rollout; the spec the coordinator publishes."""

    # rigid body (gcop Qrotor)
    mass: float = 0.5                                     # m [kg]
    inertia: tuple[float, float, float] = (2.32e-3, 2.32e-3, 4.41e-3)  # J = diag [kg m^2], body principal moments
    arm: float = 0.171                                    # centre-to-rotor [m]; radius of the collision body
    body_height: float = 0.05                             # thickness of the flat-cylinder collision body [m]
    gravity: float = 9.81                                 # g0 [m/s^2], world z up
    # input bounds
    thrust_min: float = 0.5                               # u >= thrust_min [N] (rotors cannot push down)
    thrust_max: float = 15.0                              # u <= thrust_max [N] (~3x hover)
    torque_max_xy: float = 0.5                            # |tau_x|, |tau_y| <= [N m] (~ arm x 3 N rotor difference)
    torque_max_z: float = 0.1                             # |tau_z| <= [N m] (rotor drag torque is weak)
    # process noise (paper: Gaussian random external force)
    force_noise: float = 1.0                              # std of each world component [N], redrawn every step
    # fixed (untuned) parts of the controller
    yaw_kp: float = 4.0                                   # heading PD on body w'_3 [1/s^2]
    yaw_kd: float = 4.0                                   # [1/s]
    detect_radius: float = 2.0                            # r_det: clearance below which an obstacle bends the path [m]
    min_clearance: float = 0.05                           # floor on the clearance in the 1/d law [m]
    # horizon
    dt: float = 0.01                                      # integration step [s]
    horizon: float = 15.0                                 # rollout duration [s]; T = round(horizon / dt) steps
    # scenario (contexts)
    goal: tuple[float, float, float] = (10.0, 0.0, 2.0)  # p_f [m], static
    start_lo: tuple[float, float, float] = (-1.0, -2.0, 1.0)  # start positions uniform in [start_lo, start_hi] [m]
    start_hi: tuple[float, float, float] = (1.0, 2.0, 3.0)
    start_speed: float = 0.5                              # each start velocity component uniform in +-[m/s]
    start_yaw: float = 0.5                                # start heading uniform in +- [rad], level attitude
    start_clearance: float = 0.3                          # start body bounding sphere clear of obstacles' by [m]
    goal_clearance: float = 1.0                           # obstacles' bounding spheres clear of the goal by [m]
    obstacle_set: str = "random"                          # "random", or the named static set "quadrotor-fig4"
    obstacles_min: int = 6                                # obstacle count uniform in [min, max] (random sets)
    obstacles_max: int = 12
    obstacle_lo: tuple[float, float, float] = (2.5, -3.0, 0.5)  # obstacle centres uniform in [lo, hi] [m]
    obstacle_hi: tuple[float, float, float] = (7.5, 3.0, 3.5)
    shape_probs: tuple[float, float, float] = (0.4, 0.3, 0.3)  # P(sphere), P(box), P(cylinder)
    radius_range: tuple[float, float] = (0.3, 0.7)  # sphere and cylinder radius [m]
    half_extent_range: tuple[float, float] = (0.2, 0.5)  # box half extents in x, y [m]
    half_height_range: tuple[float, float] = (0.2, 0.8)  # box and cylinder half heights [m]
    floor_z: float = 0.0                                  # the floor is an obstacle
    # cost (paper IV-A)
    r_thrust: float = 0.1                                 # R on (u - m g0) [1/N^2 s]
    r_torque: float = 10.0                                # R on tau [1/(N m)^2 s]
    qf_position: float = 4.0                              # Qf on p_N - p_f [1/m^2]
    qf_velocity: float = 0.1                              # Qf on v_N [s^2/m^2]
    cost_bound: float = 50.0                              # b; also the cost of a collision

    def __post_init__(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(msg)

        for name in ("mass", "arm", "body_height", "gravity", "dt", "horizon", "detect_radius", "min_clearance",
                     "cost_bound", "thrust_max", "torque_max_xy", "torque_max_z", "qf_position"):
            need(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("force_noise", "yaw_kp", "yaw_kd", "start_speed", "start_yaw", "start_clearance",
                     "goal_clearance", "r_thrust", "r_torque", "qf_velocity"):
            need(getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("inertia", "goal", "start_lo", "start_hi", "obstacle_lo", "obstacle_hi", "shape_probs",
                     "radius_range", "half_extent_range", "half_height_range"):
            v = getattr(self, name)
            need(isinstance(v, tuple) and all(np.isfinite(x) for x in v), f"{name} must be a tuple of finite numbers")
        need(len(self.inertia) == 3 and min(self.inertia) > 0, f"inertia must be 3 values > 0, got {self.inertia}")
        need(0 < self.thrust_min < self.mass * self.gravity < self.thrust_max,
             f"need 0 < thrust_min < m g0 = {self.mass * self.gravity:.3f} N < thrust_max, "
             f"got thrust_min={self.thrust_min}, thrust_max={self.thrust_max}")
        need(self.dt <= 0.05, f"dt must be <= 0.05 s (explicit integration of the inner loops), got {self.dt}")
        steps = self.horizon / self.dt
        need(abs(steps - round(steps)) < 1e-9 * max(1.0, steps), f"horizon / dt must be an integer, got {steps}")
        need(1 <= round(steps) <= 100_000, f"horizon / dt must be in [1, 100000] steps, got {steps}")
        need(self.detect_radius > self.min_clearance, "detect_radius must exceed min_clearance")
        for lo, hi in (("start_lo", "start_hi"), ("obstacle_lo", "obstacle_hi")):
            a, b = getattr(self, lo), getattr(self, hi)
            need(len(a) == 3 and len(b) == 3 and all(x <= y for x, y in zip(a, b)), f"need {lo} <= {hi}, 3 values each")
        need(len(self.goal) == 3, "goal must have 3 values")
        need(self.start_lo[2] > self.floor_z + np.hypot(self.arm, self.body_height / 2),
             "start_lo z must put the body above the floor")
        need(self.goal[2] > self.floor_z + np.hypot(self.arm, self.body_height / 2), "the goal must be above the floor")
        need(self.obstacle_set in ("random", STATIC_SET_NAME),
             f"obstacle_set must be 'random' or {STATIC_SET_NAME!r}, got {self.obstacle_set!r}")
        need(0 <= self.obstacles_min <= self.obstacles_max <= 64, "need 0 <= obstacles_min <= obstacles_max <= 64")
        need(len(self.shape_probs) == 3 and min(self.shape_probs) >= 0 and sum(self.shape_probs) > 0,
             "shape_probs must be 3 values >= 0 with a positive sum")
        for name in ("radius_range", "half_extent_range", "half_height_range"):
            r = getattr(self, name)
            need(len(r) == 2 and 0 < r[0] <= r[1], f"{name} must be (lo, hi) with 0 < lo <= hi, got {r}")

    @property
    def n_steps(self) -> int:
        return int(round(self.horizon / self.dt))

    @property
    def bounding_radius(self) -> float:
        """Radius of the body's bounding sphere (broad phase)."""
        return float(np.hypot(self.arm, 0.5 * self.body_height))


def constants(p: QuadrotorParams) -> np.ndarray:
    """The kernel's constants vector (quadrotor_model.C_*) for params p."""
    c = np.zeros(qm.NC)
    c[qm.C_M] = p.mass
    c[qm.C_J1], c[qm.C_J2], c[qm.C_J3] = p.inertia
    c[qm.C_G0], c[qm.C_DT] = p.gravity, p.dt
    c[qm.C_UMIN], c[qm.C_UMAX] = p.thrust_min, p.thrust_max
    c[qm.C_TXY], c[qm.C_TZ] = p.torque_max_xy, p.torque_max_z
    c[qm.C_KYAW], c[qm.C_KYAWD] = p.yaw_kp, p.yaw_kd
    c[qm.C_RDET], c[qm.C_DMIN] = p.detect_radius, p.min_clearance
    c[qm.C_GX:qm.C_GZ + 1] = p.goal
    c[qm.C_RBODY], c[qm.C_HBODY], c[qm.C_RBOUND] = p.arm, p.body_height, p.bounding_radius
    c[qm.C_FLOOR] = p.floor_z
    c[qm.C_RU], c[qm.C_RTAU] = p.r_thrust, p.r_torque
    c[qm.C_QP], c[qm.C_QV] = p.qf_position, p.qf_velocity
    return c


def hover_state(p: QuadrotorParams, position, velocity=(0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """(20,) a level state at `position` with thrust at hover (u = m g0, u' = 0)."""
    x = np.zeros(qm.NX)
    x[qm.IP:qm.IP + 3] = position
    x[qm.IV:qm.IV + 3] = velocity
    x[qm.IR:qm.IR + 9] = rotation_z(yaw).ravel()
    x[qm.IU] = p.mass * p.gravity
    return x


def pack_obstacles(obstacles) -> tuple[np.ndarray, np.ndarray]:
    """Kernel obstacle rows (B, Kmax, 17) and counts (B,) from an ObstacleBatch or a list of ObstacleSets.

    Each row's real obstacles come first in their batch order (padding NONE dropped), so kernel index
    j is index j of obstacles[b] as ObstacleBatch.__getitem__ gives it."""
    ob = obstacles if isinstance(obstacles, ObstacleBatch) else ObstacleBatch.stack(list(obstacles))
    B, K = ob.kind.shape if ob.kind.ndim == 2 else (len(ob), 0)
    valid = ob.kind != NONE
    order = np.argsort(~valid, axis=1, kind="stable")  # real ones first, order kept
    take = lambda a: np.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)  # noqa: E731
    kind, center, size, yaw, valid = take(ob.kind), take(ob.center), take(ob.size), take(ob.yaw), take(valid)
    rows = np.zeros((B, max(K, 1), qm.OBS_W))
    rows[..., 4:13] = np.eye(3).ravel()
    rows[:, :K, 0] = kind
    rows[:, :K, 1:4] = center
    rows[:, :K, 13:16] = size
    rows[:, :K, 16] = bounding_radius(kind, size)
    # only boxes are rotated (yaw about world z), as in collision.collide
    rot = np.where((kind == BOX)[..., None, None], rotation_z(yaw), np.eye(3))
    rows[:, :K, 4:13] = rot.reshape(B, K, 9)
    return rows, valid.sum(axis=1).astype(np.int64)


def sampler(p: QuadrotorParams) -> ObstacleSampler:
    return ObstacleSampler(
        region_lo=p.obstacle_lo, region_hi=p.obstacle_hi,
        kinds=(SPHERE, BOX, CYLINDER), kind_probs=p.shape_probs,
        radius=p.radius_range, half_extent=p.half_extent_range, half_height=p.half_height_range,
        random_yaw=True,
    )


def make_contexts(p: QuadrotorParams, seeds) -> ContextBatch:
    """Row b from np.random.default_rng(seeds[b]) alone: the obstacle count, the obstacles (clear of
    the goal; or the static set), then a start rejection-sampled clear of them. Start (B, 20) is a
    full state (STATE_FIELDS), level, hovering thrust, random position, velocity and heading.
    Drawn in compiled code (contexts.py, streams.py), bit for bit make_contexts_reference."""
    seeds = np.asarray(seeds, dtype=np.uint64).reshape(-1)
    b = len(seeds)
    states = seeded_states(seeds)
    goal = np.asarray(p.goal, dtype=np.float64)
    sure = np.ones(b, dtype=bool)
    if p.obstacle_set == STATIC_SET_NAME:
        obstacles = ObstacleBatch.repeat(static_obstacle_set(), b)
    else:
        counts = first_integers(states, p.obstacles_min, p.obstacles_max)
        full, sure = sampler(p).sample_streams(states, p.obstacles_max, goal[None], (p.goal_clearance + p.bounding_radius,))
        obstacles = _keep_first(full, counts, p.obstacles_max)
    start = np.zeros((0, qm.NX))
    if b:
        lo, hi = np.asarray(p.start_lo), np.asarray(p.start_hi)
        u, sure_start = rejection_sample_streams(states, lo, hi - lo, obstacles.center, _start_reach(p, obstacles), 7)
        start = _start_states(p, _propose_starts(p, u))
        sure &= sure_start
    if not sure.all():  # a clearance test too close to call in compiled code: the reference decides
        rows = np.flatnonzero(~sure)
        ref = make_contexts_reference(p, seeds[rows])
        start[rows] = ref.start
        if p.obstacle_set != STATIC_SET_NAME:
            for name in ("kind", "center", "size", "yaw"):
                getattr(obstacles, name)[rows] = getattr(ref.obstacles, name)
            obstacles = ObstacleBatch(obstacles.kind, obstacles.center, obstacles.size, obstacles.yaw)  # no stale radii
    return ContextBatch(start=start, goal=np.broadcast_to(goal, (b, 3)), obstacles=obstacles)


def make_contexts_reference(p: QuadrotorParams, seeds) -> ContextBatch:
    """make_contexts through numpy Generators (the definition the compiled draws reproduce; tests
    compare both, and make_contexts falls back on it for a row it cannot decide exactly)."""
    rngs = generators(seeds)
    b = len(rngs)
    goal = np.asarray(p.goal, dtype=np.float64)
    if p.obstacle_set == STATIC_SET_NAME:
        obstacles = ObstacleBatch.repeat(static_obstacle_set(), b)
    else:
        counts = np.array([int(r.integers(p.obstacles_min, p.obstacles_max + 1)) for r in rngs], dtype=np.int64)
        full = sampler(p).sample_batch(rngs, p.obstacles_max, goal[None], (p.goal_clearance + p.bounding_radius,))
        obstacles = _keep_first(full, counts, p.obstacles_max)
    start = sample_starts(p, rngs, obstacles) if b else np.zeros((0, qm.NX))
    return ContextBatch(start=start, goal=np.broadcast_to(goal, (b, 3)), obstacles=obstacles)


def _keep_first(full: ObstacleBatch, counts: np.ndarray, k: int) -> ObstacleBatch:
    """Row b keeps its first counts[b] obstacles, the rest become padding."""
    drop = np.arange(k)[None, :] >= counts[:, None]
    return ObstacleBatch(
        np.where(drop, NONE, full.kind).astype(np.int8), np.where(drop[..., None], 0.0, full.center),
        np.where(drop[..., None], 1.0, full.size), np.where(drop, 0.0, full.yaw))


def _start_reach(p: QuadrotorParams, obstacles: ObstacleBatch) -> np.ndarray:
    """(B, K): the distance a start's centre keeps from each obstacle's (bounding spheres and the
    clearance), -1 where there is none."""
    return np.where(obstacles.kind != NONE, p.bounding_radius + p.start_clearance + obstacles.bounding_radius, -1.0)


def _propose_starts(p: QuadrotorParams, u: np.ndarray) -> np.ndarray:
    """u (..., 7) -> (..., 7): position, velocity, yaw."""
    lo, hi = np.asarray(p.start_lo), np.asarray(p.start_hi)
    return np.concatenate([lo + (hi - lo) * u[..., :3], p.start_speed * (2 * u[..., 3:6] - 1),
                           p.start_yaw * (2 * u[..., 6:7] - 1)], axis=-1)


def _start_states(p: QuadrotorParams, c: np.ndarray) -> np.ndarray:
    """(B, 20) level, hovering states from (B, 7) position, velocity, yaw."""
    x = np.zeros((len(c), qm.NX))
    x[:, qm.IP:qm.IP + 3] = c[:, :3]
    x[:, qm.IV:qm.IV + 3] = c[:, 3:6]
    x[:, qm.IR:qm.IR + 9] = rotation_z(c[:, 6]).reshape(-1, 9)
    x[:, qm.IU] = p.mass * p.gravity
    return x


def sample_starts(p: QuadrotorParams, rngs, obstacles: ObstacleBatch) -> np.ndarray:
    """(B, 20) starts whose body bounding sphere clears every obstacle's by start_clearance.

    Bounding spheres are conservative, so an accepted start is collision-free for the exact shapes."""
    reach = _start_reach(p, obstacles)

    def accept(c, rows):
        d2 = np.sum((c[:, :, None, :3] - obstacles.center[rows][:, None]) ** 2, axis=-1)  # (R, tries, K)
        r = reach[rows][:, None]
        return np.all((r < 0) | (d2 > r * r), axis=2)

    return _start_states(p, rejection_sample(rngs, lambda u: _propose_starts(p, u), accept, 7))


def force_noise(p: QuadrotorParams, seed: int) -> np.ndarray:
    """(T, 3) the random external force of seed's rollout [N]."""
    return p.force_noise * np.random.default_rng([int(seed), NOISE_STREAM]).standard_normal((p.n_steps, 3))


# The named static obstacle set for figures (paper Fig. 4): literal, so a figure never moves with the sampler.
_STATIC = (
    [SPHERE, CYLINDER, BOX, SPHERE, CYLINDER, SPHERE, BOX, SPHERE, CYLINDER, BOX],
    [(3.0, 1.0, 2.0), (3.4, -1.2, 1.6), (4.2, 0.2, 2.6), (4.8, -0.4, 1.3), (5.2, 1.8, 2.2),
     (5.9, -1.9, 2.4), (6.3, 0.7, 1.8), (6.9, -0.8, 2.9), (7.2, 0.3, 1.2), (4.0, -2.6, 2.0)],
    [(0.55, 0.55, 0.55), (0.35, 0.35, 0.7), (0.4, 0.3, 0.35), (0.6, 0.6, 0.6), (0.4, 0.4, 0.6),
     (0.5, 0.5, 0.5), (0.35, 0.45, 0.5), (0.45, 0.45, 0.45), (0.3, 0.3, 0.6), (0.3, 0.4, 0.4)],
    [0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.1, 0.0, 0.0, 0.3],
)


def static_obstacle_set() -> ObstacleSet:
    kind, center, size, yaw = _STATIC
    return ObstacleSet(np.array(kind), np.array(center, dtype=np.float64), np.array(size, dtype=np.float64),
                       np.array(yaw))


class QuadrotorTask(Task):
    """simulate(gains (B, 9), seeds (B,)) -> SimResult(costs (B,) in [0, b], collided (B,), trajectories (B, T+1, 20))."""

    name = "quadrotor"
    version = 1
    gain_names = qm.GAIN_NAMES
    Params = QuadrotorParams
    description = "the quadrotor, a rigid body in 3D, among random cylinders (paper, section IV-B)"
    # From 27.8 at iteration 0 (M = 300), PROPS reaches 6.0 in about 75 iterations (README "Choices").
    default_bound_threshold = 6.0
    position_axes = (qm.IP, qm.IP + 1, qm.IP + 2)  # trajectory columns of the position (figures)

    def __init__(self, params: QuadrotorParams | None = None) -> None:
        super().__init__(params)
        self._c = constants(self.params)
        self._body = Shape(CYLINDER, (self.params.arm, self.params.arm, 0.5 * self.params.body_height))
        self.stats: dict = {}

    @property
    def cost_bound(self) -> float:
        return self.params.cost_bound

    @property
    def n_steps(self) -> int:
        return self.params.n_steps

    @property
    def body(self) -> Shape:
        return self._body

    def default_policy(self) -> tuple[np.ndarray, np.ndarray]:
        """mu_0: a sound hover-to-goal PD with weak inner loops and little avoidance (collides often);
        sigma_0 wide enough that the first batches span gains that avoid."""
        mu = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 4.0, 4.0, 2.0])
        sigma = np.array([0.3, 0.3, 0.3, 0.5, 0.5, 0.5, 1.5, 1.5, 2.0])
        return mu, sigma

    @staticmethod
    def controller_gains(xi: np.ndarray) -> np.ndarray:
        """The map from sampled xi (recorded unchanged) to valid gains: clip(|xi|, GAIN_LO, GAIN_HI)."""
        return qm.map_gains(xi)

    def with_static_obstacles(self, name: str = STATIC_SET_NAME) -> "QuadrotorTask":
        """The same task on the named static obstacle set (figures); starts stay random per seed."""
        return QuadrotorTask(dataclasses.replace(self.params, obstacle_set=name))

    def contexts(self, seeds) -> ContextBatch:
        """Start states (B, 20), goals (B, 3), obstacles: row b a pure function of seeds[b] alone."""
        return make_contexts(self.params, seeds)

    def context(self, seed: int) -> Context:
        """The context of one seed: exactly row 0 of contexts([seed])."""
        return self.contexts([seed])[0]

    def compile_parts(self):
        """The rollout kernels (on contexts and noise drawn by the numpy references, which compile
        nothing), the contexts' kernels and the noise's: about 3, 3 and 1 s to compile on this
        project's machine, side by side."""
        seeds = np.zeros(1, dtype=np.uint64)
        mu = np.asarray(self.default_policy()[0], dtype=np.float64)[None, :]

        def rollouts():
            noise = np.stack([force_noise(self.params, int(s)) for s in seeds])
            self.simulate(mu, seeds, prepared=(make_contexts_reference(self.params, seeds), noise))
        return (("rollouts", rollouts), ("contexts", lambda: self.contexts(seeds)), ("noise", lambda: self._noise(seeds)))

    def prepare(self, seeds) -> tuple[ContextBatch, np.ndarray]:
        """(the seeded contexts, the (B, T, 3) external force): all of a rollout but the gains."""
        seeds = np.asarray(seeds, dtype=np.uint64)
        return self.contexts(seeds), self._noise(seeds)

    def _noise(self, seeds) -> np.ndarray:
        """(B, T, 3): row b is force_noise(params, seeds[b]), bit for bit, drawn in compiled code."""
        return standard_normals(seeds, (NOISE_STREAM,), (self.n_steps, 3), self.params.force_noise)

    def simulate(self, gains, seeds, *, trajectories: bool = False, contexts: ContextBatch | None = None,
                 prepared: tuple[ContextBatch, np.ndarray] | None = None) -> SimResult:
        """gains: (B, 9), seeds: (B,) uint64 -> SimResult; `contexts` overrides the seeded ones (figures);
        `prepared` is prepare(seeds), computed ahead."""
        gains, seeds = self.check_inputs(gains, seeds)
        if prepared is not None:
            ctxs, noise = prepared
            if contexts is not None:
                ctxs = contexts
        else:
            ctxs = self.contexts(seeds) if contexts is None else contexts
            noise = self._noise(seeds)
        if len(ctxs) != len(seeds) or noise.shape[0] != len(seeds):
            raise ValueError(f"quadrotor: {len(seeds)} seeds but {len(ctxs)} contexts and {noise.shape[0]} noise rows")
        return self.rollout(gains, ctxs.start, ctxs.obstacles, noise, trajectories=trajectories)

    def step(self, X, gains, force, obstacles=None):
        """One pure batched step: X (B, 20), gains (B, 9) as sampled, force (B, 3) [N], obstacles (an
        ObstacleBatch, one ObstacleSet per row, or None) -> (X_next (B, 20), inputs (B, 4) =
        (u'', tau) applied over the step, V (B,) the Lyapunov function at X). No collision handling."""
        X = np.ascontiguousarray(X, dtype=np.float64)
        if obstacles is None:
            obstacles = ObstacleBatch.stack([ObstacleSet(np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)),
                                                         np.zeros(0))] * len(X))
        OBS, NOBS = pack_obstacles(obstacles)
        return qm.step_batch(X, self.controller_gains(gains), OBS, NOBS,
                             np.ascontiguousarray(force, dtype=np.float64), self._c)

    def rollout(self, gains, X0, obstacles, noise, *, trajectories: bool = False) -> SimResult:
        """The simulation proper: gains (B, 9) as sampled, X0 (B, 20), obstacles (an ObstacleBatch or
        one ObstacleSet per row), noise (B, T, 3) the external force [N]."""
        if not isinstance(obstacles, ObstacleBatch):
            obstacles = ObstacleBatch.stack(list(obstacles))
        p = self.params
        B, T = X0.shape[0], noise.shape[1]
        K = self.controller_gains(gains)
        OBS, NOBS = pack_obstacles(obstacles)
        X = np.array(X0, dtype=np.float64, copy=True)
        status = np.full(B, qm.RUNNING, dtype=np.int64)
        kstep = np.zeros(B, dtype=np.int64)
        cleared = np.full(B, -1, dtype=np.int64)
        runcost = np.zeros(B)
        maybe = np.zeros((B, OBS.shape[1]), dtype=bool)
        traj = np.zeros((B, T + 1, qm.NX) if trajectories else (1, 1, qm.NX))
        noise = np.ascontiguousarray(noise, dtype=np.float64)
        stats = self.stats
        while True:
            qm.run_batch(X, K, OBS, NOBS, noise, self._c, status, kstep, cleared, runcost, maybe, traj, trajectories)
            stopped = np.flatnonzero(status == qm.MAYBE)
            if stopped.size == 0:
                break
            for b in stopped:
                R = X[b, qm.IR:qm.IR + 9].reshape(3, 3)
                if collide(self._body, X[b, qm.IP:qm.IP + 3], R, obstacles[b], np.flatnonzero(maybe[b]), stats):
                    status[b] = qm.COLLIDED
                else:
                    status[b] = qm.RUNNING
                    cleared[b] = kstep[b]
        collided = status == qm.COLLIDED
        e = X[:, qm.IP:qm.IP + 3] - np.asarray(p.goal)
        v = X[:, qm.IV:qm.IV + 3]
        terminal = 0.5 * (p.qf_position * np.sum(e * e, axis=1) + p.qf_velocity * np.sum(v * v, axis=1))
        costs = runcost + terminal
        costs = np.where(collided | ~np.isfinite(costs), p.cost_bound, np.minimum(costs, p.cost_bound))
        out = None
        if trajectories:
            for b in np.flatnonzero(kstep < T):  # frozen after a collision
                traj[b, kstep[b] + 1:] = traj[b, kstep[b]]
            out = traj
        stats["steps"] = stats.get("steps", 0) + int(kstep.sum())
        return SimResult(costs=costs, collided=collided, trajectories=out)


__all__ = ["QuadrotorParams", "QuadrotorTask", "STATE_FIELDS", "STATIC_SET_NAME", "static_obstacle_set",
           "make_contexts", "force_noise", "hover_state", "pack_obstacles", "constants"]
