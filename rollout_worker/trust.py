"""What a worker believes about its run's policy: which policy, why, and what contradicts it.

Anyone may push on a run's policy key or answer its queryable in the plain profile, so a pushed
policy is a hint, not an order. Trust keeps the policy the worker works on (a Belief: the policy,
its sampling plan and its Source), the pushes heard for the iterations ahead (at most MAX_PUSHED),
the iterations whose policy must be asked of the coordinator's queryable because two pushes, or a
push and the believed policy, disagreed, and the streak of a task spec the queryable serves and
this worker cannot run (SPEC_REFUSALS). Its methods return decisions (Heard, Step, Answer,
Refusal); the worker acts on them. Pushes arrive on zenoh's thread: every method takes the lock.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, replace
from enum import Enum

from props.sampling import FixedGains, SamplingPlan
from protocol import Policy, ProtocolError

from .checks import MAX_POLICY_BYTES, read, same_policy

MAX_PUSHED = 4  # pushed policies kept ahead of the believed one (a forger may push many iterations)
# A task spec this worker cannot run (unknown task or version, a parameter it does not know) makes
# it exit (EXIT_SPEC_REFUSED) only when the coordinator's queryable serves it this many times in a
# row over at least this many seconds: one forged push or reply must not kill a worker.
SPEC_REFUSALS = 3
SPEC_REFUSAL_S = 5.0


class SpecRefused(RuntimeError):
    """The coordinator's queryable keeps serving a task spec this worker cannot run (Refusal.final)."""


class Source(Enum):
    """Why the worker believes a policy."""

    PUSH = "push"  # pushed, and nobody contradicted it
    QUERY = "query"  # the coordinator's queryable answered it
    CONFIRMED = "confirmed"  # the queryable answered it again after a push contradicted it: pushes of its iteration no longer count


@dataclass(frozen=True)
class Belief:
    """The policy a worker works on, the plan it draws gains with, and why it believes it."""

    policy: Policy
    plan: SamplingPlan | FixedGains
    source: Source


class Heard(Enum):
    """What a pushed policy told the worker."""

    UNREADABLE = "unreadable"  # oversized, malformed or of another run: ignored
    OLD = "old"  # of an iteration before the believed policy's
    KNOWN = "known"  # nothing new: the same again, its iteration already in doubt, or confirmed by the queryable
    TOO_FAR = "too_far"  # beyond the MAX_PUSHED nearest iterations
    NEW = "new"  # kept as the hint for its iteration
    CONTRADICTS = "contradicts"  # disagrees with another push or the believed policy: that iteration is asked of the queryable

    @property
    def wakes(self) -> bool:
        """The worker learnt something: a worker told to wait asks for work now."""
        return self in (Heard.NEW, Heard.CONTRADICTS)


@dataclass(frozen=True)
class PushHeard:
    heard: Heard
    it: int | None = None  # the push's iteration (None: unreadable)
    why: str = ""  # unreadable: the reason


class Act(Enum):
    """Where the policy of a lease's iteration comes from."""

    WORK = "work"  # the believed policy is that iteration's: work on it
    TAKE_PUSH = "take_push"  # a push of that iteration nobody contradicted: build and believe it
    ASK = "ask"  # ask the queryable (a late joiner, a push not arrived yet, or one in doubt)


@dataclass(frozen=True)
class Step:
    act: Act
    it: int  # the lease's iteration
    rev: int = 0  # and the revision of its policy (Policy.rev: an iteration drawn again after a rewind)
    push: Policy | None = None  # TAKE_PUSH: the push to take
    doubted: Policy | None = None  # ASK: the believed policy of this iteration that a push contradicted


class Answer(Enum):
    """What the queryable's policy, asked for a Step, means."""

    OTHER_ITERATION = "other_iteration"  # not the lease's iteration: the coordinator moved on, or the lease is not its own
    CONFIRMED = "confirmed"  # the doubted policy stands (and pushes of its iteration no longer count): work on it
    TWO_POLICIES = "two_policies"  # the queryable answered one policy, then another: trust neither
    INSTALL = "install"  # build and believe it (Source.QUERY)


@dataclass(frozen=True)
class Refusal:
    """The queryable served a spec this worker cannot run, `count` times in a row over `seconds`."""

    count: int
    seconds: float

    @property
    def final(self) -> bool:
        """SPEC_REFUSALS times over SPEC_REFUSAL_S or more: the coordinator means it, leave the run."""
        return self.count >= SPEC_REFUSALS and self.seconds >= SPEC_REFUSAL_S


@dataclass
class _Streak:
    spec_json: str
    count: int
    since: float


class Trust:
    """The worker's belief about one run's policy (reset for each run served)."""

    def __init__(self, run: str = "") -> None:
        self._lock = threading.Lock()
        self.reset(run)

    def reset(self, run: str) -> None:
        """A new run: nothing of the last one may be taken for this one's (iteration numbers repeat)."""
        with self._lock:
            self._run = run
            self._belief: Belief | None = None
            # Pushes by iteration, None where two pushes (or a push and the believed policy) disagreed.
            self._pushed: dict[int, Policy | None] = {}
            self._doubt: int | None = None  # iteration whose believed policy a push contradicted
            self._streak: _Streak | None = None

    @property
    def run(self) -> str:
        return self._run

    @property
    def belief(self) -> Belief | None:
        return self._belief

    def iteration(self) -> int:
        """The believed policy's iteration (0 before any): what a lease request names."""
        belief = self._belief
        return belief.policy.it if belief is not None else 0

    def pending(self) -> list[int]:
        """The iterations ahead that a push was heard for (contradicted ones included), in order."""
        with self._lock:
            return sorted(self._pushed)

    # ---- pushes -----------------------------------------------------------------------------------
    def hear_push(self, raw: bytes) -> PushHeard:
        """A pushed policy is kept for its iteration (at most MAX_PUSHED of them), unless another push
        or the believed policy says otherwise for that iteration; then that iteration's policy is
        asked of the coordinator's queryable (a forged push of the next iteration froze a run when
        the highest iteration won and later pushes of it were ignored)."""
        try:
            policy = read(raw, self._run, Policy, limit=MAX_POLICY_BYTES)
        except ProtocolError as e:
            return PushHeard(Heard.UNREADABLE, why=str(e))
        it = policy.it
        with self._lock:
            cached = self._belief.policy if self._belief is not None else None
            if cached is not None and it < cached.it:
                return PushHeard(Heard.OLD, it)
            if cached is not None and it == cached.it:
                # Neither replaced nor ignored: a push that contradicts the believed policy has the
                # queryable asked again (once: what it confirmed stands for this iteration).
                if not same_policy(cached, policy) and self._belief.source is not Source.CONFIRMED and self._doubt != it:
                    self._doubt = it
                    return PushHeard(Heard.CONTRADICTS, it)
                return PushHeard(Heard.KNOWN, it)
            if it in self._pushed:
                prev = self._pushed[it]
                if prev is not None and not same_policy(prev, policy):
                    self._pushed[it] = None  # two policies for one iteration: ask the queryable
                    return PushHeard(Heard.CONTRADICTS, it)
                return PushHeard(Heard.KNOWN, it)
            self._pushed[it] = policy
            self._trim()  # keep the nearest iterations: the next one is the one needed
            return PushHeard(Heard.NEW if it in self._pushed else Heard.TOO_FAR, it)

    def waited(self, it: int) -> None:
        """Told to wait in iteration `it`: pushes of earlier iterations are history. A worker that
        only waits believes no new policy, so without this its MAX_PUSHED slots stayed full of the
        iterations just after its last lease, every later push was "farther" and dropped, nothing
        woke it, and it asked only every retry_s: a worker that joined a run of fast batches got a
        lease once in 6 batches (measured)."""
        with self._lock:
            for old in [k for k in self._pushed if k < it]:
                del self._pushed[old]

    # ---- the policy of a lease ----------------------------------------------------------------------
    def next_step(self, it: int, rev: int = 0) -> Step:
        """Where the policy of iteration `it` (revision `rev`) comes from: the believed one, a push of
        that iteration nobody contradicted, else the queryable. A policy of another revision is
        another policy: after a rewind the worker asks for the iteration's new one."""
        with self._lock:
            cached = self._belief.policy if self._belief is not None else None
            doubt = self._doubt is not None and self._doubt == it
            if cached is not None and (cached.it, cached.rev) == (it, rev) and cached.run == self._run and not doubt:
                return Step(Act.WORK, it, rev)
            pushed = None if doubt else self._pushed.get(it)
        if pushed is not None and pushed.run == self._run and pushed.rev == rev:
            return Step(Act.TAKE_PUSH, it, rev, push=pushed)
        return Step(Act.ASK, it, rev, doubted=cached if doubt else None)

    def answered(self, step: Step, policy: Policy) -> Answer:
        """The queryable's policy for `step` (an ASK): what to do with it."""
        if (policy.it, policy.rev) != (step.it, step.rev):
            return Answer.OTHER_ITERATION
        doubted = step.doubted
        if doubted is not None and doubted.it == step.it and doubted.rev < policy.rev:
            with self._lock:
                self._doubt = None  # not two policies: the run rewound and drew this iteration again
            return Answer.INSTALL
        if doubted is not None and doubted.it == step.it:
            with self._lock:
                self._doubt = None
                confirmed = same_policy(doubted, policy)
                if confirmed and self._belief is not None:
                    self._belief = replace(self._belief, source=Source.CONFIRMED)
                source = self._belief.source if self._belief is not None else None
            if confirmed:
                return Answer.CONFIRMED
            if source is not Source.PUSH:
                return Answer.TWO_POLICIES
        return Answer.INSTALL

    def believe(self, policy: Policy, plan: SamplingPlan | FixedGains, source: Source) -> None:
        """Work on `policy` from now on (checked by the caller against its task and caps)."""
        with self._lock:
            self._belief = Belief(policy, plan, source)
            # Pushes of a revision before this policy's were of iterations the run drew again.
            self._pushed = {i: p for i, p in self._pushed.items() if i > policy.it and (p is None or p.rev >= policy.rev)}
            if self._doubt is not None and self._doubt <= policy.it:
                self._doubt = None

    def forget(self, it: int | None = None) -> None:
        """Drop the believed policy (of iteration `it`, if given) and trust no push for that iteration:
        its policy is asked of the queryable next."""
        with self._lock:
            cached = self._belief.policy if self._belief is not None else None
            if cached is not None and (it is None or cached.it == it):
                self._pushed[cached.it] = None
                self._belief = None
            if it is not None and it in self._pushed:
                self._pushed[it] = None
            self._trim()
            self._doubt = None

    def _trim(self) -> None:
        while len(self._pushed) > MAX_PUSHED:
            del self._pushed[max(self._pushed)]

    # ---- task specs this worker cannot run --------------------------------------------------------
    def refused(self, spec_json: str, now: float) -> Refusal:
        """The queryable served `spec_json` and this worker cannot run it: the streak so far."""
        with self._lock:
            s = self._streak
            if s is None or s.spec_json != spec_json:
                s = self._streak = _Streak(spec_json, 0, now)
            s.count += 1
            return Refusal(s.count, now - s.since)

    def ran(self) -> None:
        """A spec this worker runs: any streak of refusals is over."""
        with self._lock:
            self._streak = None
