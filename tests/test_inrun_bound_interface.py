"""The run takes its in-run bound from the algorithm (Algorithm.inrun_bound), so a custom
algorithm's is honoured: a real run (coordinator.api.run, a real local worker on a real embedded
router) whose algorithm reports a marked bound publishes that bound in every progress record, and
passes the method the run's window, the run's delta and the last iteration's alphas.
"""
from __future__ import annotations

import dataclasses

from coordinator.api import run
from helpers import free_port
from props.algorithms import RWR
from props.bound import BoundResult
from props.replay import Replay

MARK = 1000.0  # far above the quadratic task's cost bound b: no bound computed from data reads it


class MarkedBound(RWR):
    """RWR whose in-run bound is the default one moved to MARK + iteration, its alphas doubled."""

    name = "rwr-marked"

    def __init__(self, config=None):
        super().__init__(config)
        self.calls: list[dict] = []

    def inrun_bound(self, state, replay, delta, alpha_hints=(None, None)):
        cost, collision = super().inrun_bound(state, replay, delta, alpha_hints=alpha_hints)
        marked = (BoundResult(MARK + state.iteration, 2.0 * cost.alpha, delta=cost.delta, kind="cost"),
                  dataclasses.replace(collision, alpha=2.0 * collision.alpha))
        self.calls.append({"iteration": state.iteration, "window": len(replay), "is_replay": isinstance(replay, Replay),
                           "delta": delta, "cost_delta": cost.delta, "hints": tuple(alpha_hints), "returned": marked})
        return marked


def test_a_custom_algorithms_inrun_bound_is_what_the_run_publishes(tmp_path):
    alg = MarkedBound({"M": 30})
    assert alg.config.delta == 0.05 and alg.config.L == 20  # the algorithm's defaults, not the run's
    result = run("quadratic", alg, M=30, L=2, delta=0.1, max_iterations=4, local_workers=1, certify_samples=0,
                 listen=f"tcp/127.0.0.1:{free_port()}", run_dir=str(tmp_path / "run"))
    assert not result.interrupted and result.final["algorithm"] == "custom:rwr-marked"
    records = result.progress
    assert [r["iteration"] for r in records] == [0, 1, 2, 3]
    assert [c["iteration"] for c in alg.calls] == [0, 1, 2, 3]  # once per progress record, nothing else asked
    for record, call in zip(records, alg.calls):
        cost, collision = call["returned"]
        assert record["bound"]["cost"] == MARK + record["iteration"]
        assert record["bound"]["cost_alpha"] == cost.alpha and record["bound"]["collision_alpha"] == collision.alpha
        assert record["bound"]["collision"] == collision.value > 0
        assert record["bound"]["undefined_reason"] is None
        # The run's window (L = 2 batches at most) and its delta (jointly: delta / 2 each), not config's.
        assert call["is_replay"] and call["window"] == min(record["iteration"] + 1, 2)
        assert call["delta"] == 0.1 and call["cost_delta"] == 0.05
    # Each search starts from the alphas the algorithm returned the iteration before.
    assert alg.calls[0]["hints"] == (None, None)
    for before, call in zip(alg.calls, alg.calls[1:]):
        assert call["hints"] == (before["returned"][0].alpha, before["returned"][1].alpha)
    assert result.bound["cost"] == MARK + 3
