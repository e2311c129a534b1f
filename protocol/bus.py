"""Zenoh sessions and the few verbs the coordinator and workers use. The transport lives here.

Sessions are configured explicitly (never from the environment by surprise): multicast scouting
is off unless asked for, because a run must never join strangers' sessions on a shared network.
"""
from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import Callable

import zenoh
import zenoh.ext

from . import keys

def appeared(sample: zenoh.Sample) -> bool:
    """A liveliness sample announces a token (PUT), not its end (DELETE)."""
    return sample.kind == zenoh.SampleKind.PUT

MSGPACK = zenoh.Encoding("application/msgpack")
JSON = zenoh.Encoding.APPLICATION_JSON
DEFAULT_PORT = 7447
DEFAULT_LISTEN = f"tcp/127.0.0.1:{DEFAULT_PORT}"


def make_config(
    mode: str,
    *,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: str | Path | None = None,
    multicast: bool = False,
    link_lease_ms: int | None = None,
) -> zenoh.Config:
    """A zenoh config: from a file (deploy/ profiles, TLS, access control) plus explicit overrides.

    Endpoints given here win; else those of the file; else the local default (a router listens on
    tcp/127.0.0.1:7447 and a client connects there), never zenoh's own default of every interface.
    """
    if mode not in ("router", "peer", "client"):
        raise ValueError(f"zenoh mode must be router, peer or client, got {mode!r}")
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise FileNotFoundError(f"zenoh config file {path} does not exist")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as e:
            raise ValueError(f"zenoh rejected config file {path}: {e}") from None
    else:
        conf = zenoh.Config()
    pristine = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if config_file is None or not multicast:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif mode == "router" and conf.get_json("listen/endpoints") == pristine.get_json("listen/endpoints"):
        conf.insert_json5("listen/endpoints", json.dumps([DEFAULT_LISTEN]))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    elif mode == "client" and conf.get_json("connect/endpoints") == pristine.get_json("connect/endpoints"):
        conf.insert_json5("connect/endpoints", json.dumps([DEFAULT_LISTEN]))
    if mode == "client":
        _finite_attempts(conf)
    if link_lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", json.dumps(int(link_lease_ms)))
    if (mode == "router" and not multicast and not endpoints(conf, "connect")
            and conf.get_json("scouting/delay") == pristine.get_json("scouting/delay")):
        # A router that scouts nothing and joins no other router has nobody to wait for: zenoh's
        # default scouting delay made every open take 500 ms (a third of props-coord start's startup).
        conf.insert_json5("scouting/delay", json.dumps(0))
    return conf


def endpoints(conf: zenoh.Config, which: str) -> list[str]:
    """The endpoints a config will listen on or connect to (`which`: 'listen' or 'connect')."""
    value = json.loads(conf.get_json(f"{which}/endpoints"))
    if isinstance(value, dict):  # per-mode form: {"router": [...], "peer": [...]}
        value = value.get(json.loads(conf.get_json("mode")), [])
    return list(value)


ATTEMPT_MS = 1000  # one attempt to reach a router: bounds how long a signal waits to be handled
NOTICE_S = 1.0  # say what a client waits for after this long (its first attempt)...
NOTICE_EVERY_S = 10.0  # ...and again this often


def _finite_attempts(conf: zenoh.Config) -> None:
    """A client's zenoh.open makes one attempt that ends: waiting for a router is open_session's
    loop, in Python, where signals are handled and the wait is said (connect/timeout_ms -1 blocked
    in native code forever; 0 is one try whose TCP connect may hang). A config file's own positive
    timeout is kept (a router far away may need more than a second for TCP, TLS and zenoh's
    handshake); it is then also how long Ctrl-C may wait."""
    timeout = json.loads(conf.get_json("connect/timeout_ms"))
    if isinstance(timeout, dict):  # per-mode form
        timeout = timeout.get("client")
    if not isinstance(timeout, (int, float)) or timeout <= 0:
        conf.insert_json5("connect/timeout_ms", json.dumps(ATTEMPT_MS))
    conf.insert_json5("connect/exit_on_failure", json.dumps(True))


def _unreachable(error: Exception) -> bool:
    """zenoh's 'no router accepted us' (refused, timed out, handshake failed): worth another try."""
    return "Unable to connect to any of" in str(error)


def waiting_message(eps: list[str]) -> str:
    hint = "is the coordinator or zenohd up?"
    if any(e.startswith(("tls/", "quic/")) for e in eps):
        hint = "is the coordinator or zenohd up, and does it accept this host's certificate?"
    return f"waiting for a Zenoh router at {', '.join(eps)} ({hint} Ctrl-C to stop)"


def open_session(
    conf: zenoh.Config,
    *,
    stop: threading.Event | None = None,
    on_wait: Callable[[str], None] | None = None,
    give_up_s: float | None = None,
) -> zenoh.Session | None:
    """Open a session. A router or peer opens at once or raises ConnectionError (a port in use).

    A client waits for a router in a loop of short attempts (ATTEMPT_MS each), so Ctrl-C and
    `stop` take effect within about a second: on_wait(message) is called after NOTICE_S and then
    every NOTICE_EVERY_S, naming the endpoints; None is returned once `stop` is set; after
    give_up_s (None: never) a ConnectionError says who did not answer. Once open, the session
    reconnects by itself to a router that goes away and comes back (zenoh's connect/retry).
    """
    mode = json.loads(conf.get_json("mode"))
    if mode != "client":
        try:
            return zenoh.open(conf)
        except Exception as e:
            raise ConnectionError(
                f"could not open a zenoh session ({e}); if listening, is the port already in use? "
                "choose another with --listen tcp/127.0.0.1:PORT"
            ) from None
    _finite_attempts(conf)
    eps = endpoints(conf, "connect")
    stop = stop or threading.Event()
    t0 = time.monotonic()
    notice, pause = t0 + NOTICE_S, 0.05
    while not stop.is_set():
        try:
            return zenoh.open(conf)
        except zenoh.ZError as e:
            if not _unreachable(e):
                raise ConnectionError(f"could not open a zenoh session to {', '.join(eps)}: {e}") from None
        now = time.monotonic()
        if give_up_s is not None and now - t0 >= give_up_s:
            raise ConnectionError(
                f"no Zenoh router answered at {', '.join(eps)} within {give_up_s:g}s (is the coordinator or zenohd up?)"
            )
        if on_wait is not None and now >= notice:
            on_wait(waiting_message(eps))
            notice = now + NOTICE_EVERY_S
        wait = pause if give_up_s is None else min(pause, max(0.0, t0 + give_up_s - now))
        stop.wait(wait)
        pause = min(0.5, pause * 2)
    return None


def alive_runs(session: zenoh.Session, timeout: float, *, prefix: str = "", run: str = "") -> list[str]:
    """Ids of the runs whose coordinator's liveliness token is on the bus, sorted; only `run` if
    given, only those that start with `prefix`. Discovery and "is my coordinator still there"."""
    key = keys.RunKeys(run).alive_coordinator if run else keys.ALL_COORDINATORS
    runs = set()
    for reply in session.liveliness().get(key, timeout=timeout):
        if reply.ok is not None:
            found = keys.run_of(str(reply.ok.key_expr))
            if found and found.startswith(prefix):
                runs.add(found)
    return sorted(runs)


def send_query(session: zenoh.Session, key: str, payload: bytes, timeout: float):
    """Send one query to the one queryable of `key` and return at once; first_reply waits for its
    answer, so the caller can work meanwhile."""
    return session.get(
        key,
        payload=payload,
        encoding=MSGPACK,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )


def first_reply(replies) -> tuple[bool, bytes] | None:
    """(ok, payload) of a sent query's first reply, or None on silence (its timeout)."""
    for reply in replies:
        if reply.ok is not None:
            return True, reply.ok.payload.to_bytes()
        return False, reply.err.payload.to_bytes()
    return None


def request(session: zenoh.Session, key: str, payload: bytes, timeout: float) -> tuple[bool, bytes] | None:
    """One query to the one queryable of `key`: (ok, payload) of its first reply, or None on silence."""
    return first_reply(send_query(session, key, payload, timeout))


def publisher(session: zenoh.Session, key: str, encoding: zenoh.Encoding, *, kept: int = 0):
    """A publisher on `key`. kept > 0: it also keeps its last `kept` samples, which a subscriber
    declared with history (subscribe(history=True), or any zenoh advanced subscriber with history)
    receives first when it joins, then the live ones after them, none twice (zenoh.ext's
    AdvancedPublisher: a cache behind a queryable on `key`/@adv/..., whose verbatim chunk no
    wildcard of ours reaches, and a liveliness token there, so a subscriber that joined first
    still gets the history). A plain subscriber sees its samples as any others."""
    # BLOCK: progress and policies must not vanish under bursts ("Reliable + Drop = BestEffort").
    block, reliable = zenoh.CongestionControl.BLOCK, zenoh.Reliability.RELIABLE
    if kept <= 0:
        return session.declare_publisher(key, encoding=encoding, congestion_control=block, reliability=reliable)
    return zenoh.ext.declare_advanced_publisher(
        session, key, encoding=encoding, congestion_control=block, reliability=reliable,
        # The history's replies must arrive too; a full cache drops its oldest sample.
        cache=zenoh.ext.CacheConfig(kept, replies_config=zenoh.ext.RepliesConfig(congestion_control=block)),
        # Sequence numbers: the subscriber puts history and live samples in order and drops a sample
        # it has had (without them it orders by timestamp, which a client session does not stamp).
        sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=None),
        publisher_detection=True,
    )


def subscribe(session: zenoh.Session, key: str, on_payload: Callable[[str, bytes], None], *, history: bool = False):
    """A subscriber handing (key, payload bytes) of each sample to on_payload, on a zenoh thread.
    history: first what the publishers of `key` kept (publisher(kept=N)), also those that appear
    later (a coordinator started or resumed after this), in their order, then the live samples.
    Keep the returned handle: the subscriber lives as long as it does (docs/protocol.md)."""
    callback = lambda sample: on_payload(str(sample.key_expr), sample.payload.to_bytes())
    if not history:
        return session.declare_subscriber(key, callback)
    return zenoh.ext.declare_advanced_subscriber(
        session, key, callback, history=zenoh.ext.HistoryConfig(detect_late_publishers=True))


def ask_all(session: zenoh.Session, key: str, timeout: float) -> list[bytes]:
    """The payloads of every ok reply to one query on `key` (target ALL, consolidation NONE), e.g.
    the status of every run on the bus (keys.ALL_STATUS)."""
    replies = session.get(key, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
    return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]


# ---- the verbs of protocol/endpoints: handlers get plain bytes, never a zenoh object -------------
class Request:
    """One query a queryable received: its payload bytes, and one answer (`answer` on the
    queryable's key, or `refuse` as an error reply). `close` ends it (what the endpoint does after
    the handler returns, unless the handler `hold`s it to answer later)."""

    def __init__(self, query: zenoh.Query, key: str, encoding: zenoh.Encoding) -> None:
        self._query, self._encoding = query, encoding
        self.key = str(query.key_expr)  # the key the query was sent on
        # A queryable of many keys (props/<run>/lease/*) answers on the key asked: the router's access
        # control lets a reply reach its asker only on the asker's own keys.
        self._key = self.key if "*" in key else key
        payload = query.payload
        self.payload: bytes | None = payload.to_bytes() if payload is not None else None
        self.held = False

    def answer(self, payload: bytes) -> None:
        self._query.reply(self._key, payload, encoding=self._encoding)

    def refuse(self, payload: bytes) -> None:
        self._query.reply_err(payload, encoding=MSGPACK)

    def hold(self) -> None:
        self.held = True

    def close(self) -> None:
        self._query.drop()


def serve(session: zenoh.Session, key: str, handler: Callable[[Request], None], encoding: zenoh.Encoding):
    """A queryable on `key` (complete) handing each query to handler(Request) on a zenoh thread; the
    request is closed when the handler returns, unless it held it."""
    def on_query(query: zenoh.Query) -> None:
        request = Request(query, key, encoding)
        try:
            handler(request)
        finally:
            if not request.held:
                request.close()
    return session.declare_queryable(key, on_query, complete=True)


def token(session: zenoh.Session, key: str):
    """A liveliness token on `key`: present while the returned handle is declared."""
    return session.liveliness().declare_token(key)


def watch_tokens(session: zenoh.Session, key: str, on_change: Callable[[str, bool], None], history: bool = True):
    """Liveliness of the tokens under `key`: on_change(token key, appeared) for each that appears
    (with history: also those already there) or goes."""
    return session.liveliness().declare_subscriber(
        key, lambda sample: on_change(str(sample.key_expr), appeared(sample)), history=history)


# ---- for observers (the dashboard): whether the bus is there, and an end to what was declared ------
def has_router(session: zenoh.Session) -> bool:
    """Whether a client session reaches a router now. A client reconnects by itself to a router
    that went away (a coordinator's own, when the run ended) and comes back."""
    return bool(session.info.routers_zid())


def undeclare(handles) -> None:
    """End what was declared (the subscribers `subscribe` returned, and the like) in `handles`, in order."""
    for handle in handles:
        handle.undeclare()
