"""The run's event log: events.jsonl and the events key, written and published from the main thread.

Callbacks (zenoh threads) only queue what they saw (`queue`); the main thread publishes and writes it
(`flush`), so no callback ever blocks on the bus or the disk. Refusals are aggregated: one
input_rejected event per REJECTION_WINDOW_S at most (counts per code, one example reason each, cut
short), so a flood costs bounded bytes per second on the bus and on disk (measured before: 1.2 MB/s
of events.jsonl). Workers joining and leaving and leases expiring are events of their own up to
PER_WINDOW of each kind per window; beyond, they are counted, and one events_summarized event per
window gives the counts and a few ids of each (identities are free: 14,000 tokens in 62 s wrote
28,001 events, 58 KB/s, before).
"""
from __future__ import annotations

import logging
import queue
import time
from collections import Counter
from pathlib import Path
from typing import Callable

from protocol import records

from . import checkpoint as ckpt

log = logging.getLogger("props.coordinator")
REJECTION_WINDOW_S = 1.0  # at most one input_rejected event per window (a flood costs bounded bytes)
REJECTION_EXAMPLE_CHARS = 200
RATE_LIMITED = ("worker_joined", "worker_left", "lease_expired")
PER_WINDOW = 5  # events of each RATE_LIMITED kind written one by one per window; the rest summarized
SUMMARY_EXAMPLES = 8  # ids named per kind in an events_summarized event


class EventLog:
    """Events of run `run`, appended to `path` and handed to `publish` (the events key; a no-op until
    the run is on the bus). `default_it()` is the iteration an event is about when none is given
    (the batch being collected)."""

    def __init__(self, run: str, path: Path, default_it: Callable[[], int], clock: Callable[[], float] = time.time) -> None:
        self.run, self.path, self.default_it, self.clock = run, path, default_it, clock
        self.publish: Callable[[bytes], None] = lambda raw: None
        self.outbox: queue.SimpleQueue = queue.SimpleQueue()
        self._rejections: Counter = Counter()  # refusals not written yet
        self._rejection_examples: dict[str, str] = {}
        self._rejections_since: float | None = None
        self._window_since = clock()  # the window of the RATE_LIMITED kinds
        self._sent: Counter = Counter()  # of each kind, written one by one in this window
        self._held: Counter = Counter()  # ... and beyond PER_WINDOW, counted only
        self._held_examples: dict[str, list[str]] = {}

    def queue(self, kind: str, detail: dict) -> None:
        """From any thread: an event for the next flush."""
        self.outbox.put((kind, detail))

    def emit(self, kind: str, it: int | None = None, **detail) -> None:
        """From the main thread: an event published and written now (a RATE_LIMITED one beyond its
        window's share: counted for the summary)."""
        if self._admit(kind, detail):
            ckpt.append_line(self.path, self._publish(kind, detail, it))

    def _admit(self, kind: str, detail: dict) -> bool:
        """Whether an event goes out one by one; a RATE_LIMITED one beyond PER_WINDOW is held."""
        if kind not in RATE_LIMITED:
            return True
        if self._sent[kind] < PER_WINDOW:
            self._sent[kind] += 1
            return True
        self._held[kind] += 1
        examples = self._held_examples.setdefault(kind, [])
        if len(examples) < SUMMARY_EXAMPLES and detail.get("worker") not in examples:
            examples.append(detail.get("worker"))
        return False

    def _summary(self, force: bool) -> bytes | None:
        """The events_summarized event of a window that held events, once the window is over."""
        now = self.clock()
        if not force and now - self._window_since < REJECTION_WINDOW_S:
            return None
        raw = None
        if self._held:
            raw = self._publish("events_summarized", {"counts": dict(self._held), "examples": self._held_examples,
                                                      "since": self._window_since, "until": now})
        self._window_since, self._sent, self._held, self._held_examples = now, Counter(), Counter(), {}
        return raw

    def _publish(self, kind: str, detail: dict, it: int | None = None) -> bytes:
        raw = records.event(self.run, self.default_it() if it is None else it, kind, **detail)
        self.publish(raw)
        return raw

    def flush(self, force: bool = False) -> None:
        """Publish and write what the callbacks queued until now, with one fsync for all of it.

        Only what is queued when called: under a flood of bad input the queue refills as fast as it
        drains, and draining "until empty" kept the main loop here, the run stalled for good; force
        writes the pending refusals whatever their window."""
        lines = []
        for _ in range(self.outbox.qsize()):
            try:
                kind, detail = self.outbox.get_nowait()
            except queue.Empty:
                break
            if kind == "input_rejected":
                self._rejections[detail["code"]] += 1
                self._rejection_examples.setdefault(detail["code"], detail["reason"][:REJECTION_EXAMPLE_CHARS])
                self._rejections_since = self._rejections_since or self.clock()
                continue
            if self._admit(kind, detail):
                lines.append(self._publish(kind, detail))
        summary = self._summary(force)
        if summary is not None:
            lines.append(summary)
        if self._rejections and (force or self.clock() - self._rejections_since >= REJECTION_WINDOW_S):
            counts, examples = dict(self._rejections), self._rejection_examples
            log.warning("rejected input: %s; e.g. %s", counts, next(iter(examples.values())))
            lines.append(self._publish("input_rejected", {"counts": counts, "examples": examples,
                                                          "since": self._rejections_since, "until": self.clock()}))
            self._rejections, self._rejection_examples, self._rejections_since = Counter(), {}, None
        if lines:
            ckpt.append_line(self.path, b"\n".join(lines))
