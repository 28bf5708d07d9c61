"""The one transport under MemoryClient and ShardedMemory, against real Zenoh queryables on loopback:
typed replies and errors decode through one path, refusals happen before anything is sent,
a call with no answer ends as MemoryUnavailable, and a closed transport refuses."""

import numpy as np
import pytest

from skillmemo.memory_server.process import free_port
from skillmemo.protocol import keys, wire
from skillmemo.protocol.client import MemoryClient
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable
from skillmemo.protocol.schema import BankSchema
from skillmemo.protocol.session import ZenohArgs
from skillmemo.protocol.sharded import ShardedMemory
from skillmemo.protocol.transport import Transport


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
