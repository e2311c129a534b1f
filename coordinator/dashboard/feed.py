"""What fills the dashboard's Board: the bus (each live run's progress and events from its first, as
its coordinator keeps them for late joiners, then as they are published; every run's status polled)
and run directories (finished runs, and what a resumed coordinator no longer keeps). The Board
takes each record once, whichever way it came."""
from __future__ import annotations

import json
import threading
from pathlib import Path

from protocol import bus, keys

from .. import checkpoint as ckpt
from ..certification import CERTIFICATE
from .model import Board

STATUS_EVERY_S = 1.0
STATUS_TIMEOUT_S = 1.5
STOP_TIMEOUT_S = 3.0
SCAN_EVERY_S = 2.0


class BusFeed:
    """A client session (the same config as `props-coord watch`: --connect, --zenoh-config) in a
    thread of its own: the web page is up while it still waits for a router."""

    def __init__(self, board: Board, connect: list[str], zenoh_config: str | None = None, stop_by: str = "dashboard") -> None:
        self.board = board
        # Built here, so that a missing or bad config file fails the command at once.
        self.conf = bus.make_config("client", connect=connect or None, config_file=zenoh_config)
        self.endpoints = bus.endpoints(self.conf, "connect")
        self.stop_by = keys.check_id(stop_by, "the dashboard's name in stop requests")
        self.session = None  # while open: the stop button's requests go through it
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="dashboard-bus", daemon=True)

    def start(self) -> "BusFeed":
        self.thread.start()
        return self

    def close(self, timeout: float = 5.0) -> None:
        self.stop.set()
        self.thread.join(timeout)

    def _run(self) -> None:
        where = ", ".join(self.endpoints)
        self.board.set_bus("waiting", f"waiting for a Zenoh router at {where}")
        try:
            session = bus.open_session(self.conf, stop=self.stop)
        except ConnectionError as e:  # not "nobody answers" (that is waited for): a refused config, TLS setup
            self.board.set_bus("error", str(e))
            return
        if session is None:  # stopped while waiting
            return
        self.session = session
        with session:
            on_record = lambda key, raw: self.board.add_record(raw, key)
            subs = [bus.subscribe(session, key, on_record, history=True) for key in (keys.ALL_PROGRESS, keys.ALL_EVENTS)]
            try:
                while not self.stop.is_set():
                    if bus.has_router(session):
                        self.board.set_bus("connected", f"connected to {where}")
                        for raw in bus.ask_all(session, keys.ALL_STATUS, STATUS_TIMEOUT_S):
                            self.board.add_status(raw)
                    else:  # the router was a coordinator's own and it ended: the session reconnects when one is back
                        self.board.set_bus("lost", f"the router at {where} went away; waiting for it to come back")
                    self.stop.wait(STATUS_EVERY_S)
            finally:
                self.session = None
                bus.undeclare(subs)

    def request_stop(self, run: str, reason: str = "") -> dict:
        """Ask run `run` to stop at its next iteration boundary (the stop button): the run's status
        record once it took the request. StopRefused when it refused, nobody answered (the run is
        gone, or on the secure profile this dashboard's identity is not the operator's: the router
        drops the request), or the dashboard reaches no bus."""
        from ..control import StopRefused, request_stop

        session = self.session
        if session is None or not bus.has_router(session):
            raise StopRefused(f"the dashboard reaches no bus now ({self.board.bus['text']}): cannot ask run {run!r} to stop")
        status = request_stop(session, run, by=self.stop_by, reason=reason, timeout=STOP_TIMEOUT_S)
        self.board.add_status(json.dumps(status).encode())  # its stop_requested shows at once
        return status


class DirFeed:
    """Run directories under `root` (`root` itself or its subfolders, each with a config.json),
    read again as their files grow: progress.jsonl and events.jsonl from where the last read ended."""

    def __init__(self, board: Board, root: str | Path) -> None:
        self.board = board
        self.root = Path(root)  # may not exist yet (no run started here so far): it is looked for again
        board.runs_dir = str(self.root)
        self.offsets: dict[Path, tuple[int, int]] = {}  # file -> (inode, bytes read)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, name="dashboard-dirs", daemon=True)

    def start(self) -> "DirFeed":
        self.scan()  # the finished runs are on the page from its first load
        self.thread.start()
        return self

    def close(self, timeout: float = 5.0) -> None:
        self.stop.set()
        self.thread.join(timeout)

    def _loop(self) -> None:
        while not self.stop.wait(SCAN_EVERY_S):
            self.scan()

    def run_dirs(self) -> list[Path]:
        with self.board.lock:
            self.board.runs_dir = str(self.root) + ("" if self.root.is_dir() else " (no such directory yet)")
        found = [self.root] if (self.root / ckpt.CONFIG).is_file() else []
        try:
            found += sorted(d for d in self.root.iterdir() if d.is_dir() and (d / ckpt.CONFIG).is_file())
        except OSError:
            pass
        return found

    def scan(self) -> None:
        for d in self.run_dirs():
            try:
                saved = ckpt.read_json(d / ckpt.CONFIG)
                config = saved["config"]
                run = config["run_id"]
                certificate = _json_or_none(d / CERTIFICATE)
                final = _json_or_none(d / ckpt.FINAL)
                self.board.add_directory(run, str(d), config, certificate, final)
                for name in (ckpt.PROGRESS, ckpt.EVENTS):
                    for rec in self._new_lines(d / name):
                        self.board.add_record(rec)
            except (OSError, ValueError, KeyError, TypeError) as e:
                with self.board.lock:
                    self.board._bad(ValueError(f"{d}: {e}"))

    def _new_lines(self, path: Path) -> list[dict]:
        """The complete lines appended to `path` since the last call (all of them if it was replaced,
        as a resume's truncation does); a line torn by a kill, or still being written, waits."""
        try:
            st = path.stat()
        except FileNotFoundError:
            return []
        inode, offset = self.offsets.get(path, (st.st_ino, 0))
        if inode != st.st_ino or st.st_size < offset:
            offset = 0
        if st.st_size == offset:
            self.offsets[path] = (st.st_ino, offset)
            return []
        with open(path, "rb") as f:
            f.seek(offset)
            data = f.read(st.st_size - offset)
        end = data.rfind(b"\n") + 1
        self.offsets[path] = (st.st_ino, offset + end)
        out = []
        for line in data[:end].splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:
                pass  # a torn line a resume drops
        return out


def _json_or_none(path: Path) -> dict | None:
    try:
        return ckpt.read_json(path)
    except FileNotFoundError:
        return None

