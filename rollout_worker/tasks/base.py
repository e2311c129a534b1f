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


class TaskSpecError(ValueError):
    """A task spec this worker cannot run; the message names the field and how to fix it."""


@dataclass(frozen=True)
class SimResult:
    """costs: (B,) float64 in [0, b]; collided: (B,) bool; trajectories: (B, T+1, d) or None."""

    costs: np.ndarray
    collided: np.ndarray
    trajectories: np.ndarray | None = None


def params_from_dict(cls: type, values: Any, where: str):
    """Build the frozen params dataclass `cls` from a dict, refusing unknown/missing/mistyped fields."""
    if not isinstance(values, dict):
        raise TaskSpecError(f"{where} must be a mapping, got {type(values).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise TaskSpecError(f"{where}: unknown parameter(s) {unknown}; this worker knows {sorted(fields)}")
    missing = sorted(set(fields) - set(values))
    if missing:
        raise TaskSpecError(f"{where}: missing parameter(s) {missing}; a spec must state every parameter")
    out = {}
    for name, f in fields.items():
        v = values[name]
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        try:
            if isinstance(default, bool):
                if not isinstance(v, bool):
                    raise TypeError
                out[name] = v
            elif isinstance(default, int):
                if isinstance(v, bool) or not isinstance(v, int):
                    raise TypeError
                out[name] = v
            elif isinstance(default, float):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                    raise TypeError
                out[name] = float(v)
            elif isinstance(default, tuple):
                if not isinstance(v, (list, tuple)) or len(v) != len(default):
                    raise TypeError
                vv = tuple(float(x) for x in v)
                if not all(np.isfinite(vv)):
                    raise TypeError
                out[name] = vv
            elif isinstance(default, str):
                if not isinstance(v, str):
                    raise TypeError
                out[name] = v
            else:
                out[name] = v
        except (TypeError, ValueError):
            raise TaskSpecError(
                f"{where}.{name}: expected {type(default).__name__}"
                + (f" of length {len(default)}" if isinstance(default, tuple) else "")
                + f" (finite), got {v!r}"
            ) from None
    try:
        return cls(**out)
    except ValueError as e:  # the dataclass's own range checks
        raise TaskSpecError(f"{where}: {e}") from None


def params_to_dict(params) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(params).items()}


class Task(ABC):
    """A scenario a worker can simulate. Subclasses set the class attributes and Params."""

    name: ClassVar[str]
    version: ClassVar[int]
    gain_names: ClassVar[tuple[str, ...]]
    Params: ClassVar[type]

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
