"""The wire contract: round trips, and refusals of malformed input with a reason code."""
import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import Ack, Lease, LeaseRequest, Policy, ProtocolError, Reject, RunKeys, Submit, Wait, decode
from protocol.codec import MAX_MESSAGE_BYTES, SCHEMA_VERSION, encode_array, pack
from protocol.records import PROGRESS, decode_record, encode_record


def policy(**kw):
    base = dict(run="r1", it=3, job="train", task={"name": "car", "version": 1, "params": {}}, algorithm="props",
                M=300, seed=7, mu=np.arange(4.0), factor=np.full(4, 0.5), antithetic=False, b=10.0)
    base.update(kw)
    return Policy(**base)


def submit(**kw):
    base = dict(run="r1", it=3, lease=9, worker="w-1", start=10, stop=13, xi=np.ones((3, 4)), costs=np.array([0.0, 1.5, 10.0]),
                collided=np.array([False, True, False]), sim_s=0.01)
    base.update(kw)
    return Submit(**base)


def test_every_message_round_trips():
    msgs = [
        policy(), policy(factor=np.tril(np.ones((4, 4))), antithetic=True),
        LeaseRequest(run="r1", it=0, worker="w", rate=123.5),
        Lease(run="r1", it=2, lease=5, start=0, stop=40, deadline_s=10.0),
        Wait(run="r1", it=2, retry_s=0.1, reason="batch fully leased", finished=False),
        submit(), Ack(run="r1", it=3, lease=9, accepted=2, duplicates=1), Reject(run="r1", it=3, code="stale", reason="x"),
    ]
    for m in msgs:
        back = decode(m.encode())
        assert type(back) is type(m)
        for name in m.FIELDS:
            a, b = getattr(m, name), getattr(back, name)
            if isinstance(a, np.ndarray):
                assert a.dtype == b.dtype and np.array_equal(a, b)
            else:
                assert a == b


def test_arrays_travel_as_little_endian_raw_bytes():
    wire = encode_array(np.array([1.0, 2.0]))
    assert wire == {"dtype": "<f8", "shape": [2], "data": np.array([1.0, 2.0], "<f8").tobytes()}
    assert encode_array(np.array([True, False]))["dtype"] == "|u1"


@pytest.mark.parametrize(
    "mutate, code",
    [
        (lambda o: o.update(v=SCHEMA_VERSION + 1), "wrong_version"),
        (lambda o: o.update(v=float(SCHEMA_VERSION)), "wrong_version"),
        (lambda o: o.update(type="nonsense"), "wrong_type"),
        (lambda o: o.pop("costs"), "bad_field"),
        (lambda o: o.update(extra=1), "bad_field"),
        (lambda o: o.update(run="a/b"), "bad_field"),
        (lambda o: o.update(run="*"), "bad_field"),
        (lambda o: o.update(it=-1), "bad_field"),
        (lambda o: o.update(it=1.5), "bad_field"),
        (lambda o: o.update(start="0"), "bad_field"),
        (lambda o: o.update(sim_s=float("nan")), "bad_field"),
        (lambda o: o["costs"].update(data=b"\0" * 7), "bad_array"),
        (lambda o: o["costs"].update(dtype=">f8"), "bad_array"),
        (lambda o: o["costs"].update(shape=[2]), "bad_array"),
        (lambda o: o["costs"].update(data=np.array([0.0, np.nan, 1.0]).tobytes()), "non_finite"),
        (lambda o: o["costs"].update(data=np.array([0.0, np.inf, 1.0]).tobytes()), "non_finite"),
        (lambda o: o["xi"].update(shape=[4, 3]), "bad_shape"),
        (lambda o: o.update(stop=12), "bad_shape"),
        (lambda o: o.update(stop=10), "bad_field"),
        (lambda o: o["collided"].update(data=bytes([0, 2, 1])), "bad_array"),
        (lambda o: o["xi"].update(shape=[3, 2, 2]), "bad_array"),
    ],
)
def test_malformed_submissions_are_refused_with_a_reason(mutate, code):
    obj = submit().to_wire()
    mutate(obj)
    with pytest.raises(ProtocolError) as e:
        decode(msgpack.packb(obj, use_bin_type=True))
    assert e.value.code == code, str(e.value)


@pytest.mark.parametrize("raw", [b"", b"\xc1", b"\x93\x01\x02\x03", msgpack.packb(5), b"\xde\xff\xff", b"\x00" * 10])
def test_garbage_bytes_are_refused(raw):
    with pytest.raises(ProtocolError):
        decode(raw)


def test_oversized_payload_is_refused_before_unpacking():
    with pytest.raises(ProtocolError) as e:
        decode(b"\x00" * (MAX_MESSAGE_BYTES + 1))
    assert e.value.code == "oversized"
    with pytest.raises(ValueError):
        pack({"data": b"\0" * (MAX_MESSAGE_BYTES + 1)})


def test_decode_can_insist_on_a_type():
    with pytest.raises(ProtocolError) as e:
        decode(submit().encode(), Lease, Wait)
    assert e.value.code == "wrong_type"


def test_policy_shape_checks():
    obj = policy().to_wire()
    obj["factor"] = encode_array(np.ones(3))
    with pytest.raises(ProtocolError) as e:
        decode(msgpack.packb(obj, use_bin_type=True))
    assert e.value.code == "bad_shape"


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_decoding_random_bytes_never_raises_anything_but_protocol_error(raw):
    try:
        decode(raw)
    except ProtocolError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from(["v", "type", "run", "it", "xi", "costs", "start", "stop", "lease"]),
                       st.one_of(st.integers(-5, 5), st.text(max_size=5), st.binary(max_size=8), st.none(), st.floats(),
                                 st.dictionaries(st.text(max_size=5), st.integers(-2**63, 2**63 - 1), max_size=3)), max_size=9))
def test_decoding_random_maps_never_raises_anything_but_protocol_error(obj):
    obj.setdefault("v", 1)
    obj.setdefault("type", "submit")
    try:
        decode(msgpack.packb(obj, use_bin_type=True))
    except ProtocolError:
        pass


def test_keys_are_built_from_checked_ids():
    k = RunKeys("car-1")
    assert k.policy == "props/car-1/policy" and k.alive_worker("w1") == "props/car-1/alive/worker/w1"
    assert k.worker_of("props/car-1/alive/worker/w1") == "w1"
    for bad in ("", "a/b", "a*", "x" * 65, "a b", "$x"):
        with pytest.raises(ValueError):
            RunKeys(bad)


def test_progress_record_is_json_with_null_for_undefined():
    raw = encode_record(PROGRESS, "r", 4, {"bound": {"cost": float("nan"), "collision": 0.1}, "mu": np.array([1.0])})
    rec = decode_record(raw, PROGRESS)
    assert rec["schema"] == PROGRESS and rec["iteration"] == 4
    assert rec["bound"] == {"cost": None, "collision": 0.1} and rec["mu"] == [1.0]
