"""Any Gymnasium environment as a Task: tune the gains of your own batched controller on it.

A spec names a task, never code (a coordinator may be hostile), so the controller lives in a
subclass that you ship in your own plugin package and register under the `props.tasks` entry
points, as rollout_worker/tasks/cartpole.py does:

    @dataclass(frozen=True)
    class PendulumParams(GymnasiumParams):          # every field redeclared with its default
        max_episode_steps: int = 200
        return_range: tuple[float, float] = (-1600.0, 0.0)
        cost_bound: float = 10.0
        failure: Literal["terminated", "none"] = "none"

    class PendulumTask(GymnasiumTask):
        name, version, env_id = "pendulum", 1, "Pendulum-v1"
        gain_names = ("k_cos", "k_sin", "k_dot")
        Params = PendulumParams
        description = "Pendulum-v1 swing-up with a linear torque law"
        default_bound_threshold = None
        def controller(self, obs, gains):           # obs: (E, obs_dim), gains: (E, n)
            return (gains * obs).sum(axis=1, keepdims=True)   # actions: (E, 1)
        def default_policy(self):
            return np.zeros(3), np.ones(3)

One rollout, row i of simulate(gains (B, n), seeds (B,) uint64), is exactly one episode of
gymnasium.make(env_id, max_episode_steps=T, **env_kwargs()) from env.reset(seed=int(seeds[i]))
(Gymnasium takes any non-negative int as a seed, so the uint64 context seed is passed as it is),
acting with controller(obs, gains[i]) at every step until the episode terminates or T steps have
been taken. Observations reach the controller as float64 (an exact conversion); a Box action is
clipped to the action space's bounds, a Discrete one must be an integer in range (a ValueError
otherwise: a bug in the controller, not a bad sample).

The episode's return R (the sum of its rewards, in float64, in step order) becomes the cost

    cost = b * clip((R_max - R) / (R_max - R_min), 0, 1)          (R_min, R_max) = params.return_range

so R >= R_max costs 0 and R <= R_min costs b, linearly between; a non-finite R costs b. Then the
failure rule ("collision" in PROPS's words) overrides it: a failed episode costs exactly b, as the
task contract demands. params.failure:
    "terminated"  the episode ended by termination (terminated=True at its last step, also when that
                  step is the T-th), not by the time limit: CartPole's pole fell or cart left the track
    "none"        no episode fails (collided is all False); use it where termination is success
                  (MountainCar reaching the flag)
A step whose controller output is not finite ends that episode as terminated (it fails under
"terminated", costs b under either rule): a controller that cannot act has not balanced anything.
Subclasses may override return_to_cost (the map) and failed (the rule); simulate still saturates
the costs into [0, b] and gives every failed row b.

Determinism: row i depends on (gains[i], seeds[i]) alone, so a batch split into any groups gives
bit-identical costs, provided (1) reset(seed) fixes the episode (Gymnasium's reproducibility
contract: envs are reused from a pool, each episode from its own reset) and (2) the controller is
row-wise: row e of its output depends on row e of obs and gains only, and is computed the same
whatever E (elementwise numpy; no reductions across rows, no BLAS matmul whose blocking depends
on E). E changes from step to step as episodes end.

Vectorization: the default engine keeps one env per row (at most max_envs at a time) and steps
only the rows still running, with one controller call per step for all of them; a finished
episode is never autoreset (gymnasium.vector.SyncVectorEnv would step every sub-env every step,
autoresetting finished ones and simulating episodes nobody reads). A subclass whose environment
has a native numpy vector env (gymnasium.make_vec(..., vectorization_mode="vector_entry_point"),
e.g. CartPole-v1) may set native_vector = True and implement vector_reset, which puts row i of
the vector env in the state reset(seed=seeds[i]) gives; rows that have ended are then stepped (and
autoreset) by the vector env, their results ignored. That engine must give bit-identical results
to the default one (run_episodes(..., native=False)); tests/test_gymnasium_task.py checks CartPole's.

Gymnasium is imported when a task is constructed, not when this module is: a worker without it
still imports and lists every task, and refuses to build this one with TaskSpecError.
"""
from __future__ import annotations

import dataclasses
import math
from abc import abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from .base import BYTES_PER_ROLLOUT_STEP, SimResult, Task, TaskSpecError

FAILURE_RULES = ("terminated", "none")
MAX_EPISODE_STEPS = 100_000  # as the built-in tasks cap their steps: a spec sets a worker's work


def import_gymnasium(task_name: str):
    """The gymnasium module, or TaskSpecError saying how to install it."""
    try:
        import gymnasium
    except ImportError:
        raise TaskSpecError(f"task '{task_name}' needs gymnasium: pip install 'props-zenoh[gym]'") from None
    return gymnasium


@dataclass(frozen=True)
class GymnasiumParams:
    """What every Gymnasium task's spec states. A subclass redeclares each field with its default
    (Task() builds Params() with no arguments) and may add its own (env kwargs, controller knobs)."""

    max_episode_steps: int                 # T: an episode is cut (truncated) after T steps; n_steps = T
    return_range: tuple[float, float]      # (R_min, R_max): R <= R_min costs b, R >= R_max costs 0
    cost_bound: float                      # b; failed episodes cost b, all costs saturate at b
    failure: Literal["terminated", "none"]  # which episodes are failures ("collisions"); module docstring

    def __post_init__(self) -> None:
        if not 1 <= self.max_episode_steps <= MAX_EPISODE_STEPS:
            raise ValueError(f"max_episode_steps must be in [1, {MAX_EPISODE_STEPS}], got {self.max_episode_steps}")
        lo, hi = self.return_range
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"return_range must be finite (R_min, R_max) with R_min < R_max, got {self.return_range}")
        if not (math.isfinite(self.cost_bound) and self.cost_bound > 0):
            raise ValueError(f"cost_bound must be finite and > 0, got {self.cost_bound}")
        if self.failure not in FAILURE_RULES:
            raise ValueError(f"failure must be one of {list(FAILURE_RULES)}, got {self.failure!r}")


@dataclass(frozen=True)
class Episodes:
    """What run_episodes saw, row by row: returns (B,) float64, lengths (B,) int (steps taken),
    terminated (B,) bool (the last step terminated), truncated (B,) bool (cut by the time limit
    T and not terminated), aborted (B,) bool (the controller's action was not finite: the episode
    ended there, terminated, and costs b), trajectories (B, T+1, obs_dim) float64 observations (row
    i holds its last observation after its episode ended) or None."""

    returns: np.ndarray
    lengths: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    aborted: np.ndarray
    trajectories: np.ndarray | None = None


class GymnasiumTask(Task):
    """Gains of a user's controller on a Gymnasium environment; subclasses set the class attributes,
    Params (a GymnasiumParams subclass), controller() and default_policy()."""

    env_id: ClassVar[str]
    description: ClassVar[str] = "a Gymnasium environment"
    default_bound_threshold: ClassVar[float | None] = None
    position_axes: ClassVar[tuple[int, ...] | None] = None  # no trajectory figure (figures need obstacles)
    native_vector: ClassVar[bool] = False  # True: the subclass implements vector_reset (module docstring)
    max_envs: ClassVar[int] = 64  # default engine: envs stepped together (one controller call for all)

    def __init__(self, params: GymnasiumParams | None = None) -> None:
        super().__init__(params)
        if not isinstance(self.params, GymnasiumParams):
            raise TaskSpecError(f"task '{self.name}': Params must derive from GymnasiumParams, got {type(self.params).__name__}")
        self._gym = import_gymnasium(self.name)
        try:
            self._gym.spec(self.env_id)
        except self._gym.error.Error as e:
            raise TaskSpecError(f"task '{self.name}': gymnasium {self._gym.__version__} has no environment {self.env_id!r} ({e})") from None
        self._envs: list = []
        try:
            probe = self._make_env()
        except (TypeError, ValueError, self._gym.error.Error) as e:  # env_kwargs() the environment refuses
            raise TaskSpecError(f"task '{self.name}': gymnasium.make({self.env_id!r}) refused the params: {type(e).__name__}: {e}") from None
        self._envs.append(probe)
        obs_space, self.action_space = probe.observation_space, probe.action_space
        spaces = self._gym.spaces
        if not (isinstance(obs_space, spaces.Box) and len(obs_space.shape) == 1):
            raise TaskSpecError(f"task '{self.name}': {self.env_id} observations must be a flat Box, got {obs_space}")
        if not isinstance(self.action_space, (spaces.Box, spaces.Discrete)):
            raise TaskSpecError(f"task '{self.name}': {self.env_id} actions must be Box or Discrete, got {self.action_space}")
        self.obs_dim = int(obs_space.shape[0])

    # -- what a subclass provides -----------------------------------------------------------------

    @abstractmethod
    def controller(self, obs: np.ndarray, gains: np.ndarray) -> np.ndarray:
        """obs: (E, obs_dim) float64, gains: (E, n) float64 -> actions: (E,) for a Discrete action
        space, (E, *action_shape) for a Box. Row-wise (module docstring: determinism)."""

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of gymnasium.make besides max_episode_steps, from self.params alone."""
        return {}

    def return_to_cost(self, returns: np.ndarray) -> np.ndarray:
        """returns: (B,) float64 -> costs (B,) in [0, b]: b * clip((R_max - R) / (R_max - R_min), 0, 1);
        a non-finite return costs b."""
        lo, hi = self.params.return_range
        b = self.params.cost_bound
        with np.errstate(invalid="ignore"):
            costs = b * np.clip((hi - returns) / (hi - lo), 0.0, 1.0)
        return np.where(np.isfinite(costs), costs, b)

    def failed(self, episodes: Episodes) -> np.ndarray:
        """(B,) bool: the failures ("collisions") under params.failure."""
        if self.params.failure == "terminated":
            return episodes.terminated.copy()
        return np.zeros(episodes.returns.shape, dtype=bool)

    def vector_reset(self, venv, seeds: np.ndarray, prepared: Any) -> np.ndarray:
        """native_vector only: set row i of the native vector env `venv` (num_envs = len(seeds)) to
        the state env.reset(seed=int(seeds[i])) of one env gives; return the observations (E, obs_dim)."""
        raise NotImplementedError(f"task '{self.name}' sets native_vector but does not implement vector_reset")

    # -- the Task contract -------------------------------------------------------------------------

    @property
    def cost_bound(self) -> float:
        return self.params.cost_bound

    @property
    def n_steps(self) -> int:
        return self.params.max_episode_steps

    @property
    def bytes_per_rollout(self) -> int:
        """A recorded trajectory holds obs_dim float64 a step; the envs themselves are a fixed pool."""
        return self.n_steps * max(BYTES_PER_ROLLOUT_STEP, 8 * self.obs_dim)

    def simulate(self, gains, seeds, *, trajectories: bool = False, prepared: Any = None) -> SimResult:
        gains, seeds = self.check_inputs(gains, seeds)
        episodes = self.run_episodes(gains, seeds, trajectories=trajectories, prepared=prepared)
        b = self.params.cost_bound
        collided = np.asarray(self.failed(episodes), dtype=bool)
        costs = np.clip(np.asarray(self.return_to_cost(episodes.returns), dtype=np.float64), 0.0, b)
        costs = np.where(collided | episodes.aborted | ~np.isfinite(costs), b, costs)
        return SimResult(costs=costs, collided=collided, trajectories=episodes.trajectories)

    def run_episodes(self, gains, seeds, *, trajectories: bool = False, prepared: Any = None,
                     native: bool | None = None) -> Episodes:
        """One episode per row (module docstring). native: None = the task's engine, False = the
        default engine (one env per row, the reference), True = the native vector env."""
        gains, seeds = self.check_inputs(gains, seeds)
        native = self.native_vector if native is None else bool(native)
        if native and not self.native_vector:
            raise ValueError(f"task '{self.name}' has no native vector engine")
        if native:
            return self._episodes(_NativeEngine(self, seeds, prepared), gains, trajectories)
        chunks = range(0, max(len(seeds), 1), self.max_envs)
        parts = [self._episodes(_PoolEngine(self, seeds[lo:lo + self.max_envs]), gains[lo:lo + self.max_envs], trajectories)
                 for lo in chunks]
        if len(parts) == 1:
            return parts[0]
        return Episodes(*(np.concatenate([getattr(p, f.name) for p in parts])
                          for f in dataclasses.fields(Episodes) if f.name != "trajectories"),
                        trajectories=np.concatenate([p.trajectories for p in parts]) if trajectories else None)

    def close(self) -> None:
        for env in self._envs:
            env.close()
        self._envs.clear()

    # -- the episode loop, shared by both engines --------------------------------------------------

    def _make_env(self):
        return self._gym.make(self.env_id, max_episode_steps=self.params.max_episode_steps,
                              disable_env_checker=True, **self.env_kwargs())

    def _episodes(self, engine, gains: np.ndarray, trajectories: bool) -> Episodes:
        E, T = gains.shape[0], self.params.max_episode_steps
        obs = np.array(engine.reset(), dtype=np.float64).reshape(E, self.obs_dim)
        returns = np.zeros(E)
        lengths = np.zeros(E, dtype=np.int64)
        terminated = np.zeros(E, dtype=bool)
        truncated = np.zeros(E, dtype=bool)
        aborted = np.zeros(E, dtype=bool)
        active = np.ones(E, dtype=bool)
        traj = np.empty((E, T + 1, self.obs_dim)) if trajectories else None
        if traj is not None:
            traj[:, 0] = obs
        for t in range(T):
            rows = np.flatnonzero(active)
            if rows.size == 0:
                break
            actions, bad = self._actions(obs[rows], gains[rows])
            o, r, te, tu = engine.step(rows, actions, bad)
            # A row whose action is not finite takes no step: it ends where it is, as terminated.
            ok = ~bad
            obs[rows[ok]] = o[ok]
            returns[rows[ok]] += r[ok]
            lengths[rows[ok]] += 1
            aborted[rows[bad]] = True
            te = np.where(ok, te, True)
            tu = tu & ok
            end = te | tu | (t == T - 1)
            terminated[rows] = te
            truncated[rows] = end & ~te
            if traj is not None:
                traj[rows, t + 1] = obs[rows]
            active[rows[end]] = False
        if traj is not None:  # a finished row holds its last observation to the end
            steps = np.arange(T + 1)[None, :]
            last = traj[np.arange(E), lengths]
            traj = np.where((steps > lengths[:, None])[:, :, None], last[:, None, :], traj)
        return Episodes(returns, lengths, terminated, truncated, aborted, traj)

    def _actions(self, obs: np.ndarray, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The controller's actions for these rows, checked and fitted to the action space, and (E,) bool:
        rows whose action is not finite (they end, as terminated; a placeholder action is sent)."""
        E = obs.shape[0]
        space = self.action_space
        raw = np.asarray(self.controller(obs, gains))
        if isinstance(space, self._gym.spaces.Discrete):
            if raw.shape != (E,):
                raise ValueError(f"{self.name}: controller must return actions of shape ({E},), got {raw.shape}")
            if raw.dtype == bool:
                raw = raw.astype(np.int64)
            bad = ~np.isfinite(raw) if raw.dtype.kind == "f" else np.zeros(E, dtype=bool)
            lo, hi = int(space.start), int(space.start) + int(space.n)
            values = np.where(bad, lo, raw)
            if np.any(values != np.round(values)) or np.any((values < lo) | (values >= hi)):
                raise ValueError(f"{self.name}: a {space} action must be an integer in [{lo}, {hi}), got {raw[~bad]}")
            return values.astype(np.int64), bad
        shape = (E, *space.shape)
        if raw.size != math.prod(shape):
            raise ValueError(f"{self.name}: controller must return actions of shape {shape}, got {raw.shape}")
        raw = raw.reshape(shape).astype(np.float64)
        bad = ~np.all(np.isfinite(raw).reshape(E, -1), axis=1)
        actions = np.clip(np.where(np.isfinite(raw), raw, 0.0), space.low, space.high).astype(space.dtype)
        return actions, bad


class _PoolEngine:
    """One gymnasium.make env per row, reused across calls (each episode starts from its own reset)."""

    def __init__(self, task: GymnasiumTask, seeds: np.ndarray) -> None:
        while len(task._envs) < len(seeds):
            task._envs.append(task._make_env())
        self.envs = task._envs[: len(seeds)]
        self.seeds = seeds
        self.obs_dim = task.obs_dim

    def reset(self) -> np.ndarray:
        obs = np.empty((len(self.envs), self.obs_dim))
        for i, (env, seed) in enumerate(zip(self.envs, self.seeds)):
            obs[i] = env.reset(seed=int(seed))[0]
        return obs

    def step(self, rows, actions, bad):
        """(obs, rewards, terminated, truncated) of the given rows; rows marked bad are not stepped."""
        n = len(rows)
        obs, rew = np.zeros((n, self.obs_dim)), np.zeros(n)
        te, tu = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        discrete = actions.ndim == 1
        for j, i in enumerate(rows):
            if not bad[j]:
                obs[j], rew[j], te[j], tu[j], _ = self.envs[i].step(int(actions[j]) if discrete else actions[j])
        return obs, rew, te, tu


class _NativeEngine:
    """gymnasium.make_vec(env_id, num_envs=E, vectorization_mode="vector_entry_point"), every row set to
    its own seed's reset state by the task's vector_reset; ended rows are stepped, autoreset and ignored."""

    def __init__(self, task: GymnasiumTask, seeds: np.ndarray, prepared: Any) -> None:
        self.task, self.seeds, self.prepared = task, seeds, prepared
        self.E = len(seeds)

    def reset(self) -> np.ndarray:
        t = self.task
        if self.E == 0:
            return np.empty((0, t.obs_dim))
        self.venv = t._gym.make_vec(t.env_id, num_envs=self.E, vectorization_mode="vector_entry_point",
                                    max_episode_steps=t.params.max_episode_steps, **t.env_kwargs())
        self.venv.reset(seed=0)  # allocates its state; vector_reset then overwrites every row
        return np.asarray(t.vector_reset(self.venv, self.seeds, self.prepared), dtype=np.float64)

    def step(self, rows, actions, bad):
        full = np.repeat(actions[:1], self.E, axis=0)  # ended rows get a valid placeholder action
        full[rows] = actions
        o, r, te, tu, _ = self.venv.step(full)
        return (np.asarray(o, dtype=np.float64)[rows], np.asarray(r, dtype=np.float64)[rows],
                np.asarray(te, dtype=bool)[rows], np.asarray(tu, dtype=bool)[rows])


__all__ = ["FAILURE_RULES", "Episodes", "GymnasiumParams", "GymnasiumTask", "import_gymnasium"]
