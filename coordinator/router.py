"""`props-coord router`: a standalone Zenoh router from the Python package, for a user who has no
zenohd (it is not on PyPI). eclipse-zenoh opens a session in router mode and routes every client
that connects, with any profile: deploy/zenoh/router.json5 (plain) or router-secure.json5 (mutual
TLS and the access control, which a router session applies to its clients' links as zenohd does).

With the router apart from the coordinator, the coordinator can be stopped or killed and started
again with --resume while the workers stay connected to the router and serve the resumed run.

    serve_router(listen=["tcp/0.0.0.0:7447"])                          # until Ctrl-C or SIGTERM
    serve_router(zenoh_config="deploy/zenoh/router-secure.json5", stop=event, on_ready=log.info)

`python -m coordinator.router [--listen EP]... [--zenoh-config FILE]` runs it too.
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from typing import Callable, Sequence

from protocol import bus

from .app import bus_error_text
from .config import check_endpoints

log = logging.getLogger("props.router")


def router_config(listen: Sequence[str] = (), zenoh_config: str | None = None):
    """The router's zenoh config: the profile (if any) with `listen` in place of its endpoints (none
    in either: tcp/127.0.0.1:7447, this host only). ConfigError (a ValueError) for a malformed
    endpoint, FileNotFoundError or ValueError for a missing or refused profile."""
    check_endpoints("--listen", listen)
    return bus.make_config("router", listen=list(listen), config_file=zenoh_config or None)


def open_router(listen: Sequence[str] = (), zenoh_config: str | None = None):
    """(session, the endpoints it listens on). ConnectionError, said as a person can act on it, for
    a port in use or an address not this host's."""
    conf = router_config(listen, zenoh_config)
    try:
        session = bus.open_session(conf)
    except ConnectionError as e:
        raise ConnectionError(bus_error_text(str(e))) from None
    return session, bus.endpoints(conf, "listen")


def ready_text(endpoints: list[str], zenoh_config: str | None) -> str:
    profile = f" with {zenoh_config}" if zenoh_config else ""
    return (f"Zenoh router listening on {', '.join(endpoints)}{profile}: coordinators and workers join it with "
            f"--connect (Ctrl-C or SIGTERM to stop)")


def serve_router(listen: Sequence[str] = (), zenoh_config: str | None = None, *, stop: threading.Event | None = None,
                 on_ready: Callable[[str], None] = print) -> None:
    """Route until `stop` is set (the caller maps Ctrl-C and SIGTERM to it; in the main thread with
    no `stop`, this function does). on_ready(text) says where it listens once it does."""
    session, endpoints = open_router(listen, zenoh_config)
    own = stop is None
    stop = stop or threading.Event()
    previous = {}
    if own and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        on_ready(ready_text(endpoints, zenoh_config))
        while not stop.wait(0.5):  # a short wait: a signal's handler runs between two
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        session.close()
        log.info("router on %s closed", ", ".join(endpoints))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m coordinator.router", description=__doc__.split("\n\n")[0])
    p.add_argument("--listen", "-l", action="append", default=[], metavar="EP",
                   help="Endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447; default: the profile's, else tcp/127.0.0.1:7447.")
    p.add_argument("--zenoh-config", metavar="FILE", help="A zenoh profile, e.g. deploy/zenoh/router.json5 or router-secure.json5.")
    args = p.parse_args(argv)
    try:
        serve_router(args.listen, args.zenoh_config, on_ready=lambda text: print(text, flush=True))
    except (ValueError, FileNotFoundError, ConnectionError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
