"""The saved IVF index (<data>/index/<bank>.npz): a restart loads it and answers as before; a
stale, corrupt or foreign file is detected (reconciled or rebuilt, logged); kill -9 loses nothing."""

import logging
import shutil

import numpy as np
import pytest

from skillmemo.memory_server.index import ExactIndex, IVFIndex
from skillmemo.memory_server.index_file import IndexFileError, key_fingerprints, read_index_file, write_index_file
from skillmemo.memory_server.local import LocalMemory
from skillmemo.memory_server.process import MemdProcess
from skillmemo.protocol.schema import BankSchema, Provenance

from float_tol import assert_same_answers, cosine_tol  # noqa: E402

D, N, L = 16, 3, 4


def gates(rng, b):
    return rng.dirichlet(np.ones(N), size=(b, L)).astype(np.float32)  # (B, L, N)


def clustered(rng, m, c=30, d=D, noise=0.3):
    centres = rng.normal(size=(c, d)) * 3
    return (centres[rng.integers(0, c, m)] + noise * rng.normal(size=(m, d))).astype(np.float32)  # (m, d)


def schema(name="b", d=D):
    return BankSchema(name, d, N, L, "fs", capacity=100_000, delta=-1, index="ivf")


def fill(mem, rng, m, name="b", batch=500):
    keys, ids = clustered(rng, m), []
    for a in range(0, m, batch):
        ids += mem.insert(name, keys[a : a + batch], gates(rng, len(keys[a : a + batch])), Provenance(), "fs")
    return dict(zip(ids, keys))


def answers(mem, q, name="b"):
    """(ids (Q, 8), sims (Q, 8)) for a batch, and the first query alone (the single-query path)."""
    res = mem.retrieve(name, q, 8, "fs")
    [one] = mem.retrieve(name, q[0], 8, "fs")
    return np.stack([r.ids for r in res]), np.stack([r.similarities for r in res]), one.ids, one.similarities


def assert_same(a, b):
    """The same answers up to float32 rounding: a restored index holds the same keys, but its
    lists may be laid out in another order, so BLAS sums the dot products in another order
    (observed: 16 of 512 similarities 1 ulp apart, 1.19e-07, on an AMD EPYC).  Ids must agree
    except where two similarities are within that rounding of each other."""
    assert_same_answers(a, b, cosine_tol(D))


def assert_finds_itself(mem, stored, name="b"):
    ids = np.array(list(stored))
    keys = np.stack(list(stored.values()))
    for a in range(0, len(ids), 200):
        res = mem.retrieve(name, keys[a : a + 200], 1, "fs")
        assert [int(r.ids[0]) for r in res] == ids[a : a + 200].tolist()


def test_restart_loads_the_saved_index_and_answers_the_same(tmp_path):
    rng = np.random.default_rng(0)
    with LocalMemory(tmp_path) as mem:
        mem.create_bank(schema())
        stored = fill(mem, rng, 3000)
        gone = list(stored)[100:300]
        mem.delete("b", gone)
        for i in gone:
            del stored[i]
        b = mem.bank("b")
        assert b.wait_index(30)
        q = clustered(rng, 64)
        before = answers(mem, q)
        cent = b.index.q.centroids.copy()
        nlist = b.index.nlist
    path = tmp_path / "index" / "b.npz"
    arrays, meta = read_index_file(path, {"bank": "b"})
    assert meta["entries"] == 2800 and meta["nlist"] == nlist and set(arrays["ids"].tolist()) == set(stored)
    with LocalMemory(tmp_path) as mem:
        info = mem.stats("b")["index"]
        assert info["origin"] == "loaded" and info["loaded"] == {"kept": 2800, "added": 0, "changed": 0, "dropped": 0}
        np.testing.assert_array_equal(mem.bank("b").index.q.centroids, cent)
        assert_same(answers(mem, q), before)
        assert_finds_itself(mem, stored)
        saves = mem.store.index_saves
    assert saves == 0  # closed again unchanged: the file was current


def test_entries_stored_after_the_save_are_assigned_on_load(tmp_path, caplog):
    """A crash after inserts and deletes were committed but before the index was saved again:
    the old file is reconciled with the stored entries (nothing rebuilt), answers unchanged."""
    rng = np.random.default_rng(1)
    with LocalMemory(tmp_path) as mem:
        mem.create_bank(schema())
        stored = fill(mem, rng, 2500)
        assert mem.bank("b").wait_index(30)
    path = tmp_path / "index" / "b.npz"
    shutil.copy(path, tmp_path / "old.npz")
    with LocalMemory(tmp_path) as mem:
        stored.update(fill(mem, rng, 400))
        gone = list(stored)[:200]
        mem.delete("b", gone)
        for i in gone:
            del stored[i]
        q = clustered(rng, 64)
        before = answers(mem, q)
    shutil.copy(tmp_path / "old.npz", path)  # the file as it was before those changes
    caplog.set_level(logging.INFO, "skillmemo")
    with LocalMemory(tmp_path) as mem:
        info = mem.stats("b")["index"]
        assert info["origin"] == "loaded"
        assert info["loaded"] == {"kept": 2300, "added": 400, "changed": 0, "dropped": 200}
        assert info["entries"] == mem.bank("b").n == 2700
        assert "index loaded" in caplog.text
        assert_same(answers(mem, q), before)
        assert_finds_itself(mem, stored)
    _, meta = read_index_file(path, {})
    assert meta["entries"] == 2700  # saved again, reconciled


def _corrupt(tmp_path, how):
    path = tmp_path / "index" / "b.npz"
    raw = path.read_bytes()
    if how == "truncated":
        path.write_bytes(raw[: len(raw) // 2])
    elif how == "flipped":
        i = len(raw) // 2
        path.write_bytes(raw[:i] + bytes([raw[i] ^ 0x40]) + raw[i + 1 :])
    elif how == "garbage":
        path.write_bytes(b"not an index" * 100)
    elif how == "empty":
        path.write_bytes(b"")
    elif how in ("other-schema", "other-bank"):
        other = tmp_path.parent / f"{tmp_path.name}-other"
        with LocalMemory(other) as mem:  # a bank saved elsewhere: another key_dim, or another name
            mem.create_bank(schema("b", d=D) if how == "other-bank" else schema("b", d=D + 2))
            if how == "other-bank":
                mem.create_bank(schema("c"))
                fill(mem, np.random.default_rng(5), 2000, name="c")
                mem.bank("c").wait_index(30)
                src = other / "index" / "c.npz"
            else:
                mem.insert("b", np.random.default_rng(5).normal(size=(300, D + 2)), gates(np.random.default_rng(5), 300),
                           Provenance(), "fs")
                mem.bank("b").wait_index(30)
                src = other / "index" / "b.npz"
        shutil.copy(src, path)


@pytest.mark.parametrize("how", ["truncated", "flipped", "garbage", "empty", "other-schema", "other-bank"])
def test_a_corrupt_or_foreign_index_file_is_logged_and_rebuilt(tmp_path, caplog, how):
    rng = np.random.default_rng(2)
    with LocalMemory(tmp_path) as mem:
        mem.create_bank(schema())
        stored = fill(mem, rng, 2000)
        assert mem.bank("b").wait_index(30)
    _corrupt(tmp_path, how)
    path = tmp_path / "index" / "b.npz"
    with pytest.raises(IndexFileError):
        read_index_file(path, {"bank": "b", "schema": schema().to_wire()})
    caplog.set_level(logging.INFO, "skillmemo")
    with LocalMemory(tmp_path) as mem:
        assert "saved index not used, building a new one" in caplog.text
        assert mem.stats("b")["index"]["origin"] == "built"
        assert_finds_itself(mem, stored)
    arrays, meta = read_index_file(path, {"bank": "b", "schema": schema().to_wire()})  # written anew
    assert set(arrays["ids"].tolist()) == set(stored)


def test_restore_reassigns_changed_keys_and_refuses_a_stale_file():
    """Ids reused with other keys (a database restored from a backup, or an index saved with an
    insert whose commit never happened) are detected by the key fingerprints."""
    rng = np.random.default_rng(3)
    keys = clustered(rng, 3000)
    inv = 1.0 / np.linalg.norm(keys, axis=1)
    ids = np.arange(1, 3001)
    arrays, meta = IVFIndex.build(keys, inv, seed=0).capture(ids)()
    keys2 = keys.copy()
    keys2[:50] = clustered(rng, 50)  # ids 1..50 now hold other keys
    inv2 = 1.0 / np.linalg.norm(keys2, axis=1)
    order = rng.permutation(3000)  # the bank's slots need not be in id order
    idx = IVFIndex.restore(arrays, meta, keys2[order], inv2[order], ids[order])
    assert idx.loaded == {"kept": 2950, "added": 0, "changed": 50, "dropped": 0}
    ex = ExactIndex(D)
    ex.add(keys2[order], inv2[order])
    q = keys2[:50] / np.linalg.norm(keys2[:50], axis=1, keepdims=True)  # (50, d) the changed keys
    assert (ids[order][idx.search(q, 1, ids[order])[0][:, 0]] == np.arange(1, 51)).all()
    assert (idx.search(q, 1, ids[order])[0] == ex.search(q, 1, ids[order])[0]).all()
    other = clustered(rng, 3000)  # none of the saved keys: stale, the caller builds anew
    with pytest.raises(IndexFileError, match="stale"):
        IVFIndex.restore(arrays, meta, other, 1.0 / np.linalg.norm(other, axis=1), ids)
    assert key_fingerprints(keys[:3]).tolist() == key_fingerprints(keys[:3].copy()).tolist()
    assert (key_fingerprints(keys2[:50]) != key_fingerprints(keys[:50])).all()


def test_write_is_atomic_and_read_checks_the_arrays(tmp_path):
    rng = np.random.default_rng(4)
    keys = clustered(rng, 500)
    arrays, meta = IVFIndex.build(keys, 1.0 / np.linalg.norm(keys, axis=1)).capture(np.arange(500) + 1)()
    path = tmp_path / "x.npz"
    write_index_file(path, arrays, meta)
    assert not (tmp_path / "x.npz.tmp").exists()
    got, m = read_index_file(path, {"d": D})
    assert m["entries"] == 500 and (got["ids"] == arrays["ids"]).all()
    with pytest.raises(IndexFileError, match="saved for d=16, the bank has d=17"):
        read_index_file(path, {"d": 17})
    bad = dict(arrays, counts=arrays["counts"][:-1])  # a consistent checksum over arrays that do not fit
    write_index_file(path, bad, meta)
    with pytest.raises(IndexFileError, match="do not fit together"):
        read_index_file(path, {})
    with pytest.raises(IndexFileError, match="does not exist"):
        read_index_file(tmp_path / "missing.npz", {})


def test_kill_9_after_inserts_loses_nothing_acked_and_answers_correctly(tmp_path):
    rng = np.random.default_rng(5)
    memd = MemdProcess(tmp_path / "memd")
    try:
        memd.start()
        mem = memd.client(timeout=20)
        mem.create_bank(schema())
        stored = fill(mem, rng, 1500)
        memd.stop()  # clean: the index is saved
        assert (tmp_path / "memd" / "index" / "b.npz").exists()
        memd.start()
        mem = memd.client(timeout=20)
        stored.update(fill(mem, rng, 300, batch=100))  # acked, then a crash before any index save
        memd.kill()
        memd.start()
        mem = memd.client(timeout=20)
        st = mem.stats("b")
        assert st["entries"] == 1800
        assert st["index"]["origin"] == "loaded" and st["index"]["loaded"]["added"] == 300
        assert_finds_itself(mem, stored)
        for i, k in list(stored.items())[::97]:
            np.testing.assert_array_equal(mem.entry("b", i).key, k)
    finally:
        memd.close()


def test_an_index_grown_by_splits_saves_and_restores_the_same(tmp_path):
    """Lists split since the build (new centroids appended, the last top range widened) are
    saved and restored like built ones: the same lists, centroids and answers; and a capture
    taken before further splits still writes the index as it was when captured."""
    rng = np.random.default_rng(9)
    keys = clustered(rng, 6000) * rng.uniform(0.5, 3, size=(6000, 1)).astype(np.float32)
    inv = (1.0 / np.linalg.norm(keys, axis=1)).astype(np.float32)
    ids = np.arange(1, 6001) * 3
    idx = IVFIndex.build(keys[:200], inv[:200], seed=0)
    idx.add(keys[200:4000], inv[200:4000])
    assert idx.splits > 0
    grab = idx.capture(ids[:4000])  # with the lock, cheap; its rows are read below
    cent, nlist = idx.q.centroids.copy(), idx.nlist
    idx.add(keys[4000:], inv[4000:])  # more splits before the saver reads the capture
    assert idx.nlist > nlist
    path = tmp_path / "b.npz"
    write_index_file(path, *grab())
    arrays, meta = read_index_file(path, {})
    assert meta["nlist"] == nlist and meta["entries"] == 4000
    np.testing.assert_array_equal(arrays["centroids"], cent)
    back = IVFIndex.restore(arrays, meta, keys[:4000], inv[:4000], ids[:4000])
    assert back.loaded == {"kept": 4000, "added": 0, "changed": 0, "dropped": 0} and back.nlist == nlist
    saved_list = np.repeat(np.arange(nlist), arrays["counts"])  # (4000,) list of each saved id
    np.testing.assert_array_equal(back._where_list[arrays["ids"] // 3 - 1], saved_list)  # each key in its saved list
    q = clustered(rng, 64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    both = IVFIndex.restore(arrays, meta, keys, inv, ids)  # 2,000 entries newer than the file
    assert both.loaded["added"] == 2000
    both.nprobe = idx.nprobe = 10_000  # every list: both exact
    sa, sb = both.search(q, 8, ids), idx.search(q, 8, ids)
    assert_same((ids[sa[0]], sa[1], ids[sa[0][0]], sa[1][0]), (ids[sb[0]], sb[1], ids[sb[0][0]], sb[1][0]))
