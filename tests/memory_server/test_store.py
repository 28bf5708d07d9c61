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
