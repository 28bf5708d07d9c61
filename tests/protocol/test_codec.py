import math

import msgpack
import numpy as np
import pytest

from skillmemo.protocol import codec, limits, wire
from skillmemo.protocol.errors import ErrorCode, MemoryRejected
from skillmemo.protocol.schema import SCHEMA_VERSION, BankSchema, EntryInfo, PruneCriteria, PruneReport, Provenance, RetrievalResult

rng = np.random.default_rng(0)

ROUND_TRIP = [
    ("empty", {}),
    ("scalars", {"a": 1, "b": -2.5, "c": "text", "d": None, "e": True, "f": [1, 2, 3]}),
    ("f32 vector", {"q": rng.normal(size=256).astype(np.float32)}),
    ("f32 batch", {"q": rng.normal(size=(7, 256)).astype(np.float32)}),
    ("f64", {"x": rng.normal(size=(3, 4))}),
    ("i64 ids", {"ids": np.arange(10, dtype=np.int64)}),
    ("i32", {"x": np.arange(-5, 5, dtype=np.int32)}),
    ("u8", {"x": np.arange(256, dtype=np.uint8)}),
    ("bool", {"x": np.array([True, False, True])}),
    ("f16", {"x": np.linspace(0, 1, 5, dtype=np.float16)}),
    ("3-d gates", {"gates": rng.dirichlet(np.ones(5), size=(8, 16)).astype(np.float32)}),
    ("zero-size", {"x": np.zeros((0, 256), np.float32)}),
    ("0-d", {"x": np.array(3.5, np.float32)}),
    ("big-endian in", {"x": np.arange(4, dtype=">f4")}),
    ("non-contiguous", {"x": np.arange(20, dtype=np.float32).reshape(4, 5)[:, ::2]}),
    ("nested", {"results": [{"ids": np.arange(3), "sims": np.ones(3, np.float32), "values": None}]}),
    ("nan passes codec", {"x": np.array([np.nan, np.inf], np.float32)}),
]


@pytest.mark.parametrize("name,msg", ROUND_TRIP, ids=[r[0] for r in ROUND_TRIP])
def test_round_trip(name, msg):
    out = codec.decode(codec.encode(msg))
    assert set(out) == set(msg)
    for k, v in msg.items():
        _assert_same(out[k], v)


def _assert_same(a, b):
    if isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray)
        assert a.shape == b.shape
        assert a.dtype == b.dtype.newbyteorder("<") or a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    elif isinstance(b, list):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _assert_same(x, y)
    elif isinstance(b, dict):
        assert set(a) == set(b)
        for k in b:
            _assert_same(a[k], b[k])
    elif isinstance(b, float) and math.isnan(b):
        assert math.isnan(a)
    else:
        assert a == b


RECORDS = [
    BankSchema("b1", 8, 3, 4, "fs", capacity=10, delta=0.25, index="exact"),
    Provenance("r", "put x in y", "ep1", 12.5),
    PruneCriteria(older_than_s=5, min_failure_ratio=0.5, keep=3),
    PruneCriteria(unused_for_s=1.5, min_lookups=0),
    PruneReport(True, [1, 2], ["age", "keep"]),
]
_CONVERTERS = {BankSchema: (wire.schema_wire, wire.schema), Provenance: (wire.provenance_wire, wire.provenance),
               PruneCriteria: (wire.criteria_wire, wire.criteria), PruneReport: (wire.report_wire, wire.report)}


@pytest.mark.parametrize("rec", RECORDS, ids=lambda r: type(r).__name__)
def test_records_round_trip_through_their_one_converter(rec):
    to, back = _CONVERTERS[type(rec)]
    w = to(rec)
    assert back(wire.decode_as(type(w), wire.encode(w))) == rec


def test_result_and_entry_round_trip():
    res = RetrievalResult(np.arange(2), np.ones(2, np.float32), 1.0, True, 0.5, np.ones((2, 4, 3), np.float32) / 3)
    back = wire.result(wire.decode_as(wire.ResultWire, wire.encode(wire.result_wire(res))))
    np.testing.assert_array_equal(back.values, res.values)
    assert back.reliable and back.mean_similarity == 1.0 and back.ids.dtype == np.int64
    p = Provenance("r", "t", "e", 12.5)
    e = EntryInfo(3, p, 1, 2, 3.0, 4, 5, np.ones(8, np.float32), None)
    eb = wire.entry(wire.decode_as(wire.EntryWire, wire.encode(wire.entry_wire(e))))
    assert eb.provenance == p and eb.value is None and eb.key.tolist() == [1.0] * 8 and (eb.uses, eb.outcome_failures) == (1, 5)
    # a bank export's record: exports written before (codec.encode of the entry's map) read the same
    old = codec.encode(e.to_wire())
    for data in (old, wire.encode_entry_record(e)):
        r = wire.decode_entry_record(data)
        assert (r.id, r.provenance, r.uses, r.key.tolist(), r.value) == (3, p, 1, [1.0] * 8, None)
    assert codec.decode(wire.encode_entry_record(e)).keys() == codec.decode(old).keys()
    for bad, code in ((codec.encode_raw({**e.to_wire(), "v": 1}), ErrorCode.BAD_VERSION), (b"\xc1", ErrorCode.BAD_PAYLOAD),
                      (codec.encode({"id": 1}), ErrorCode.BAD_REQUEST)):
        with pytest.raises(MemoryRejected) as ei:
            wire.decode_entry_record(bad)
        assert ei.value.code is code


def test_record_checks_apply_to_decoded_messages():
    with pytest.raises(MemoryRejected, match="created"):
        wire.provenance(wire.ProvenanceWire("r", "t", "e", -1.0))
    with pytest.raises(MemoryRejected, match="key_dim"):
        wire.schema(wire.SchemaWire("b", 0, 2, 3, "fs"))
    with pytest.raises(MemoryRejected, match="min_failure_ratio"):
        wire.criteria(wire.CriteriaWire(min_failure_ratio=2.0))
    assert wire.schema(wire.SchemaWire("b", 4, 2, 3, "fs")) == BankSchema("b", 4, 2, 3, "fs")  # defaults fill in


# The v2 maps peers wrote before every reply was declared (codec.encode of plain maps) decode
# as the typed replies, and the typed replies as those maps: the layout did not change, so
# SCHEMA_VERSION stays 2 and old and new v2 peers understand each other.
OLD_V2_REPLIES = [
    (wire.FoundReply, {"found": 3}),
    (wire.DeletedReply, {"deleted": 0}),
    (wire.PruneReply, {"dry_run": True, "ids": [1, 2], "reasons": ["age", "keep"]}),
    (wire.SchemaReply, {"schema": BankSchema("b", 4, 2, 3, "fs").to_wire()}),
    (wire.BanksReply, {"banks": [BankSchema("b", 4, 2, 3, "fs").to_wire()]}),
    (wire.EntryReply, {"entry": EntryInfo(1, Provenance("r"), 0, 0, 0.0, 0, 0, np.ones(4, np.float32),
                                          np.ones((3, 2), np.float32)).to_wire()}),
    (wire.EntriesReply, {"entries": [EntryInfo(1, Provenance("r"), 0, 0, 0.0, 0, 0).to_wire()]}),
    (wire.InsertReply, {"ids": np.arange(3, dtype=np.int64)}),
]


@pytest.mark.parametrize("kind,old", OLD_V2_REPLIES, ids=[k.__name__ for k, _ in OLD_V2_REPLIES])
def test_old_v2_reply_maps_decode_as_typed_replies(kind, old):
    typed = wire.decode_reply(kind, codec.encode(old))
    again = codec.decode(wire.encode(typed))
    assert again.keys() == old.keys()
    with pytest.raises(MemoryRejected) as ei:  # another version is bad_version, not a garbled reply
        wire.decode_reply(kind, codec.encode_raw({**old, "v": 1}))
    assert ei.value.code is ErrorCode.BAD_VERSION


def _ext(dtype, shape, raw):
    return msgpack.packb({"v": SCHEMA_VERSION, "x": msgpack.ExtType(wire.ARRAY_EXT, msgpack.packb([dtype, shape, raw]))})


BAD = [
    ("empty", b""),
    ("garbage", b"\xc1\xff\x00garbage"),
    ("truncated", codec.encode({"q": np.ones(256, np.float32)})[:-7]),
    ("not a map", msgpack.packb([1, 2, 3])),
    ("object dtype", _ext("|O", [1], b"\x00" * 8)),
    ("short array data", _ext("<f4", [4], b"\x00" * 15)),
    ("long array data", _ext("<f4", [4], b"\x00" * 17)),
    ("negative shape", _ext("<f4", [-1], b"")),
    ("too many dims", _ext("<f4", [1] * 9, b"\x00" * 4)),
    ("unknown ext", msgpack.packb({"v": SCHEMA_VERSION, "x": msgpack.ExtType(42, b"abc")})),
    ("trailing bytes", codec.encode({}) + b"\x00"),
    ("int map key", msgpack.packb({1: 2, "v": SCHEMA_VERSION})),
]


@pytest.mark.parametrize("name,data", BAD, ids=[b[0] for b in BAD])
def test_bad_payloads_are_refused(name, data):
    with pytest.raises(MemoryRejected) as ei:
        codec.decode(data)
    assert ei.value.code is ErrorCode.BAD_PAYLOAD
    assert ei.value.message


@pytest.mark.parametrize("data", [msgpack.packb({"a": 1}), msgpack.packb({"v": 99}), msgpack.packb({"v": 1, "q": 1})],
                         ids=["no version", "future version", "v1"])
def test_other_versions_are_bad_version(data):
    with pytest.raises(MemoryRejected) as ei:
        codec.decode(data)
    assert ei.value.code is ErrorCode.BAD_VERSION and "v2" in ei.value.message


def test_oversized_payload_is_too_large(monkeypatch):
    monkeypatch.setattr(limits, "MAX_PAYLOAD_BYTES", 1000)
    with pytest.raises(MemoryRejected) as ei:
        codec.decode(codec.encode({"x": np.zeros(1000, np.float32)}))
    assert ei.value.code is ErrorCode.TOO_LARGE


def test_error_payload_round_trip():
    err = MemoryRejected(ErrorCode.DIM_MISMATCH, "keys (3,) need (B, 8)")
    back = wire.decode_error(wire.encode_error(err))
    assert back.code is ErrorCode.DIM_MISMATCH and back.message == err.message
    shard, e2 = wire.error_of(wire.encode_error(err, "a"))
    assert shard == "a" and (e2.code, e2.message) == (back.code, back.message)
    assert wire.decode_error(b"junk").code is ErrorCode.INTERNAL
    # an old v2 error map (no shard) and one with a code this side does not know
    old = wire.decode_error(codec.encode({"code": "not_found", "message": "no entry 3"}))
    assert old.code is ErrorCode.NOT_FOUND and old.message == "no entry 3"
    new = wire.decode_error(codec.encode({"code": "quota", "message": "over"}))
    assert new.code is ErrorCode.INTERNAL and "quota" in new.message
