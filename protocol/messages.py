"""The messages of the worker protocol, as typed values; see docs/protocol.md for the bytes.

Every message is a msgpack map carrying `v` (schema version), `type`, `run` and `it` (iteration).
`decode(raw, *types)` returns the typed message or raises ProtocolError with a reason code.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from .codec import SCHEMA_VERSION, ProtocolError, decode_array, encode_array, pack, unpack
from .keys import check_id

MAX_SAMPLES = 100_000  # M per batch or K per evaluation
MAX_GAINS = 64
MAX_RETRY_S = 3600.0  # a wait longer than this is not a wait


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _check(value, kind, name: str):
    """Validate one decoded field; kind is a python type, 'array', 'id' or 'real'."""
    if kind == "array":
        return decode_array(value, name)
    if kind == "id":
        try:
            return check_id(value, name)
        except ValueError as e:
            raise ProtocolError("bad_field", str(e)) from None
    if kind == "real":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
            raise ProtocolError("bad_field", f"{name}: expected a finite number, got {value!r}")
        return float(value)
    if kind is int:
        if not _is_int(value):
            raise ProtocolError("bad_field", f"{name}: expected an integer, got {value!r}")
        return value
    if kind is str and isinstance(value, str):
        return value
    if kind is bool and isinstance(value, bool):
        return value
    if kind is dict and isinstance(value, dict):
        return value
    if kind not in (str, bool, dict):
        raise AssertionError(kind)
    raise ProtocolError("bad_field", f"{name}: expected {kind.__name__}, got {type(value).__name__}")


@dataclass(frozen=True)
class Message:
    """Base: a run id and an iteration on every message."""

    TYPE: ClassVar[str] = ""
    FIELDS: ClassVar[dict[str, Any]] = {}
    run: str
    it: int

    def to_wire(self) -> dict:
        out = {"v": SCHEMA_VERSION, "type": self.TYPE}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = encode_array(v) if isinstance(v, np.ndarray) else v
        return out

    def encode(self) -> bytes:
        return pack(self.to_wire())

    def validate(self) -> None:
        """Cross-field checks beyond types; raise ProtocolError."""

    @classmethod
    def from_wire(cls, obj: dict) -> "Message":
        expected = {"v", "type", *cls.FIELDS}
        missing, unknown = sorted(expected - set(obj)), sorted(set(obj) - expected)
        if missing:
            raise ProtocolError("bad_field", f"{cls.TYPE}: missing field(s) {missing}")
        if unknown:
            raise ProtocolError("bad_field", f"{cls.TYPE}: unknown field(s) {unknown}")
        values = {name: _check(obj[name], kind, f"{cls.TYPE}.{name}") for name, kind in cls.FIELDS.items()}
        if values["it"] < 0:
            raise ProtocolError("bad_field", f"{cls.TYPE}.it must be >= 0, got {values['it']}")
        msg = cls(**values)
        msg.validate()
        return msg


def _base(**fields) -> dict:
    return {"run": "id", "it": int, **fields}


@dataclass(frozen=True)
class Policy(Message):
    """The coordinator's current sampling plan: workers draw sample j from (seed, it, j) and it."""

    TYPE: ClassVar[str] = "policy"
    FIELDS: ClassVar[dict] = _base(
        job=str, task=dict, algorithm=str, M=int, seed=int, mu="array", factor="array", antithetic=bool, b="real"
    )
    job: str  # "train" or "eval/<name>": the seed space and the meaning of `it`
    task: dict  # the complete task spec (rollout_worker.tasks.make_task)
    algorithm: str
    M: int  # samples in this iteration's batch: indices 0 .. M-1
    seed: int  # seed root
    mu: np.ndarray  # (n,)
    factor: np.ndarray  # (n,) sigma, or (n, n) lower-triangular
    antithetic: bool
    b: float  # the declared cost bound

    def validate(self) -> None:
        if not 1 <= self.M <= MAX_SAMPLES:
            raise ProtocolError("bad_field", f"policy.M must be in [1, {MAX_SAMPLES}], got {self.M}")
        if not 0 <= self.seed < 2**63:
            raise ProtocolError("bad_field", f"policy.seed must be in [0, 2^63), got {self.seed}")
        n = self.mu.shape[0] if self.mu.ndim == 1 else -1
        if not 1 <= n <= MAX_GAINS or self.factor.shape not in ((n,), (n, n)):
            raise ProtocolError(
                "bad_shape", f"policy: mu must be (n,) with 1 <= n <= {MAX_GAINS} and factor (n,) or (n, n); got {self.mu.shape} and {self.factor.shape}"
            )
        if self.b <= 0:
            raise ProtocolError("bad_field", f"policy.b must be > 0, got {self.b}")
        # What a worker cannot sample from is refused here, not discovered inside its loop.
        f = self.factor
        if f.ndim == 1 and np.any(f <= 0):
            raise ProtocolError("bad_field", "policy.factor (sigma) must be > 0")
        if f.ndim == 2 and (np.any(np.triu(f, 1) != 0) or np.any(np.diag(f) <= 0)):
            raise ProtocolError("bad_field", "policy.factor (n, n) must be lower-triangular with a positive diagonal")


@dataclass(frozen=True)
class LeaseRequest(Message):
    """A worker asks for work. `rate` is its measured samples/s (0: unknown) to size the lease."""

    TYPE: ClassVar[str] = "lease_request"
    FIELDS: ClassVar[dict] = _base(worker="id", rate="real")
    worker: str
    rate: float

    def validate(self) -> None:
        if self.rate < 0:
            raise ProtocolError("bad_field", f"lease_request.rate must be >= 0, got {self.rate}")


@dataclass(frozen=True)
class Lease(Message):
    """Sample indices [start, stop) of iteration `it`, to be submitted within `deadline_s`. `last`:
    no index of the batch is left unleased after this one, so the worker may start on the seed-only
    work of the next iteration as soon as it has sent its results."""

    TYPE: ClassVar[str] = "lease"
    FIELDS: ClassVar[dict] = _base(lease=int, start=int, stop=int, deadline_s="real", last=bool)
    lease: int
    start: int
    stop: int
    deadline_s: float
    last: bool = False

    def validate(self) -> None:
        if not 0 <= self.start < self.stop <= MAX_SAMPLES:
            raise ProtocolError("bad_field", f"lease: need 0 <= start < stop <= {MAX_SAMPLES}, got [{self.start}, {self.stop})")


@dataclass(frozen=True)
class Wait(Message):
    """No work now (batch fully leased, update running, run finished): ask again after retry_s."""

    TYPE: ClassVar[str] = "wait"
    FIELDS: ClassVar[dict] = _base(retry_s="real", reason=str, finished=bool)
    retry_s: float
    reason: str
    finished: bool = False

    def validate(self) -> None:
        if not 0 <= self.retry_s <= MAX_RETRY_S:
            raise ProtocolError("bad_field", f"wait.retry_s must be in [0, {MAX_RETRY_S}], got {self.retry_s}")


@dataclass(frozen=True)
class Submit(Message):
    """A lease's results. xi is echoed so the coordinator can check it against (seed, it, j)."""

    TYPE: ClassVar[str] = "submit"
    FIELDS: ClassVar[dict] = _base(
        lease=int, worker="id", start=int, stop=int, xi="array", costs="array", collided="array", sim_s="real"
    )
    lease: int
    worker: str
    start: int
    stop: int
    xi: np.ndarray  # (k, n) float64
    costs: np.ndarray  # (k,) float64
    collided: np.ndarray  # (k,) bool (uint8 on the wire)
    sim_s: float  # seconds of simulation, for throughput

    def validate(self) -> None:
        k = self.stop - self.start
        if not 0 <= self.start < self.stop <= MAX_SAMPLES:
            raise ProtocolError("bad_field", f"submit: need 0 <= start < stop <= {MAX_SAMPLES}, got [{self.start}, {self.stop})")
        if self.xi.ndim != 2 or self.xi.shape[0] != k or self.costs.shape != (k,) or self.collided.shape != (k,):
            raise ProtocolError(
                "bad_shape",
                f"submit for [{self.start}, {self.stop}) needs xi ({k}, n), costs ({k},), collided ({k},); "
                f"got {self.xi.shape}, {self.costs.shape}, {self.collided.shape}",
            )
        if self.xi.dtype != np.float64 or self.costs.dtype != np.float64:
            raise ProtocolError("bad_array", "submit: xi and costs must be float64 (<f8)")
        if self.collided.dtype != np.uint8 or np.any(self.collided > 1):
            raise ProtocolError("bad_array", "submit: collided must be 0/1 bytes (|u1)")
        if self.sim_s < 0:
            raise ProtocolError("bad_field", "submit.sim_s must be >= 0")
        object.__setattr__(self, "collided", self.collided.astype(bool))


@dataclass(frozen=True)
class Ack(Message):
    """The coordinator's answer to a submit: how many samples it took and how many it had already."""

    TYPE: ClassVar[str] = "ack"
    FIELDS: ClassVar[dict] = _base(lease=int, accepted=int, duplicates=int)
    lease: int
    accepted: int
    duplicates: int


@dataclass(frozen=True)
class Reject(Message):
    """A refusal with a machine-readable code and a human reason; sent as a query error reply."""

    TYPE: ClassVar[str] = "reject"
    FIELDS: ClassVar[dict] = _base(code=str, reason=str)
    code: str
    reason: str


MESSAGES = {m.TYPE: m for m in (Policy, LeaseRequest, Lease, Wait, Submit, Ack, Reject)}


def decode(raw, *types: type[Message]) -> Message:
    """Bytes -> a typed message of one of `types` (all if none given), or ProtocolError."""
    obj = unpack(raw)
    v = obj.get("v")
    if type(v) is not int or v != SCHEMA_VERSION:  # an integer: 2.0 or True is not version 2
        raise ProtocolError("wrong_version", f"schema version {v!r} is not {SCHEMA_VERSION}; upgrade the older side")
    cls = MESSAGES.get(obj.get("type")) if isinstance(obj.get("type"), str) else None
    if cls is None or (types and cls not in types):
        want = [t.TYPE for t in types] or sorted(MESSAGES)
        raise ProtocolError("wrong_type", f"message type {obj.get('type')!r} is not one of {want}")
    return cls.from_wire(obj)
