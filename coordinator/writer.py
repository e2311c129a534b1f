"""The run's writes off the critical path: progress lines and checkpoints go to one writer thread, in
order, while the main thread publishes the next policy and the workers simulate.

What a kill can lose (docs/run-directory.md): writes still queued. Never a result: the writer keeps
their order (iteration i's progress line before iteration i + 1's checkpoint), so a resumed run
starts from the last checkpoint that landed, with the progress lines before it, and recomputes the
rest the same way. A write that fails is raised in the main thread at its next use of the writer.
"""
from __future__ import annotations

import queue
import threading
from typing import Callable


class Writer:
    def __init__(self, name: str = "props-writer") -> None:
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._error: BaseException | None = None
        self._idle = threading.Event()
        self._idle.set()
        self._pending = 0
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                if self._error is None:  # after a failure nothing more is written (the last good state stays)
                    job()
            except BaseException as e:  # surfaced in the main thread (raise_error)
                self._error = e
            finally:
                with self._lock:
                    self._pending -= 1
                    if self._pending == 0:
                        self._idle.set()

    def raise_error(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    def submit(self, job: Callable[[], None]) -> None:
        """Queue job() after every job queued before it; a failure of an earlier one is raised here."""
        self.raise_error()
        with self._lock:
            self._pending += 1
            self._idle.clear()
        self._jobs.put(job)

    def flush(self) -> None:
        """Wait until every queued job is done; raise what failed."""
        self._idle.wait()
        self.raise_error()

    def close(self) -> None:
        """Finish what is queued and end the thread (errors are left to flush)."""
        self._idle.wait()
        self._jobs.put(None)
        self._thread.join()
