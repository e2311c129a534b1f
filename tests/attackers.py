"""Attackers that run as processes of their own, as a real one would: an attacker thread in the test's
process shares the coordinator's interpreter lock (the run under test is a thread there too), so its
own Python work was measured as the defence's cost (a hoarder thread halved the honest rate on a
loaded CI machine while the coordinator had nothing to do with it).

    python tests/attackers.py hoard ENDPOINT RUN_ID

prints {"first_lease": it} when it holds its first lease, runs until its stdin closes, then prints
{"ids": ..., "leases": ..., "iterations": [...]}: one JSON line each.
"""
from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol import Lease, LeaseRequest, RunKeys, bus, decode  # noqa: E402


def hoard(endpoint: str, run: str, stop: threading.Event) -> dict:
    """A new worker id for every lease request (identities are free), each with its liveliness token
    on the bus; every lease it gets is kept and never submitted."""
    session = bus.open_session(bus.make_config("client", connect=[endpoint]))
    keys, tokens, iterations, leases = RunKeys(run), [], set(), 0
    try:
        while not stop.is_set():
            who = f"sybil-{len(tokens) + 1}"
            tokens.append(session.liveliness().declare_token(keys.alive_worker(who)))
            got = bus.request(session, keys.lease, LeaseRequest(run=run, it=0, worker=who, rate=1e6).encode(), 2.0)
            msg = decode(got[1]) if got and got[0] else None
            if isinstance(msg, Lease):
                if not leases:  # the attack has begun: the test measures from here
                    print(json.dumps({"first_lease": msg.it}), flush=True)
                leases += 1
                iterations.add(msg.it)
            time.sleep(0.002)
        return {"ids": len(tokens), "leases": leases, "iterations": sorted(iterations)}
    finally:
        for t in tokens:
            t.undeclare()
        session.close()


def main() -> None:
    what, endpoint, run = sys.argv[1:4]
    assert what == "hoard", what
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    print(json.dumps(hoard(endpoint, run, stop)), flush=True)


if __name__ == "__main__":
    main()
