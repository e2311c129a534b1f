"""The records a run publishes and writes, as pure functions of what it measured: one progress record
per iteration (schema props.progress/1, docs/protocol.md) and the final policy (final_policy.json)."""
from __future__ import annotations

from props.bound import BoundResult
from props.replay import Batch
from props.sampling import SamplingPlan

from .config import RunConfig
from .state import RunState


INRUN = "inrun"  # bound["kind"] of the in-run bound (progress records, final_policy.json)
# Not robust to lies either: a training sample counts once its worker holds the lease and it passes
# the task's invariants, and only some are audited, so the window may hold lies no audit caught; each
# certification sample has its own audit coin, and the certificate's bounds allow for what escaped.
INRUN_NOTE = ("in-run bound: the paper's eq. (5) on the replay window that chose this policy; it steers the search "
              "and is not a guarantee (its data chose the policy), nor robust to lies (training samples may hold "
              "lies no audit caught); the claim is the held-out certificate, each of its samples on its own audit coin")


def progress_record(config: RunConfig, task, batch: Batch, bounds: tuple[BoundResult, BoundResult],
                    predicted: float | None, policy: SamplingPlan, state: RunState, audited: int, wall: float,
                    elapsed: float, rev: int = 0) -> dict:
    """The record of the batch just closed: its costs, the in-run bound (eq. 5 on the replay window)
    of the policy that drew it, the bound the update predicted, and the run's counters. rev: the
    run's revision; a record of an iteration with a higher rev supersedes the earlier ones of that
    iteration (the run rewound past a liar and drew it again: docs/protocol.md, "Rewinds")."""
    cost_bound, collision_bound = bounds
    w = state.workers
    return {
        "algorithm": config.algorithm,
        "task": config.task,
        "M": config.M,
        "L": config.L,
        "delta": config.delta,
        "b": float(task.cost_bound),
        "cost": {
            "mean": float(batch.costs.mean()),
            "std": float(batch.costs.std()),
            "min": float(batch.costs.min()),
            "max": float(batch.costs.max()),
        },
        "collision_rate": float(batch.collided.mean()),
        "bound": {
            "cost": cost_bound.value,
            "cost_alpha": cost_bound.alpha,
            "collision": collision_bound.value,
            "collision_alpha": collision_bound.alpha,
            "undefined_reason": cost_bound.reason or collision_bound.reason,
            # The paper's eq. (5) on the replay window that chose this policy: it steers the search and
            # the stopping rule, and holds no probability for a policy chosen on that data (the
            # held-out certificate does). Named, with its note in every record (status replies carry
            # the latest), so that no reader of one record takes it for the guarantee.
            "kind": INRUN,
            "note": INRUN_NOTE,
        },
        "predicted_bound": predicted,
        "policy": {"mu": policy.mu.tolist(), "factor": policy.factor.tolist(), "gain_names": list(task.gain_names)},
        "workers": w.counted(),  # counted by their work (Workers.active)
        "tokens": len(w.tokens),
        "audited": audited,  # samples re-simulated by the coordinator so far
        "quarantined": sorted(w.quarantined),
        "rollouts_per_s": config.M / wall if wall > 0 else None,
        "batch_wall_s": wall,
        "elapsed_s": elapsed,
        "rejected": dict(state.rejected),
        "leases": dict(state.lease_counts),
        "rev": rev,
    }


def final_record(run: str, it: int, task, config: RunConfig, policy: SamplingPlan, record: dict, reasons: dict) -> dict:
    """final_policy.json: the policy the stopping rule left, with its last progress record's numbers."""
    return {
        "run": run,
        "iteration": it,
        "task": task.spec,
        "algorithm": config.algorithm,
        "gain_names": list(task.gain_names),
        "mu": policy.mu.tolist(),
        "factor": policy.factor.tolist(),
        "bound": {**record["bound"], "note": INRUN_NOTE},  # a record written before the note had none
        "delta": config.delta,
        "b": record["b"],
        "cost_mean": record["cost"]["mean"],
        "collision_rate": record["collision_rate"],
        "stopped_by": reasons,
    }
