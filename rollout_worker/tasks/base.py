"""The task contract: what a worker needs to turn gains and seeds into bounded costs.

A task is fully determined by its spec (a JSON-able dict the coordinator publishes). A worker
builds the task from the spec alone and refuses, with TaskSpecError, any spec it cannot run
exactly: unknown task, unknown version, unknown, missing or mistyped parameter. There is no
silent fallback to defaults, because the bound is only valid for the simulation it was computed on.
"""
from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from props.typed import TypedError, from_dict


class TaskSpecError(ValueError):
    """A task spec this worker cannot run; the message names the field and how to fix it."""


@dataclass(frozen=True)
class SimResult:
    """costs: (B,) float64 in [0, b]; collided: (B,) bool; trajectories: (B, T+1, d) or None."""

    costs: np.ndarray
    collided: np.ndarray
    trajectories: np.ndarray | None = None


def params_from_dict(cls: type, values: Any, where: str):
    """Build the frozen params dataclass `cls` from a dict, refusing unknown/missing/mistyped fields.

    The types are cls's hints, checked by props.typed with every parameter required (require_all):
    a worker must simulate exactly what the coordinator asked, so nothing is filled in from this
    worker's defaults. The class's __post_init__ checks the ranges."""
    try:
        return from_dict(cls, values, where, require_all=True)
    except TypedError as e:
        raise TaskSpecError(_spec_message(e, where)) from None


def _spec_message(e: TypedError, where: str) -> str:
    """The wording of a refused spec: parameters, the expected type, how to fix it."""
    keys = [str(k) for k in e.keys]
    if e.kind == "unknown":
        return f"{where}: unknown parameter(s) {keys}; this worker knows {sorted(e.known)}"
    if e.kind == "missing":
        return f"{where}: missing parameter(s) {keys}; a spec must state every parameter"
    if e.kind == "range":
        return f"{where}: {e.reason}"
    if not e.path:
        return f"{where} must be a mapping, got {type(e.value).__name__}"
    if e.kind == "type":
        return f"{where}.{e.path}: expected {e.expected}, got {e.got}"
    return f"{where}.{e.path}: {e.reason}"


def params_to_dict(params) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(params).items()}


# Bytes one rollout step holds while a lease is simulated, unless a task says otherwise: the heaviest
# built-in task keeps 3 float64 of force noise per step (the quadrotor's prepare), 48 bytes with the
# stacked copy the integrator makes, rounded up. Workers bound a lease's memory by it.
BYTES_PER_ROLLOUT_STEP = 64


class Task(ABC):
    """A scenario a worker can simulate. Subclasses set the class attributes and Params.

    Everything the coordinator needs about a task is declared here, so nothing about tasks is
    hard-coded in coordinator/ (docs/tasks.md is this contract written for users)."""

    name: ClassVar[str]
    version: ClassVar[int]  # bump it whenever simulate's results change: a bound is only valid for its simulation
    gain_names: ClassVar[tuple[str, ...]]
    Params: ClassVar[type]
    description: ClassVar[str] = ""  # one line, for props-worker --list-tasks and --help
    # The stopping rule's default: stop once the cost bound is at or below this; None runs to max_iterations.
    default_bound_threshold: ClassVar[float | None] = None
    # Trajectory columns of the position, (x, y) or (x, y, z), for the trajectory figures; None: no such figure.
    position_axes: ClassVar[tuple[int, ...] | None] = None

    def __init__(self, params=None) -> None:
        self.params = params if params is not None else self.Params()

    @property
    def n(self) -> int:
        return len(self.gain_names)

    @property
    def spec(self) -> dict:
        """JSON-able and complete: make_task(task.spec) simulates exactly the same thing."""
        return {"name": self.name, "version": self.version, "params": params_to_dict(self.params)}

    @classmethod
    def from_spec(cls, spec: dict) -> "Task":
        return cls(params_from_dict(cls.Params, spec.get("params"), f"task spec '{cls.name}' params"))

    @property
    @abstractmethod
    def cost_bound(self) -> float:
        """b: every cost this task returns lies in [0, b], declared before any rollout."""

    @property
    @abstractmethod
    def n_steps(self) -> int:
        """Integration steps per rollout (for rollout-steps/s figures)."""

    @property
    def work_per_rollout(self) -> int:
        """One rollout's time in integration-step equivalents: workers bound a lease's time by it."""
        return int(self.n_steps)

    @property
    def bytes_per_rollout(self) -> int:
        """Memory one rollout holds while its lease is simulated: workers bound a lease's memory by it."""
        return int(self.n_steps) * BYTES_PER_ROLLOUT_STEP

    @abstractmethod
    def default_policy(self) -> tuple[np.ndarray, np.ndarray]:
        """The initial policy (mu_0, sigma_0), each (n,)."""

    @abstractmethod
    def simulate(self, gains: np.ndarray, seeds: np.ndarray, *, trajectories: bool = False, prepared: Any = None) -> SimResult:
        """gains: (B, n) float64, seeds: (B,) uint64 -> SimResult. Row b depends on (gains[b], seeds[b]) only.
        prepared: what prepare(seeds) returned for these very seeds (the same result, sooner)."""

    def prepare(self, seeds: np.ndarray) -> Any:
        """The part of simulate() that depends on the seeds alone (contexts, noise), computed ahead:
        a worker prepares its next lease while the coordinator updates the policy. Default: nothing."""
        return None

    def compile_parts(self) -> tuple[tuple[str, Any], ...]:
        """(name, fn) pairs: each fn() compiles (or loads from numba's cache) a part of the task's
        kernels that the others do not need, so that the processes of a fresh host compile them side
        by side (rollout_worker/batch.py load_kernels). Together they compile every kernel simulate
        uses. Default: one part, a rollout of the default policy."""
        def rollout():
            mu, _ = self.default_policy()
            self.simulate(np.asarray(mu, dtype=np.float64)[None, :], np.zeros(1, dtype=np.uint64))
        return (("simulate", rollout),)

    def check_inputs(self, gains: np.ndarray, seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        gains = np.asarray(gains, dtype=np.float64)
        seeds = np.asarray(seeds, dtype=np.uint64)
        if gains.ndim != 2 or gains.shape[1] != self.n:
            raise ValueError(f"{self.name}: gains must have shape (B, {self.n}), got {gains.shape}")
        if seeds.shape != (gains.shape[0],):
            raise ValueError(f"{self.name}: seeds must have shape ({gains.shape[0]},), got {seeds.shape}")
        if not np.all(np.isfinite(gains)):
            raise ValueError(f"{self.name}: gains must be finite")
        return gains, seeds
