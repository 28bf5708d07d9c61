"""The typed wire messages: round trips, zero-copy arrays, and every kind of bad input refused by name."""

import msgpack
import numpy as np
import pytest

from skillmemo.protocol import codec, limits, wire
from skillmemo.protocol.errors import ErrorCode, MemoryRejected
from skillmemo.protocol.schema import SCHEMA_VERSION, RetrievalResult

V = SCHEMA_VERSION
rng = np.random.default_rng(0)


def test_retrieve_request_round_trip_and_zero_copy_array():
    q = rng.normal(size=(3, 16)).astype(np.float32)  # (Q, d)
    data = wire.encode(wire.RetrieveRequest(v=V, q=wire.array(q), top_n=4, feature_space="fs", delta=0.5,
                                            deadline_ms=50.0, sent_at=1e9))
    m = wire.decode_request("retrieve", data)
    assert (m.top_n, m.feature_space, m.delta, m.deadline_ms, m.sent_at) == (4, "fs", 0.5, 50.0, 1e9)
    a = wire.ndarray(m.q, "q")
    np.testing.assert_array_equal(a, q)
    assert a.dtype == np.float32 and not a.flags.owndata and not a.flags.writeable  # a view of the payload
    # the same bytes are a plain message map for the generic codec (and any msgpack tool)
    g = codec.decode(data)
    np.testing.assert_array_equal(g["q"], q)


def test_generic_map_decodes_as_typed_message():
    data = codec.encode({"keys": np.ones((2, 4), np.float32), "values": np.full((2, 3, 2), 0.5, np.float32),
                         "prov": [{"robot_id": "r"}, {"task": "t"}], "feature_space": "fs", "request_id": "abc"})
    m = wire.decode_request("insert", data)
    assert wire.ndarray(m.values, "values").shape == (2, 3, 2)  # (B, L, N)
    assert [p.robot_id for p in m.prov] == ["r", ""] and m.request_id == "abc"


def test_retrieve_reply_round_trip():
    r = RetrievalResult(np.arange(3, dtype=np.int64), np.ones(3, np.float32), 1.0, True, 0.5,
                        np.full((3, 4, 2), 0.5, np.float32))
    miss = RetrievalResult(r.ids, r.similarities, 0.1, False, 0.5)
    data = wire.encode(wire.RetrieveReply(results=[wire.result_wire(r), wire.result_wire(miss)]))
    back = [wire.result(x) for x in wire.decode_reply(wire.RetrieveReply, data).results]
    assert back[0].ids.tolist() == [0, 1, 2] and back[0].values.shape == (3, 4, 2) and back[0].reliable
    assert back[1].values is None and not back[1].reliable


def _ext(dtype, shape, raw):
    return msgpack.ExtType(wire.ARRAY_EXT, msgpack.packb([dtype, shape, raw]))


BAD = [
    ("garbage", b"\xc1\xff", ErrorCode.BAD_PAYLOAD, "decode"),
    ("trailing bytes", codec.encode({"q": np.ones(4, np.float32), "top_n": 1, "feature_space": "fs"}) + b"\x00",
     ErrorCode.BAD_PAYLOAD, "trailing"),
    ("not a map", msgpack.packb([1, 2]), ErrorCode.BAD_PAYLOAD, "map"),
    ("no version", msgpack.packb({"top_n": 1}), ErrorCode.BAD_VERSION, "None"),
    ("v1", msgpack.packb({"v": 1, "q": _ext("<f4", [1], b"\x00" * 4), "top_n": 1, "feature_space": "fs"}),
     ErrorCode.BAD_VERSION, "v2"),
    ("bool version", msgpack.packb({"v": True, "top_n": 1}), ErrorCode.BAD_VERSION, "True"),
    ("str for int", codec.encode({"q": np.ones(4, np.float32), "top_n": "4", "feature_space": "fs"}),
     ErrorCode.BAD_REQUEST, "$.top_n"),
    ("missing field", codec.encode({"q": np.ones(4, np.float32), "feature_space": "fs"}), ErrorCode.BAD_REQUEST, "top_n"),
    ("unknown field", codec.encode({"q": np.ones(4, np.float32), "top_n": 1, "feature_space": "fs", "x": 1}),
     ErrorCode.BAD_REQUEST, "`x`"),
    ("list for array", codec.encode({"q": [1.0], "top_n": 1, "feature_space": "fs"}), ErrorCode.BAD_REQUEST, "$.q"),
    ("deadline out of range", codec.encode({"q": np.ones(4, np.float32), "top_n": 1, "feature_space": "fs",
                                            "deadline_ms": limits.MAX_DEADLINE_MS * 2}), ErrorCode.BAD_REQUEST, "$.deadline_ms"),
]


@pytest.mark.parametrize("name,data,code,named", BAD, ids=[b[0] for b in BAD])
def test_bad_requests_are_refused_by_name(name, data, code, named):
    with pytest.raises(MemoryRejected) as ei:
        wire.decode_request("retrieve", data)
    assert ei.value.code is code, ei.value
    assert named in ei.value.message, ei.value


BAD_ARRAYS = [
    ("object dtype", _ext("|O", [1], b"\x00" * 8)),
    ("short data", _ext("<f4", [4], b"\x00" * 15)),
    ("long data", _ext("<f4", [4], b"\x00" * 17)),
    ("negative shape", _ext("<f4", [-1], b"")),
    ("too many dims", _ext("<f4", [1] * 9, b"\x00" * 4)),
    ("unknown ext", msgpack.ExtType(42, b"abc")),
    ("garbage inside", msgpack.ExtType(wire.ARRAY_EXT, b"\xc1")),
]


@pytest.mark.parametrize("name,ext", BAD_ARRAYS, ids=[b[0] for b in BAD_ARRAYS])
def test_bad_arrays_are_refused(name, ext):
    m = wire.decode_request("retrieve", msgpack.packb({"v": V, "q": ext, "top_n": 1, "feature_space": "fs"}))
    with pytest.raises(MemoryRejected) as ei:
        wire.ndarray(m.q, "q")
    assert ei.value.code is ErrorCode.BAD_PAYLOAD and "'q'" in ei.value.message


def test_oversized_and_empty_payloads():
    with pytest.raises(MemoryRejected) as ei:
        wire.decode_request("retrieve", b"")
    assert ei.value.code is ErrorCode.BAD_PAYLOAD
    with pytest.raises(MemoryRejected) as ei:
        wire.decode_request("retrieve", b"\x00" * (limits.MAX_PAYLOAD_BYTES + 1))
    assert ei.value.code is ErrorCode.TOO_LARGE
