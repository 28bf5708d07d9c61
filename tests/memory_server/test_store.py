"""The durable store: persistence across restarts, the data-dir lock, usage flushing."""

import numpy as np
import pytest

from skillmemo.memory_server.local import LocalMemory
from skillmemo.memory_server.store import DataDirLocked
from skillmemo.protocol.schema import BankSchema, PruneCriteria, Provenance

D, N, L = 8, 3, 4


def gates(rng, b):
    return rng.dirichlet(np.ones(N), size=(b, L)).astype(np.float32)


def test_everything_reloads_after_restart(tmp_path):
    rng = np.random.default_rng(0)
    keys, vals = rng.normal(size=(30, D)), gates(rng, 30)
    with LocalMemory(tmp_path) as mem:
        mem.create_bank(BankSchema("a", D, N, L, "fs", capacity=25, delta=0.1))
        mem.create_bank(BankSchema("b", D, N, L, "fs2"))
        ids = mem.insert("a", keys, vals[:, :, :], [Provenance(f"r{i % 2}", "t", f"e{i}") for i in range(30)][:25], "fs") if False else None
        ids = mem.insert("a", keys[:25], vals[:25], [Provenance(f"r{i % 2}", "t", f"e{i}") for i in range(25)], "fs")
        ids += mem.insert("a", keys[25:], vals[25:], Provenance("r9"), "fs")  # prunes 5 to capacity
        mem.retrieve("a", keys[29], 1, "fs")
        mem.feedback("a", [ids[-1]], True)
        mem.delete("a", [ids[-2]])
        mem.prune("a", PruneCriteria(keep=20))
        before = {e.id: e for e in mem.entries("a", limit=100, with_arrays=True)}
        stats_before = mem.stats("a")
    with LocalMemory(tmp_path) as mem:
        assert [s.name for s in mem.list_banks()] == ["a", "b"]
        after = {e.id: e for e in mem.entries("a", limit=100, with_arrays=True)}
        assert after.keys() == before.keys()
        for i, e in before.items():
            a = after[i]
            assert a.provenance == e.provenance
            assert (a.uses, a.failures, a.successes, a.last_used) == (e.uses, e.failures, e.successes, e.last_used)
            np.testing.assert_array_equal(a.key, e.key)
            np.testing.assert_array_equal(a.value, e.value)
        st = mem.stats("a")
        for k in ("entries", "inserts", "retrievals", "reliable", "prunes", "robots"):
            assert st[k] == stats_before[k], k
        # ids keep growing: a deleted id is never reused
        new = mem.insert("a", keys[0], vals[0], Provenance(), "fs")
        assert new[0] > max(ids)
        [res] = mem.retrieve("a", keys[29], 1, "fs")
        assert res.ids.tolist() == [ids[-1]]


def test_second_owner_of_a_data_dir_fails_clearly(tmp_path):
    with LocalMemory(tmp_path):
        with pytest.raises(DataDirLocked, match="in use by another skillmemo-memd"):
            LocalMemory(tmp_path)
    LocalMemory(tmp_path).close()  # released on close


def test_group_commit_batches_concurrent_inserts(tmp_path):
    import threading

    rng = np.random.default_rng(1)
    with LocalMemory(tmp_path) as mem:
        mem.create_bank(BankSchema("a", D, N, L, "fs", capacity=10_000))
        keys, vals = rng.normal(size=(400, D)), gates(rng, 400)
        c0 = mem.store.commits
        out: list[int] = []
        lock = threading.Lock()

        def worker(lo):
            for i in range(lo, lo + 50):
                ids = mem.insert("a", keys[i], vals[i], Provenance(), "fs")
                with lock:
                    out.extend(ids)

        ts = [threading.Thread(target=worker, args=(k * 50,)) for k in range(8)]
        [t.start() for t in ts]
        [t.join() for t in ts]
        commits = mem.store.commits - c0
        assert len(set(out)) == 400
        assert commits < 400  # concurrent inserts shared transactions
    with LocalMemory(tmp_path) as mem:
        assert mem.stats("a")["entries"] == 400


def _damage(kind: str, f):
    b = bytearray(f.read_bytes())
    if kind == "truncated":
        b = b[: len(b) // 2]
    elif kind == "emptied":
        b = bytearray()
    elif kind == "garbled-header":
        b[0:16] = b"garbage garbage!"
    elif kind == "garbled-pages":  # b-tree pages overwritten with noise
        b[4096 * 3 : 4096 * 6] = np.random.default_rng(1).integers(0, 256, 4096 * 3, dtype=np.uint8).tobytes()
    f.write_bytes(bytes(b))


@pytest.mark.parametrize("kind", ["truncated", "emptied", "garbled-header", "garbled-pages"])
def test_corrupt_database_is_refused_at_start_never_served_empty(tmp_path, kind):
    import shutil
    import subprocess
    import sys

    from skillmemo.memory_server.store import DB_NAME, StoreCorrupt

    data = tmp_path / "d"
    rng = np.random.default_rng(0)
    with LocalMemory(data) as mem:
        mem.create_bank(BankSchema("a", 64, N, L, "fs", capacity=5000))
        mem.insert("a", rng.normal(size=(2000, 64)), gates(rng, 2000), Provenance("r"), "fs")
    shutil.copy(data / DB_NAME, tmp_path / "backup.sqlite")
    db = data / DB_NAME
    _damage(kind, db)
    damaged = db.read_bytes()
    p = subprocess.run([sys.executable, "-m", "skillmemo.memory_server.daemon", "--data", str(data), "--listen", "tcp/127.0.0.1:0"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert f"database {db}" in p.stderr and "restore it from a backup" in p.stderr and "ready" not in p.stderr
    assert db.read_bytes() == damaged  # refused, and nothing written over the evidence
    with pytest.raises(StoreCorrupt, match=str(db)):
        LocalMemory(data)
    shutil.copy(tmp_path / "backup.sqlite", db)  # restored: the directory was released, it opens again
    with LocalMemory(data) as mem:
        assert mem.stats("a")["entries"] == 2000


def test_a_new_data_dir_gets_a_complete_database_and_a_lost_one_is_noticed(tmp_path):
    from skillmemo.memory_server.store import DB_NAME, StoreCorrupt

    with LocalMemory(tmp_path / "d") as mem:
        mem.create_bank(BankSchema("a", D, N, L, "fs"))
        mem.insert("a", np.ones(D), gates(np.random.default_rng(0), 1)[0], Provenance(), "fs")
        wal = tmp_path / "d" / (DB_NAME + "-wal")
        assert wal.stat().st_size > 0
        (tmp_path / "d" / DB_NAME).rename(tmp_path / "lost.sqlite")  # the database vanishes under memd
        keep = wal.read_bytes()
    wal.write_bytes(keep)
    with pytest.raises(StoreCorrupt, match="is missing but skillmemo.sqlite-wal is there"):
        LocalMemory(tmp_path / "d")
    assert not (tmp_path / "d" / DB_NAME).exists()


def test_full_disk_refuses_inserts_keeps_serving_loses_nothing_and_recovers(tmp_path):
    """SQLite's max_page_count (SKILLMEMO_MAX_DB_PAGES) makes a full disk on demand."""
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.memory_server.store import MAX_PAGES_ENV
    from skillmemo.protocol.errors import ErrorCode, MemoryRejected

    d = 64
    rng = np.random.default_rng(0)
    m = MemdProcess(tmp_path / "m", env={MAX_PAGES_ENV: "100"}).start()  # 100 pages of 4 KB: ~1000 of these entries
    try:
        c = m.client(timeout=10)
        c.create_bank(BankSchema("a", d, N, L, "fs", capacity=100_000))
        sent: dict[int, np.ndarray] = {}
        refused = []
        for i in range(80):
            k = rng.normal(size=(20, d)).astype(np.float32)
            try:
                for eid, key in zip(c.insert("a", k, gates(rng, 20), Provenance("r", "t", f"e{i}"), "fs"), k):
                    sent[eid] = key
            except MemoryRejected as exc:
                assert exc.code == ErrorCode.STORAGE_FULL, exc
                refused.append(k)
        assert sent and refused, (len(sent), len(refused))  # it filled up, and refused cleanly
        st = c.stats("a")
        assert st["entries"] == st["inserts"] == len(sent)  # a refused insert changed nothing in RAM
        for k in refused[:5]:  # retrievals keep working, and never return a refused entry
            [res] = c.retrieve("a", k[0], 4, "fs")
            assert set(res.ids.tolist()) <= sent.keys()
        assert "storage full" in m.read_log()
        # space returns (an operator deletes entries): inserts succeed again, without a restart
        gone = sorted(sent)[: len(sent) // 2]
        assert c.delete("a", gone) == len(gone)
        for eid in gone:
            del sent[eid]
        k = rng.normal(size=(5, d)).astype(np.float32)
        for eid, key in zip(c.insert("a", k, gates(rng, 5), Provenance("r", "t", "after"), "fs"), k):
            sent[eid] = key
        m.kill()  # a crash: every acknowledged entry is there, byte for byte
        m.start()
        c = m.client(timeout=10)
        got = {e.id: e for e in c.entries("a", limit=10_000, with_arrays=True)}
        assert got.keys() == sent.keys()
        for eid, key in sent.items():
            np.testing.assert_array_equal(got[eid].key, key)
    finally:
        m.close()


def test_bad_max_pages_setting_is_refused(tmp_path, monkeypatch):
    from skillmemo.memory_server.store import MAX_PAGES_ENV

    monkeypatch.setenv(MAX_PAGES_ENV, "lots")
    with pytest.raises(ValueError, match="SKILLMEMO_MAX_DB_PAGES='lots' must be a positive number"):
        LocalMemory(tmp_path)
    monkeypatch.delenv(MAX_PAGES_ENV)
    LocalMemory(tmp_path).close()  # and the directory was released


def test_a_damaged_index_page_is_refused_by_quick_check_before_serving(tmp_path):
    """quick_check runs alongside the load (its own connection): a store whose primary-key index
    page is noise is still refused, with the check's message, and nothing is served."""
    import sqlite3

    from skillmemo.memory_server.store import DB_NAME, StoreCorrupt

    data = tmp_path / "d"
    rng = np.random.default_rng(0)
    with LocalMemory(data) as mem:
        mem.create_bank(BankSchema("a", 64, N, L, "fs", capacity=5000))
        mem.insert("a", rng.normal(size=(2000, 64)), gates(rng, 2000), Provenance("r"), "fs")
    db = data / DB_NAME
    con = sqlite3.connect(db)
    try:
        pages = [p for (p,) in con.execute("SELECT pageno FROM dbstat WHERE name LIKE 'sqlite_autoindex_entries%'")]
    except sqlite3.OperationalError:
        pytest.skip("this sqlite has no dbstat table")
    finally:
        con.close()
    page, size = pages[-1], 4096
    b = bytearray(db.read_bytes())
    b[(page - 1) * size : page * size] = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
    db.write_bytes(bytes(b))
    with pytest.raises(StoreCorrupt, match=f"database {db} is corrupt"):
        LocalMemory(data)
