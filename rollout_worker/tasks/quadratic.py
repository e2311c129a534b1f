"""A synthetic task: a noisy quadratic in the gains, saturated at b.

Not a vehicle: it exists so the runtime (leases, faults, load with hundreds of workers) can be
exercised at bus speed, and so the algorithms can be checked on a problem with a known optimum.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import streams
from .base import SimResult, Task


@dataclass(frozen=True)
class QuadraticParams:
    n: int = 4
    target: float = 1.0          # optimum at xi = target * ones
    noise: float = 0.1           # std of the additive Gaussian cost noise (per seed)
    bound: float = 50.0          # b
    collision_radius: float = 1.5  # |xi - target| above this counts as a "collision"
    work: int = 0                # busy-loop iterations per simulate call, whatever its size: a fixed cost per lease (slow workers)

    def __post_init__(self):
        if not 1 <= self.n <= 64:
            raise ValueError(f"n must be in [1, 64], got {self.n}")
        if self.bound <= 0 or self.noise < 0 or self.work < 0:
            raise ValueError("bound must be > 0, noise >= 0, work >= 0")


class QuadraticTask(Task):
    name = "quadratic"
    version = 2  # 2: a collision costs b, as the task contract says
    Params = QuadraticParams
    description = "a noisy quadratic in the gains, saturated at b (runtime and algorithm tests)"
    default_bound_threshold = 2.0

    @property
    def gain_names(self):  # type: ignore[override]
        return tuple(f"x{k}" for k in range(self.params.n))

    @property
    def cost_bound(self) -> float:
        return self.params.bound

    @property
    def n_steps(self) -> int:
        return 1

    @property
    def work_per_rollout(self) -> int:
        # Its busy loop is the time a lease takes, not its one step: a worker's time budget must see it.
        return 1 + self.params.work

    def default_policy(self):
        n = self.params.n
        return np.zeros(n), np.ones(n)

    def simulate(self, gains, seeds, *, trajectories=False, prepared=None):
        gains, seeds = self.check_inputs(gains, seeds)
        p = self.params
        # np.random.default_rng(seed).standard_normal() per rollout, bit for bit, drawn in compiled code:
        # one Generator per rollout in Python capped a worker at ~50k rollouts/s, and this task exists to
        # measure the runtime's ceiling, not numpy's constructor.
        noise = streams.standard_normals(seeds, (), ())
        dist2 = np.sum((gains - p.target) ** 2, axis=1)
        for _ in range(p.work):
            np.sum(gains * gains)
        collided = dist2 > p.collision_radius**2
        # The task contract (every task): a collided rollout costs exactly b (version 1 did not).
        costs = np.where(collided, p.bound, np.clip(dist2 + p.noise * noise, 0.0, p.bound))
        return SimResult(costs=costs, collided=collided)
