"""What a worker says: bad input, rate-limited (Complaints) and answered by backing off (Backoff),
and, without -v, its first lease of a run and a line every REPORT_EVERY_S of what it did (Pulse)."""
from __future__ import annotations

import logging
import threading
import time

log = logging.getLogger("props.worker")

REPORT_EVERY_S = 60.0  # a worker says what it did (leases, rollouts/s, run) this often, at INFO
COMPLAIN_EVERY_S = 10.0  # bad input of one kind is logged at most this often (with a count of the rest)
BACKOFF_S = (0.1, 2.0)  # after bad input: sleep from 0.1 s, doubling to 2 s (MAX_WAIT_S), reset by an acknowledged submission


class Complaints:
    """Bad input logged at most once per COMPLAIN_EVERY_S per kind (a literal), with a count of the
    rest: a responder flooding the worker must not flood its log too."""

    def __init__(self, worker_id: str) -> None:
        self.worker_id = worker_id
        self._last: dict[str, list] = {}  # kind -> [last logged (monotonic), suppressed since]; kinds are literals

    def say(self, kind: str, message: str, level: int = logging.WARNING) -> None:
        now = time.monotonic()
        last = self._last.setdefault(kind, [-float("inf"), 0])
        if now - last[0] < COMPLAIN_EVERY_S:
            last[1] += 1
            return
        more = f" ({last[1]} more like it in the last {COMPLAIN_EVERY_S:g} s)" if last[1] else ""
        last[0], last[1] = now, 0
        log.log(level, "worker %s: %s%s", self.worker_id, message[:400], more)


class Backoff:
    """The pause after bad input, doubling from BACKOFF_S[0] to BACKOFF_S[1], so that a responder
    answering garbage at bus speed gets no more than a few queries a second."""

    def __init__(self) -> None:
        self.seconds = BACKOFF_S[0]

    def pause(self, stop: threading.Event) -> None:
        stop.wait(self.seconds)
        self.seconds = min(BACKOFF_S[1], self.seconds * 2)

    def reset(self) -> None:
        """Served: whatever went wrong before is over."""
        self.seconds = BACKOFF_S[0]


class Pulse:
    """A worker's life at INFO, for a terminal without -v: its first lease of each run, then every
    `every_s` (0: never) the leases and rollouts of the period, its rate, and the run's total."""

    def __init__(self, worker_id: str, every_s: float = REPORT_EVERY_S, clock=time.monotonic) -> None:
        self.worker_id, self.every_s, self.clock = worker_id, float(every_s), clock
        self.start("")

    def start(self, run: str) -> None:
        """A run served from now on."""
        self.run, self.leases, self.total = run, 0, 0
        self._since, self._leases, self._rollouts = self.clock(), 0, 0

    def leased(self, it: int, start: int, stop: int) -> None:
        """Samples [start, stop) of iteration `it` simulated."""
        if self.leases == 0:
            log.info("worker %s: first lease of run %s: iteration %d, samples [%d, %d)", self.worker_id, self.run, it, start, stop)
        self.leases += 1
        self.total += stop - start
        self._leases += 1
        self._rollouts += stop - start

    def tick(self) -> None:
        """Say what the last period held, once it is `every_s` long."""
        now = self.clock()
        elapsed = now - self._since
        if self.every_s <= 0 or elapsed < self.every_s:
            return
        log.info("worker %s, run %s: %d leases, %d rollouts in the last %.3g s (%.1f rollouts/s); %d leases, %d rollouts in all",
                 self.worker_id, self.run, self._leases, self._rollouts, elapsed, self._rollouts / elapsed, self.leases, self.total)
        self._since, self._leases, self._rollouts = now, 0, 0
