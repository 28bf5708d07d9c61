"""The one transport under MemoryClient and ShardedMemory, against real Zenoh queryables on loopback:
typed replies and errors decode through one path, refusals happen before anything is sent,
a call with no answer ends as MemoryUnavailable, and a closed transport refuses; against a real
memd, batches larger than one message are split and joined (inserts exactly once per piece)."""

import time

import numpy as np
import pytest

from skillmemo.memory_server.process import free_port
from skillmemo.protocol import keys, limits, wire
from skillmemo.client.client import MemoryClient
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable
from skillmemo.protocol.interface import RetrievalRequest
from skillmemo.protocol.schema import BankSchema, Provenance, check_request_id
from skillmemo.client.session import ZenohArgs
from skillmemo.client.sharded import ShardedMemory
from skillmemo.client.transport import Transport, piece_request_id


@pytest.fixture
def queryable():
    """A router whose queryable answers by a function of (key, payload): (ok bytes | None, err bytes | None)."""
    port = free_port()
    server = ZenohArgs(mode="router", listen=[f"tcp/127.0.0.1:{port}"]).open()
    seen = []
    answer = {"fn": lambda key, data: (None, None)}

    def on_query(query):
        with query:
            data = query.payload.to_bytes() if query.payload is not None else b""
            seen.append((str(query.key_expr), data))
            ok, err = answer["fn"](str(query.key_expr), data)
            if ok is not None:
                query.reply(query.key_expr, ok)
            elif err is not None:
                query.reply_err(err)

    qa = server.declare_queryable(f"{keys.PREFIX}/**", on_query)
    try:
        yield f"tcp/127.0.0.1:{port}", answer, seen
    finally:
        qa.undeclare()
        server.close()


def test_typed_reply_and_typed_error_through_one_path(queryable):
    ep, answer, seen = queryable
    banks = wire.BanksReply(banks=[wire.schema_wire(BankSchema("b", 4, 2, 3, "fs"))])
    answer["fn"] = lambda key, data: (wire.encode(banks), None) if key.endswith("banks") else \
        (None, wire.encode_error(MemoryRejected(ErrorCode.UNKNOWN_BANK, "no bank 'x'"), shard="a"))
    with Transport(ep, mode="peer", timeout=5.0) as t:
        got = t.call(keys.admin_key("banks"), wire.empty(), wire.BanksReply, 5.0)
        assert [wire.schema(s) for s in got.banks] == [BankSchema("b", 4, 2, 3, "fs")]
        with pytest.raises(MemoryRejected) as ei:
            t.call(keys.bank_key("x", "stats"), wire.empty(), wire.Stats, 5.0)
        assert ei.value.code is ErrorCode.UNKNOWN_BANK and ei.value.message == "no bank 'x'"
    # every request went out typed, with its deadline
    for key, data in seen:
        msg = wire.decode_request("banks", data)
        assert msg.v == wire.SCHEMA_VERSION and 0 < msg.deadline_ms <= 5000 and msg.sent_at > 0


def test_a_reply_of_the_wrong_shape_is_internal_and_plain_text_errors_too(queryable):
    ep, answer, _ = queryable
    answer["fn"] = lambda key, data: (wire.encode(wire.FoundReply(found=1)), None) if key.endswith("banks") else (None, b"boom")
    with Transport(ep, mode="peer", timeout=5.0) as t:
        with pytest.raises(MemoryRejected) as ei:
            t.call(keys.admin_key("banks"), wire.empty(), wire.BanksReply, 5.0)
        assert ei.value.code is ErrorCode.INTERNAL and "BanksReply" in ei.value.message
        with pytest.raises(MemoryRejected) as ei:
            t.call(keys.admin_key("stats"), wire.empty(), wire.Stats, 5.0)
        assert ei.value.code is ErrorCode.INTERNAL and "boom" in ei.value.message


def test_refusals_before_anything_is_sent(queryable):
    ep, _, seen = queryable
    with Transport(ep, mode="peer", timeout=5.0, max_message_bytes=2000) as t:
        big = wire.retrieve_request(np.ones(1000, np.float32), 4, "fs", None)
        with pytest.raises(MemoryRejected) as ei:
            t.call(keys.bank_key("b", "retrieve"), big, wire.RetrieveReply, 5.0)
        assert ei.value.code is ErrorCode.PAYLOAD_TOO_LARGE and "2000" in ei.value.message
        odd = wire.EntryRequest(v=wire.SCHEMA_VERSION, id=object())
        with pytest.raises(MemoryRejected) as ei:
            t.call(keys.bank_key("b", "entry"), odd, wire.EntryReply, 5.0)
        assert ei.value.code is ErrorCode.BAD_REQUEST and "does not encode" in ei.value.message
    assert seen == []
    t.close()  # twice is fine
    with pytest.raises(MemoryRejected) as ei:
        t.call(keys.admin_key("banks"), wire.empty(), wire.BanksReply, 1.0)
    assert ei.value.code is ErrorCode.CLOSED


def test_no_answer_is_unavailable(queryable):
    ep, answer, seen = queryable
    answer["fn"] = lambda key, data: (None, None)  # finished without a reply: the caller re-sends until its deadline
    with Transport(ep, mode="peer", timeout=0.3) as t:
        with pytest.raises(MemoryUnavailable, match="within 300 ms"):
            t.call(keys.admin_key("banks"), wire.empty(), wire.BanksReply, 0.3)
    assert seen  # it did reach the queryable


def test_both_clients_hold_a_transport():
    with MemoryClient("tcp/127.0.0.1:9", mode="peer", timeout=0.2) as c, \
            ShardedMemory(["a"], connect="tcp/127.0.0.1:9", mode="peer", timeout=0.2) as s:
        assert isinstance(c.transport, Transport) and isinstance(s.transport, Transport)
        c.timeout = 0.5
        assert c.transport.timeout == 0.5 and s.timeout == 0.2
        with pytest.raises(ValueError, match="timeout"):
            s.timeout = 0


# ---------------------------------------------------------------------- batches larger than one message
# Against a real memd on loopback, at the real limit (limits.MAX_PAYLOAD_BYTES): the client splits
# what does not fit one message (Transport.insert_requests / retrieve_requests) and joins the answers.
WD, WN, WL = 1024, 4, 4  # one entry: 4 KB of key + 64 B of values


def _wide(n, seed=0):
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(n, WD)).astype(np.float32)  # (n, d)
    v = rng.dirichlet(np.ones(WN), size=(n, WL)).astype(np.float32)  # (n, L, N)
    provs = [Provenance(f"robot-{i % 3}", "t", f"ep{i}", 1e9 + i) for i in range(n)]
    return k, v, provs


def _keys_by_id(c, bank):
    out, off = {}, 0
    while page := c.entries(bank, off, 1000, with_arrays=True):
        out.update((e.id, e.key) for e in page)
        off += len(page)
    return out


def test_piece_request_ids_are_derived_within_the_id_rules():
    assert [piece_request_id("ep-7", i) for i in range(3)] == ["ep-7", "ep-7.1", "ep-7.2"]
    long = "x" * limits.MAX_REQUEST_ID_LEN
    derived = piece_request_id(long, 12)
    assert derived == piece_request_id(long, 12) and derived.endswith(".12") and derived != piece_request_id(long, 13)
    for rid in (long, "ep-7"):
        assert check_request_id(piece_request_id(rid, 9999)) and piece_request_id(rid, 0) == rid


def test_a_split_insert_lands_every_entry_in_order_and_its_retry_adds_nothing(memd):
    c = memd.client(timeout=60.0)
    n = int(2.5 * limits.MAX_PAYLOAD_BYTES) // (4 * (WD + WL * WN)) + 1  # 2.5 messages' worth
    c.create_bank(BankSchema("wide", WD, WN, WL, "fs", capacity=2 * n))
    k, v, provs = _wide(n)
    msgs = c.transport.insert_requests(k, v, provs, "fs", "big-1", lambda: c.list_banks()[0])
    assert len(msgs) == 3 and [m.request_id for m in msgs] == ["big-1", "big-1.1", "big-1.2"]
    assert all(c.transport.size_of(m) <= limits.MAX_PAYLOAD_BYTES for m in msgs)
    ids = c.insert("wide", k, v, provs, "fs", request_id="big-1")
    assert len(ids) == n == len(set(ids)) and ids == sorted(ids)
    got = _keys_by_id(c, "wide")
    np.testing.assert_array_equal(np.stack([got[i] for i in ids]), k)  # each id names its own row
    st = c.stats("wide")
    assert st["entries"] == n and st["inserts"] == n
    again = c.insert("wide", k, v, provs, "fs", request_id="big-1")  # the retry of the whole call
    assert again == ids
    st = c.stats("wide")
    assert st["entries"] == n and st["inserts"] == n and st["request_ids"]["replayed"] == 3
    c.close()


def test_a_split_insert_cut_short_is_completed_exactly_once_by_its_retry(memd):
    """A client that died after the first piece committed: the retry with the same request id
    stores the rest once, and answers the first piece's ids for its rows."""
    c = memd.client(timeout=60.0)
    n = int(2.5 * limits.MAX_PAYLOAD_BYTES) // (4 * (WD + WL * WN)) + 1
    c.create_bank(BankSchema("wide", WD, WN, WL, "fs", capacity=2 * n))
    k, v, provs = _wide(n, seed=1)
    msgs = c.transport.insert_requests(k, v, provs, "fs", "cut-1", lambda: c.list_banks()[0])
    first = c.transport.insert_pieces(keys.bank_key("wide", "insert"), msgs[:1], 60.0, time.monotonic() + 60.0)
    assert c.stats("wide")["entries"] == len(first) < n  # a prefix committed
    ids = c.insert("wide", k, v, provs, "fs", request_id="cut-1")
    assert ids[:len(first)] == first and len(ids) == n == len(set(ids))
    assert c.stats("wide")["entries"] == n
    got = _keys_by_id(c, "wide")
    np.testing.assert_array_equal(np.stack([got[i] for i in ids]), k)
    c.close()


def test_a_split_batch_with_one_bad_row_is_refused_whole(memd):
    c = memd.client(timeout=60.0)
    n = int(1.5 * limits.MAX_PAYLOAD_BYTES) // (4 * (WD + WL * WN)) + 1
    c.create_bank(BankSchema("wide", WD, WN, WL, "fs", capacity=2 * n))
    k, v, provs = _wide(n, seed=2)
    k[-1, 3] = np.nan  # in the last piece
    with pytest.raises(MemoryRejected) as ei:
        c.insert("wide", k, v, provs, "fs")
    assert ei.value.code is ErrorCode.NOT_FINITE and c.stats("wide")["entries"] == 0
    q = np.random.default_rng(3).normal(size=(limits.MAX_QUERY_BATCH + 1, WD))
    with pytest.raises(MemoryRejected) as ei:
        c.retrieve("wide", q, 4, "fs")  # over the batch limit: refused as the bank refuses it, not split
    assert ei.value.code is ErrorCode.TOO_LARGE and "batch limit" in ei.value.message
    assert c.stats("wide")["retrievals"] == 0
    c.close()


def test_split_retrievals_equal_the_unsplit_in_process_answer(memd):
    """A query batch whose request does not fit, and one whose reply would not fit, answer what
    LocalMemory answers to the whole batch (ids and values exactly, similarities within float32
    rounding of a 1024-term dot product)."""
    from skillmemo.memory_server.local import LocalMemory

    n = 300
    big_n, big_l = 64, 16  # 4 KB of values per entry: a reply of top-256 is 1 MB per query
    k, _, provs = _wide(n, seed=4)
    v = np.random.default_rng(5).dirichlet(np.ones(big_n), size=(n, big_l)).astype(np.float32)  # (n, L, N)
    schema = BankSchema("ret", WD, big_n, big_l, "fs", capacity=1000, delta=0.0)
    q_req = np.random.default_rng(6).normal(size=(1024, WD)).astype(np.float32)  # (1024, d): 4 MB of queries
    q_wide = np.concatenate([k[:12] + 0.05, q_req[:8]]).astype(np.float32)  # (20, d): about 20 MB of reply at top-256
    c = memd.client(timeout=60.0)
    c.create_bank(schema)
    with LocalMemory() as ref:
        ref.create_bank(schema)
        assert ref.insert("ret", k, v, provs, "fs") == c.insert("ret", k, v, provs, "fs")
        c.max_message_bytes = 2 * 1024 * 1024  # 2 MB: the 4 MB query batch needs at least 3 requests
        assert len(c.transport.retrieve_requests(q_req, 4, "fs", None, None, lambda: schema)) >= 3
        assert len(c.transport.retrieve_requests(q_wide, 8, "fs", None, None, lambda: schema)) == 1  # 20 x 33 KB fits
        assert len(c.transport.retrieve_requests(q_wide, 256, "fs", -1.0, None, lambda: schema)) == 20  # 1 MB each
        for q, top_n, delta in ((q_req, 4, None), (q_wide, 256, -1.0), (q_wide, 8, 0.2)):
            want = ref.retrieve("ret", q, top_n, "fs", delta)
            got = c.retrieve("ret", q, top_n, "fs", delta)
            [many] = c.retrieve_many([RetrievalRequest("ret", q, top_n, "fs", delta)])
            assert len(got) == len(want) == len(many) == len(q)
            for a, b, m in zip(got, want, many):
                np.testing.assert_array_equal(a.ids, b.ids)
                np.testing.assert_array_equal(m.ids, b.ids)
                np.testing.assert_allclose(a.similarities, b.similarities, atol=1e-5)
                assert a.reliable == b.reliable
                if b.values is not None:
                    np.testing.assert_array_equal(a.values, b.values)
    c.close()


def test_a_request_over_the_limit_sent_raw_is_refused_and_memd_keeps_serving(memd):
    """A well-formed insert just over the limit, sent without the client's split: memd refuses it
    ``too_large`` before decoding it, stores nothing, and answers the next call."""
    c = memd.client(timeout=30.0)
    n = limits.MAX_PAYLOAD_BYTES // (4 * (WD + WL * WN)) + 8
    c.create_bank(BankSchema("wide", WD, WN, WL, "fs", capacity=2 * n))
    k, v, provs = _wide(n, seed=7)
    payload = wire.encode(wire.insert_request(k, v, provs, "fs", "raw-1"))
    assert len(payload) > limits.MAX_PAYLOAD_BYTES
    s = ZenohArgs(mode="peer", connect=[memd.endpoint]).open()
    try:
        deadline, reply = time.monotonic() + 20, None
        while reply is None and time.monotonic() < deadline:
            reply = next(iter(s.get(keys.bank_key("wide", "insert"), payload=payload, timeout=10)), None)
    finally:
        s.close()
    assert reply is not None and reply.err is not None
    err = wire.decode_error(reply.err.payload.to_bytes())
    assert err.code is ErrorCode.TOO_LARGE and str(limits.MAX_PAYLOAD_BYTES) in err.message
    assert c.stats("wide")["entries"] == 0
    assert len(c.insert("wide", k[:10], v[:10], provs[:10], "fs")) == 10  # still serving
    c.close()
