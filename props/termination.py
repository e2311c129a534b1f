"""When a run stops: the bound on cost below a threshold (the seed paper's Algorithm 1, line 2),
optionally the bound on collision probability below its own, or a maximum number of iterations.

`check_termination` returns every reason with whether it fired, e.g. {"bound_threshold": True,
"max_iterations": False} (plus "collision_threshold" when that rule is set), so progress can say
why a run ended;
`should_stop` is any of them. An undefined bound (policy outside the domain) never fires a
threshold: there is no certificate to stop on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from .bound import BoundResult

REASONS = ("bound_threshold", "collision_threshold", "max_iterations")


def _doc(default, text):
    return field(default=default, metadata={"doc": text})


@dataclass(frozen=True)
class TerminationConfig:
    """Stopping rules; None disables a rule."""

    bound_threshold: float | None = _doc(None, "stop when the PAC bound on expected cost is <= this")
    collision_threshold: float | None = _doc(None, "stop when the PAC bound on collision probability is <= this")
    max_iterations: int | None = _doc(None, "stop after this many policy updates (tells)")

    def __post_init__(self) -> None:
        for name in ("bound_threshold", "collision_threshold"):
            value = getattr(self, name)
            if value is not None:
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ValueError(f"TerminationConfig.{name} must be a finite number or None, got {value!r}")
                object.__setattr__(self, name, float(value))
        m = self.max_iterations
        if m is not None and (isinstance(m, bool) or not isinstance(m, int) or m < 0):
            raise ValueError(f"TerminationConfig.max_iterations must be an integer >= 0 or None, got {m!r}")

    @classmethod
    def from_dict(cls, values: dict | None) -> "TerminationConfig":
        values = dict(values or {})
        unknown = sorted(set(values) - set(REASONS))
        if unknown:
            raise ValueError(f"unknown TerminationConfig key(s) {unknown}; valid keys: {list(REASONS)}")
        return cls(**values)


def _value(bound: BoundResult | float | None) -> float | None:
    if isinstance(bound, BoundResult):
        return bound.value
    if bound is None:
        return None
    value = float(bound)
    return value if math.isfinite(value) else None


def _below(bound: BoundResult | float | None, threshold: float | None) -> bool:
    value = _value(bound)
    return threshold is not None and value is not None and value <= threshold


def check_termination(iteration: int, cost_bound: BoundResult | float | None, config: TerminationConfig,
                      collision_bound: BoundResult | float | None = None) -> dict[str, bool]:
    """{reason: fired}: "bound_threshold" and "max_iterations" always, "collision_threshold" when set.

    iteration: the iterations done so far (the coordinator's count of batches / policy updates).
    cost_bound, collision_bound: a BoundResult or its value (None, or a non-finite value, is
    undefined and never fires its threshold).
    """
    if not isinstance(config, TerminationConfig):
        raise TypeError(f"config must be a TerminationConfig, got {type(config).__name__}")
    reasons = {
        "bound_threshold": _below(cost_bound, config.bound_threshold),
        "max_iterations": config.max_iterations is not None and iteration >= config.max_iterations,
    }
    if config.collision_threshold is not None:  # only when asked for, so the default dict stays two keys
        reasons["collision_threshold"] = _below(collision_bound, config.collision_threshold)
    return reasons


def should_stop(reasons: dict[str, bool]) -> bool:
    return any(reasons.values())
