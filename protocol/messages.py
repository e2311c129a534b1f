"""The messages of the worker protocol, as typed values; see docs/protocol.md for the bytes.

Every message is a msgpack map carrying `v` (schema version), `type`, `run` and `it` (iteration).
`decode(raw, *types)` returns the typed message or raises ProtocolError with a reason code.
A message's fields and their type hints are its schema: props.typed checks them (the one validator
of configs, task specs and messages), `validate` checks across fields.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar

import numpy as np

from props.typed import TypedError, from_dict

from .codec import SCHEMA_VERSION, ProtocolError, decode_array, encode_array, pack, unpack
from .keys import check_id

MAX_SAMPLES = 100_000  # M per batch or K per evaluation
MAX_GAINS = 64
MAX_RETRY_S = 3600.0  # a wait longer than this is not a wait
# What a policy's batch is for. "train": a batch of the search (seed streams of props.sampling's
# "train" purpose). "certify/policy": held-out samples of a final policy; "certify/gains": held-out
# rollouts of one fixed gain vector (mu; factor all zeros), both from the "certify" streams, which
# no training batch uses.
JOBS = ("train", "certify/policy", "certify/gains")


def _wire_id(value: str) -> str:
    """Run and worker ids become key chunks (protocol.keys.check_id)."""
    return check_id(value, "id")


def _iteration(value: int) -> int:
    if value < 0:
        raise ValueError(f"must be >= 0, got {value}")
    return value


def _wire_array(value) -> np.ndarray:
    """An array map -> ndarray; its ProtocolError (bad_array, oversized, non_finite) keeps its code."""
    return decode_array(value, "array")


def _lease_key(value: str) -> str:
    if value and not (len(value) == LEASE_KEY_HEX and all(c in "0123456789abcdef" for c in value)):
        raise ValueError(f"a lease key is {LEASE_KEY_HEX} lowercase hex digits, got {len(value)} characters")
    return value


# A lease's key: 128 random bits the coordinator draws for each lease and sends only in the reply to
# the request that got it. A submission must carry it, so a client that knows a worker's id (from
# its liveliness token or the events) still cannot submit for that worker's lease.
LEASE_KEY_HEX = 32


# The field kinds of the wire, as type hints (props.typed checks them): a bare `float` is a finite
# number (NaN and infinities are refused), `int` is never a bool, `dict` has str keys.
Id = Annotated[str, _wire_id]  # a key chunk: 1-64 of A-Z a-z 0-9 _ -
Iteration = Annotated[int, _iteration]
Array = Annotated[Any, _wire_array]  # {dtype, shape, data} on the wire, an ndarray once decoded
LeaseKey = Annotated[str, _lease_key]


def _message(cls):
    """@dataclass(frozen=True), and FIELDS: the names of the message's fields beyond v and type,
    read off the dataclass (its hints are the schema), so that a field is declared once."""
    cls = dataclass(frozen=True)(cls)
    cls.FIELDS = tuple(f.name for f in dataclasses.fields(cls))
    return cls


@_message
class Message:
    """Base: a run id and an iteration on every message. Each field's type hint is its wire
    schema; `validate` holds the checks across fields."""

    TYPE: ClassVar[str] = ""
    FIELDS: ClassVar[tuple[str, ...]] = ("run", "it")
    run: Id
    it: Iteration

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
        """The decoded map (v and type already checked by decode) -> the message, or ProtocolError.
        Every field must be present, defaults included: the wire has no optional fields."""
        values = {k: v for k, v in obj.items() if k not in ("v", "type")}
        try:
            msg = from_dict(cls, values, cls.TYPE, require_all=True)
        except TypedError as e:
            raise _protocol_error(cls.TYPE, e) from None
        msg.validate()
        return msg


def _protocol_error(type_: str, e: TypedError) -> ProtocolError:
    """props.typed's refusal as a ProtocolError: an array keeps the code decode_array gave it
    (bad_array, oversized, non_finite), everything else about a field is bad_field."""
    keys = sorted(str(k) for k in e.keys)
    if e.kind == "missing":
        return ProtocolError("bad_field", f"{type_}: missing field(s) {keys}")
    if e.kind == "unknown":
        return ProtocolError("bad_field", f"{type_}: unknown field(s) {keys}")
    if isinstance(e.cause, ProtocolError):
        return ProtocolError(e.cause.code, f"{type_}.{e.path}: {e.cause}")
    if e.kind == "type":
        return ProtocolError("bad_field", f"{type_}.{e.path}: expected {e.expected}, got {e.got}")
    return ProtocolError("bad_field", f"{type_}.{e.path}: {e.reason}")


@_message
class Policy(Message):
    """The coordinator's current sampling plan: workers draw sample j from (seed, it, j) and it."""

    TYPE: ClassVar[str] = "policy"
    job: str  # one of JOBS: the seed streams the batch is drawn from, and whether its gains are fixed
    task: dict  # the complete task spec (rollout_worker.tasks.make_task)
    algorithm: str
    M: int  # samples in this iteration's batch: indices 0 .. M-1
    seed: int  # seed root
    mu: Array  # (n,)
    factor: Array  # (n,) sigma, or (n, n) lower-triangular
    antithetic: bool
    b: float  # the declared cost bound
    # The run's revision: how many times it rewound past a liar caught late (docs/protocol.md,
    # "Rewinds"). An iteration drawn again has a new rev and another policy; same seeds, same indices.
    rev: int = 0

    def validate(self) -> None:
        if self.rev < 0:
            raise ProtocolError("bad_field", f"policy.rev must be >= 0, got {self.rev}")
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
        if self.job not in JOBS:
            raise ProtocolError("bad_field", f"policy.job must be one of {list(JOBS)}, got {self.job!r}")
        f = self.factor
        if self.job == "certify/gains":
            if f.shape != (n,) or np.any(f != 0) or self.antithetic:
                raise ProtocolError("bad_field", "policy of job certify/gains: factor must be (n,) zeros and antithetic false (every sample runs mu)")
            return
        # What a worker cannot sample from is refused here, not discovered inside its loop.
        if f.ndim == 1 and np.any(f <= 0):
            raise ProtocolError("bad_field", "policy.factor (sigma) must be > 0")
        if f.ndim == 2 and (np.any(np.triu(f, 1) != 0) or np.any(np.diag(f) <= 0)):
            raise ProtocolError("bad_field", "policy.factor (n, n) must be lower-triangular with a positive diagonal")

    @property
    def purpose(self) -> str:
        """The props.sampling purpose of this batch's seed streams."""
        return "train" if self.job == "train" else "certify"


@_message
class LeaseRequest(Message):
    """A worker asks for work. `rate` is its measured samples/s (0: unknown) to size the lease."""

    TYPE: ClassVar[str] = "lease_request"
    worker: Id
    rate: float

    def validate(self) -> None:
        if self.rate < 0:
            raise ProtocolError("bad_field", f"lease_request.rate must be >= 0, got {self.rate}")


@_message
class Lease(Message):
    """Sample indices [start, stop) of iteration `it`, to be submitted within `deadline_s`. `last`:
    no index of the batch is left unleased after this one, so the worker may start on the seed-only
    work of the next iteration as soon as it has sent its results."""

    TYPE: ClassVar[str] = "lease"
    lease: int
    start: int
    stop: int
    deadline_s: float
    last: bool = False
    key: LeaseKey = ""  # the lease's key, to be sent back with its results (LEASE_KEY_HEX)
    rev: int = 0  # the revision of the policy it is of (Policy.rev): work on that policy only

    def validate(self) -> None:
        if self.rev < 0:
            raise ProtocolError("bad_field", f"lease.rev must be >= 0, got {self.rev}")
        if not 0 <= self.start < self.stop <= MAX_SAMPLES:
            raise ProtocolError("bad_field", f"lease: need 0 <= start < stop <= {MAX_SAMPLES}, got [{self.start}, {self.stop})")


@_message
class Wait(Message):
    """No work now (batch fully leased, update running, run finished): ask again after retry_s."""

    TYPE: ClassVar[str] = "wait"
    retry_s: float
    reason: str
    finished: bool = False

    def validate(self) -> None:
        if not 0 <= self.retry_s <= MAX_RETRY_S:
            raise ProtocolError("bad_field", f"wait.retry_s must be in [0, {MAX_RETRY_S}], got {self.retry_s}")


@_message
class Submit(Message):
    """A lease's results. xi is echoed so the coordinator can check it against (seed, it, j)."""

    TYPE: ClassVar[str] = "submit"
    lease: int
    worker: Id
    start: int
    stop: int
    xi: Array  # (k, n) float64
    costs: Array  # (k,) float64
    collided: Array  # (k,) bool (uint8 on the wire)
    sim_s: float  # seconds of simulation, for throughput
    key: LeaseKey = ""  # the key its lease came with: results without it are not the holder's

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


@_message
class Ack(Message):
    """The coordinator's answer to a submit: how many samples it took and how many it had already."""

    TYPE: ClassVar[str] = "ack"
    lease: int
    accepted: int
    duplicates: int


@_message
class Reject(Message):
    """A refusal with a machine-readable code and a human reason; sent as a query error reply."""

    TYPE: ClassVar[str] = "reject"
    code: str
    reason: str


@_message
class StopRequest(Message):
    """Ask a run to stop cleanly at its next iteration boundary (props-coord stop, the dashboard's
    stop button); on the secure profile only the operator identity may send it (deploy/)."""

    TYPE: ClassVar[str] = "stop"
    by: Id  # who asks, for the log and the event
    reason: str

    def validate(self) -> None:
        if len(self.reason) > 512:
            raise ProtocolError("bad_field", f"stop.reason: at most 512 characters, got {len(self.reason)}")


MESSAGES = {m.TYPE: m for m in (Policy, LeaseRequest, Lease, Wait, Submit, Ack, Reject, StopRequest)}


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
