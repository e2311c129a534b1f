"""Public records (progress, events, status, certificates): JSON with a versioned schema, for any tool to read.

JSON rather than msgpack so that a zenoh command-line subscriber, a dashboard or a shell script can
read progress without this project; an undefined bound is `null`, never a made-up number.
"""
from __future__ import annotations

import math
import time

from .codec import ProtocolError, from_json, to_json

PROGRESS = "props.progress/1"
EVENT = "props.event/1"
STATUS = "props.status/1"
CERTIFICATE = "props.certificate/2"
SCHEMAS = (PROGRESS, EVENT, STATUS, CERTIFICATE)
ENCODING = "application/json"

EVENT_KINDS = (
    "run_started",
    "batch_sized",
    "worker_joined",
    "worker_left",
    "lease_expired",
    "input_rejected",
    "events_summarized",
    "stop_requested",
    "worker_quarantined",
    "window_recomputed",
    "rewound",  # a liar caught late: the run went back to the first batch it lied in (its records after it are superseded)
    "rewind_impossible",  # ... or could not (lies older than the rewind horizon or the last --resume, pipeline_depth 1, the redo budget)
    "certified",
    "run_finished",
)


def _clean(value):
    """Non-finite floats become null: JSON has no NaN, and 'undefined' must read as undefined."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return _clean(value.tolist())
    return value


def encode_record(schema: str, run: str, iteration: int, body: dict) -> bytes:
    if schema not in SCHEMAS:
        raise ValueError(f"unknown record schema {schema!r}")
    return to_json({"schema": schema, "run": run, "iteration": int(iteration), "time": time.time(), **_clean(body)})


def standing(progress: list[dict]) -> list[dict]:
    """The progress records of one run that stand, in order: a run that rewound past a liar caught
    late (event "rewound") reports the iteration it returned to again under a higher "rev", and
    every record of a lower rev from that iteration on is superseded (its iterations were drawn
    again, or never will be). Records without "rev" are of rev 0."""
    first: dict[int, int] = {}  # rev -> the first iteration reported under it
    for r in progress:
        rev = int(r.get("rev", 0))
        first[rev] = min(first.get(rev, r["iteration"]), r["iteration"])
    return [r for r in progress
            if not any(v > int(r.get("rev", 0)) and it <= r["iteration"] for v, it in first.items())]


def event(run: str, iteration: int, kind: str, **detail) -> bytes:
    if kind not in EVENT_KINDS:
        raise ValueError(f"unknown event kind {kind!r}; known: {EVENT_KINDS}")
    return encode_record(EVENT, run, iteration, {"event": kind, "detail": detail})


def decode_record(raw, schema: str | None = None) -> dict:
    obj = from_json(raw)
    if obj.get("schema") not in SCHEMAS or (schema is not None and obj.get("schema") != schema):
        raise ProtocolError("wrong_schema", f"record schema {obj.get('schema')!r} is not {schema or SCHEMAS}")
    return obj
