"""Controlling a run from outside: ask it to stop at its next iteration boundary (props-coord stop,
the dashboard's stop button). On the secure profile only the operator identity may (deploy/)."""
from __future__ import annotations

from protocol import ProtocolError, Reject, RunKeys, StopRequest, bus, decode, records


class StopRefused(RuntimeError):
    """The run did not take the request: it refused it (its reason), or nobody answered (no such
    run, or access control denied this identity)."""


def stop_run(session, run: str, *, by: str = "operator", reason: str = "", timeout: float = 5.0) -> dict:
    """The run's status record after it took the request (its `stop_requested` says by whom). The
    run ends cleanly at its next iteration boundary: final policy, certificate, run_finished."""
    keys = RunKeys(run)
    got = bus.request(session, keys.stop, StopRequest(run=run, it=0, by=by, reason=reason).encode(), timeout)
    if got is None:
        raise StopRefused(f"run {run!r} did not answer a stop request within {timeout:g}s: is it running (props-coord "
                          f"status), and may this identity stop runs (on the secure profile only the operator may)?")
    ok, raw = got
    if not ok:
        try:
            msg = decode(raw, Reject)
        except ProtocolError:
            raise StopRefused(f"run {run!r} refused the stop request: {raw[:200]!r}") from None
        raise StopRefused(f"run {run!r} refused the stop request ({msg.code}): {msg.reason}")
    return records.decode_record(raw, records.STATUS)
