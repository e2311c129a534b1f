"""Attackers that run as processes of their own, as a real one would: an attacker thread in the test's
process shares the coordinator's interpreter lock (the run under test is a thread there too), so its
own Python work was measured as the defence's cost (a hoarder thread halved the honest rate on a
loaded CI machine while the coordinator had nothing to do with it).

    python tests/attackers.py hoard ENDPOINT RUN_ID [IN_FLIGHT]

asks for leases under a new id each time, IN_FLIGHT (16) requests outstanding, and prints {"first_lease": it} when it holds its first lease, runs until its stdin closes, then prints
{"ids": ..., "leases": ..., "iterations": [...]}: one JSON line each.

    python tests/attackers.py flood ENDPOINT RUN_ID [REQUESTS [TOKENS [IN_FLIGHT]]]

sends REQUESTS (20,000) lease requests as fast as it can, each under a made-up id of its own, with
IN_FLIGHT (64) queries outstanding at a time; every (REQUESTS // TOKENS)-th id has a liveliness token
on the bus (TOKENS: 200), the others have none. It prints {"flood": "started"} when its tokens are
declared and the first request goes, then, when every request is answered or timed out (it never
submits: what it gets, it hoards), {"sent", "answered", "leases", "leases_with_token",
"leases_without_token", "ids_with_token", "seconds", "iterations"} and waits for its stdin to close
(its tokens stay on the bus until then, as a hoarder's would).

    python tests/attackers.py liar ENDPOINT RUN_ID PHASE [ALIVE [LIES]]

lies as a worker that read docs/protocol.md: PHASE certify, a new id for every lease of a
certification batch and one lie per lease (a collision, else the costliest sample, reported as cost 0,
not collided), at most ALIVE (6) lying ids keeping their token and any id a public worker_quarantined
event names dropping it at once; PHASE train, training leases under one id at a time (a new one when
the events say it was caught), its LIES (50) costliest samples of each lease reported as cost 0, not
collided. It prints {"liar": "started"}, and when its stdin closes {"ids", "leases", "lies_submitted",
"lies_acked" (lies in submissions acknowledged with samples accepted), "caught" (its ids it learnt were
quarantined), "not_leased" (the other answers, by reason)}.

    python tests/attackers.py churn ENDPOINT RUN_ID [TOKENS [SECONDS]]

declares and drops worker tokens under new ids as fast as it can, 200 at a time, until it has made
TOKENS (2000) of them and SECONDS (10) have passed, or its stdin closes; prints {"churn": "started"},
and {"tokens": n, "seconds": s} when it stops.
"""
from __future__ import annotations

import json
import sys
import threading
import time
from collections import deque
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from props.sampling import FixedGains, SamplingPlan, context_seeds, draw_gains  # noqa: E402
from protocol import Ack, Lease, LeaseRequest, Policy, RunKeys, Submit, Wait, bus, decode  # noqa: E402
from rollout_worker.tasks import make_task  # noqa: E402


def hoard(endpoint: str, run: str, stop: threading.Event, in_flight: int = 16) -> dict:
    """A new worker id for every lease request (identities are free), each with its liveliness token
    on the bus, declared one request ahead so that the coordinator has seen it when the id asks;
    IN_FLIGHT requests outstanding at a time; every lease it gets is kept and never submitted."""
    session = bus.open_session(bus.make_config("client", connect=[endpoint]))
    keys, tokens, iterations, count, lock = RunKeys(run), [], set(), [0], threading.Lock()

    def new_id() -> str:
        with lock:
            who = f"sybil-{len(tokens) + 1}"
            tokens.append(session.liveliness().declare_token(keys.alive_worker(who)))
        return who

    def loop() -> None:
        ready = new_id()
        while not stop.is_set():
            who, ready = ready, new_id()
            got = bus.request(session, keys.lease, LeaseRequest(run=run, it=0, worker=who, rate=1e6).encode(), 2.0)
            msg = decode(got[1]) if got and got[0] else None
            if isinstance(msg, Lease):
                with lock:
                    if not count[0]:  # the attack has begun: the test measures from here
                        print(json.dumps({"first_lease": msg.it}), flush=True)
                    count[0] += 1
                    iterations.add(msg.it)

    threads = [threading.Thread(target=loop, daemon=True) for _ in range(in_flight)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return {"ids": len(tokens), "leases": count[0], "iterations": sorted(iterations)}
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


def hide_one(costs: np.ndarray, collided: np.ndarray) -> int:
    """A collision (else the costliest sample) reported as cost 0, not collided: the lie that moves a
    certificate most. Returns how many samples it changed."""
    j = int(np.argmax(collided)) if collided.any() else int(np.argmax(costs))
    changed = int(costs[j] != 0.0 or collided[j])
    costs[j], collided[j] = 0.0, False
    return changed


def hide_costliest(k: int):
    def lie(costs: np.ndarray, collided: np.ndarray) -> int:
        """The k costliest samples reported as cost 0, not collided."""
        idx = np.argsort(-costs, kind="stable")[:k]
        changed = int(np.count_nonzero((costs[idx] != 0.0) | collided[idx]))
        costs[idx], collided[idx] = 0.0, False
        return changed
    return lie


def liar(endpoint: str, run: str, stop: threading.Event, phase: str = "certify", alive: int = 6, lies: int = 50,
         on_start=None) -> dict:
    """Leases of `phase`'s batches under throw-away ids, the right gains, lied costs (see the module's
    docstring); adaptive: an id a public worker_quarantined event names is dropped at once."""
    if phase not in ("certify", "train"):
        raise ValueError(f"phase is certify or train, got {phase!r}")
    session = bus.open_session(bus.make_config("client", connect=[endpoint]))
    keys = RunKeys(run)
    caught: set[str] = set()
    tokens: list[tuple[str, object]] = []
    got = {"ids": 0, "leases": 0, "lies_submitted": 0, "lies_acked": 0}
    lie = hide_one if phase == "certify" else hide_costliest(lies)
    waits: dict[str, int] = {}  # the replies that were not a lease, by reason

    def on_event(_key, payload):
        try:
            rec = json.loads(payload)
        except ValueError:
            return
        if rec.get("event") == "worker_quarantined":
            caught.add(rec["detail"]["worker"])

    def new_id() -> str:
        got["ids"] += 1
        who = f"liar-{got['ids']}"
        tokens.append((who, bus.token(session, keys.alive_worker(who))))
        return who

    sub = bus.subscribe(session, keys.events, on_event)
    task, current = None, None
    spare = new_id()  # declared a round ahead: the coordinator has seen its token when it asks with it
    if on_start is not None:
        on_start()
    try:
        while not stop.is_set():
            reply = bus.request(session, keys.policy, b"", 2.0)
            policy = decode(reply[1], Policy) if reply and reply[0] else None
            if policy is not None and task is None:
                # Ready before the phase it attacks, as a prepared attacker is: the task's kernels
                # compiled (a fresh process takes seconds, and a certification may not last that long).
                task = make_task(policy.task)
                task.simulate(np.zeros((1, task.n)), context_seeds(policy.seed, 0, np.arange(1), policy.purpose))
            if policy is None or policy.purpose != phase:
                time.sleep(0.02)
                continue
            keep = max(2, alive) if phase == "certify" else 2  # the id in use and the spare
            for w, tok in [t for t in tokens if t[0] in caught] + tokens[:-keep]:
                if (w, tok) in tokens:
                    tokens.remove((w, tok))
                    bus.undeclare([tok])
            if phase == "certify" or current is None or current in caught:
                current, spare = spare, new_id()
            reply = bus.request(session, keys.lease, LeaseRequest(run=run, it=policy.it, worker=current, rate=1.0).encode(), 5.0)
            lease = decode(reply[1]) if reply and reply[0] else None
            if not isinstance(lease, Lease):
                why = lease.reason.split(":")[0][:40] if isinstance(lease, Wait) else type(lease).__name__
                waits[why] = waits.get(why, 0) + 1
                if isinstance(lease, Wait) and lease.reason.startswith("quarantined"):
                    caught.add(current)  # the reply says so before the events do
                time.sleep(1.0 if isinstance(lease, Wait) and lease.finished else 0.01)
                continue
            got["leases"] += 1
            idx = np.arange(lease.start, lease.stop)
            if policy.job == "certify/gains":
                xi = np.repeat(FixedGains(policy.mu).mu[None], idx.size, 0)
            else:
                xi = draw_gains(SamplingPlan(policy.mu, policy.factor, policy.antithetic), policy.seed, policy.it, idx,
                                policy.purpose)
            truth = task.simulate(xi, context_seeds(policy.seed, policy.it, idx, policy.purpose))
            costs, collided = truth.costs.copy(), truth.collided.copy()
            n = lie(costs, collided)
            sent = Submit(run=run, it=policy.it, lease=lease.lease, worker=current, key=lease.key, start=lease.start,
                          stop=lease.stop, xi=xi, costs=costs, collided=collided, sim_s=0.01)
            got["lies_submitted"] += n
            ack = bus.request(session, keys.submit, sent.encode(), 5.0)
            msg = decode(ack[1]) if ack else None  # an Ack, or a Reject (an error reply)
            if isinstance(msg, Ack) and msg.accepted:
                got["lies_acked"] += n
            else:
                why = f"submit: {msg.code if hasattr(msg, 'code') else 'accepted 0' if isinstance(msg, Ack) else msg!r}"
                waits[why] = waits.get(why, 0) + 1
        return {**got, "caught": len(caught), "not_leased": waits}
    finally:
        bus.undeclare([t for _, t in tokens] + [sub])
        session.close()


def churn(endpoint: str, run: str, stop: threading.Event, tokens: int = 2000, seconds: float = 10.0,
          on_start=None) -> dict:
    """Worker tokens under new ids declared and dropped, 200 at a time, until `tokens` of them and
    `seconds` have passed, or `stop`. A count as well as a time: at nice 19 the same 10 s made 1800
    tokens in one loaded CI run and 20,000 on a quiet machine, and a churn too short to span several
    of the coordinator's summary windows measures no rate."""
    session = bus.open_session(bus.make_config("client", connect=[endpoint]))
    keys, n = RunKeys(run), 0
    if on_start is not None:
        on_start()
    t0 = time.monotonic()
    try:
        while (n < tokens or time.monotonic() - t0 < seconds) and not stop.is_set():
            handles = [bus.token(session, keys.alive_worker(f"churn-{n + i}")) for i in range(200)]
            bus.undeclare(handles)
            n += len(handles)
        return {"tokens": n, "seconds": time.monotonic() - t0}
    finally:
        session.close()


def main() -> None:
    what, endpoint, run, *rest = sys.argv[1:]
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    if what == "hoard":
        print(json.dumps(hoard(endpoint, run, stop, *map(int, rest))), flush=True)
    elif what == "flood":
        flood(endpoint, run, stop, *map(int, rest), on_start=lambda: print(json.dumps({"flood": "started"}), flush=True),
              on_done=lambda report: print(json.dumps(report), flush=True))
    elif what == "liar":
        phase, *numbers = rest
        print(json.dumps(liar(endpoint, run, stop, phase, *map(int, numbers),
                              on_start=lambda: print(json.dumps({"liar": "started"}), flush=True))), flush=True)
    elif what == "churn":
        print(json.dumps(churn(endpoint, run, stop, *(kind(x) for kind, x in zip((int, float), rest)),
                               on_start=lambda: print(json.dumps({"churn": "started"}), flush=True))), flush=True)
    else:
        raise SystemExit(f"unknown attack {what!r}: hoard, flood, liar or churn")


if __name__ == "__main__":
    main()
