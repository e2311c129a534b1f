"""A worker's processes: a simulation process started as `python -m rollout_worker.process`
(WorkerProcess, start_processes), its entry (process_main), and how every worker process leaves:
within 2 s of a signal or of its parent's death, whatever killed it, skipping the interpreter's
teardown (exit_process)."""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time

from .config import WorkerConfig, default_worker_id

log = logging.getLogger("props.worker")


@contextlib.contextmanager
def compiling(task_name: str, part: str, wait: bool = True):
    """Held while a process of this host loads (or compiles) one part of a task's kernels
    (Task.compile_parts): one process per part at a time, so that on a fresh host the processes
    compile different parts side by side into numba's cache and then load the others' (measured, car,
    2 local workers on 2 cores: each compiled all of its 5 s alone, and the coordinator's own compile
    shared the cores with both). Yields True when held; with wait=False, False at once where another
    process holds it. A host without flock, or a lock file that cannot be opened, just compiles."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield True
        return
    cache = hashlib.sha256(os.environ.get("NUMBA_CACHE_DIR", "").encode()).hexdigest()[:12]  # processes of one cache
    path = os.path.join(tempfile.gettempdir(), f"props-compile-{os.getuid()}-{cache}-{task_name}-{part}.lock")
    try:
        f = open(path, "a")
    except OSError:
        yield True
        return
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            if not wait:
                yield False
                return
            log.info("another process of this host is compiling the %s task's %s kernels; waiting to load them", task_name, part)
            fcntl.flock(f, fcntl.LOCK_EX)  # released when the file closes, or when the process dies
        yield True


def part_free(task_name: str, part: str) -> bool:
    """Whether no process of this host is compiling this part of the task's kernels right now."""
    with compiling(task_name, part, wait=False) as held:
        return held


HELPER_ENV = "PROPS_COMPILE_HELPER"  # set in a compile helper: it starts no helper of its own


def start_compile_helper(task_name: str) -> subprocess.Popen | None:
    """A process that compiles the parts of the (default) task's kernels nobody is compiling, beside
    this one (`python -m rollout_worker.process --compile NAME`), so that a lone worker on a host of
    several cores compiles its parts side by side too. None where it cannot start: this one compiles all."""
    try:
        return subprocess.Popen([sys.executable, "-m", "rollout_worker.process", "--compile", task_name],
                                env={**os.environ, HELPER_ENV: "1"}, stdin=subprocess.DEVNULL, start_new_session=False)
    except OSError as e:
        log.debug("no compile helper: %s", e)
        return None


def exit_process(code) -> None:
    """Leave the process now, its work done and its session closed: flush the output and skip the
    interpreter's teardown, which took 0.15-0.3 s with numba, scipy and zenoh loaded (a local
    worker's exit is waited for at the end of every props-coord start)."""
    if code is None:
        code = 0
    elif not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # a closed pipe: nothing more to say
            pass
    os._exit(code)


def run_then_exit(main) -> None:
    """A console script's entry: run `main` (a typer app), then exit_process with its exit code."""
    try:
        main()
        code = 0
    except SystemExit as e:
        code = e.code
    exit_process(code)


STOP_GRACE_S = 1.5  # a stopped process that has not left by then (a query out, a lease half done) exits anyway


def leave_soon(stop: threading.Event, grace_s: float = STOP_GRACE_S, code: int = 0) -> None:
    """Set `stop`, and exit the process after grace_s if its work has not returned by then: a
    signal or a dead parent must end a process within 2 s, whatever it was waiting for."""
    stop.set()

    def deadline():
        time.sleep(grace_s)
        log.warning("still busy %.1fs after being told to stop; exiting now", grace_s)
        exit_process(code)

    threading.Thread(target=deadline, name="props-leave", daemon=True).start()


def stop_on_signals(stop: threading.Event) -> None:
    """SIGINT and SIGTERM stop this process cleanly (leave_soon): for a process that is all worker."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: leave_soon(stop))


PARENT_FD_ENV = "PROPS_PARENT_FD"  # a started simulation process: the read end of a pipe its parent holds


def watch_parent(stop: threading.Event, poll_s: float = 0.5) -> None:
    """In a started process: leave (leave_soon) when the parent dies, whatever killed it, SIGKILL
    included, so that no simulation process outlives the command that started it. The parent holds
    the write end of a pipe whose read end this process got (PARENT_FD_ENV): the kernel closes it
    when the parent dies, and the read returns. A process of multiprocessing (the evaluation's
    followers) watches its parent's sentinel instead; a changed parent pid backs both up.
    PR_SET_PDEATHSIG would be Linux-only and fire when the spawning thread, not the process, ends."""
    ppid = os.getppid()
    fd = os.environ.pop(PARENT_FD_ENV, "")
    parent = mp.parent_process()
    sentinels = [int(fd)] if fd.isdigit() else ([parent.sentinel] if parent is not None and parent.sentinel is not None else [])

    def gone() -> bool:
        from multiprocessing.connection import wait

        if sentinels:
            if wait(sentinels, timeout=poll_s):
                return True
        else:
            time.sleep(poll_s)
        return os.getppid() != ppid

    def watch():
        while not gone():
            pass
        log.warning("parent process %d is gone; leaving", ppid)
        leave_soon(stop, code=1)

    threading.Thread(target=watch, name="props-parent-watch", daemon=True).start()


def process_main(config: WorkerConfig, log_level: int) -> None:
    """Entry of a started simulation process: its own session, token and signal handling."""
    logging.basicConfig(level=log_level, format="%(asctime)s %(name)s[%(process)d] %(levelname)s %(message)s")
    stop = threading.Event()
    stop_on_signals(stop)
    watch_parent(stop)
    from .worker import Worker

    exit_process(Worker(config, stop, own_process=True).run())


class WorkerProcess:
    """A simulation process started as `python -m rollout_worker.process`, not by multiprocessing:
    a fresh interpreter that never imports the caller's __main__, so a script without an
    `if __name__ == "__main__":` guard, `python -c`, stdin and notebooks start workers alike (with
    spawn, the re-imported script started workers of its own and they all died: the run hung).
    Zenoh does not survive fork(), and this is no fork. The multiprocessing.Process methods the
    callers use: pid, is_alive, join, terminate, kill, exitcode."""

    def __init__(self, config: WorkerConfig, log_level: int) -> None:
        read_end, self._parent_end = os.pipe()  # held open until this object is gone: see watch_parent
        env = {**os.environ, PARENT_FD_ENV: str(read_end)}
        args = json.dumps({"config": {k: list(v) if isinstance(v, tuple) else v for k, v in config.__dict__.items()},
                           "log_level": log_level})
        try:
            self._popen = subprocess.Popen([sys.executable, "-m", "rollout_worker.process", args], env=env,
                                           pass_fds=(read_end,), stdin=subprocess.DEVNULL)
        finally:
            os.close(read_end)
        self.pid = self._popen.pid

    @property
    def exitcode(self) -> int | None:
        return self._popen.poll()

    def is_alive(self) -> bool:
        return self._popen.poll() is None

    def join(self, timeout: float | None = None) -> None:
        try:
            self._popen.wait(timeout)
        except subprocess.TimeoutExpired:
            pass

    def terminate(self) -> None:
        if self.is_alive():
            self._popen.terminate()

    def kill(self) -> None:
        if self.is_alive():
            self._popen.kill()

    def __del__(self) -> None:
        try:
            os.close(self._parent_end)
        except (OSError, AttributeError):
            pass


def supervise(children: list[WorkerProcess], stopping: list[float], leave_together: bool, poll_s: float = 0.1) -> list[int | None]:
    """Wait for `children` to exit; their exit codes. `stopping` holds the time of the first
    SIGINT/SIGTERM the caller forwarded: a child still alive STOP_GRACE_S later is stuck and is
    killed. With `leave_together` (props-worker --exit-when-done), the first child to exit 0 has
    seen the run finish or its coordinator go, and the others serve that same run: they are stopped
    (SIGTERM) too. Without it, a sibling that never reached the coordinator waited for it forever:
    the run of two iterations ended before its first lease request, and where the coordinator is
    the router nothing is left to tell it so."""
    told = False
    while any(c.is_alive() for c in children):
        for c in children:
            c.join(poll_s / max(1, len(children)))
        if leave_together and not told and any(c.exitcode == 0 for c in children):
            told = True
            for c in children:
                c.terminate()  # each leaves within STOP_GRACE_S (leave_soon)
            stopping.append(time.monotonic())
        if stopping and time.monotonic() - stopping[0] > STOP_GRACE_S + 0.3:
            for c in children:  # they exit by themselves after STOP_GRACE_S: this one is stuck
                c.kill()
    return [c.exitcode for c in children]


def config_from_json(text: str) -> tuple[WorkerConfig, int]:
    data = json.loads(text)
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in data["config"].items()}
    return WorkerConfig(**values), int(data["log_level"])


def start_processes(config: WorkerConfig, procs: int, log_level: int = logging.INFO) -> list[WorkerProcess]:
    """Start `procs` worker processes (WorkerProcess); ids get a -p<k> suffix to stay unique."""
    base = config.worker_id or default_worker_id(config.zenoh_config)
    return [WorkerProcess(WorkerConfig(**{**config.__dict__, "worker_id": f"{base}-p{p}" if procs > 1 else base}), log_level)
            for p in range(procs)]
