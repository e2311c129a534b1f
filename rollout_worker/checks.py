"""What a worker accepts from the bus: every reply and push read against the run, the task's spec
and this worker's caps before any work (read, check_policy, check_lease, lease_cap, wait_seconds,
check_ack), and the policies and specs it compares (same_policy, spec_key)."""
from __future__ import annotations

import json
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np

from protocol import Ack, Lease, Policy, ProtocolError, Reject, Submit, Wait, decode
from protocol.codec import MAX_MESSAGE_BYTES
from protocol.messages import MAX_SAMPLES, Message

from .tasks import Task, TaskSpecError

if TYPE_CHECKING:
    from .config import WorkerConfig

# |mu| and |factor| at most this: the car's controller saturates every input beyond gains of 1e6
# (CarTask.GAIN_MAX), no trained policy comes near it, and it keeps every drawn gain finite and
# small enough to square in any task: a standard draw is below 8.7 in size (Box-Muller on 53-bit
# uniforms), so |xi| <= 1e6 (1 + 64 x 8.7) < 6e8 and |xi|^2 summed over 64 gains < 3e19.
# mu = sigma = 1e308 decoded fine (finite) and made every gain infinite inside the task.
GAIN_LIMIT = 1e6
# A worker never sleeps longer than this on a `wait`, whatever retry_s says (3600 is a valid
# wait): the coordinator's policy pushes wake it sooner anyway, and a forged wait cost an hour.
MAX_WAIT_S = 2.0
MAX_REPLY_BYTES = 64 * 1024  # a lease, wait, ack or reject is under 5 KiB (a reason is at most 4096 bytes)
MAX_POLICY_BYTES = 256 * 1024  # a policy: mu (n <= 64), factor (n, n) at most 32 KiB, a task spec of a few KiB
SUBMIT_OVERHEAD = 4096  # bytes of a submit beyond its arrays (fields, msgpack framing)


class Take(Enum):
    """What one reply of a query is to the worker that reads it (the replies of every responder
    are read, and a forger may answer first)."""

    ACT = "act"  # act on it at once (work)
    FALLBACK = "fallback"  # only to fall back on: it would make this worker leave or give up
    REFUSE = "refuse"  # unreadable or refused: read the next reply


def read(raw, run: str, *types: type[Message], limit: int = MAX_REPLY_BYTES) -> Message:
    """A reply or push -> its message, or ProtocolError: too large (before decoding anything), not
    one of `types`, malformed, or of another run."""
    if raw is not None and len(raw) > limit:
        raise ProtocolError("oversized", f"{len(raw)} bytes exceed the {limit} a worker reads for {'/'.join(t.TYPE for t in types)}")
    msg = decode(raw, *types)
    if msg.run != run:
        raise ProtocolError("wrong_run", f"{msg.TYPE} of run {msg.run!r}, not {run!r}")
    return msg


def is_reject(raw: bytes) -> bool:
    """Whether an error reply is a protocol Reject (a coordinator's refusal, of whatever run), not
    zenoh's own error text ('Timeout' when a queryable held the query past its timeout)."""
    if len(raw) > MAX_REPLY_BYTES:
        return False
    try:
        decode(raw, Reject)
    except ProtocolError:
        return False
    return True


def check_policy(policy: Policy, task: Task) -> str | None:
    """Why this worker will not sample from `policy` for the task built from its spec, or None."""
    n = task.n
    if policy.mu.shape != (n,):
        return f"the policy has {policy.mu.shape[0] if policy.mu.ndim == 1 else policy.mu.shape} gains, its task {task.name} has {n}"
    for name in ("mu", "factor"):
        a = getattr(policy, name)
        if not np.all(np.isfinite(a)) or np.max(np.abs(a), initial=0.0) > GAIN_LIMIT:
            return f"policy.{name} must be finite with |value| <= {GAIN_LIMIT:g}"
    return None


def check_lease(lease: Lease, policy: Policy) -> str | None:
    """Why this worker will not simulate `lease` of `policy` (its batch is [0, M)), or None."""
    if lease.run != policy.run or (lease.it, lease.rev) != (policy.it, policy.rev):
        return (f"lease of run {lease.run!r} iteration {lease.it} (rev {lease.rev}), policy of {policy.run!r} iteration "
                f"{policy.it} (rev {policy.rev})")
    if not 0 <= lease.start < lease.stop <= policy.M:
        return f"lease [{lease.start}, {lease.stop}) is not inside the batch [0, {policy.M})"
    return None


def lease_cap(task: Task, config: WorkerConfig) -> int:
    """The most samples of one lease this worker simulates for `task`: config.max_lease_samples,
    the time and memory budgets (what the task declares one rollout costs: work_per_rollout steps,
    bytes_per_rollout bytes), and a submission that fits a message (xi (k, n), costs, collided).
    0: not even one sample."""
    steps, nbytes = int(task.work_per_rollout), int(task.bytes_per_rollout)
    if steps < 1 or nbytes < 1:
        return 0
    by_message = (MAX_MESSAGE_BYTES - SUBMIT_OVERHEAD) // (8 * task.n + 9)
    return max(0, min(config.max_lease_samples, MAX_SAMPLES, by_message, config.max_lease_rollout_steps // steps,
                      config.max_lease_bytes // nbytes))


def wait_seconds(wait: Wait) -> float:
    """How long a worker sleeps on a `wait`: retry_s, at most MAX_WAIT_S."""
    return min(max(float(wait.retry_s), 0.0), MAX_WAIT_S)


def check_ack(ack: Ack, sub: Submit) -> str | None:
    """Why `ack` is no acknowledgement of `sub`, or None: its iteration and lease, and counts that
    add up to at most the samples sent."""
    k = sub.stop - sub.start
    if (ack.run, ack.it, ack.lease) != (sub.run, sub.it, sub.lease):
        return f"ack for run {ack.run!r} iteration {ack.it} lease {ack.lease}, not {sub.run!r} {sub.it} {sub.lease}"
    if not (0 <= ack.accepted and 0 <= ack.duplicates and ack.accepted + ack.duplicates <= k):
        return f"ack counts accepted {ack.accepted} + duplicates {ack.duplicates} for {k} samples sent"
    return None


def same_policy(a: Policy, b: Policy) -> bool:
    """Two policies that draw the same samples (and name the same run, iteration and task)."""
    return (
        (a.run, a.it, a.rev, a.job, a.algorithm, a.M, a.seed, a.antithetic, a.b)
        == (b.run, b.it, b.rev, b.job, b.algorithm, b.M, b.seed, b.antithetic, b.b)
        and a.mu.shape == b.mu.shape and a.factor.shape == b.factor.shape
        and np.array_equal(a.mu, b.mu) and np.array_equal(a.factor, b.factor)
        and _same_spec(a.task, b.task)
    )


def spec_key_or_repr(spec) -> str:
    try:
        return spec_key(spec)
    except TaskSpecError:
        return repr(spec)


def _same_spec(a, b) -> bool:
    try:
        return spec_key(a) == spec_key(b)
    except TaskSpecError:
        return False


def spec_key(spec) -> str:
    """A task spec as canonical JSON (what the cached task was built from); TaskSpecError when it is
    no JSON data (msgpack may carry bytes or non-string keys)."""
    try:
        return json.dumps(spec, sort_keys=True, allow_nan=True)
    except (TypeError, ValueError, RecursionError) as e:
        raise TaskSpecError(f"a task spec must be JSON data: {type(e).__name__}: {e}") from None
