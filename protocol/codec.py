"""Bytes on the wire: msgpack maps with arrays as {dtype, shape, data}, and JSON for public records.

Decoding never trusts its input: sizes are capped before and during unpacking, every field is
type-checked, arrays must be finite and their byte length must match dtype and shape.
"""
from __future__ import annotations

import json
import math

import msgpack
import numpy as np

SCHEMA_VERSION = 5  # 3: policy.job names the seed streams (train, certify/policy, certify/gains); 4: a lease's key;
# 5: a policy's and a lease's rev (the run rewound past a caught liar: an iteration drawn again)
MAX_MESSAGE_BYTES = 4 * 1024 * 1024  # far above a lease's results, far below zenoh's trouble zone
MAX_ARRAY_ELEMENTS = 1 << 20
MAX_STR = 4096
# Little-endian dtypes only: a reader in any language knows exactly what the bytes are.
ARRAY_DTYPES = {"<f8": np.float64, "<i8": np.int64, "<u8": np.uint64, "|u1": np.uint8}


class ProtocolError(ValueError):
    """Input that is not a valid message; `code` is a short machine-readable reason."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def encode_array(a) -> dict:
    a = np.asarray(a)
    if a.dtype == np.bool_:
        a = a.astype(np.uint8)
    for key, kind in ARRAY_DTYPES.items():
        if a.dtype == kind:
            return {"dtype": key, "shape": list(a.shape), "data": np.ascontiguousarray(a, dtype=key).tobytes()}
    raise ValueError(f"dtype {a.dtype} has no wire form; use float64, int64, uint64, uint8 or bool")


def decode_array(value, field: str) -> np.ndarray:
    if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
        raise ProtocolError("bad_array", f"{field}: an array must be a map with exactly dtype, shape, data")
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    if dtype not in ARRAY_DTYPES:
        raise ProtocolError("bad_array", f"{field}: dtype {dtype!r} is not one of {sorted(ARRAY_DTYPES)}")
    if (
        not isinstance(shape, list)
        or len(shape) > 2
        or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s <= MAX_ARRAY_ELEMENTS for s in shape)
    ):
        raise ProtocolError("bad_array", f"{field}: shape must be a list of at most 2 non-negative ints, got {shape!r}")
    count = math.prod(shape)
    if count > MAX_ARRAY_ELEMENTS:
        raise ProtocolError("oversized", f"{field}: {count} elements exceed the limit {MAX_ARRAY_ELEMENTS}")
    if not isinstance(data, bytes) or len(data) != count * np.dtype(dtype).itemsize:
        got = len(data) if isinstance(data, bytes) else type(data).__name__
        raise ProtocolError(
            "bad_array", f"{field}: data must be {count * np.dtype(dtype).itemsize} bytes for {dtype} {shape}, got {got}"
        )
    a = np.frombuffer(data, dtype=dtype).reshape(shape)
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise ProtocolError("non_finite", f"{field}: contains NaN or infinity")
    return a.astype(ARRAY_DTYPES[dtype])  # native byte order, writable copy


def pack(obj: dict) -> bytes:
    raw = msgpack.packb(obj, use_bin_type=True)
    if len(raw) > MAX_MESSAGE_BYTES:
        raise ValueError(f"message of {len(raw)} bytes exceeds the limit {MAX_MESSAGE_BYTES}; send smaller leases")
    return raw


def unpack(raw) -> dict:
    if raw is None:
        raise ProtocolError("empty", "no payload")
    raw = bytes(raw)
    if not raw:
        raise ProtocolError("empty", "empty payload")
    if len(raw) > MAX_MESSAGE_BYTES:
        raise ProtocolError("oversized", f"payload of {len(raw)} bytes exceeds the limit {MAX_MESSAGE_BYTES}")
    try:
        obj = msgpack.unpackb(
            raw,
            raw=False,
            strict_map_key=True,
            max_str_len=MAX_STR,
            max_bin_len=MAX_MESSAGE_BYTES,
            max_array_len=MAX_ARRAY_ELEMENTS,
            max_map_len=1024,
            max_ext_len=0,
        )
    except Exception as e:  # msgpack raises a zoo of types on malformed input
        raise ProtocolError("malformed", f"not a msgpack message: {type(e).__name__}: {e}") from None
    if not isinstance(obj, dict):
        raise ProtocolError("malformed", f"a message must be a msgpack map, got {type(obj).__name__}")
    return obj


def to_json(obj: dict) -> bytes:
    """Public records (progress, events, status): JSON, NaN refused (undefined is null)."""
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def from_json(raw) -> dict:
    try:
        obj = json.loads(bytes(raw))
    except (ValueError, UnicodeDecodeError) as e:
        raise ProtocolError("malformed", f"not a JSON record: {e}") from None
    if not isinstance(obj, dict):
        raise ProtocolError("malformed", "a record must be a JSON object")
    return obj
