"""The mujoco-reach task: a planar two-link MuJoCo arm reaches out to a random target past random spheres.

Scene (all from np.random.default_rng(seed); the numbers are ReachParams'): the arm's base is at
the origin and both hinges turn about world z, in a horizontal plane. It starts at rest, folded,
its hand inside a ring of 2 to 4 spheres that stand within +-0.8 rad of the target's direction;
the target lies outside the ring, so the forearm must pass between the spheres (or stop short).
The spheres are out of the upper arm's reach: only the forearm can touch them.

Controller, gains xi (4,) = (kp, kd, krep, rho), every control_period (20 ms, zero-order hold):
    tau = kp * clip(q_goal - q, -s, s)                        joint-space attraction, s = attraction_saturation
        + sum over links and spheres of krep * w * J(p)^T n   repulsion at each link's point p closest to a sphere
    w   = max(0, 1 / max(d, d_min) - 1 / rho) if d < rho else 0   (d: clearance, rho: influence distance)
q_goal is the inverse kinematics of the target (the start's elbow side), n the unit vector from the
sphere to p; the motors clip tau at torque_max. The joint dampers, -kd * qdot, are MuJoCo
actuators: evaluated at every physics step and integrated implicitly (implicitfast), so a stiff kd
cannot destabilise the loop. The controller uses clip(|xi|, 0, GAIN_MAX); xi itself is what the
policy sampled and is never altered.

Cost, per rollout, from the hand's distance to the target d_t (a MuJoCo site sensor) at every
physics state t = 0..T:
    J = mean_t d_t + qf * d_T        [m], saturated at b = cost_bound
Collision: any contact MuJoCo finds between the arm and a sphere (a contact sensor; the model's
collision filter admits no other contact) at any state 0..T. The rollout ends there (its
trajectory is padded with the state of first contact) and costs b. A rollout MuJoCo stops as
unstable (a warning freezes it) also counts as a collision: a failure the safety bound must count.

Batching: mujoco.rollout simulates the whole batch over one control period in one C call (on the
calling thread: a worker process is one core; nthread > 0 uses MuJoCo's thread pool), and the
controller runs vectorised over the batch in numpy between calls. Rows that collided leave the
batch. Row i depends on (gains[i], seeds[i]) only, bit for bit: mujoco.rollout sets each rollout's
full physics state, controls, mocap positions (the spheres) and warmstart before stepping it, and
the controller is elementwise numpy on contiguous arrays, its sums in a fixed order.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from rollout_worker.tasks.base import SimResult, Task

from . import model as mdl

TRAJECTORY_FIELDS = ("hand_x", "hand_y", "q_shoulder", "q_elbow", "qdot_shoulder", "qdot_elbow")
GAIN_MAX = np.array([500.0, mdl.DAMPER_MAX, 50.0, 0.5])  # kp [N m/rad], kd [N m s/rad], krep [N m^2], rho [m]

# The scene="fixed" layout (figures): obstacles and target fixed, starts still random per seed.
FIXED_TARGET = (0.849, 0.042)
FIXED_OBSTACLES = ((0.638, -0.233), (0.669, 0.207), (0.476, 0.443))


@dataclass(frozen=True)
class ReachParams:
    """Everything a reach rollout depends on; the spec the coordinator publishes."""

    # arm: two capsules in a horizontal plane, hinges about world z
    link_length: tuple[float, float] = (0.5, 0.4)      # upper arm, forearm [m]
    link_radius: tuple[float, float] = (0.03, 0.025)   # capsule radii [m]
    link_mass: tuple[float, float] = (1.0, 0.7)        # [kg]
    armature: float = 0.01                             # reflected rotor inertia at each joint [kg m^2]
    joint_damping: float = 0.05                        # passive joint damping [N m s/rad]
    torque_max: tuple[float, float] = (8.0, 5.0)       # |motor + damper torque| at shoulder, elbow [N m]
    # time
    dt: float = 0.005                                  # physics step [s]
    horizon: float = 2.0                               # rollout duration [s]; T = horizon / dt steps
    control_period: float = 0.02                       # the controller's zero-order hold [s], a multiple of dt
    # scene (contexts)
    scene: str = "random"                              # "random", or "fixed": FIXED_TARGET, FIXED_OBSTACLES (figures)
    obstacles_min: int = 2                             # obstacle count uniform in [min, max]
    obstacles_max: int = 4
    obstacle_radius: float = 0.07                      # spheres [m]
    obstacle_ring: tuple[float, float] = (0.62, 0.74)  # distance of obstacle centres from the base [m]
    obstacle_spread: float = 0.8                       # obstacle polar angle within +- this of the target's [rad]
    start_shoulder: tuple[float, float] = (-1.2, -0.4)  # start joint angles uniform in these [rad], at rest
    start_elbow: tuple[float, float] = (2.0, 2.5)      # (folded: the hand starts inside the obstacles' ring)
    target_ring: tuple[float, float] = (0.8, 0.88)     # target distance from the base [m] (outside the ring)
    target_arc: tuple[float, float] = (-0.5, 0.5)      # target polar angle [rad]
    start_clearance: float = 0.1                       # obstacles clear the start arm by this [m]
    target_clearance: float = 0.1                      # obstacle surfaces clear the target by this [m]
    # fixed parts of the controller
    attraction_saturation: float = 0.5                 # joint error beyond which the attraction stops growing [rad]
    min_clearance: float = 0.005                       # d_min in the repulsion law [m]
    # cost
    qf: float = 1.0                                    # weight of the final distance
    cost_bound: float = 1.5                            # b; also the cost of a collision
    # the simulator: results differ between MuJoCo releases, and audits compare them bit for bit
    mujoco_version: str = mujoco.__version__

    def __post_init__(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(msg)

        need(self.mujoco_version == mujoco.__version__,
             f"the run simulates with mujoco {self.mujoco_version}, this host has mujoco {mujoco.__version__}: "
             f"pip install 'mujoco=={self.mujoco_version}'")
        for name in ("link_length", "link_radius", "link_mass", "torque_max"):
            v = getattr(self, name)
            need(len(v) == 2 and all(np.isfinite(x) and x > 0 for x in v), f"{name} must be 2 finite values > 0, got {v}")
        need(all(r < 0.5 * l for r, l in zip(self.link_radius, self.link_length)), "link_radius must be < half its link_length")
        for name in ("dt", "horizon", "control_period", "obstacle_radius", "attraction_saturation", "min_clearance",
                     "cost_bound"):
            need(np.isfinite(getattr(self, name)) and getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("armature", "joint_damping", "obstacle_spread", "start_clearance", "target_clearance", "qf"):
            need(np.isfinite(getattr(self, name)) and getattr(self, name) >= 0, f"{name} must be >= 0, got {getattr(self, name)}")
        need(self.dt <= 0.02, f"dt must be <= 0.02 s, got {self.dt}")
        steps, hold = self.horizon / self.dt, self.control_period / self.dt
        need(abs(steps - round(steps)) < 1e-9 * max(1.0, steps) and 1 <= round(steps) <= 100_000,
             f"horizon / dt must be a whole number of steps in [1, 100000], got {steps}")
        need(abs(hold - round(hold)) < 1e-9 * max(1.0, hold) and round(hold) >= 1,
             f"control_period / dt must be a whole number >= 1, got {hold}")
        need(round(steps) % round(hold) == 0, f"horizon must be a whole number of control periods, got {steps} / {hold} steps")
        need(self.scene in ("random", "fixed"), f"scene must be 'random' or 'fixed', got {self.scene!r}")
        need(1 <= self.obstacles_min <= self.obstacles_max <= 16, "need 1 <= obstacles_min <= obstacles_max <= 16")
        need(self.scene != "fixed" or self.obstacles_max >= len(FIXED_OBSTACLES),
             f"scene 'fixed' needs obstacles_max >= {len(FIXED_OBSTACLES)}")
        for name in ("obstacle_ring", "start_shoulder", "start_elbow", "target_ring", "target_arc"):
            lo, hi = getattr(self, name)
            need(np.isfinite(lo) and np.isfinite(hi) and lo <= hi, f"{name} must be (lo, hi) with lo <= hi, got {(lo, hi)}")
        need(self.obstacle_ring[0] >= 0 and self.target_ring[0] >= 0, "rings must be at distances >= 0")

    @property
    def n_steps(self) -> int:
        return int(round(self.horizon / self.dt))

    @property
    def control_steps(self) -> int:
        return int(round(self.control_period / self.dt))


class Scenes(NamedTuple):
    """B contexts, as the simulation reads them: q0 (B, 2) start joint angles (at rest), target
    (B, 2), q_goal (B, 2) the joint angles that put the hand on the target (inverse kinematics, the
    start's elbow side), obstacles (B, K, 2) sphere centres in the arm's plane, present (B, K) bool
    (K = obstacles_max; absent ones are parked far away and ignored by the controller)."""

    q0: np.ndarray
    target: np.ndarray
    q_goal: np.ndarray
    obstacles: np.ndarray
    present: np.ndarray


def arm_points(q: np.ndarray, p: ReachParams) -> tuple[np.ndarray, np.ndarray]:
    """Elbow and hand positions (B, 2) of joint angles q (B, 2)."""
    l1, l2 = p.link_length
    q1 = np.ascontiguousarray(q[:, 0])  # contiguous: numpy's cos/sin take one code path whatever B
    q12 = q1 + np.ascontiguousarray(q[:, 1])
    elbow = np.stack([l1 * np.cos(q1), l1 * np.sin(q1)], axis=1)
    return elbow, elbow + np.stack([l2 * np.cos(q12), l2 * np.sin(q12)], axis=1)


def _segment_distance(ax: float, ay: float, bx: float, by: float, cx: float, cy: float) -> float:
    """Distance from point c to the segment a-b (plain floats: contexts are sampled one at a time)."""
    ux, uy = bx - ax, by - ay
    t = min(1.0, max(0.0, ((cx - ax) * ux + (cy - ay) * uy) / (ux * ux + uy * uy)))
    return math.hypot(ax + t * ux - cx, ay + t * uy - cy)


def sample_scene(p: ReachParams, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One context from np.random.default_rng(seed) alone: start angles, target, obstacles (k, 2).

    Draw order: start (2), target (2), count (1), then each obstacle by rejection (2 per try) until
    it clears the start arm by start_clearance and the target by target_clearance; an obstacle with
    no clear spot in 200 tries is left out (the same for this seed on any host)."""
    rng = np.random.default_rng(int(seed))
    q1, q2 = float(rng.uniform(*p.start_shoulder)), float(rng.uniform(*p.start_elbow))
    if p.scene == "fixed":
        return np.array([q1, q2]), np.array(FIXED_TARGET), np.array(FIXED_OBSTACLES)
    r, phi_t = float(rng.uniform(*p.target_ring)), float(rng.uniform(*p.target_arc))
    tx, ty = r * math.cos(phi_t), r * math.sin(phi_t)
    count = int(rng.integers(p.obstacles_min, p.obstacles_max + 1))
    (l1, l2), (r1, r2) = p.link_length, p.link_radius
    ex, ey = l1 * math.cos(q1), l1 * math.sin(q1)
    hx, hy = ex + l2 * math.cos(q1 + q2), ey + l2 * math.sin(q1 + q2)
    found = []
    for _ in range(count):
        for _ in range(200):
            r, phi = float(rng.uniform(*p.obstacle_ring)), float(rng.uniform(phi_t - p.obstacle_spread, phi_t + p.obstacle_spread))
            cx, cy = r * math.cos(phi), r * math.sin(phi)
            if (_segment_distance(0.0, 0.0, ex, ey, cx, cy) > p.obstacle_radius + r1 + p.start_clearance
                    and _segment_distance(ex, ey, hx, hy, cx, cy) > p.obstacle_radius + r2 + p.start_clearance
                    and math.hypot(cx - tx, cy - ty) > p.obstacle_radius + p.target_clearance):
                found.append((cx, cy))
                break
    return np.array([q1, q2]), np.array([tx, ty]), np.array(found).reshape(-1, 2)


def make_scenes(p: ReachParams, seeds) -> Scenes:
    """Row b from seeds[b] alone (sample_scene), padded to obstacles_max."""
    seeds = np.asarray(seeds, dtype=np.uint64).reshape(-1)
    B, K = seeds.size, p.obstacles_max
    q0, target = np.zeros((B, 2)), np.zeros((B, 2))
    obstacles, present = np.zeros((B, K, 2)), np.zeros((B, K), dtype=bool)
    q_goal = np.zeros((B, 2))
    for i, s in enumerate(seeds):
        q0[i], target[i], obs = sample_scene(p, int(s))
        q_goal[i] = inverse_kinematics(p, target[i], q0[i])
        obstacles[i, : len(obs)], present[i, : len(obs)] = obs, True
    return Scenes(q0, target, q_goal, obstacles, present)


def inverse_kinematics(p: ReachParams, target, q0) -> np.ndarray:
    """The joint angles (2,) that put the hand on target (2,), elbow on the side of q0's, shoulder
    within pi of q0's (the short way round)."""
    (l1, l2), (tx, ty) = p.link_length, (float(target[0]), float(target[1]))
    c2 = (tx * tx + ty * ty - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    q2 = math.copysign(math.acos(min(1.0, max(-1.0, c2))), float(q0[1]) or 1.0)
    q1 = math.atan2(ty, tx) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    q1 += 2.0 * math.pi * round((float(q0[0]) - q1) / (2.0 * math.pi))
    return np.array([q1, q2])


def controller_gains(xi: np.ndarray) -> np.ndarray:
    """The map from sampled xi (B, 4) to the gains the controller uses: clip(|xi|, 0, GAIN_MAX)."""
    return np.minimum(np.abs(np.asarray(xi, dtype=np.float64)), GAIN_MAX)


def torques(q: np.ndarray, scenes: Scenes, g: np.ndarray, p: ReachParams) -> np.ndarray:
    """The motor torques (B, 2) at joint angles q (B, 2) for controller gains g (B, 4) (unclipped:
    the motors' ctrlrange clips them)."""
    kp, krep, rho = (np.ascontiguousarray(g[:, i]) for i in (0, 2, 3))
    elbow, hand = arm_points(q, p)
    ex, ey, hx, hy = elbow[:, 0], elbow[:, 1], hand[:, 0], hand[:, 1]
    s = p.attraction_saturation
    tau1 = kp * np.clip(scenes.q_goal[:, 0] - q[:, 0], -s, s)
    tau2 = kp * np.clip(scenes.q_goal[:, 1] - q[:, 1], -s, s)
    zero = np.zeros_like(ex)
    inv_rho, krep, rho = 1.0 / np.maximum(rho, 1e-9)[:, None], krep[:, None], rho[:, None]
    cx, cy, present = scenes.obstacles[:, :, 0], scenes.obstacles[:, :, 1], scenes.present  # (B, K)
    for ax, ay, bx, by, radius, forearm in ((zero, zero, ex, ey, p.link_radius[0], False), (ex, ey, hx, hy, p.link_radius[1], True)):
        ax, ay, ux, uy = ax[:, None], ay[:, None], (bx - ax)[:, None], (by - ay)[:, None]
        t = np.clip(((cx - ax) * ux + (cy - ay) * uy) / (ux * ux + uy * uy), 0.0, 1.0)
        px, py = ax + t * ux, ay + t * uy  # (B, K): the link's point closest to each obstacle
        vx, vy = px - cx, py - cy
        dc = np.maximum(np.sqrt(vx * vx + vy * vy), 1e-12)
        clearance = dc - (p.obstacle_radius + radius)
        w = np.where(present & (clearance < rho), np.maximum(0.0, 1.0 / np.maximum(clearance, p.min_clearance) - inv_rho), 0.0)
        nx, ny = vx / dc, vy / dc
        # krep w J(p)^T n: the joint torques of a push on p away from the obstacle, summed over the
        # obstacles in a fixed order (not np.sum, whose order may depend on the array's layout)
        push1 = krep * w * (px * ny - py * nx)
        push2 = krep * w * ((px - ex[:, None]) * ny - (py - ey[:, None]) * nx) if forearm else None
        for k in range(cx.shape[1]):
            tau1 = tau1 + push1[:, k]
            if forearm:
                tau2 = tau2 + push2[:, k]
    return np.stack([tau1, tau2], axis=1)


class ReachTask(Task):
    """A planar two-link MuJoCo arm reaching past random spheres; gains xi = (kp, kd, krep, rho)."""

    name = "mujoco-reach"
    version = 1
    gain_names = ("kp", "kd", "krep", "rho")
    Params = ReachParams
    description = "a two-link MuJoCo arm reaching a random target past 2-4 random spheres (examples/mujoco_reach)"
    default_bound_threshold: float | None = 0.6
    position_axes: tuple[int, ...] | None = (0, 1)  # trajectory columns of the hand (figures)
    # One physics step of this model with its controller takes about as long as 8 of the quadrotor's
    # (0.35 M against ~2-3 M rollout-steps/s per core, bench/bench_mujoco.py, bench/bench_tasks.py):
    # a worker's time budget must see it.
    WORK_PER_STEP = 8

    def __init__(self, params: ReachParams | None = None, *, nthread: int = 0) -> None:
        """nthread: mujoco.rollout's threads (0: the calling thread, what a one-core worker process
        wants); results do not depend on it."""
        super().__init__(params)
        self.model, self.layout = mdl.build(self.params)
        self.nthread = int(nthread)
        self._data = [mujoco.MjData(self.model) for _ in range(max(1, self.nthread))]
        self._rollout = mj_rollout.Rollout(nthread=self.nthread)

    # -- the contract ---------------------------------------------------------------------------
    @property
    def cost_bound(self) -> float:
        return self.params.cost_bound

    @property
    def n_steps(self) -> int:
        return self.params.n_steps

    @property
    def work_per_rollout(self) -> int:
        return self.n_steps * self.WORK_PER_STEP

    @property
    def bytes_per_rollout(self) -> int:
        # Per row while a lease runs: its scene, state and held controls, one control period's states
        # and sensors from mujoco.rollout, numpy temporaries of the controller: 2.2 KiB measured with
        # K = 4 (bench/bench_mujoco.py, tracemalloc peak of a batch of 300), declared with a 2x margin.
        k, K, lay = self.params.control_steps + 1, self.params.obstacles_max, self.layout
        return 2 * (8 * (4 * (lay.nstate + lay.ncontrol) + k * (lay.ncontrol + lay.nstate + lay.nsensor) + 6 * K + 16) + 64)

    def default_policy(self):
        """mu_0, sigma_0: a fast reach with weak, short-sighted avoidance (most of its rollouts
        collide); gains near (5, 1.5, 1, 0.05) collide in 1-2% and cost about 0.5, so learning has
        somewhere to go."""
        return np.array([8.0, 0.5, 0.05, 0.05]), np.array([3.0, 0.3, 0.1, 0.05])

    def with_static_obstacles(self) -> ReachTask:
        """The same task on the fixed scene (figures); starts stay random per seed."""
        return ReachTask(dataclasses.replace(self.params, scene="fixed"), nthread=self.nthread)

    def prepare(self, seeds) -> Scenes:
        """The seeded scenes: the seed-only part of a rollout worth doing ahead."""
        return make_scenes(self.params, np.asarray(seeds, dtype=np.uint64))

    def contexts(self, seeds):
        """The scenes as rollout_worker.tasks.contexts.ContextBatch (figures: spheres, target, start)."""
        from rollout_worker.tasks.contexts import NONE, SPHERE, ContextBatch, ObstacleBatch

        s = self.prepare(seeds)
        B, K = s.present.shape
        center = np.concatenate([s.obstacles, np.full((B, K, 1), mdl.PLANE_Z)], axis=2)
        kind = np.where(s.present, SPHERE, NONE).astype(np.int8)
        size = np.where(s.present[..., None], self.params.obstacle_radius, 1.0) * np.ones((B, K, 3))
        obstacles = ObstacleBatch(kind, np.where(s.present[..., None], center, 0.0), size, np.zeros((B, K)))
        goal = np.concatenate([s.target, np.full((B, 1), mdl.PLANE_Z)], axis=1)
        return ContextBatch(start=s.q0, goal=goal, obstacles=obstacles)

    def simulate(self, gains, seeds, *, trajectories: bool = False, prepared: Scenes | None = None) -> SimResult:
        """gains (B, 4) as sampled, seeds (B,) uint64 -> SimResult; prepared: prepare(seeds)."""
        gains, seeds = self.check_inputs(gains, seeds)
        scenes = self.prepare(seeds) if prepared is None else prepared
        if len(scenes.q0) != len(seeds):
            raise ValueError(f"{self.name}: {len(seeds)} seeds but {len(scenes.q0)} prepared scenes")
        return self._run(controller_gains(gains), scenes, trajectories)

    # -- simulation ----------------------------------------------------------------------------
    def _run(self, g: np.ndarray, scenes: Scenes, trajectories: bool) -> SimResult:
        p, lay = self.params, self.layout
        B, K = scenes.present.shape
        T, k = p.n_steps, p.control_steps
        n_periods = T // k
        state = np.zeros((B, lay.nstate))
        state[:, mdl.S_QPOS:mdl.S_QPOS + 2] = scenes.q0
        control = np.zeros((B, lay.ncontrol))
        control[:, 2] = control[:, 3] = np.minimum(g[:, 1], mdl.DAMPER_MAX)  # the dampers' gain kd
        parked = mdl.PARK + np.arange(K)[:, None] * np.array([1.0, 0.0, 0.0])  # (K, 3)
        mocap = np.where(scenes.present[..., None],
                         np.concatenate([scenes.obstacles, np.full((B, K, 1), mdl.PLANE_Z)], axis=2), parked)
        control[:, mdl.NU:] = mocap.reshape(B, 3 * K)
        dist_sum, final = np.zeros(B), np.zeros(B)
        failed = np.zeros(B, dtype=bool)
        ended_at = np.full(B, -1)  # the state a failed rollout ends at (trajectories)
        traj = np.zeros((B, T + 1, len(TRAJECTORY_FIELDS))) if trajectories else None
        models = [self.model] * B
        live = np.arange(B)
        for period in range(n_periods):
            if live.size == 0:
                break
            n = live.size
            # The last period takes one more step: its sensors are those of state T (the sensors
            # of step j are computed from the state the step starts from).
            steps = k + 1 if period == n_periods - 1 else k
            s0 = state[live]
            sub = Scenes(*(a[live] for a in scenes))
            u = control[live]
            u[:, :2] = torques(s0[:, mdl.S_QPOS:mdl.S_QPOS + 2], sub, g[live], p)
            held = np.ascontiguousarray(np.broadcast_to(u[:, None, :], (n, steps, lay.ncontrol)))
            out = np.empty((n, steps, lay.nstate))
            sensors = np.empty((n, steps, lay.nsensor))
            self._rollout.rollout(models[:n], self._data, s0, held, control_spec=mdl.CONTROL_SPEC, skip_checks=True,
                                  nstep=steps, state=out, sensordata=sensors)
            # state t = period * k + j for sensors[:, j]
            hand = sensors[:, :, mdl.SENSOR_EE:mdl.SENSOR_EE + 2]
            dx = hand[:, :, 0] - sub.target[:, None, 0]
            dy = hand[:, :, 1] - sub.target[:, None, 1]
            d = np.sqrt(dx * dx + dy * dy)
            acc = dist_sum[live]
            for j in range(steps):  # a fixed order of additions, whatever the batch
                acc = acc + d[:, j]
            dist_sum[live] = acc
            final[live] = d[:, steps - 1]
            touched = sensors[:, :, mdl.SENSOR_CONTACT] > 0
            times = np.concatenate([s0[:, None, mdl.S_TIME], out[:, :, mdl.S_TIME]], axis=1)
            broken = ~np.all(np.diff(times, axis=1) > 0, axis=1) | ~np.all(np.isfinite(out), axis=(1, 2))
            if traj is not None:
                t0 = period * k
                traj[live, t0:t0 + steps, 0:2] = hand
                traj[live, t0, 2:6] = s0[:, mdl.S_QPOS:mdl.S_QPOS + 4]
                traj[live, t0 + 1:t0 + steps, 2:6] = out[:, :steps - 1, mdl.S_QPOS:mdl.S_QPOS + 4]
                first = np.where(touched.any(axis=1), np.argmax(touched, axis=1), np.where(broken, 0, -1))
                ended_at[live] = np.where(first >= 0, t0 + first, -1)
            state[live] = out[:, k - 1]
            ended = touched.any(axis=1) | broken
            failed[live[ended]] = True
            live = live[~ended]
        if traj is not None:
            for r in np.flatnonzero(ended_at >= 0):  # a collision ends the rollout: padded with that state
                traj[r, ended_at[r] + 1:] = traj[r, ended_at[r]]
        b = p.cost_bound
        costs = dist_sum / (T + 1) + p.qf * final
        costs = np.where(failed | ~np.isfinite(costs), b, np.clip(costs, 0.0, b))
        return SimResult(costs=costs, collided=failed.copy(), trajectories=traj)
