"""The bank's search indexes: exact vs IVF vs a brute-force reference, tombstones, rebuilds, pruning;
the IVF as a bank grows by inserts (retrains at the growth factor, a finished background build
swapped in by the next write while writers hold the lock, deletes during growth)."""

import math
import threading
import time

import numpy as np
import pytest

from skillmemo.memory_server import bank as bank_mod
from skillmemo.memory_server import index as index_mod
from skillmemo.memory_server.bank import Bank
from skillmemo.memory_server.index import ExactIndex, IVFIndex, compaction_moves, kth_largest, topk_rows
from skillmemo.memory_server.local import LocalMemory
from skillmemo.protocol.errors import MemoryRejected
from skillmemo.protocol.schema import BankSchema, Provenance

from float_tol import assert_same_ranking, cosine_tol  # noqa: E402

D, N, L = 16, 3, 4


def gates(rng, b):
    return rng.dirichlet(np.ones(N), size=(b, L)).astype(np.float32)  # (B, L, N)


def clustered(rng, m, c=20, d=D, noise=0.3):
    centres = rng.normal(size=(c, d))
    return (centres[rng.integers(0, c, m)] + noise * rng.normal(size=(m, d))).astype(np.float32)  # (m, d)


def unit(x):
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def reference(keys, ids, q, k):
    """float64 cosine, sorted by (similarity desc, id asc) after rounding: ids (Q, k)."""
    s = unit(q).astype(np.float64) @ unit(keys).astype(np.float64).T  # (Q, M)
    return np.array([[ids[i] for i in sorted(range(len(ids)), key=lambda i: (-round(row[i], 5), ids[i]))[:k]] for row in s])


def test_topk_rows_orders_by_similarity_then_key_including_ties_at_the_cut():
    s = np.array([[0.5, 0.9, 0.5, 0.5, 0.1], [0.2, 0.2, 0.2, 0.2, 0.2]], np.float32)
    key = np.array([9, 1, 7, 3, 2])
    assert topk_rows(s, key, 3).tolist() == [[1, 3, 2], [1, 4, 3]]  # ids 1,3,7 / 1,2,3
    assert topk_rows(s[:1], key, 2).tolist() == [[1, 3]]  # single-row path
    assert topk_rows(s, key, 5)[0].tolist() == [1, 3, 2, 0, 4]


def test_compaction_moves_fill_holes_from_the_tail():
    src, dst = compaction_moves(6, np.array([1, 4, 5]))
    assert src.tolist() == [3] and dst.tolist() == [1]
    src, dst = compaction_moves(5, np.array([0, 1]))
    assert (src.tolist(), dst.tolist()) == ([3, 4], [0, 1])


@pytest.mark.parametrize("m,k", [(1, 1), (9, 4), (300, 8), (2000, 16)])
def test_exact_and_full_probe_ivf_equal_brute_force(m, k):
    rng = np.random.default_rng(m)
    keys = clustered(rng, m) * rng.uniform(0.5, 3, size=(m, 1)).astype(np.float32)
    inv = 1.0 / np.linalg.norm(keys, axis=1)
    ids = rng.permutation(10 * m)[:m] + 1  # ties break by id, not by slot
    ex = ExactIndex(D)
    ex.add(keys, inv)
    nl = index_mod.nlist_for(m)
    ivf = IVFIndex.build(keys, inv, seed=1, nprobe=nl)  # probes every list: exact by construction
    q = unit(clustered(rng, 40))
    kk = min(k, m)
    ref = reference(keys, ids, q, kk)
    for idx in (ex, ivf):
        slots, sims = idx.search(q, kk, ids)
        assert (ids[slots] == ref).all(), idx.kind
        want = np.sum(unit(q)[:, None, :] * unit(keys)[slots], axis=2)  # (Q, k)
        np.testing.assert_allclose(sims, want, atol=1e-5)
        assert (np.diff(sims, axis=1) <= 1e-7).all()


def test_exact_tiles_and_query_chunks_give_the_same_answer(monkeypatch):
    rng = np.random.default_rng(3)
    keys = clustered(rng, 3000)
    inv = 1.0 / np.linalg.norm(keys, axis=1)
    ids = np.arange(1, 3001)
    q = unit(clustered(rng, 50))
    ex = ExactIndex(D)
    ex.add(keys, inv)
    whole = ex.search(q, 8, ids)
    monkeypatch.setattr(index_mod, "BLOCK_ELEMS", 700)  # 7 queries x 100-entry tiles
    tiled = ex.search(q, 8, ids)
    assert (whole[0] == tiled[0]).all()
    np.testing.assert_allclose(whole[1], tiled[1], atol=1e-6)  # BLAS blocks round differently
    ivf = IVFIndex.build(keys, inv, nprobe=8)
    monkeypatch.setattr(index_mod, "BLOCK_ELEMS", 1 << 20)
    a = ivf.search(q, 8, ids)
    monkeypatch.setattr(index_mod, "BLOCK_ELEMS", 2000)
    b = ivf.search(q, 8, ids)  # batched probes in small query chunks
    c = np.concatenate([ivf.search(q[i : i + 1], 8, ids)[0] for i in range(len(q))])  # one by one
    assert (a[0] == b[0]).all() and (a[0] == c).all()


def test_ivf_recall_on_clustered_keys():
    rng = np.random.default_rng(4)
    m = 20_000
    keys = clustered(rng, m, c=200, d=32, noise=0.5)
    inv = 1.0 / np.linalg.norm(keys, axis=1)
    ids = np.arange(1, m + 1)
    ivf = IVFIndex.build(keys, inv, seed=0)
    assert abs(ivf.nlist - index_mod.nlist_for(m)) <= 0.05 * index_mod.nlist_for(m) and ivf.nprobe == index_mod.NPROBE
    ex = ExactIndex(32)
    ex.add(keys, inv)
    q = unit(keys[rng.integers(0, m, 200)] + 0.5 * rng.normal(size=(200, 32)).astype(np.float32))
    a, b = ex.search(q, 8, ids)[0], ivf.search(q, 8, ids)[0]
    recall = np.mean([len(set(x) & set(y)) / 8 for x, y in zip(a.tolist(), b.tolist())])
    assert recall >= 0.95


def test_ivf_tombstones_moves_appends_and_compaction_match_exact():
    rng = np.random.default_rng(5)
    keys = clustered(rng, 500)
    inv = 1.0 / np.linalg.norm(keys, axis=1)
    ids = np.arange(1, 501)
    ex, ivf = ExactIndex(D), IVFIndex.build(keys, inv, nprobe=10_000)  # full probe: must equal exact
    ex.add(keys, inv)
    alive = list(range(1, 501))  # ids by slot
    for step in range(30):
        gone = rng.choice(len(alive), 15, replace=False)
        src, dst = compaction_moves(len(alive), gone)
        for idx in (ex, ivf):
            idx.remove(gone, src, dst)
        arr = np.array(alive)
        arr[dst] = arr[src]
        alive = arr[: len(alive) - 15].tolist()
        new = clustered(rng, 12)
        for idx in (ex, ivf):
            idx.add(new, 1.0 / np.linalg.norm(new, axis=1))
        alive += list(range(1000 + 12 * step, 1012 + 12 * step))
        idv = np.array(alive)
        q = unit(clustered(rng, 5))
        se, si = ex.search(q, 6, idv), ivf.search(q, 6, idv)
        assert (idv[se[0]] == idv[si[0]]).all()
        np.testing.assert_allclose(se[1], si[1], atol=1e-6)
        slots = np.arange(len(alive))
        np.testing.assert_array_equal(ex.keys(slots), ivf.keys(slots))  # raw keys back, byte for byte
    assert ivf.n == ex.n == len(alive)
    assert ivf.dead < 30 * 15  # appends compacted lists that carried many tombstones


def test_bank_keys_come_back_as_inserted_and_schema_index_field():
    rng = np.random.default_rng(6)
    for kind in ("exact", "ivf", "auto"):
        mem = LocalMemory()
        mem.create_bank(BankSchema("b", D, N, L, "fs", capacity=100, index=kind))
        keys = (rng.normal(size=(30, D)) * 7.3).astype(np.float32)
        ids = mem.insert("b", keys, gates(rng, 30), Provenance(), "fs")
        for i, k in zip(ids, keys):
            np.testing.assert_array_equal(mem.entry("b", i).key, k)
        assert mem.stats("b")["index"]["kind"] == ("ivf" if kind == "ivf" else "exact")
        mem.bank("b").wait_index()
    assert BankSchema.from_wire({"name": "x", "key_dim": 4, "n_experts": 2, "segment_len": 3, "feature_space": "f"}).index == "auto"
    with pytest.raises(MemoryRejected, match="schema.index='hnsw'"):
        BankSchema("x", 4, 2, 3, "f", index="hnsw")


def test_auto_switches_to_ivf_in_the_background_and_back(monkeypatch):
    monkeypatch.setattr(bank_mod, "IVF_MIN_ENTRIES", 400)
    monkeypatch.setattr(bank_mod, "SYNC_SWITCH_MAX", 0)  # the background switch (larger banks)
    rng = np.random.default_rng(7)
    mem = LocalMemory()
    mem.create_bank(BankSchema("b", D, N, L, "fs", capacity=5000, delta=-1))
    keys = clustered(rng, 600)
    ids = mem.insert("b", keys[:300], gates(rng, 300), Provenance(), "fs")
    b = mem.bank("b")
    assert b.index.kind == "exact" and b._job is None
    ids += mem.insert("b", keys[300:], gates(rng, 300), Provenance(), "fs")  # crosses 400: build starts
    [res] = mem.retrieve("b", keys[5], 1, "fs")  # answered meanwhile, by whichever index is in place
    assert res.ids.tolist() == [ids[5]]
    assert b.wait_index(30)
    assert b.index.kind == "ivf" and mem.stats("b")["index"]["rebuilds"] == 1
    [res] = mem.retrieve("b", keys[5], 1, "fs")
    assert res.ids.tolist() == [ids[5]]
    mem.delete("b", ids[:450])  # below IVF_MIN_ENTRIES / 2: back to exact at once
    assert b.index.kind == "exact"
    for i, k in zip(ids[450:], keys[450:]):
        np.testing.assert_array_equal(mem.entry("b", i).key, k)


def test_changes_made_during_a_rebuild_are_replayed_on_the_new_index():
    rng = np.random.default_rng(8)
    b = Bank(BankSchema("b", D, N, L, "fs", capacity=10_000, delta=-1, index="ivf"))
    now = time.time()

    def insert(keys):
        k, v, p = b.validate_insert(keys, gates(rng, len(keys)), Provenance(), "fs")
        with b.lock:
            return b.plan_insert(k, v, p, now)[0]

    keys = clustered(rng, 200)
    ids = insert(keys)
    assert b.wait_index(30)
    sent = dict(zip(ids, keys))
    with b.lock:
        job = bank_mod._Rebuild(b.index.snapshot(), seed=3)  # what rebuild_index does, stepped by hand
        b._job = job
    more = clustered(rng, 50)
    sent.update(zip(insert(more), more))  # inserts while the new index is being built
    with b.lock:
        b.apply_delete(ids[:70])  # and removals (moving rows)
    for i in ids[:70]:
        del sent[i]
    job.run()
    assert len(job.journal) == 2 and job.replayed == 2  # an insert and a delete, caught up by the build's thread, not under the lock
    old = b.index
    with b.lock:
        b._finish_rebuild(job)
    assert b.index is not old and b.index.n == len(sent) == b.n
    with b.lock:
        for i, k in sent.items():
            np.testing.assert_array_equal(b.info(i, True).key, k)
        q = unit(np.stack(list(sent.values())))
        res = b.retrieve(q, 1, -1.0, now)
    assert [r.ids[0] for r in res] == list(sent)


def test_capacity_prune_is_batched_and_lowest_utility_first():
    rng = np.random.default_rng(9)
    cap = 1000
    mem = LocalMemory()
    mem.create_bank(BankSchema("b", D, N, L, "fs", capacity=cap, delta=0.99))
    keys = rng.normal(size=(cap, D))
    ids = mem.insert("b", keys, gates(rng, cap), Provenance(), "fs")
    for i in range(0, 500):
        mem.retrieve("b", keys[i], 1, "fs")  # used: kept
    mem.insert("b", rng.normal(size=D), gates(rng, 1)[0], Provenance(), "fs")
    st = mem.stats("b")
    batch = math.ceil(bank_mod.PRUNE_BATCH * cap)
    assert st["entries"] == cap + 1 - batch and st["prunes"]["unused"] == batch
    alive = {e.id for e in mem.entries("b", limit=2000)}
    assert set(ids[:500]) <= alive
    assert set(ids[500 : 500 + batch]).isdisjoint(alive)  # equal utility: the oldest ids go first
    for _ in range(batch - 1):  # the room made is used before the next prune
        mem.insert("b", rng.normal(size=D), gates(rng, 1)[0], Provenance(), "fs")
    assert sum(mem.stats("b")["prunes"].values()) == batch


def test_ivf_bank_retrieval_reliability_and_usage_like_exact():
    rng = np.random.default_rng(10)
    keys = clustered(rng, 3000, c=40)
    vals = gates(rng, 3000)
    q = keys[rng.integers(0, 3000, 20)] + 0.1 * rng.normal(size=(20, D)).astype(np.float32)
    mems = {}
    for kind in ("exact", "ivf"):
        mem = LocalMemory()
        mem.create_bank(BankSchema("b", D, N, L, "fs", capacity=5000, delta=0.9, index=kind))
        mem.insert("b", keys, vals, Provenance(), "fs")
        mem.bank("b").wait_index()
        mems[kind] = (mem, mem.retrieve("b", q, 4, "fs"))
    (me, re_), (mi, ri) = mems["exact"], mems["ivf"]
    agree = np.mean([set(a.ids.tolist()) == set(b.ids.tolist()) for a, b in zip(re_, ri)])
    assert agree >= 0.9
    for a, b in zip(re_, ri):
        assert b.reliable == (b.mean_similarity >= 0.9)  # the gate reads the index's own top-N
        assert (b.values is not None) == b.reliable
        if set(a.ids.tolist()) == set(b.ids.tolist()):
            assert a.reliable == b.reliable
    se, si = me.stats("b"), mi.stats("b")
    assert si["reliable"] == sum(r.reliable for r in ri) and si["index"]["kind"] == "ivf"
    e = mi.entry("b", int(ri[0].ids[0]))
    assert e.uses + e.failures >= 1


# ---------------------------------------------------------------------------- growth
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


@pytest.mark.parametrize("gather", [True, False])  # small lists copied into one block, or one product per list
@pytest.mark.parametrize("nprobe", [1, 3, 12])  # one list; a few by argmax; more by a selection
@pytest.mark.parametrize("tombstones", [False, True])
def test_single_query_probe_equals_the_batch_path_and_exact_over_the_same_lists(tombstones, nprobe, gather, monkeypatch):
    monkeypatch.setattr(index_mod, "GATHER_ROWS", 10_000 if gather else 0)
    rng = np.random.default_rng(1)
    m = 3000
    keys = clustered(rng, m, c=40) * rng.uniform(0.5, 3, size=(m, 1)).astype(np.float32)
    inv = (1.0 / np.linalg.norm(keys, axis=1)).astype(np.float32)
    ids = rng.permutation(10 * m)[:m] + 1
    ivf = IVFIndex.build(keys, inv, seed=0, nprobe=nprobe)
    assert ivf.nprobe < ivf.nlist  # the single-query fast path, not the full scan
    assert (nprobe <= index_mod.ARGMAX_PROBES) == (nprobe < 12)
    if tombstones:
        gone = rng.choice(m, 300, replace=False)
        src, dst = compaction_moves(m, gone)
        ivf.remove(gone, src, dst)
        ids = ids.copy()
        ids[dst] = ids[src]
        ids = ids[: m - 300]
        assert ivf.dead == 300
    q = unit(clustered(rng, 40, c=40))
    batch = ivf.search(q, 8, ids)
    for i in range(len(q)):
        one = ivf.search(q[i : i + 1], 8, ids)
        np.testing.assert_array_equal(ids[one[0][0]], ids[batch[0][i]])  # same winners, same order
        np.testing.assert_allclose(one[1][0], batch[1][i], atol=1e-6)  # a product vs a GEMV: ulps apart
        # and they are the exact top-8 over the probed lists
        lists = ivf.q.probes(q[i : i + 1], ivf.nprobe)[0]
        live = np.nonzero(np.isin(ivf._where_list[: ivf.n], lists))[0]  # slots in those lists
        if len(live) < 8:  # fewer than k there: the search falls back to every list
            live = np.arange(ivf.n)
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
    keys = clustered(rng, 6000, c=40)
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
    monkeypatch.setattr(bank_mod, "SYNC_SWITCH_MAX", 0)  # the switch in the background, as for a large bank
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


def _check_layout(ivf):
    """Every slot sits where the index says, once, and the live rows are the slots 0..n-1."""
    live = []
    for j in range(ivf.nlist):
        s = ivf._slot[j][: ivf._size[j]]
        assert int((s < 0).sum()) == ivf._dead[j]
        live.append(s[s >= 0])
        rows = np.nonzero(s >= 0)[0]
        assert (ivf._where_list[s[rows]] == j).all() and (ivf._where_pos[s[rows]] == rows).all()
    assert np.array_equal(np.sort(np.concatenate(live)), np.arange(ivf.n))
    assert ivf.q.centroids.shape == (ivf.nlist, ivf.d) and ivf.q.bounds[-1] == ivf.nlist


def test_lists_split_as_an_ivf_grows_far_beyond_its_build():
    """Built on 300 keys and grown to 12,000 by inserts (with removals): lists split by 2-means
    instead of growing 40-fold, the layout stays consistent, keys come back byte for byte, a
    full probe is still exact and recall at the default nprobe holds."""
    rng = np.random.default_rng(11)
    keys = clustered(rng, 12_000, c=60) * rng.uniform(0.5, 3, size=(12_000, 1)).astype(np.float32)
    inv = (1.0 / np.linalg.norm(keys, axis=1)).astype(np.float32)
    ivf = IVFIndex.build(keys[:300], inv[:300], seed=0)
    nl0 = ivf.nlist
    for a in range(300, 8000, 250):  # growth alone: every list within the split limit afterwards
        ivf.add(keys[a : a + 250], inv[a : a + 250])
        limit = max(index_mod.SPLIT_MIN, index_mod.SPLIT_FACTOR * ivf.n / index_mod.nlist_for(ivf.n))
        live = ivf._size - ivf._dead
        assert (live <= np.maximum(limit, index_mod.SPLIT_FACTOR * ivf._born)).all()
    assert ivf.splits > 0 and ivf.nlist == nl0 + ivf.splits
    _check_layout(ivf)
    order = np.arange(ivf.n)  # slot -> row of ``keys``
    for a in range(8000, 12_000, 500):  # then removals (rows moved) between inserts
        gone = rng.choice(ivf.n, 150, replace=False)
        src, dst = compaction_moves(ivf.n, gone)
        ivf.remove(gone, src, dst)
        order[dst] = order[src]
        order = order[: ivf.n]
        ivf.add(keys[a : a + 500], inv[a : a + 500])
        order = np.concatenate([order, np.arange(a, a + 500)])
    _check_layout(ivf)
    np.testing.assert_array_equal(ivf.keys(np.arange(ivf.n)), keys[order])  # raw, byte for byte
    ids = order + 1
    q = unit(keys[rng.integers(0, 12_000, 200)] + 0.3 * rng.normal(size=(200, D)).astype(np.float32))
    ex = ExactIndex(D)
    ex.add(keys[order], inv[order])
    ref = ids[ex.search(q, 8, ids)[0]]
    got = ids[ivf.search(q, 8, ids)[0]]
    # 200 queries: measured 0.99; 0.95 leaves several standard errors (about 0.007 here)
    assert np.mean([len(set(x) & set(y)) / 8 for x, y in zip(ref.tolist(), got.tolist())]) >= 0.95
    ivf.nprobe = ivf.nlist  # every list: exact by construction, splits or not
    full, exact = ivf.search(q, 8, ids), ex.search(q, 8, ids)
    for i in range(len(q)):  # the same answer up to float32 rounding (near ties may swap)
        assert_same_ranking(ids[full[0][i]], full[1][i], ids[exact[0][i]], exact[1][i], cosine_tol(D))


def test_duplicate_keys_do_not_split_forever():
    """A list of identical keys cannot be split (2-means puts all on one side): it is left
    alone until it doubles again, and everything stays findable."""
    rng = np.random.default_rng(12)
    base = clustered(rng, 400)
    inv = (1.0 / np.linalg.norm(base, axis=1)).astype(np.float32)
    ivf = IVFIndex.build(base, inv, seed=0)
    dup = np.repeat(base[:1], 2000, axis=0)
    ivf.add(dup, np.repeat(inv[:1], 2000))
    _check_layout(ivf)
    j = int(ivf._where_list[400])
    assert (ivf._where_list[400:2400] == j).all()  # one list holds them all
    assert ivf._born[j] >= 1000  # the failed split recorded its size: no retry on every insert
    ids = np.arange(1, 2401)
    slots, _ = ivf.search(unit(base[:1]), 8, ids)
    assert set(ids[slots[0]].tolist()) <= {1} | set(range(401, 2401))


def test_a_small_auto_bank_switches_to_ivf_in_the_write_that_crosses(monkeypatch):
    """At most ``SYNC_SWITCH_MAX`` entries the switch is built in the crossing write (a few tens
    of ms), so back-to-back inserts cannot leave a growing bank on the exact scan meanwhile;
    later retrains stay in the background."""
    monkeypatch.setattr(bank_mod, "IVF_MIN_ENTRIES", 400)
    rng = np.random.default_rng(13)
    b = Bank(BankSchema("w", D, N, L, "fs", capacity=50_000, delta=-1, index="auto"))
    keys = clustered(rng, 1200)
    ids = insert(b, rng, keys[:300])
    assert b.index.kind == "exact"
    ids += insert(b, rng, keys[300:500])  # crosses 400
    assert b.index.kind == "ivf" and b._job is None and b.index.trained_on == 500
    ids += insert(b, rng, keys[500:1200])  # past 2x the build: a retrain, in the background
    assert b._job is not None or b.stats()["index"]["rebuilds"] >= 2
    assert b.wait_index(60)
    with b.lock:
        res = b.retrieve(unit(keys), 1, -1.0, time.time())
    assert [int(r.ids[0]) for r in res] == ids
