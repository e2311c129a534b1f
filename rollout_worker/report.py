"""What a worker says about bad input: rate-limited (Complaints), and answered by backing off (Backoff)."""
from __future__ import annotations

import logging
import threading
import time

log = logging.getLogger("props.worker")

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
