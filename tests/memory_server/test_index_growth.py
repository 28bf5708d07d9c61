"""The IVF as a bank grows by inserts: the single-query probe against the batch path and exact,
retrains triggered by growth, a finished background build swapped in by the next write even
while writers hold the lock back to back, and consistency of deletes made during a rebuild."""

import threading
import time

import numpy as np
import pytest

from skillmemo.memory_server import bank as bank_mod
from skillmemo.memory_server import index as index_mod
from skillmemo.memory_server.bank import Bank
from skillmemo.memory_server.index import ExactIndex, IVFIndex, compaction_moves, kth_largest
from skillmemo.protocol.schema import BankSchema, Provenance

D, N, L = 16, 3, 4


def gates(rng, b):
    return rng.dirichlet(np.ones(N), size=(b, L)).astype(np.float32)  # (B, L, N)


def clustered(rng, m, c=40, d=D, noise=0.3):
    centres = rng.normal(size=(c, d))
    return (centres[rng.integers(0, c, m)] + noise * rng.normal(size=(m, d))).astype(np.float32)  # (m, d)


def unit(x):
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def insert(b, rng, keys):
    k, v, p = b.validate_insert(keys, gates(rng, len(keys)), Provenance(), "fs")
    with b.lock:
        return b.plan_insert(k, v, p, time.time())[0]


def test_kth_largest_is_what_partition_gives():
    rng = np.random.default_rng(0)
    for n in (1, 7, 513, 600, 4000, 20_000):
        for k in sorted({1, 2, 8, 40, n}):
            if k > n:
                continue
            for rounded in (False, True):  # ties included
                x = rng.standard_normal(n).astype(np.float32)
                if rounded:
                    x = np.round(x, 1)
                assert kth_largest(x, k) == np.partition(x, n - k)[n - k], (n, k, rounded)


@pytest.mark.parametrize("tombstones", [False, True])
def test_single_query_probe_equals_the_batch_path_and_exact_over_the_same_lists(tombstones):
    rng = np.random.default_rng(1)
    m = 3000
    keys = clustered(rng, m) * rng.uniform(0.5, 3, size=(m, 1)).astype(np.float32)
    inv = (1.0 / np.linalg.norm(keys, axis=1)).astype(np.float32)
    ids = rng.permutation(10 * m)[:m] + 1
    ivf = IVFIndex.build(keys, inv, seed=0, nprobe=3)
    assert ivf.nprobe < ivf.nlist  # the single-query fast path, not the full scan
    if tombstones:
        gone = rng.choice(m, 300, replace=False)
        src, dst = compaction_moves(m, gone)
        ivf.remove(gone, src, dst)
        ids = ids.copy()
        ids[dst] = ids[src]
        ids = ids[: m - 300]
        assert ivf.dead == 300
    q = unit(clustered(rng, 40))
    batch = ivf.search(q, 8, ids)
    for i in range(len(q)):
        one = ivf.search(q[i : i + 1], 8, ids)
        np.testing.assert_array_equal(ids[one[0][0]], ids[batch[0][i]])  # same winners, same order
        np.testing.assert_allclose(one[1][0], batch[1][i], atol=1e-6)  # a product vs a GEMV: ulps apart
        # and they are the exact top-8 over the probed lists
        lists = ivf.q.probes(q[i : i + 1], ivf.nprobe)[0]
        live = np.nonzero(np.isin(ivf._where_list[: ivf.n], lists))[0]  # slots in those lists
        s = unit(ivf.keys(live)).astype(np.float64) @ q[i].astype(np.float64)
        best = live[np.lexsort((ids[live], -np.round(s, 5)))[:8]]
        assert set(ids[best].tolist()) == set(ids[one[0][0]].tolist())


def test_exact_assignment_puts_every_key_in_its_nearest_list():
    rng = np.random.default_rng(2)
    keys = clustered(rng, 6000, c=300, d=32)
    inv = (1.0 / np.linalg.norm(keys, axis=1)).astype(np.float32)
    ivf = IVFIndex.build(keys, inv, seed=0)
    assert ivf.nlist > 64 and index_mod.ASSIGN_TOP == 0
    nearest = np.argmax(unit(keys) @ ivf.q.centroids.T, axis=1)  # (m,)
    np.testing.assert_array_equal(ivf._where_list[: ivf.n], nearest)


def test_growth_retrains_at_the_rebuild_factor_and_recall_holds(monkeypatch):
    monkeypatch.setattr(bank_mod, "IVF_MIN_ENTRIES", 300)
    rng = np.random.default_rng(3)
    b = Bank(BankSchema("g", D, N, L, "fs", capacity=50_000, delta=-1, index="auto"))
    keys = clustered(rng, 6000)
    sent = []
    for a in range(0, len(keys), 300):
        sent += insert(b, rng, keys[a : a + 300])
        assert b.wait_index(60)
        with b.lock:
            b.maintain_index(background=False)  # what the next write would do, now
            info = b.stats()["index"]
        if b.n >= 300:
            assert info["kind"] == "ivf" and not info["rebuilding"]
            assert b.n <= bank_mod.REBUILD_FACTOR * info["trained_on"], (b.n, info)  # never far behind the size
    assert b.stats()["index"]["rebuilds"] >= 4  # 300 -> ... -> 6,000 at 2x
    ex = ExactIndex(D)
    ex.add(keys, (1.0 / np.linalg.norm(keys, axis=1)).astype(np.float32))
    q = unit(keys[rng.integers(0, len(keys), 200)] + 0.3 * rng.normal(size=(200, D)).astype(np.float32))
    ids = np.array(sent)
    ref = ids[ex.search(q, 8, ids)[0]]
    with b.lock:
        got = np.stack([r.ids for r in b.retrieve(q, 8, -1.0, time.time())])
    recall = np.mean([len(set(x) & set(y)) / 8 for x, y in zip(ref.tolist(), got.tolist())])
    assert recall >= 0.95, recall


def test_a_finished_build_is_swapped_in_by_the_next_write_while_writers_hold_the_lock(monkeypatch):
    monkeypatch.setattr(bank_mod, "IVF_MIN_ENTRIES", 500)
    rng = np.random.default_rng(4)
    b = Bank(BankSchema("s", D, N, L, "fs", capacity=50_000, delta=-1, index="auto"))
    insert(b, rng, clustered(rng, 600))  # crosses 500: a background build starts
    job = b._job
    assert job is not None and b.index.kind == "exact"
    k, v, p = b.validate_insert(clustered(rng, 50), gates(rng, 50), Provenance(), "fs")
    with b.lock:  # a writer holds the lock: the build's own thread cannot swap it in
        assert job.done.wait(60)
        assert b.index.kind == "exact" and not job.swapped
        new_ids = b.plan_insert(k, v, p, time.time())[0]  # this write swaps it in
        assert job.swapped and b.index.kind == "ivf" and b.index.n == b.n == 650
        [res] = b.retrieve(unit(k[:1]), 1, -1.0, time.time())
        assert res.ids.tolist() == [new_ids[0]]
    job.thread.join(30)
    assert not job.thread.is_alive() and b.stats()["index"]["rebuilds"] == 1  # swapped once


def test_deletes_and_inserts_during_background_growth_keep_the_index_consistent(monkeypatch):
    monkeypatch.setattr(bank_mod, "IVF_MIN_ENTRIES", 300)
    rng = np.random.default_rng(5)
    b = Bank(BankSchema("c", D, N, L, "fs", capacity=50_000, delta=-1, index="auto"))
    sent = {}
    stop = threading.Event()
    errors = []

    def reader():  # searches all the time, as robots do
        while not stop.is_set():
            with b.lock:
                if b.n:
                    b.retrieve(unit(rng.normal(size=(1, D)).astype(np.float32)), 4, -1.0, time.time())
            time.sleep(0)

    t = threading.Thread(target=reader)
    t.start()
    try:
        for step in range(12):
            keys = clustered(rng, 300)
            sent.update(zip(insert(b, rng, keys), keys))
            gone = list(sent)[step * 37 % 50 :: 9][:60]
            with b.lock:
                b.apply_delete(gone)
            for i in gone:
                del sent[i]
    except AssertionError as exc:  # pragma: no cover - reported below
        errors.append(exc)
    finally:
        stop.set()
        t.join(30)
    assert not errors
    assert b.wait_index(60)
    with b.lock:
        b.maintain_index(background=False)
        assert b.index.n == b.n == len(sent)
        for i, k in sent.items():
            np.testing.assert_array_equal(b.info(i, True).key, k)  # raw keys, byte for byte
        res = b.retrieve(unit(np.stack(list(sent.values()))), 1, -1.0, time.time())
    assert [r.ids[0] for r in res] == list(sent)  # every key finds itself
