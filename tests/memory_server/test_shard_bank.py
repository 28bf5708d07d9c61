"""The bank's side of sharding: ungated search, usage reports, an id space."""

import numpy as np
import pytest

from skillmemo.memory_server.bank import Bank
from skillmemo.memory_server.local import LocalMemory
from skillmemo.protocol.errors import ErrorCode, MemoryRejected
from skillmemo.protocol.schema import BankSchema, Provenance
from skillmemo.client.sharded import id_space

SCHEMA = BankSchema("b", key_dim=6, n_experts=3, segment_len=2, feature_space="fs", capacity=100, delta=0.5)


def _bank(n=10, seed=0):
    rng = np.random.default_rng(seed)
    b = Bank(SCHEMA)
    k = rng.normal(size=(n, 6)).astype(np.float32)  # (n, d)
    v = np.full((n, 2, 3), 1 / 3, np.float32)  # (n, L, N)
    with b.lock:
        b.plan_insert(k, v, [Provenance("r")] * n, 1.0)
    return b, k


def test_ungated_search_counts_nothing_but_returns_values():
    b, k = _bank()
    q, top_n, delta = b.validate_queries(np.stack([k[0], -k[0]]), 4, "fs", None)  # (2, d)
    with b.lock:
        gated = b.retrieve(q, top_n, delta, 2.0)
    b2, _ = _bank()
    with b2.lock:
        ung = b2.retrieve(q, top_n, delta, 2.0, ungated=True)
        st = b2.stats()
    for g, u in zip(gated, ung):
        assert g.ids.tolist() == u.ids.tolist() and np.array_equal(g.similarities, u.similarities)
        assert u.values is not None and u.values.shape == (4, 2, 3)
    assert not gated[1].reliable and gated[1].values is None  # the gated one withholds them
    assert st["retrievals"] == 0 and st["reliable"] == 0 and st["shard_searches"] == 2
    with b2.lock:
        assert all(b2.info(i, False).uses == b2.info(i, False).failures == 0 for i in b2.list_ids(0, 100))
    empty = Bank(SCHEMA)
    with empty.lock:
        [r] = empty.retrieve(q[:1], 3, 0.5, 2.0, ungated=True)
    assert r.ids.shape == (0,) and r.values.shape == (0, 2, 3) and not r.reliable


def test_usage_report_counts_like_retrievals():
    b, _ = _bank()
    ids = [1, 2, 3]
    with b.lock:
        found = b.record_usage([1, 1, 2, 999], [3], 5.0, retrievals=3, reliable=2, similarity_sum=2.1)
        e1, e2, e3 = (b.info(i, False) for i in ids)
        st = b.stats()
    assert found == 4  # 999 is not in the bank
    assert (e1.uses, e1.last_used, e2.uses, e3.failures, e3.uses) == (2, 5.0, 1, 1, 0)
    assert st["retrievals"] == 3 and st["reliable"] == 2 and st["mean_similarity"] == pytest.approx(0.7)


def test_id_space_is_claimed_and_checked(tmp_path):
    base, end = id_space("a")
    mem = LocalMemory(tmp_path / "a", id_space=(base, end))
    mem.create_bank(SCHEMA)
    ids = mem.insert("b", np.ones((2, 6)), np.full((2, 2, 3), 1 / 3), Provenance("r"), "fs")
    assert ids == [base, base + 1]
    mem.close()
    again = LocalMemory(tmp_path / "a", id_space=(base, end))  # reopened: it goes on in its space
    assert again.insert("b", np.ones(6), np.full((2, 3), 1 / 3), Provenance("r"), "fs") == [base + 2]
    again.close()
    with pytest.raises(ValueError, match=r"holds entry id \d+, outside this shard.s id space"):
        LocalMemory(tmp_path / "a", id_space=id_space("b"))
    plain = LocalMemory(tmp_path / "a")  # the directory was not left locked by the refusal
    plain.close()
    b = Bank(SCHEMA)
    b.claim_id_space(10, 12)
    with b.lock:
        b.plan_insert(np.ones((2, 6), np.float32), np.full((2, 2, 3), 1 / 3, np.float32), [Provenance("r")] * 2, 1.0)
        with pytest.raises(MemoryRejected) as ei:
            b.plan_insert(np.ones((1, 6), np.float32), np.full((1, 2, 3), 1 / 3, np.float32), [Provenance("r")], 1.0)
    assert ei.value.code is ErrorCode.TOO_LARGE and "id space" in ei.value.message and b.n == 2
    with pytest.raises(ValueError, match="must lie within"):
        Bank(SCHEMA).claim_id_space(0, 5)
