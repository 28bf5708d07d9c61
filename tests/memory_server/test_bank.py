"""The bank in-process: retrieval against a brute-force reference, the gate, usage, pruning."""

import numpy as np
import pytest

from skillmemo.memory_server.bank import utility
from skillmemo.memory_server.local import LocalMemory
from skillmemo.protocol.errors import ErrorCode, MemoryRejected
from skillmemo.protocol.schema import BankSchema, PruneCriteria, Provenance

D, N, L = 16, 4, 5


def gates(rng, b):
    return rng.dirichlet(np.ones(N), size=(b, L)).astype(np.float32)  # (B, L, N)


def make(capacity=1000, delta=0.5, name="b"):
    mem = LocalMemory()
    mem.create_bank(BankSchema(name, D, N, L, "fs", capacity=capacity, delta=delta))
    return mem


def reference_topn(keys, ids, q, n):
    """Brute force in float64: cosine, sort by similarity desc then id asc."""
    k = keys / np.linalg.norm(keys, axis=1, keepdims=True)
    qq = q / np.linalg.norm(q)
    sims = k @ qq
    order = sorted(range(len(ids)), key=lambda i: (-round(sims[i], 5), ids[i]))[:n]
    return [ids[i] for i in order], sims[order]


@pytest.mark.parametrize("m,top_n", [(1, 1), (10, 3), (50, 8), (200, 16), (5, 8), (7, 7)])
def test_retrieval_matches_brute_force(m, top_n):
    rng = np.random.default_rng(m * 31 + top_n)
    mem = make()
    keys = rng.normal(size=(m, D))
    ids = mem.insert("b", keys, gates(rng, m), Provenance("r"), "fs")
    for _ in range(5):
        q = rng.normal(size=D)
        [res] = mem.retrieve("b", q, top_n, "fs", delta=-1.0)
        ref_ids, ref_sims = reference_topn(keys, ids, q, top_n)
        assert len(res.ids) == min(top_n, m)  # top_n > entries returns all of them
        assert res.ids.tolist() == ref_ids
        np.testing.assert_allclose(res.similarities, ref_sims, atol=1e-5)
        assert res.mean_similarity == pytest.approx(float(np.mean(ref_sims)), abs=1e-5)


def test_ties_break_by_lower_id_including_at_the_cut():
    rng = np.random.default_rng(1)
    mem = make()
    base = rng.normal(size=D)
    other = rng.normal(size=(3, D))
    # ids 1..3 far, then 6 exact copies of base (ids 4..9), inserted in two batches
    mem.insert("b", other, gates(rng, 3), Provenance(), "fs")
    mem.insert("b", np.tile(base, (3, 1)), gates(rng, 3), Provenance(), "fs")
    mem.insert("b", np.tile(base * 2.0, (3, 1)), gates(rng, 3), Provenance(), "fs")  # same direction
    [res] = mem.retrieve("b", base, 4, "fs", delta=-1)
    assert res.ids.tolist() == [4, 5, 6, 7]
    np.testing.assert_allclose(res.similarities, 1.0, atol=1e-6)
    [res] = mem.retrieve("b", np.stack([base, -base]), 2, "fs", delta=-1)[:1]
    assert res.ids.tolist() == [4, 5]


def test_batch_retrieval_equals_single():
    rng = np.random.default_rng(2)
    mem = make()
    mem.insert("b", rng.normal(size=(40, D)), gates(rng, 40), Provenance(), "fs")
    qs = rng.normal(size=(6, D))
    batch = mem.retrieve("b", qs, 5, "fs", delta=-1)
    for q, r in zip(qs, batch):
        [s] = mem.retrieve("b", q, 5, "fs", delta=-1)
        assert s.ids.tolist() == r.ids.tolist()
        np.testing.assert_allclose(s.similarities, r.similarities, atol=1e-6)


def test_reliability_gate_and_usage_accounting():
    rng = np.random.default_rng(3)
    mem = make(delta=0.9)
    keys = rng.normal(size=(20, D))
    vals = gates(rng, 20)
    ids = mem.insert("b", keys, vals, Provenance("r1"), "fs")
    # a query equal to key 0: top-1 similarity 1.0 >= 0.9 -> reliable, profile returned
    [res] = mem.retrieve("b", keys[0], 1, "fs")
    assert res.reliable and res.delta == 0.9
    np.testing.assert_array_equal(res.values[0], vals[0])
    e = mem.entry("b", ids[0])
    assert (e.uses, e.failures) == (1, 0) and e.last_used > 0
    # top-3 around key 0: mean similarity of random others is far below 0.9 -> unreliable
    [res] = mem.retrieve("b", keys[0], 3, "fs")
    assert not res.reliable and res.values is None
    for i in res.ids.tolist():
        e = mem.entry("b", i)
        assert e.failures == 1
    assert mem.entry("b", ids[0]).uses == 1
    # a per-request delta overrides the bank's
    [res] = mem.retrieve("b", keys[0], 3, "fs", delta=-1.0)
    assert res.reliable and res.values.shape == (3, L, N)
    st = mem.stats("b")
    assert st["retrievals"] == 3 and st["reliable"] == 2
    assert st["reliable_fraction"] == pytest.approx(2 / 3)
    # entries not returned are untouched
    untouched = set(ids) - set(res.ids.tolist()) - {ids[0]}
    for i in list(untouched)[:3]:
        e = mem.entry("b", i)
        assert e.uses == 0


def test_empty_bank_is_unreliable():
    mem = make(delta=-1.0)
    [res] = mem.retrieve("b", np.ones(D), 8, "fs")
    assert not res.reliable and res.ids.size == 0 and res.values is None


def test_feedback_counts_outcomes():
    rng = np.random.default_rng(4)
    mem = make()
    ids = mem.insert("b", rng.normal(size=(3, D)), gates(rng, 3), Provenance(), "fs")
    assert mem.feedback("b", [ids[0], ids[1], 999], True) == 2
    assert mem.feedback("b", [ids[0]], False) == 1
    e = mem.entry("b", ids[0])
    assert (e.successes, e.outcome_failures) == (2 - 1, 1)


def test_capacity_never_exceeded_and_prunes_lowest_utility():
    rng = np.random.default_rng(5)
    cap = 10
    mem = make(capacity=cap, delta=0.99)
    keys = rng.normal(size=(cap, D))
    ids = mem.insert("b", keys, gates(rng, cap), Provenance(), "fs")
    # make entry 0..2 "used" (reliable hits), entries 3,4 failing
    for i in range(3):
        mem.retrieve("b", keys[i], 1, "fs")
    for i in (3, 4):
        for _ in range(3):
            mem.retrieve("b", np.stack([keys[i]]) + 0, 2, "fs")  # top-2 mean < 0.99 -> failure
    for round_ in range(30):
        mem.insert("b", rng.normal(size=(3, D)), gates(rng, 3), Provenance(), "fs")
        assert mem.stats("b")["entries"] <= cap
    st = mem.stats("b")
    assert st["entries"] == cap
    assert sum(st["prunes"].values()) == 10 + 90 - cap
    assert st["prunes"]["failure"] >= 2


def test_capacity_prune_order_failure_then_unused_then_used():
    rng = np.random.default_rng(6)
    mem = make(capacity=4, delta=0.99)
    keys = rng.normal(size=(4, D)) * np.arange(1, 5)[:, None]
    ids = mem.insert("b", keys, gates(rng, 4), Provenance(), "fs")
    mem.retrieve("b", keys[0], 1, "fs")  # ids[0] used
    mem.retrieve("b", keys[1], 1, "fs")  # ids[1] used
    # ids[2] fails: a top-4 query centred on it is unreliable, but that counts a failure for all 4
    # so use a specific pattern: fail ids[2] three times via top-1 with a high delta override
    for _ in range(3):
        mem.retrieve("b", keys[2] + rng.normal(size=D) * 2, 1, "fs", delta=1.0)
    e2 = mem.entry("b", ids[2])
    assert e2.failures >= 3 and e2.uses == 0
    # ids[3] never looked up -> utility(unused) > utility(failing)
    mem.insert("b", rng.normal(size=D), gates(rng, 1)[0], Provenance(), "fs")
    alive = {e.id for e in mem.entries("b")}
    assert ids[2] not in alive and {ids[0], ids[1], ids[3]} <= alive
    mem.insert("b", rng.normal(size=D), gates(rng, 1)[0], Provenance(), "fs")
    alive = {e.id for e in mem.entries("b")}
    assert ids[3] not in alive and {ids[0], ids[1]} <= alive


def test_utility_formula():
    now = 1.0e9
    u = utility(now, np.array([now, now, now, now - 7 * 86400.0]), np.zeros(4), np.array([0, 3, 0, 0]),
                np.array([0, 0, 3, 0]), np.zeros(4), np.zeros(4), 7 * 86400.0)
    assert u[0] == pytest.approx(0.5 * 0.5)  # fresh, never looked up, no feedback
    assert u[1] > u[0] > u[2]  # used > unused > failing
    assert u[3] == pytest.approx(u[0] / 2)  # one half-life older


def test_explicit_prune_criteria_and_dry_run():
    rng = np.random.default_rng(7)
    mem = make(delta=0.99)
    now = __import__("time").time()
    old = Provenance("r", "t", "e", now - 100 * 86400)
    mid = Provenance("r", "t", "e", now - 10 * 86400)
    new = Provenance("r", "t", "e", 0)
    keys = rng.normal(size=(6, D))
    ids = mem.insert("b", keys, gates(rng, 6), [old, old, mid, mid, new, new], "fs")
    # ids[4] fails 2 of 2 lookups; ids[5] used
    for _ in range(2):
        mem.retrieve("b", keys[4] + rng.normal(size=D) * 3, 1, "fs", delta=1.0)
    mem.retrieve("b", keys[5], 1, "fs")
    before = [e.id for e in mem.entries("b")]

    rep = mem.prune("b", PruneCriteria(older_than_s=50 * 86400), dry_run=True)
    assert rep.dry_run and rep.ids == ids[:2] and rep.reasons == ["age", "age"]
    assert [e.id for e in mem.entries("b")] == before  # a dry run removes nothing

    rep = mem.prune("b", PruneCriteria(unused_for_s=5 * 86400), dry_run=True)
    assert rep.ids == ids[:4] and set(rep.reasons) == {"unused"}

    rep = mem.prune("b", PruneCriteria(min_failure_ratio=0.9, min_lookups=2), dry_run=True)
    assert rep.ids == [ids[4]] and rep.reasons == ["failure"]

    rep = mem.prune("b", PruneCriteria(keep=2), dry_run=True)
    assert len(rep.ids) == 4 and set(rep.reasons) == {"keep"}
    assert ids[5] not in rep.ids  # the used, fresh entry is kept
    assert rep.ids[:2] == ids[:2]  # the oldest go first

    rep = mem.prune("b", PruneCriteria(older_than_s=50 * 86400, min_failure_ratio=0.9, min_lookups=2))
    assert not rep.dry_run and rep.ids == [ids[0], ids[1], ids[4]]
    assert [e.id for e in mem.entries("b")] == [ids[2], ids[3], ids[5]]
    assert mem.stats("b")["prunes"] == {"age": 2, "unused": 0, "failure": 1, "keep": 0}


def test_delete_and_stats_per_robot():
    rng = np.random.default_rng(8)
    mem = make()
    ids = mem.insert("b", rng.normal(size=(5, D)), gates(rng, 5),
                     [Provenance("r1")] * 3 + [Provenance("r2")] * 2, "fs")
    assert mem.delete("b", [ids[0], ids[0], 12345]) == 1
    st = mem.stats("b")
    assert st["entries"] == 4 and st["robots"] == {"r1": 2, "r2": 2}
    with pytest.raises(MemoryRejected) as ei:
        mem.entry("b", ids[0])
    assert ei.value.code is ErrorCode.NOT_FOUND


def test_closed_instance_refuses():
    mem = make()
    mem.close()
    with pytest.raises(MemoryRejected) as ei:
        mem.stats("b")
    assert ei.value.code is ErrorCode.CLOSED
