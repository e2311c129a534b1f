"""The ask/tell contract every algorithm implements, its typed config, and helpers they share.

    alg = make_algorithm("reps", {"eps": 0.5})
    state = alg.init(mu0, sigma0)                 # immutable
    plan = alg.plan(state)                        # the distribution of the next batch (workers draw it)
    state, info = alg.tell(state, replay)         # replay.newest was drawn from plan(state)
    cost, collision = alg.inrun_bound(state, replay.window(L), delta)  # PAC bounds of alg.policy(state)

The diagonal-Gaussian methods (RWR, REPS, PGPE, LSFD, PROPS) subclass DiagonalAlgorithm, which
holds their shared init, plan and policy; each writes only its update rule (`tell`).

The algorithms never draw samples: workers do, from the plan, with props.sampling.draw_gains, so a
run is the same whatever the number of workers. States are frozen dataclasses of read-only arrays
and plain numbers; `tell` returns a new state. A checkpoint stores a state as plain data, never as a
pickle:

    values, arrays = alg.state_to_data(state)     # JSON values, float64 arrays (exact round trip)
    state = alg.state_from_data(values, arrays, history)   # history: the batches told so far,
                                                  # read only where alg.needs_history (CMA-ES)

Configs are frozen dataclasses with a one-line doc per field (`field_docs`), validated on
construction (types by props.typed from the field hints, ranges by `validate`), built from a plain
dict (TOML, CLI) by `from_dict`, which refuses unknown or mistyped keys by name, and exported by
`to_dict` (dataclasses.asdict).
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ..bound import BoundResult, inrun_bound
from ..replay import Batch, Replay
from ..sampling import SamplingPlan
from ..typed import TypedError, check_value, field_hints
from ..typed import from_dict as typed_from_dict


def doc(default: Any, text: str) -> Any:
    """A config field with its default and one-line documentation."""
    return field(default=default, metadata={"doc": text})


def _config_error(cls: type, e: TypedError) -> ValueError:
    """props.typed's error in the words configs have always used ("PROPSConfig.M must be int, got
    '300' (str)"): the CLI prints them and users know them. A range check's own error is kept as is."""
    name = cls.__name__
    if e.kind == "range" and e.cause is not None:
        return e.cause
    if e.kind == "unknown":
        message = f"unknown {name} key(s) {[str(k) for k in e.keys]}; valid keys: {list(e.known)}"
    elif e.kind == "type" and e.path:
        message = f"{name}.{e.path} must be {e.expected}, got {e.got}"
    elif e.path:
        message = f"{name}.{e.path}: {e.reason}"
    else:
        message = f"{name}: {e.reason}"
    return TypedError(e.path, e.reason, where=name, kind=e.kind, expected=e.expected, value=e.value, keys=e.keys,
                      known=e.known, cause=e.cause, message=message)


@dataclass(frozen=True)
class AlgorithmConfig:
    """Fields every algorithm has. Subclasses add theirs and extend `validate`."""

    M: int = doc(300, "samples per batch: the batch size workers draw from plan(state) (paper: 300)")
    L: int = doc(20, "batches in the replay window the bound is computed on; PROPS optimizes over them (paper: 20)")
    delta: float = doc(0.05, "confidence: the reported cost and collision bounds hold jointly w.p. >= 1 - delta (paper: 0.05)")
    sigma_floor: float = doc(1e-6, "lower limit on every sigma_k, in gain units (weighted-MLE methods shrink sigma geometrically)")

    def __post_init__(self) -> None:
        # Types first (props.typed, from the field hints), so that validate() compares numbers.
        # A config built directly in Python gets the same checks as one from a dict.
        hints = field_hints(type(self))
        for f in dataclasses.fields(self):
            try:
                value = check_value(hints[f.name], getattr(self, f.name), f.name)
            except TypedError as e:
                raise _config_error(type(self), e) from None
            object.__setattr__(self, f.name, value)
        self.validate()

    def validate(self) -> None:
        """Range checks that need no knowledge of n (those that do are in Algorithm.init)."""
        _require(self, "M", self.M >= 1, "must be >= 1")
        _require(self, "L", self.L >= 1, "must be >= 1")
        _require(self, "delta", 0.0 < self.delta < 1.0, "must be in (0, 1)")
        _require(self, "sigma_floor", math.isfinite(self.sigma_floor) and self.sigma_floor > 0, "must be finite and > 0")

    @classmethod
    def from_dict(cls, values: Mapping | None) -> "AlgorithmConfig":
        """Build from a plain mapping (TOML, CLI); unknown keys or wrong types raise ValueError naming them."""
        try:
            return typed_from_dict(cls, {} if values is None else values, cls.__name__)
        except TypedError as e:
            raise _config_error(cls, e) from None

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def field_docs(cls) -> dict[str, str]:
        """{field name: one-line doc}, e.g. for CLI help."""
        return {f.name: f.metadata.get("doc", "") for f in dataclasses.fields(cls)}


def _require(config: AlgorithmConfig, name: str, ok: bool, what: str) -> None:
    if not ok:
        raise ValueError(f"{type(config).__name__}.{name} {what}, got {getattr(config, name)!r}")


def frozen_array(value, dtype=np.float64) -> np.ndarray:
    arr = np.array(value, dtype=dtype, copy=True)
    arr.setflags(write=False)
    return arr


def info_dict(**values) -> dict:
    """A JSON-able info dict: numpy scalars to float/int, bools to int, non-finite floats dropped."""
    out = {}
    for key, value in values.items():
        if value is None:
            continue
        if isinstance(value, (bool, np.bool_)):
            out[key] = int(value)
        elif isinstance(value, (int, np.integer)):
            out[key] = int(value)
        else:
            value = float(value)
            if math.isfinite(value):
                out[key] = value
    return out


class Algorithm(ABC):
    """One policy-search method behind ask/tell. Holds only its config; all else is in the state."""

    name: ClassVar[str]
    config_class: ClassVar[type[AlgorithmConfig]]
    state_class: ClassVar[type]
    # True where the state is rebuilt from every batch told so far (state_from_data's history), not
    # read from its own data: the checkpoint then keeps all batches on disk, not only the replay's.
    needs_history: ClassVar[bool] = False

    def __init__(self, config: AlgorithmConfig | dict | None = None) -> None:
        if config is None or isinstance(config, dict):
            config = self.config_class.from_dict(config)
        if not isinstance(config, self.config_class):
            raise TypeError(f"{type(self).__name__} needs a {self.config_class.__name__}, got {type(config).__name__}")
        self.config = config

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.config!r})"

    @abstractmethod
    def init(self, mu0, sigma0) -> Any:
        """The state of iteration 0. mu0: (n,). sigma0: (n,) or a scalar, > 0."""

    @abstractmethod
    def plan(self, state) -> SamplingPlan:
        """The distribution the next batch (config.M samples) is drawn from."""

    @abstractmethod
    def tell(self, state, replay: Replay) -> tuple[Any, dict]:
        """(new state, info) from the replay whose newest batch was drawn from plan(state). `state`
        itself is left as it was (states are values): a run that rewinds past a liar returns to it."""

    @abstractmethod
    def policy(self, state) -> SamplingPlan:
        """The current policy nu (non-antithetic): the one whose bound is reported."""

    def inrun_bound(self, state, replay: Replay, delta: float,
                    alpha_hints: tuple[float | None, float | None] = (None, None)) -> tuple[BoundResult, BoundResult]:
        """(cost bound, collision bound) of policy(state) on `replay` (the run passes its window of
        L batches), the paper's in-run bound (eq. 5), holding jointly with probability >= 1 - delta
        (delta/2 each); undefined (BoundResult.value None) where the policy leaves the domain. The
        alpha searches start from alpha_hints (the last iteration's (cost, collision) alphas).
        delta and the window are the run's (RunConfig), not config.delta and config.L, which are
        only defaults. Not the held-out certificate (props.certificate)."""
        return inrun_bound(self.policy(state), replay, delta, alpha_hints=alpha_hints)

    # -- the state as plain data (checkpoints) ------------------------------------------------------

    def state_to_data(self, state) -> tuple[dict, dict[str, np.ndarray]]:
        """(values, arrays): the state's numbers as JSON values (floats exact by repr, non-finite ones
        as "inf", "-inf", "nan") and its arrays as float64, which state_from_data turns back into an
        equal state, to the bit."""
        return dataclass_to_data(state)

    def state_from_data(self, values: Mapping, arrays: Mapping[str, np.ndarray], history: Iterable[Batch] = ()):
        """The state that state_to_data gave (values, arrays) for. Refuses (ValueError naming the field)
        an unknown or missing field, a mistyped value, a non-float64 or non-finite array, or a state
        that is no valid policy. `history` (the batches of iterations 0 .. iteration - 1, in order) is
        read only where needs_history."""
        state = dataclass_from_data(self.state_class, values, arrays, f"{self.name} state")
        self._check_state(state)
        return state

    def _check_state(self, state) -> None:
        """What makes a restored state usable: its plan and policy are valid sampling plans."""
        try:
            self.plan(state)
            self.policy(state)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{self.name} state: not a valid policy: {e}") from None

    # -- shared checks ----------------------------------------------------------------------------

    def _initial(self, mu0, sigma0) -> tuple[np.ndarray, np.ndarray]:
        """Validated (mu0 (n,), sigma0 (n,)) as read-only float64 arrays."""
        mu = np.array(mu0, dtype=np.float64)
        if mu.ndim != 1 or mu.size == 0 or not np.all(np.isfinite(mu)):
            raise ValueError(f"{self.name}.init: mu0 must be a finite (n,) array, got shape {mu.shape}")
        sigma = np.array(sigma0, dtype=np.float64)
        if sigma.ndim == 0:
            sigma = np.full(mu.shape, float(sigma))
        if sigma.shape != mu.shape:
            raise ValueError(f"{self.name}.init: sigma0 must be a scalar or have shape {mu.shape} like mu0, got {sigma.shape}")
        if not np.all(np.isfinite(sigma)) or np.any(sigma <= 0):
            raise ValueError(f"{self.name}.init: sigma0 must be finite and > 0, got {sigma.tolist()}")
        if np.any(sigma < self.config.sigma_floor):
            raise ValueError(f"{self.name}.init: sigma0 {sigma.tolist()} is below sigma_floor = {self.config.sigma_floor}")
        return frozen_array(mu), frozen_array(sigma)

    def _newest(self, state, replay: Replay):
        """The replay's newest batch, checked to be a full batch drawn from plan(state)."""
        batch = self._full(replay)
        if not batch.plan.draws_as(self.plan(state)):
            raise ValueError(f"{self.name}.tell: the replay's newest batch was not drawn from plan(state)")
        return batch

    def _full(self, replay: Replay):
        """The replay's newest batch, checked to be a full batch."""
        if not isinstance(replay, Replay):
            raise TypeError(f"{self.name}.tell needs a Replay, got {type(replay).__name__}")
        batch = replay.newest
        if batch.M != self.config.M:
            raise ValueError(f"{self.name}.tell: the newest batch has M = {batch.M} samples, config.M = {self.config.M}")
        return batch


def weighted_mle(xi: np.ndarray, p: np.ndarray, unbiased: bool, sigma_floor: float):
    """Weighted maximum likelihood of a diagonal Gaussian, shared by RWR and REPS.

    xi: (M, n). p: (M,) weights summing to 1. mu' = sum_j p_j xi_j;
    sigma'^2 = sum_j p_j (xi_j - mu')^2 / Z, Z = 1 (biased) or 1 - sum_j p_j^2 (unbiased). With an
    effective sample size ESS = 1 / sum p_j^2 near 1 the unbiased Z -> 0 is ill-posed, so the
    biased estimate is used below ESS = 1.5. sigma' is floored at sigma_floor.
    Returns (mu' (n,), sigma' (n,), ESS).
    """
    sum_p2 = float(np.sum(p * p))
    ess = 1.0 / sum_p2
    mu = p @ xi
    var = p @ (xi - mu) ** 2
    if unbiased and ess >= 1.5:
        var = var / (1.0 - sum_p2)
    sigma = np.maximum(np.sqrt(var), sigma_floor)
    return mu, sigma, ess


@dataclass(frozen=True)
class DiagState:
    """State of a diagonal-Gaussian method: the iteration count and nu = (mu (n,), sigma (n,))."""

    iteration: int
    mu: np.ndarray
    sigma: np.ndarray


class DiagonalAlgorithm(Algorithm):
    """An algorithm whose state is a DiagState (RWR, REPS, PGPE, LSFD, PROPS): its policy is
    nu = N(mu, diag sigma^2), and the next batch is drawn from nu itself, in antithetic pairs where
    `antithetic` (PGPE). Subclasses write their update rule (`tell`); a state with more fields than
    (iteration, mu, sigma) at iteration 0 needs its own `init`."""

    antithetic: ClassVar[bool] = False

    def init(self, mu0, sigma0) -> DiagState:
        mu, sigma = self._initial(mu0, sigma0)
        return self.state_class(0, mu, sigma)

    def plan(self, state: DiagState) -> SamplingPlan:
        return SamplingPlan(state.mu, state.sigma, antithetic=self.antithetic)

    def policy(self, state: DiagState) -> SamplingPlan:
        return SamplingPlan(state.mu, state.sigma)


# ---- states as plain data ---------------------------------------------------------------------------

_NONFINITE = {"inf": math.inf, "-inf": -math.inf, "nan": math.nan}


def float_to_data(value) -> float | str:
    """A float as a JSON value: itself if finite (json writes repr, which reads back to the same
    double), else "inf", "-inf" or "nan" (JSON has no such numbers)."""
    value = float(value)
    if math.isfinite(value):
        return value
    return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")


def float_from_data(value, where: str) -> float:
    if isinstance(value, str) and value in _NONFINITE:
        return _NONFINITE[value]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{where} must be a number, got {value!r}")
    return float(value)


def dataclass_to_data(state) -> tuple[dict, dict[str, np.ndarray]]:
    """(values, arrays) of a frozen dataclass of ints, floats, bools, strings, None and float64 arrays."""
    values: dict = {}
    arrays: dict[str, np.ndarray] = {}
    for f in dataclasses.fields(state):
        value = getattr(state, f.name)
        if isinstance(value, np.ndarray):
            if value.dtype != np.float64:
                raise TypeError(f"{type(state).__name__}.{f.name}: only float64 arrays are stored, got {value.dtype}")
            arrays[f.name] = value
        elif value is None or isinstance(value, (bool, str)):
            values[f.name] = value
        elif isinstance(value, np.bool_):
            values[f.name] = bool(value)
        elif isinstance(value, (int, np.integer)):
            values[f.name] = int(value)
        elif isinstance(value, (float, np.floating)):
            values[f.name] = float_to_data(value)
        else:
            raise TypeError(f"{type(state).__name__}.{f.name}: {type(value).__name__} is not plain data")
    return values, arrays


def _options(hint) -> set:
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        return set(typing.get_args(hint))
    return {hint}


def dataclass_from_data(cls: type, values: Mapping, arrays: Mapping[str, np.ndarray], where: str):
    """The `cls` instance (values, arrays) describe, each field checked against its type hint."""
    if not isinstance(values, Mapping):
        raise ValueError(f"{where}: values must be a mapping, got {type(values).__name__}")
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    both = sorted(set(values) & set(arrays))
    unknown = sorted((set(values) | set(arrays)) - set(names), key=str)
    if both or unknown:
        raise ValueError(f"{where}: " + (f"fields {both} given twice" if both else f"unknown fields {unknown}") +
                         f"; {cls.__name__} has {names}")
    hints = typing.get_type_hints(cls)
    out = {}
    for name in names:
        options, path = _options(hints[name]), f"{where}.{name}"
        if name in arrays:
            if np.ndarray not in options:
                raise ValueError(f"{path} must not be an array")
            arr = arrays[name]
            if not isinstance(arr, np.ndarray) or arr.dtype != np.float64 or arr.ndim not in (1, 2):
                got = f"{arr.dtype} {arr.shape}" if isinstance(arr, np.ndarray) else type(arr).__name__
                raise ValueError(f"{path} must be a float64 array of 1 or 2 dimensions, got {got}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{path} must be finite")
            out[name] = frozen_array(arr)
            continue
        if name not in values:
            raise ValueError(f"{path} is missing")
        value = values[name]
        if value is None:
            if type(None) not in options:
                raise ValueError(f"{path} must not be null")
            out[name] = None
        elif bool in options:
            if not isinstance(value, bool):
                raise ValueError(f"{path} must be true or false, got {value!r}")
            out[name] = value
        elif int in options and float not in options:
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{path} must be an integer >= 0, got {value!r}")
            out[name] = value
        elif float in options:
            out[name] = float_from_data(value, path)
        elif str in options:
            if not isinstance(value, str):
                raise ValueError(f"{path} must be a string, got {value!r}")
            out[name] = value
        else:
            raise ValueError(f"{path} must be an array, got {value!r}")
    return cls(**out)
