"""Zenoh sessions and the few verbs the coordinator and workers use. The transport lives here.

Sessions are configured explicitly (never from the environment by surprise): multicast scouting
is off unless asked for, because a run must never join strangers' sessions on a shared network.
"""
from __future__ import annotations

import json
from pathlib import Path

import zenoh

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
        # Keep retrying forever so a worker started before its coordinator just waits for it.
        conf.insert_json5("connect/timeout_ms", json.dumps(-1))
        conf.insert_json5("connect/exit_on_failure", json.dumps(False))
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


def open_session(conf: zenoh.Config) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except Exception as e:
        raise ConnectionError(
            f"could not open a zenoh session ({e}); if listening, is the port already in use? "
            "choose another with --listen tcp/127.0.0.1:PORT"
        ) from None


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


def publisher(session: zenoh.Session, key: str, encoding: zenoh.Encoding):
    # BLOCK: progress and policies must not vanish under bursts ("Reliable + Drop = BestEffort").
    return session.declare_publisher(
        key, encoding=encoding, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
    )
