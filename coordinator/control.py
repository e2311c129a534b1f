"""Controlling a run from outside: ask it to stop at its next iteration boundary (props-coord stop,
the dashboard's stop button). On the secure profile only the operator identity may (deploy/)."""
from __future__ import annotations

from protocol import ProtocolError, Reject, RunKeys, StopRequest, bus, decode, records


class StopRefused(RuntimeError):
    """The run did not take the request: it refused it (its reason), or nobody answered (no such
    run, or access control denied this identity)."""


class StopUnanswered(StopRefused):
    """Nobody answered the stop request: no such run on the bus, or the router dropped the request."""


def stop_run(session, run: str, *, by: str = "operator", reason: str = "", timeout: float = 5.0) -> dict:
    """The run's status record after it took the request (its `stop_requested` says by whom). The
    run ends cleanly at its next iteration boundary: final policy, certificate, run_finished."""
    keys = RunKeys(run)
    got = bus.request(session, keys.stop, StopRequest(run=run, it=0, by=by, reason=reason).encode(), timeout)
    if got is None:
        raise StopUnanswered(f"run {run!r} did not answer a stop request within {timeout:g}s: is it running (props-coord "
                          f"status), and may this identity stop runs (on the secure profile only the operator may)?")
    ok, raw = got
    if not ok:
        try:
            msg = decode(raw, Reject)
        except ProtocolError:
            raise StopRefused(f"run {run!r} refused the stop request: {raw[:200]!r}") from None
        raise StopRefused(f"run {run!r} refused the stop request ({msg.code}): {msg.reason}")
    return records.decode_record(raw, records.STATUS)


def request_stop(session, run: str, *, by: str = "operator", reason: str = "", timeout: float = 5.0) -> dict:
    """stop_run, for `props-coord stop` and the dashboard's stop button: when the run does not answer
    the request but answers a status query, it is on the bus and the router's access control dropped
    the request (on the secure profile only the operator identity may stop runs): StopRefused says so."""
    try:
        return stop_run(session, run, by=by, reason=reason, timeout=timeout)
    except StopUnanswered:
        if bus.request(session, RunKeys(run).status, b"", timeout) is None:
            raise
        raise StopRefused(f"access denied: run {run!r} is on the bus (its status answers) but no stop request of this "
                          "identity reaches it; the router's access control lets only the operator identity stop runs "
                          "(--zenoh-config deploy/zenoh/operator-secure.json5, make-certs.sh --operator)") from None


def requester() -> str:
    """Who asks, by default (the `by` of a StopRequest): this user's login name as an id, else 'operator'."""
    import getpass
    import re

    try:
        name = re.sub(r"[^A-Za-z0-9_-]", "-", getpass.getuser())[:64].strip("-")
    except (OSError, KeyError):
        name = ""
    return name or "operator"
