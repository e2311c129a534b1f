"""Where the search is: the iteration, the algorithm's state, the replay window, and what a rewind
returns to. The steps of the iteration that change these (a batch closes into the window, a rewind
goes back, the window is patched past a liar, the next policy is told, the in-run bound is taken)
are methods here, with no bus, no files and no clock: the run's shell (run.py) publishes, writes
and logs what they return. A function of the run's settings, its state and the batches' samples, so
a resumed or rewound run computes exactly what an uninterrupted one would.
"""
from __future__ import annotations

from dataclasses import dataclass

from props.replay import Batch, Replay

from . import audit, rewind, update
from .config import RunConfig


@dataclass
class Rewound:
    """A rewind made: back to `at` from `was`, and what was recomputed in batch `at` (None: nothing)."""

    at: int
    was: int
    closed: rewind.Closed
    redone: audit.Recomputed | None


class Search:
    """The search's position (iteration, alg_state, replay), its rewinds (rewind.Rewinds) and what
    the next report starts from (predicted, alpha_hints)."""

    def __init__(self, alg, config: RunConfig, task, iteration: int, alg_state, replay: Replay,
                 rewinds: rewind.Rewinds, predicted: float | None = None, alpha_hints: tuple = (None, None)) -> None:
        self.alg, self.config, self.task = alg, config, task
        self.iteration, self.alg_state, self.replay = iteration, alg_state, replay
        self.rewinds = rewinds
        self.predicted = predicted  # the bound the update that made alg_state predicted
        self.alpha_hints = alpha_hints  # the last in-run bound's (cost, collision) alphas: where the next searches start
        self.previous_window: Replay | None = None  # the window tell_beside used (patch replaces replay)
        self.rewound_beside: update.Beside | None = None  # pipeline_depth 1: the update a rewind starts again

    def close(self, it: int, job: str, plan, book, wall: float) -> None:
        """The complete LeaseBook of batch `it` (drawn from `plan`) joins the window; a training batch
        is kept, with who delivered each of its samples, for a rewind to return to."""
        batch = Batch(plan=plan, xi=book.xi.copy(), costs=book.costs.copy(), collided=book.collided.copy(),
                      b=float(self.task.cost_bound))
        self.previous_window = self.replay  # what tell_beside must have used (patch replaces it)
        if job == "train":
            self.rewinds.closed(rewind.Closed(it, self.alg_state, self.predicted, self.alpha_hints, self.replay, batch,
                                              book.source.copy(), tuple(book.sources), wall))
        self.replay = self.replay.push(batch)

    def patch(self, liars: set[str], over_budget: int) -> tuple[list[audit.Recomputed], str | None]:
        """The samples `liars` delivered in the window's batches simulated again and replaced (what a
        rewind cannot undo); what was recomputed, and why their lies could not be rewound past (None
        when nothing they moved stays moved). over_budget: Rewinds.ask's."""
        self.replay, redone = audit.recompute_window(self.task, self.config.seed, self.replay, self.iteration,
                                                     self.rewinds.history.sources(), liars)
        lag = bool(self.config.pipeline_depth) and any(r.changed for r in redone)
        return redone, self.rewinds.impossible(liars, self.iteration, over_budget, lag)

    def go_back(self, quarantined: set[str]) -> Rewound:
        """The rewind an audit asked for (rewinds.to): the state that drew that batch, the batch with
        the quarantined workers' samples simulated here as the window's newest. With pipeline_depth 1
        the next policy is the update of that state on the window before the batch, as it was when
        the batch was drawn (and is again, the liars' samples aside): started here, taken by tell."""
        was = self.iteration
        at, closed, redone = self.rewinds.go_back(was, self.task, self.config.seed, quarantined)
        self.iteration, self.alg_state = at, closed.alg_state
        self.predicted, self.alpha_hints = closed.predicted, closed.alpha_hints
        self.previous_window, self.replay = closed.before, closed.before.push(closed.batch)
        if self.config.pipeline_depth:
            self.rewound_beside = update.tell_beside(self.alg, closed.alg_state, closed.before, at, self.config.max_iterations)
        return Rewound(at, was, closed, redone)

    def tell_beside(self) -> update.Beside | None:
        """pipeline_depth 1: the next policy's update, started beside the collection."""
        if not self.config.pipeline_depth:
            return None
        return update.tell_beside(self.alg, self.alg_state, self.replay, self.iteration, self.config.max_iterations)

    def tell(self, beside: update.Beside | None):
        """(state, info) of the next policy, or None when this batch is the run's last. beside: the
        update started beside the collection (pipeline_depth 1), unless a rewind started another."""
        if self.rewound_beside is not None:
            beside, self.rewound_beside = self.rewound_beside, None
        if beside is not None:
            return update.beside_result(self.alg, beside, self.previous_window)
        return update.tell_ahead(self.alg, self.alg_state, self.replay, self.iteration, self.config.max_iterations)

    def inrun_bound(self):
        """The in-run bound (eq. 5) of the policy that drew the newest batch, on the window: the
        algorithm's own (a custom one is honoured), its alpha searches started from the last
        iteration's (checkpointed, so a resumed run computes exactly as an uninterrupted one)."""
        bounds = self.alg.inrun_bound(self.alg_state, self.replay, self.config.delta, alpha_hints=self.alpha_hints)
        self.alpha_hints = (bounds[0].alpha, bounds[1].alpha)
        return bounds

    def advance(self, ahead) -> None:
        """On to the next iteration, from the told (state, info)."""
        self.alg_state, info = ahead
        self.predicted = info.get("bound") if isinstance(info, dict) else None
        self.iteration += 1
