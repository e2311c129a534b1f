"""The update: the algorithm's tell on the replay, ahead of the report (pipeline_depth 0) or beside
the next batch's collection (pipeline_depth 1). Both are deterministic functions of the state and
the window, so a resumed run recomputes them the same way."""
from __future__ import annotations

import dataclasses
import threading
from typing import Callable

from props.replay import Replay


class Beside:
    """The update of pipeline_depth 1, in a thread of its own: fn() -> (state, info), of `state` on
    `replay`; or `value` at once. The main thread takes its result (or its exception)."""

    def __init__(self, fn: Callable | None, state, replay: Replay, value=None) -> None:
        self.state, self.replay = state, replay
        self._out, self._err, self._thread = value, None, None
        if fn is not None:
            def target():
                try:
                    self._out = fn()
                except BaseException as e:  # re-raised in the main thread
                    self._err = e
            self._thread = threading.Thread(target=target, name="props-tell-beside", daemon=True)
            self._thread.start()

    def result(self):
        if self._thread is not None:
            self._thread.join()
        if self._err is not None:
            raise self._err
        return self._out


def last(iteration: int, max_iterations: int) -> bool:
    """The batch of `iteration` is the run's last: no update after it."""
    return iteration + 1 >= max_iterations


def tell_ahead(alg, state, replay: Replay, iteration: int, max_iterations: int):
    """(state, info) of the next policy from the replay, or None when the run ends anyway."""
    return None if last(iteration, max_iterations) else alg.tell(state, replay)


def tell_beside(alg, state, replay: Replay, iteration: int, max_iterations: int) -> Beside:
    """The policy of batch k + 1 from the batches up to k - 1, computed while batch k is drawn, so
    workers never wait for an update. Until there is a batch to learn from, the next batch is drawn
    from the same policy (one iteration on: states count their iterations)."""
    if last(iteration, max_iterations):
        return Beside(None, state, replay)
    if not replay.batches:
        return Beside(None, state, replay, value=(dataclasses.replace(state, iteration=state.iteration + 1), {}))
    return Beside(lambda: alg.tell(state, replay, lagged=True), state, replay)


def beside_result(alg, beside: Beside, window: Replay):
    """The update beside's result, done again on `window` (the window it should have used) where an
    audit recomputed older samples meanwhile (audit.recompute replaced the replay)."""
    ahead = beside.result()
    if ahead is not None and beside.replay.batches and window is not beside.replay:
        ahead = alg.tell(beside.state, window, lagged=True)
    return ahead
