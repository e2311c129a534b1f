"""CartPole-v1 balanced by a bang-bang linear state-feedback law: the worked Gymnasium example.

    task = CartPoleTask()       # or make_task({"name": "cartpole", "version": 1, "params": {...}}); needs gymnasium
    res = task.simulate(gains (B, 4), seeds (B,) uint64)

Controller: push right (action 1) iff k . obs > 0, obs = (x, x_dot, theta, theta_dot) and gains
k = (k_x, k_xdot, k_theta, k_thetadot); only the direction of k matters. Context: reset(seed) draws
the initial state uniformly in [-0.05, 0.05]^4. Failure ("collision"): the episode terminated (the
pole passed 12 degrees or the cart left [-2.4, 2.4]) before the 500-step time limit, and costs b.
Every step pays reward 1, so an episode that does not fail has R = 500 and costs 0: with the
default params the cost is b times the failure indicator, and the PAC bound on cost is b times a
bound on the probability of dropping the pole. failure = "none" in the spec instead grades every
episode by its length, b * (500 - R) / 500, and never reports a collision.

Default policy: mu_0 = (0, 0, 1, 0), "push towards the side the pole leans", which as a fixed gain
drops the pole in every episode (it does not damp the swing); sigma_0 = 0.5 per gain, of which about
12% of samples balance for 500 steps. PROPS finds the damping (k_thetadot > 0) from there.

Engine: CartPole-v1 has a native numpy vector env (CartPoleVectorEnv), stepped here for every row
at once; vector_reset writes each row's reset(seed) state into it, computed by prepare() with one
CartPole-v1 env, so each row is the episode gymnasium.make("CartPole-v1") plays from that seed, to
the bit (tests/test_gymnasium_task.py compares both engines).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from .gymnasium_adapter import GymnasiumParams, GymnasiumTask


@dataclass(frozen=True)
class CartPoleParams(GymnasiumParams):
    """CartPole-v1's knobs; the spec carries all of them."""

    max_episode_steps: int = 500                          # T (CartPole-v1's own time limit)
    return_range: tuple[float, float] = (0.0, 500.0)      # (R_min, R_max): R is the number of steps survived
    cost_bound: float = 10.0                              # b
    failure: Literal["terminated", "none"] = "terminated"  # the pole fell or the cart left the track


class CartPoleTask(GymnasiumTask):
    """CartPole-v1 with u = 1[k . obs > 0]; gains k = (k_x, k_xdot, k_theta, k_thetadot)."""

    name = "cartpole"
    version = 1
    env_id = "CartPole-v1"
    gain_names = ("k_x", "k_xdot", "k_theta", "k_thetadot")
    Params = CartPoleParams
    description = "Gymnasium CartPole-v1 balanced by a bang-bang linear state-feedback law (4 gains)"
    default_bound_threshold = 1.0  # b / 10: measured reachable by PROPS at M = 300 (docs/tasks.md)
    position_axes = None
    native_vector = True

    def __init__(self, params: CartPoleParams | None = None) -> None:
        super().__init__(params)
        self._context_env = None

    def controller(self, obs: np.ndarray, gains: np.ndarray) -> np.ndarray:
        # k . obs summed column by column (not a matmul), so each row is computed the same for any E.
        s = gains[:, 0] * obs[:, 0]
        for k in range(1, obs.shape[1]):
            s = s + gains[:, k] * obs[:, k]
        return (s > 0.0).astype(np.int64)

    def default_policy(self):
        return np.array([0.0, 0.0, 1.0, 0.0]), np.full(4, 0.5)

    def prepare(self, seeds) -> np.ndarray:
        """The contexts: (B, 4) float64 initial states, row i the state of reset(seed=int(seeds[i]))."""
        seeds = np.asarray(seeds, dtype=np.uint64).reshape(-1)
        if self._context_env is None:  # its own env: the pool's are mid-episode during a simulate
            self._context_env = self._make_env().unwrapped
        env = self._context_env
        states = np.empty((seeds.size, 4))
        for i, seed in enumerate(seeds):
            env.reset(seed=int(seed))
            states[i] = env.state
        return states

    def vector_reset(self, venv, seeds: np.ndarray, prepared: Any) -> np.ndarray:
        states = self.prepare(seeds) if prepared is None else np.asarray(prepared, dtype=np.float64)
        if states.shape != (len(seeds), 4):
            raise ValueError(f"{self.name}: prepared must be prepare(seeds), shape ({len(seeds)}, 4), got {states.shape}")
        venv.unwrapped.state = states.T.copy()  # CartPoleVectorEnv holds its state as (4, num_envs)
        # The observation CartPole-v1's reset returns: its float64 state as float32.
        return states.astype(np.float32)
