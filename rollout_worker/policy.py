"""The policy a lease is worked on (PolicyKeeper): the believed one, a push nobody contradicted, or
the coordinator's queryable's answer, as the Trust decides; built into a task and checked against
this worker's caps before it is believed."""
from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

from props.sampling import FixedGains, SamplingPlan
from protocol import Policy, ProtocolError

from .checks import MAX_POLICY_BYTES, Take, check_policy, read, spec_key_or_repr
from .tasks import TaskSpecError
from .trust import Act, Answer, Source, SpecRefused

if TYPE_CHECKING:
    from .serve import RunServer


class PolicyKeeper:
    """Gets and checks the policy of a lease's iteration for one run (see RunServer)."""

    def __init__(self, server: RunServer) -> None:
        self.server = server
        self.trust, self.tasks, self.config = server.trust, server.tasks, server.config

    def policy_for(self, it: int, rev: int = 0) -> bool:
        """Make the believed policy iteration `it`'s (of revision `rev`), checked against its task and
        this worker's caps. False when there is none to work on (the caller asks for a new lease)."""
        s = self.server
        step = self.trust.next_step(it, rev)
        if step.act is Act.WORK:
            return True
        if step.act is Act.TAKE_PUSH:
            return self.install(step.push, Source.PUSH)
        policy = self._query()  # a late joiner, a push not arrived yet, or one in doubt
        if policy is None:
            return False
        answer = self.trust.answered(step, policy)
        if answer is Answer.OTHER_ITERATION:
            # The coordinator moved on meanwhile (rare: leases are of its current policy), or the
            # lease is not its own: ask for a new lease, after a pause.
            s.bad("lease_iteration", f"a lease of iteration {it} while the policy is iteration {policy.it}", logging.INFO)
            return False
        if answer is Answer.CONFIRMED:
            return True
        if answer is Answer.TWO_POLICIES:
            # The queryable said one thing, then another: trust neither, start afresh.
            s.distrust("policy_disagrees", f"run {s.run} iteration {it}: the policy queryable answers two policies", it)
            return False
        return self.install(policy, Source.QUERY)

    def _read(self, raw) -> Policy:
        return read(raw, self.server.run, Policy, limit=MAX_POLICY_BYTES)

    def _query(self) -> Policy | None:
        s = self.server
        got = s.ask(s.link.ask_policy(), None, lambda raw: Take.ACT if self.tasks.runnable(self._read(raw).task) else Take.FALLBACK)
        if got is None:
            return None
        try:
            return self._read(got[1])
        except ProtocolError as e:
            s.bad("policy_reply", f"no usable policy in the reply ({e})", logging.ERROR)
            return None

    def install(self, policy: Policy, source: Source) -> bool:
        """Build (or reuse) the task of `policy`'s spec, check the policy against it, and believe both.
        False, the policy distrusted, on anything this worker will not run; SpecRefused when the
        queryable keeps serving a spec this worker cannot run (SPEC_REFUSALS)."""
        s = self.server
        where = f"policy of run {s.run} iteration {policy.it} ({'pushed' if source is Source.PUSH else 'from the queryable'})"
        try:
            task = self.tasks.use(policy.task)
        except TaskSpecError as e:
            if source is Source.PUSH:  # anyone may push: only the queryable's refusal counts
                s.distrust("spec", f"{where}: this worker cannot run its task spec: {e}", policy.it)
            else:
                self._refuse_spec(spec_key_or_repr(policy.task), e, policy.it)
            return False
        except Exception as e:  # a spec the task's validation let through, and its constructor did not
            s.distrust("task", f"{where}: building its task failed: {type(e).__name__}: {e}", policy.it)
            return False
        self.trust.ran()  # a spec this worker runs: any streak of refusals is over
        why = check_policy(policy, task)
        if why is None and self.tasks.cap < 1:
            why = (f"one rollout of its task ({task.work_per_rollout} steps, {task.bytes_per_rollout} bytes) exceeds this "
                   f"worker's budget: max_lease_rollout_steps {self.config.max_lease_rollout_steps}, max_lease_bytes "
                   f"{self.config.max_lease_bytes}")
        try:
            # A certification of one gain vector runs mu on every sample (factor zeros, protocol.JOBS).
            plan = None if why else (FixedGains(policy.mu) if policy.job == "certify/gains" else SamplingPlan(policy.mu, policy.factor, policy.antithetic))
        except ValueError as e:
            why = str(e)
        if why is not None:
            s.distrust("policy", f"{where}: {why}", policy.it)
            return False
        self.trust.believe(policy, plan, source)
        return True

    def _refuse_spec(self, spec_json: str, error: TaskSpecError, it: int) -> None:
        """The queryable served a spec this worker cannot run: SpecRefused once it did so
        SPEC_REFUSALS times in a row over SPEC_REFUSAL_S seconds or more, else back off and ask again."""
        s = self.server
        refusal = self.trust.refused(spec_json, time.monotonic())
        message = f"refusing run {s.run}: this worker cannot run its task spec: {error}"
        if refusal.final:
            raise SpecRefused(message)
        s.distrust("spec", f"{message} (asking again: refused {refusal.count} time(s) in {refusal.seconds:.1f} s)", it)
