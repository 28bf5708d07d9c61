"""Usage accounting: a dirty flag per row, set by retrievals and feedback, moved with the rows,
taken and cleared by ``Bank.take_dirty`` (what the store's writer flushes)."""

import numpy as np

from skillmemo.memory_server.bank import Bank
from skillmemo.memory_server.local import LocalMemory
from skillmemo.protocol.schema import BankSchema, Provenance

D, N, L = 8, 3, 2


def make(n=8, capacity=100):
    b = Bank(BankSchema("b", D, N, L, "fs", capacity=capacity, delta=0.0))
    keys = np.eye(n, D, dtype=np.float32) + 0.01  # (n, D): entry i points along axis i (n <= D)
    if n > D:
        keys = np.random.default_rng(0).normal(size=(n, D)).astype(np.float32)
    vals = np.full((n, L, N), 1.0 / N, np.float32)
    with b.lock:
        k, v, provs = b.validate_insert(keys, vals, Provenance("r"), "fs")
        ids, _ = b.plan_insert(k, v, provs, now=100.0)
    return b, keys, ids


def unit(x):
    x = np.asarray(x, np.float32).reshape(-1, D)  # (Q, D)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def rows_by_id(rows):
    return {r[-1]: r for r in rows}


def test_nothing_dirty_after_insert_and_retrieval_marks_exactly_the_returned_entries():
    b, keys, ids = make()
    with b.lock:
        assert b.take_dirty()[0] == []
        [r] = b.retrieve(unit(keys[3]), 2, 0.0, now=200.0)
        rows, counters = b.take_dirty()
    assert sorted(rows_by_id(rows)) == sorted(r.ids.tolist())
    row = rows_by_id(rows)[int(r.ids[0])]
    assert row == (1, 0, 200.0, 0, 0, "b", int(r.ids[0]))  # absolute values: uses, failures, last_used, succ, ofail
    assert all(type(v) in (int, float, str) for v in row)  # plain Python values for SQLite
    assert counters["retrievals"] == 1
    with b.lock:
        assert b.take_dirty() == ([], None)  # taken and cleared


def test_batch_retrieval_and_unreliable_queries_mark_their_entries():
    b, keys, ids = make()
    with b.lock:
        e = np.eye(D, dtype=np.float32)
        q = unit(e[[0, 1, 0]] + 0.2 * e[[4, 5, 4]])  # (3, D): nearest entries 0, 1, 0 at cosine ~0.98
        rs = b.retrieve(q, 1, 0.99, now=300.0)  # entry 0 returned twice
        rows = rows_by_id(b.take_dirty()[0])
    assert set(rows) == {ids[0], ids[1]}
    assert [r.reliable for r in rs] == [False, False, False]  # below delta 0.99: counted as failures
    assert rows[ids[0]][:2] == (0, 2) and rows[ids[1]][:2] == (0, 1)


def test_feedback_marks_dirty_and_unknown_ids_do_not():
    b, _, ids = make()
    with b.lock:
        assert b.feedback([ids[4], 999_999], True) == 1
        rows = b.take_dirty()[0]
    assert [(r[3], r[-1]) for r in rows] == [(1, ids[4])]


def test_flags_move_with_rows_on_removal_and_do_not_leak_to_new_rows():
    b, keys, ids = make(n=8)
    with b.lock:
        b.retrieve(unit(keys[7]), 1, 0.0, now=400.0)  # the last row dirty
        b.retrieve(unit(keys[1]), 1, 0.0, now=400.0)  # row 1 dirty, then deleted
        n, _ = b.apply_delete([ids[1], ids[2]])  # the last rows move into the holes
        assert n == 2
        rows = rows_by_id(b.take_dirty()[0])
    assert set(rows) == {ids[7]}  # the moved entry kept its flag under its own id; the deleted one is gone
    assert rows[ids[7]][:3] == (1, 0, 400.0)
    with b.lock:
        b.retrieve(unit(keys[6]), 1, 0.0, now=500.0)
        b.apply_delete([ids[0]])
        new_ids, _ = b.plan_insert(*b.validate_insert(keys[:2] + 1.0, np.full((2, L, N), 1.0 / N, np.float32),
                                                      Provenance("r"), "fs"), now=600.0)
        rows = rows_by_id(b.take_dirty()[0])
    assert set(rows) == {ids[6]}  # rows freed by the delete and reused by the insert are not dirty


def test_flags_survive_growth_of_the_arrays():
    b, keys, ids = make(n=4, capacity=5000)
    with b.lock:
        b.retrieve(unit(keys[2]), 1, 0.0, now=700.0)
        more = np.random.default_rng(1).normal(size=(2000, D)).astype(np.float32)  # beyond the first 1024 rows
        b.plan_insert(*b.validate_insert(more, np.full((2000, L, N), 1.0 / N, np.float32), Provenance("r"), "fs"), now=800.0)
        assert b._dirty.shape[0] >= b.n == 2004
        rows = rows_by_id(b.take_dirty()[0])
    assert set(rows) == {ids[2]}


def test_flushed_usage_survives_a_restart(tmp_path):
    rng = np.random.default_rng(2)
    keys = rng.normal(size=(20, D)).astype(np.float32)
    with LocalMemory(tmp_path / "d", flush_interval_s=0.05) as m:
        m.create_bank(BankSchema("b", D, N, L, "fs", capacity=100, delta=-1.0))
        ids = m.insert("b", keys, np.full((20, L, N), 1.0 / N, np.float32), Provenance("r"), "fs")
        for _ in range(3):
            m.retrieve("b", keys[5], 1, "fs")
        m.feedback("b", [ids[9]], False)
        m.delete("b", [ids[0]])  # moves the last row into slot 0
        m.retrieve("b", keys[19], 1, "fs")
    with LocalMemory(tmp_path / "d") as m:
        e5, e9, e19 = m.entry("b", ids[5]), m.entry("b", ids[9]), m.entry("b", ids[19])
    assert (e5.uses, e9.outcome_failures, e19.uses) == (3, 1, 1)
