"""Attackers that run as processes of their own, as a real one would: an attacker thread in the test's
process shares the coordinator's interpreter lock (the run under test is a thread there too), so its
own Python work was measured as the defence's cost (a hoarder thread halved the honest rate on a
loaded CI machine while the coordinator had nothing to do with it).

    python tests/attackers.py hoard ENDPOINT RUN_ID

prints {"first_lease": it} when it holds its first lease, runs until its stdin closes, then prints
{"ids": ..., "leases": ..., "iterations": [...]}: one JSON line each.

    python tests/attackers.py flood ENDPOINT RUN_ID [REQUESTS [TOKENS [IN_FLIGHT]]]

sends REQUESTS (20,000) lease requests as fast as it can, each under a made-up id of its own, with
IN_FLIGHT (64) queries outstanding at a time; every (REQUESTS // TOKENS)-th id has a liveliness token
on the bus (TOKENS: 200), the others have none. It prints {"flood": "started"} when its tokens are
declared and the first request goes, then, when every request is answered or timed out (it never
submits: what it gets, it hoards), {"sent", "answered", "leases", "leases_with_token",
"leases_without_token", "ids_with_token", "seconds", "iterations"} and waits for its stdin to close
(its tokens stay on the bus until then, as a hoarder's would).
"""
from __future__ import annotations

import json
import sys
import threading
import time
from collections import deque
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


def flood(endpoint: str, run: str, stop: threading.Event, requests: int = 20_000, tokens: int = 200,
          in_flight: int = 64, on_start=None, on_done=None) -> dict:
    """`requests` lease requests, each under a new made-up id, `in_flight` at a time (a query waited
    for one by one would let the coordinator set the pace); one id in every requests // tokens has a
    liveliness token. Leases are counted by whether their id had a token: leases never go to ids
    without one, and the ids with one share the probation budget. on_start() is called as the first
    request goes, on_done(report) when all are answered; then it holds its tokens until `stop`."""
    session = bus.open_session(bus.make_config("client", connect=[endpoint]))
    keys = RunKeys(run)
    every = max(1, requests // max(1, tokens)) if tokens else 0
    tokened = {f"flood-{k}" for k in range(0, requests, every)} if every else set()
    handles = [session.liveliness().declare_token(keys.alive_worker(who)) for who in sorted(tokened)]
    got = {"sent": 0, "answered": 0, "leases_with_token": 0, "leases_without_token": 0}
    iterations: set[int] = set()
    pending: deque = deque()

    def collect() -> None:
        who, replies = pending.popleft()
        reply = bus.first_reply(replies)
        if reply is None:
            return
        got["answered"] += 1
        msg = decode(reply[1]) if reply[0] else None
        if isinstance(msg, Lease):
            got["leases_with_token" if who in tokened else "leases_without_token"] += 1
            iterations.add(msg.it)

    try:
        if handles:
            time.sleep(0.5)  # the coordinator sees the tokens first: those ids are as live as a worker's
        t0 = time.monotonic()
        if on_start is not None:
            on_start()
        for k in range(requests):
            if stop.is_set():
                break
            who = f"flood-{k}"
            payload = LeaseRequest(run=run, it=0, worker=who, rate=1e6).encode()
            pending.append((who, bus.send_query(session, keys.lease, payload, 2.0)))
            got["sent"] += 1
            if len(pending) >= in_flight:
                collect()
        while pending:
            collect()
        report = {**got, "leases": got["leases_with_token"] + got["leases_without_token"], "ids_with_token": len(tokened),
                  "seconds": time.monotonic() - t0, "iterations": sorted(iterations)}
        if on_done is not None:
            on_done(report)
        return report
    finally:
        stop.wait()  # its tokens stay (and its leases are held) until it is told to leave
        for h in handles:
            h.undeclare()
        session.close()


def main() -> None:
    what, endpoint, run, *rest = sys.argv[1:]
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    if what == "hoard":
        print(json.dumps(hoard(endpoint, run, stop)), flush=True)
    elif what == "flood":
        flood(endpoint, run, stop, *map(int, rest), on_start=lambda: print(json.dumps({"flood": "started"}), flush=True),
              on_done=lambda report: print(json.dumps(report), flush=True))
    else:
        raise SystemExit(f"unknown attack {what!r}: hoard or flood")


if __name__ == "__main__":
    main()
