"""Bad input over the wire: a clear error, the bank unchanged, the server still serving."""

import msgpack
import numpy as np
import pytest
import zenoh

from skillmemo.protocol import codec, keys, limits, wire
from skillmemo.protocol.errors import ErrorCode, MemoryRejected
from skillmemo.protocol.schema import SCHEMA_VERSION, BankSchema, Provenance
from skillmemo.client.session import ZenohArgs

D, N, L = 16, 5, 4


@pytest.fixture
def bank(memd):
    c = memd.client()
    c.create_bank(BankSchema("b", D, N, L, "fs", capacity=100))
    rng = np.random.default_rng(0)
    c.insert("b", rng.normal(size=(10, D)), rng.dirichlet(np.ones(N), size=(10, L)), Provenance("r"), "fs")
    return c


def snapshot(c):
    st = c.stats("b")
    ents = [(e.id, e.uses, e.failures, e.successes) for e in c.entries("b", limit=1000)]
    return st["entries"], st["inserts"], st["retrievals"], ents


def good_values(b=1):
    return np.full((b, L, N), 1.0 / N, np.float32)


BAD_CALLS = [
    ("insert wrong key dim", lambda c: c.insert("b", np.ones((1, D + 1)), good_values(), Provenance(), "fs"), ErrorCode.DIM_MISMATCH),
    ("insert wrong value shape", lambda c: c.insert("b", np.ones((1, D)), np.full((1, L, N + 1), 1 / (N + 1)), Provenance(), "fs"), ErrorCode.DIM_MISMATCH),
    ("insert batch mismatch", lambda c: c.insert("b", np.ones((2, D)), good_values(1), Provenance(), "fs"), ErrorCode.DIM_MISMATCH),
    ("insert NaN key", lambda c: c.insert("b", np.full((1, D), np.nan), good_values(), Provenance(), "fs"), ErrorCode.NOT_FINITE),
    ("insert Inf value", lambda c: c.insert("b", np.ones((1, D)), np.full((1, L, N), np.inf), Provenance(), "fs"), ErrorCode.NOT_FINITE),
    ("insert non-gate value", lambda c: c.insert("b", np.ones((1, D)), np.ones((1, L, N)), Provenance(), "fs"), ErrorCode.BAD_REQUEST),
    ("insert zero key", lambda c: c.insert("b", np.zeros((1, D)), good_values(), Provenance(), "fs"), ErrorCode.BAD_REQUEST),
    ("insert wrong feature space", lambda c: c.insert("b", np.ones((1, D)), good_values(), Provenance(), "enc-other"), ErrorCode.FEATURE_SPACE_MISMATCH),
    ("insert unknown bank", lambda c: c.insert("nob", np.ones((1, D)), good_values(), Provenance(), "fs"), ErrorCode.UNKNOWN_BANK),
    ("insert over capacity", lambda c: c.insert("b", np.ones((101, D)), good_values(101), Provenance(), "fs"), ErrorCode.TOO_LARGE),
    ("insert provenance count", lambda c: c.insert("b", np.ones((2, D)), good_values(2), [Provenance()], "fs"), ErrorCode.BAD_REQUEST),
    ("retrieve wrong dim", lambda c: c.retrieve("b", np.ones(D - 1), 4, "fs"), ErrorCode.DIM_MISMATCH),
    ("retrieve NaN", lambda c: c.retrieve("b", np.full(D, np.nan), 4, "fs"), ErrorCode.NOT_FINITE),
    ("retrieve Inf", lambda c: c.retrieve("b", np.full(D, np.inf), 4, "fs"), ErrorCode.NOT_FINITE),
    ("retrieve wrong space", lambda c: c.retrieve("b", np.ones(D), 4, "enc-other"), ErrorCode.FEATURE_SPACE_MISMATCH),
    ("retrieve unknown bank", lambda c: c.retrieve("nob", np.ones(D), 4, "fs"), ErrorCode.UNKNOWN_BANK),
    ("retrieve top_n 0", lambda c: c.retrieve("b", np.ones(D), 0, "fs"), ErrorCode.BAD_REQUEST),
    ("retrieve top_n huge", lambda c: c.retrieve("b", np.ones(D), limits.MAX_TOP_N + 1, "fs"), ErrorCode.TOO_LARGE),
    ("retrieve too many queries", lambda c: c.retrieve("b", np.ones((limits.MAX_QUERY_BATCH + 1, D)), 4, "fs"), ErrorCode.TOO_LARGE),
    ("retrieve bad delta", lambda c: c.retrieve("b", np.ones(D), 4, "fs", delta=2.0), ErrorCode.BAD_REQUEST),
    ("feedback bad ids", lambda c: c.feedback("b", ["x"], True), ErrorCode.BAD_REQUEST),
    ("entries huge limit", lambda c: c.entries("b", limit=limits.MAX_LIST_LIMIT + 1), ErrorCode.TOO_LARGE),
    ("entry missing", lambda c: c.entry("b", 424242), ErrorCode.NOT_FOUND),
    ("stats unknown bank", lambda c: c.stats("nob"), ErrorCode.UNKNOWN_BANK),
]


@pytest.mark.parametrize("name,call,code", BAD_CALLS, ids=[b[0] for b in BAD_CALLS])
def test_bad_call_is_refused_and_changes_nothing(bank, name, call, code):
    before = snapshot(bank)
    with pytest.raises(MemoryRejected) as ei:
        call(bank)
    assert ei.value.code is code, ei.value
    assert len(ei.value.message) > 10
    assert snapshot(bank) == before
    # still serving
    [r] = bank.retrieve("b", np.ones(D), 2, "fs", delta=-1)
    assert r.reliable and len(r.ids) == 2


def _raw_get(memd, key, payload):
    s = ZenohArgs(mode="peer", connect=[memd.endpoint]).open()
    try:
        import time
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            for reply in s.get(key, payload=payload, timeout=5):
                return reply
            time.sleep(0.01)
        raise AssertionError("no reply")
    finally:
        s.close()


RAW = [
    ("garbage", b"\x00\xffgarbage\x13"),
    ("truncated", codec.encode({"q": np.ones(D, np.float32), "top_n": 4, "feature_space": "fs"})[:-9]),
    ("wrong version", msgpack.packb({"v": 7, "q": [1.0]})),
    ("v1 client", msgpack.packb({"v": 1, "q": msgpack.ExtType(1, msgpack.packb(["<f4", [D], b"\x00" * 4 * D])), "top_n": 4,
                                 "feature_space": "fs", "keys": 1})),
    ("no version", msgpack.packb({"top_n": 4, "feature_space": "fs"})),
    ("bool for int", codec.encode({"q": np.ones(D, np.float32), "top_n": True, "feature_space": "fs"})),
    ("unknown field", codec.encode({"q": np.ones(D, np.float32), "top_n": 4, "feature_space": "fs", "junk": 1})),
    ("NaN deadline", codec.encode({"q": np.ones(D, np.float32), "top_n": 4, "feature_space": "fs", "deadline_ms": float("nan")})),
    ("not a map", msgpack.packb([1, 2])),
    ("array lies about size", msgpack.packb({"v": SCHEMA_VERSION, "q": msgpack.ExtType(1, msgpack.packb(["<f4", [D], b"\x00" * 8])), "top_n": 4, "feature_space": "fs"})),
    ("list instead of array", codec.encode({"q": [1.0] * D, "top_n": 4, "feature_space": "fs"})),
    ("missing field", codec.encode({"top_n": 4, "feature_space": "fs"})),
    ("empty", None),
]


@pytest.mark.parametrize("op", ["retrieve", "insert"])
@pytest.mark.parametrize("name,payload", RAW, ids=[r[0] for r in RAW])
def test_garbage_payloads_get_structured_errors(memd, bank, op, name, payload):
    before = snapshot(bank)
    reply = _raw_get(memd, keys.bank_key("b", op), payload)
    assert reply.err is not None
    err = wire.decode_error(reply.err.payload.to_bytes())
    if "version" in name or "v1" in name:
        assert err.code is ErrorCode.BAD_VERSION, err  # an old or foreign client is told so
    else:
        assert err.code in (ErrorCode.BAD_PAYLOAD, ErrorCode.BAD_REQUEST), err
    if op == "retrieve" and name in ("bool for int", "unknown field", "NaN deadline"):
        field = {"bool for int": "top_n", "unknown field": "junk", "NaN deadline": "deadline_ms"}[name]
        assert field in err.message, err  # the error names the field
    assert snapshot(bank) == before
    assert bank.retrieve("b", np.ones(D), 2, "fs", delta=-1)[0].reliable


def test_oversized_request_refused_by_server(memd, bank):
    before = snapshot(bank)
    blob = b"\x00" * (limits.MAX_PAYLOAD_BYTES + 1)
    reply = _raw_get(memd, keys.bank_key("b", "insert"), blob)
    err = wire.decode_error(reply.err.payload.to_bytes())
    assert err.code is ErrorCode.TOO_LARGE
    assert snapshot(bank) == before
    assert bank.retrieve("b", np.ones(D), 2, "fs", delta=-1)[0].reliable


def test_an_oversized_request_is_refused_before_its_payload_is_copied(tmp_path):
    """memd reads the size Zenoh reports and refuses ``too_large`` from Zenoh's callback: the 8 MB
    payload is never copied into a Python object (none of its bytes in tracemalloc's peak, which
    the copy ``ZBytes.to_bytes`` made before) and never queued on the large lane."""
    import time
    import tracemalloc

    from skillmemo.memory_server.local import LocalMemory
    from skillmemo.memory_server.process import free_port
    from skillmemo.memory_server.service import MemoryService

    ep = f"tcp/127.0.0.1:{free_port()}"
    memory = LocalMemory(tmp_path / "data")
    server = ZenohArgs(mode="peer", listen=[ep]).open()
    service = MemoryService(memory, server)
    service.start()
    client = ZenohArgs(mode="peer", connect=[ep]).open()
    blob = b"\x00" * (limits.MAX_PAYLOAD_BYTES + 1)

    def ask(key, payload):
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            for reply in client.get(key, payload=payload, timeout=10):
                return reply
            time.sleep(0.01)
        raise AssertionError(f"no reply to {key}")

    try:
        ask(keys.admin_key("banks"), None)  # the link is up
        for op in ("insert", "retrieve"):
            tracemalloc.start()
            try:
                reply = ask(keys.bank_key("b", op), blob)
                _, peak = tracemalloc.get_traced_memory()
            finally:
                tracemalloc.stop()
            assert wire.decode_error(reply.err.payload.to_bytes()).code is ErrorCode.TOO_LARGE
            assert peak < limits.MAX_PAYLOAD_BYTES // 4, f"{op}: {peak} bytes allocated in Python while refusing it"
        assert service.large == 0 and service.lane.held == 0
        assert service.rejected[ErrorCode.TOO_LARGE.value] == 2
        assert ask(keys.admin_key("banks"), None).ok is not None  # still serving
    finally:
        client.close()
        service.stop()
        server.close()
        memory.close()


def test_a_batch_over_the_message_limit_is_checked_whole_before_it_is_split(bank):
    """Larger than one message, so the client would split it; but it breaks the bank's batch
    limit, so it is refused as the bank refuses it and no piece is sent."""
    before = snapshot(bank)
    n = limits.MAX_PAYLOAD_BYTES // (D * 4) + 10
    with pytest.raises(MemoryRejected) as ei:
        bank.insert("b", np.ones((n, D)), np.full((n, L, N), 0.2), Provenance(), "fs")
    assert ei.value.code is ErrorCode.TOO_LARGE and f"insert batch of {n} exceeds" in ei.value.message
    assert snapshot(bank) == before


def test_unknown_op_and_foreign_key(memd, bank):
    reply = _raw_get(memd, "skillmemo/v1/b/drop_everything", codec.encode({}))
    assert wire.decode_error(reply.err.payload.to_bytes()).code is ErrorCode.BAD_REQUEST
    assert bank.stats("b")["entries"] == 10


def test_stats_readable_as_json_by_a_generic_tool(memd, bank):
    import json

    s = ZenohArgs(mode="peer", connect=[memd.endpoint]).open()
    try:
        got = {}
        import time
        deadline = time.monotonic() + 5
        while not got and time.monotonic() < deadline:
            for reply in s.get("skillmemo/v1/*/stats", timeout=5):
                got[str(reply.ok.key_expr)] = json.loads(reply.ok.payload.to_string())
        assert got["skillmemo/v1/b/stats"]["entries"] == 10
        assert str(reply.ok.encoding).startswith("application/json")
    finally:
        s.close()
