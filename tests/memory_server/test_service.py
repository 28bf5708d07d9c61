"""The service answers a backlog of concurrent retrievals in one batch, exactly as one by one."""

import numpy as np
import pytest

from skillmemo.memory_server.local import LocalMemory
from skillmemo.memory_server.process import MemdProcess
from skillmemo.protocol import codec, keys, wire
from skillmemo.protocol.errors import ErrorCode
from skillmemo.protocol.schema import BankSchema, Provenance

D, N, L = 24, 4, 6


@pytest.mark.parametrize("serve", ["workers", "hybrid", "inline"])
def test_backlog_of_retrievals_is_answered_like_single_calls(tmp_path, serve):
    memd = MemdProcess(tmp_path / "memd", extra_args=("--serve", serve)).start()
    try:
        _backlog(memd, serve)
    finally:
        memd.close()


def _backlog(memd, serve):
    rng = np.random.default_rng(0)
    keys_ = rng.normal(size=(80, D)).astype(np.float32)
    vals = rng.dirichlet(np.ones(N), size=(80, L)).astype(np.float32)
    client = memd.client()
    ref = LocalMemory()
    for mem in (client, ref):
        mem.create_bank(BankSchema("b", D, N, L, "fs", delta=0.4))
        mem.insert("b", keys_, vals, Provenance("r", "t", "e", 1e9), "fs")
    client.list_banks()
    qs = keys_[:40] + 0.5 * rng.normal(size=(40, D)).astype(np.float32)
    reqs = []
    for i, q in enumerate(qs):
        msg = {"q": q, "top_n": 3 + i % 3, "feature_space": "fs", "delta": None if i % 4 else 0.9}
        if i % 10 == 7:
            msg["q"] = np.full(D, np.nan, np.float32)  # bad ones in the middle of the backlog
        reqs.append(msg)
    # fire everything before reading anything: the server sees a queue, not a sequence
    handles = [client.session.get(keys.bank_key("b", "retrieve"), payload=codec.encode(m), timeout=10) for m in reqs]
    for i, (msg, h) in enumerate(zip(reqs, handles)):
        replies = list(h)
        assert len(replies) == 1
        if i % 10 == 7:
            assert wire.decode_error(replies[0].err.payload.to_bytes()).code is ErrorCode.NOT_FINITE
            continue
        [got] = [wire.result(x) for x in wire.decode_reply(wire.RetrieveReply, replies[0].ok.payload.to_bytes()).results]
        [want] = ref.retrieve("b", msg["q"], msg["top_n"], "fs", delta=msg["delta"])
        assert got.ids.tolist() == want.ids.tolist()
        np.testing.assert_allclose(got.similarities, want.similarities, atol=1e-6)
        assert got.reliable == want.reliable
    # usage accounting equals the reference's after the same retrievals
    a = {e.id: (e.uses, e.failures) for e in client.entries("b", limit=100)}
    b = {e.id: (e.uses, e.failures) for e in ref.entries("b", limit=100)}
    assert a == b
    assert client.stats("b")["retrievals"] == ref.stats("b")["retrievals"] == 36
    server = client.server_stats()["server"]
    assert server["serve"] == serve
    if serve == "workers":
        assert server["batched_retrievals"] > 0 and server["inline"] == 0  # the batch path ran
    elif serve == "inline":
        assert server["inline"] == 36 + 4 and server["batched_retrievals"] == 0  # (4 bad ones answered inline too)
