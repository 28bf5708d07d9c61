"""No entry is visible before its commit: a retrieval never shows an id a crash could take back.

The store's writer is held (``Store.hold_commits``, its documented fault injection: a disk that
stalls on demand), so an insert stays in flight for as long as the test looks; the test waits
for it with generous timeouts only, never for a time.  The kill -9 version of the same promise
is the crasher drill (bench/chaos/crasher.py: ids shown, then gone or renamed after a crash).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from skillmemo.memory_server.bank import Bank
from skillmemo.memory_server.local import LocalMemory
from skillmemo.protocol.errors import ErrorCode, MemoryRejected
from skillmemo.protocol.schema import BankSchema, Provenance

D, N, L = 6, 3, 4
SCHEMA = BankSchema("b", D, N, L, "fs", capacity=4, delta=0.0)


def _entry(seed: int):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(1, D)).astype(np.float32),  # (1, d)
            rng.dirichlet(np.ones(N), size=(1, L)).astype(np.float32))  # (1, L, N)


def _wait_until(cond, what: str, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > t_end:
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(0.005)


def test_a_planned_insert_is_invisible_until_published():
    b = Bank(SCHEMA)
    k, v = _entry(0)
    with b.lock:
        ids, op = b.plan_insert(*b.validate_insert(k, v, Provenance("r"), "fs"), now=1.0, publish=False)
        q = b.validate_queries(k, 1, "fs", None)[0]
        [r] = b.retrieve(q, 1, 0.0, 2.0)
        assert r.ids.tolist() == [] and not r.reliable
        with pytest.raises(MemoryRejected) as ei:
            b.info(ids[0], False)
        assert ei.value.code is ErrorCode.NOT_FOUND
        assert b.feedback(ids, True) == 0 and b.record_usage(ids, [], 2.0) == 0 and b.apply_delete(ids)[0] == 0
        st = b.stats()
        assert st["entries"] == 0 and st["in_flight"] == 1 and st["inserts"] == 0 and b.list_ids(0, 10) == []
        b.publish_insert(op.insert)
        [r] = b.retrieve(q, 1, 0.0, 3.0)
        assert r.ids.tolist() == ids and r.reliable
        st = b.stats()
        assert st["entries"] == 1 and st["in_flight"] == 0 and st["inserts"] == 1
        b.publish_insert(op.insert)  # idempotent
        assert b.stats()["entries"] == 1


def test_in_flight_entries_count_against_capacity_and_a_discarded_one_never_shows():
    b = Bank(SCHEMA)  # capacity 4
    with b.lock:
        ops = []
        for s in range(4):
            ops.append(b.plan_insert(*b.validate_insert(*_entry(s), Provenance("r"), "fs"), now=1.0 + s, publish=False)[1])
        for op in ops[:3]:
            b.publish_insert(op.insert)
        b.discard_insert(ops[3].insert)
        b.publish_insert(ops[3].insert)  # a discarded insert is not published afterwards
        assert b.n == 3 and b.in_flight == 0
        assert ops[3].insert.ids[0] not in b.list_ids(0, 10)
        # 3 visible + 1 in flight fill the bank: the next insert prunes a visible entry first
        _, pending = b.plan_insert(*b.validate_insert(*_entry(9), Provenance("r"), "fs"), now=10.0, publish=False)
        _, op = b.plan_insert(*b.validate_insert(*_entry(10), Provenance("r"), "fs"), now=11.0, publish=False)
        assert op.deletes and b.n + b.in_flight <= SCHEMA.capacity


def test_an_insert_in_flight_is_not_retrievable_until_its_commit(tmp_path):
    mem = LocalMemory(tmp_path / "data", flush_interval_s=0.05)
    try:
        mem.create_bank(SCHEMA)
        k0, v0 = _entry(0)
        [first] = mem.insert("b", k0, v0, Provenance("r"), "fs")
        k, v = _entry(1)
        mem.store.hold_commits()
        out: dict = {}
        t = threading.Thread(target=lambda: out.setdefault("ids", mem.insert("b", k, v, Provenance("r", "t", "late"), "fs")))
        try:
            t.start()
            _wait_until(lambda: mem.stats("b")["in_flight"] == 1, "the insert is planned")
            # planned, its id given, not committed: nothing shows it
            [r] = mem.retrieve("b", k, 2, "fs", delta=-1.0)
            assert r.ids.tolist() == [first]
            assert [e.id for e in mem.entries("b")] == [first]
            with pytest.raises(MemoryRejected) as ei:
                mem.entry("b", first + 1)
            assert ei.value.code is ErrorCode.NOT_FOUND
            assert mem.feedback("b", [first + 1], True) == 0 and mem.delete("b", [first + 1]) == 0
            st = mem.stats("b")
            assert st["entries"] == 1 and st["inserts"] == 1 and "ids" not in out
        finally:
            mem.store.release_commits()
            t.join(60)
        assert out["ids"] == [first + 1]
        [r] = mem.retrieve("b", k, 1, "fs")
        assert r.ids.tolist() == out["ids"]
        assert mem.entry("b", out["ids"][0]).provenance.episode == "late"
        assert mem.stats("b")["in_flight"] == 0
    finally:
        mem.close()


def test_a_refused_commit_never_shows_its_entries(tmp_path, monkeypatch):
    """A full disk refuses the insert (``storage_full``): its entries were never visible, the
    bank is as before, and the next insert that fits gets through."""
    monkeypatch.setenv("SKILLMEMO_MAX_DB_PAGES", "40")
    mem = LocalMemory(tmp_path / "data")
    try:
        mem.create_bank(BankSchema("big", 64, 4, 64, "fs", capacity=10_000))
        rng = np.random.default_rng(0)
        refused = None
        for i in range(200):
            k = rng.normal(size=(20, 64)).astype(np.float32)  # (20, d), ~20 KB of values per insert
            v = rng.dirichlet(np.ones(4), size=(20, 64)).astype(np.float32)  # (20, L, N)
            try:
                mem.insert("big", k, v, Provenance("r"), "fs")
            except MemoryRejected as exc:
                assert exc.code is ErrorCode.STORAGE_FULL
                refused = k
                break
        assert refused is not None, "the capped database never filled"
        n = mem.stats("big")["entries"]
        [r] = mem.retrieve("big", refused[0], 1, "fs", delta=-1.0)
        assert r.similarities[0] < 0.999  # the refused entry was never searchable
        assert mem.stats("big")["in_flight"] == 0 and mem.stats("big")["entries"] == n
    finally:
        mem.close()


def test_through_memd_an_insert_is_not_retrievable_before_it_is_acknowledged(tmp_path):
    """The same through a real memd and MemoryClients: the commit is held from outside
    (``SKILLMEMO_HOLD_COMMITS``: commits wait while the file exists)."""
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.memory_server.store import HOLD_ENV

    hold = tmp_path / "HOLD"
    with MemdProcess(tmp_path / "memd", env={HOLD_ENV: str(hold)}).start() as memd:
        writer, reader = memd.client(timeout=60), memd.client(timeout=10)
        writer.create_bank(SCHEMA)
        k0, v0 = _entry(0)
        [first] = writer.insert("b", k0, v0, Provenance("r"), "fs")
        k, v = _entry(1)
        hold.touch()
        out: dict = {}
        t = threading.Thread(target=lambda: out.setdefault("ids", writer.insert("b", k, v, Provenance("r"), "fs")))
        try:
            t.start()
            _wait_until(lambda: reader.stats("b")["in_flight"] == 1, "memd planned the insert")
            [r] = reader.retrieve("b", k, 2, "fs", delta=-1.0)
            assert r.ids.tolist() == [first] and "ids" not in out
            assert [e.id for e in reader.entries("b")] == [first]
        finally:
            hold.unlink()
            t.join(60)
        [r] = reader.retrieve("b", k, 1, "fs")
        assert out["ids"] == [first + 1] and r.ids.tolist() == out["ids"]


def test_a_stalled_commit_delays_no_request_queued_behind_its_insert(tmp_path):
    """memd merges the requests queued behind one into a worker's batch; a write in it waits for
    its commit, so nothing may be merged after a write, and its retrievals run first.  memd is
    frozen while an insert and then retrievals and stats are sent, so that they are queued
    together when it resumes; the commit stays held until every other answer is in."""
    from concurrent.futures import ThreadPoolExecutor

    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.memory_server.store import HOLD_ENV

    hold = tmp_path / "HOLD"
    with MemdProcess(tmp_path / "memd", env={HOLD_ENV: str(hold)}, extra_args=("--workers", "2")).start() as memd:
        writer = memd.client(timeout=120)
        readers = [memd.client(timeout=30) for _ in range(6)]
        writer.create_bank(SCHEMA)
        k0, v0 = _entry(0)
        [first] = writer.insert("b", k0, v0, Provenance("r"), "fs")
        for r in readers:
            r.stats("b")  # connected
        hold.touch()
        with ThreadPoolExecutor(8) as pool:
            try:
                memd.freeze()
                ins = pool.submit(writer.insert, "b", *_entry(1), Provenance("r"), "fs")
                time.sleep(0.2)  # (not a bound: only makes it likely that the insert is queued first)
                calls = [pool.submit(r.stats, "b") if i % 2 else pool.submit(r.retrieve, "b", k0, 1, "fs")
                         for i, r in enumerate(readers)]
                time.sleep(0.2)
                memd.thaw()
                answers = [c.result(60) for c in calls]  # answered while the insert's commit is held
                assert not ins.done()
            finally:
                hold.unlink(missing_ok=True)
                memd.thaw()
            assert ins.result(60) == [first + 1]
        for i, a in enumerate(answers):
            if i % 2:
                assert a["entries"] == 1
            else:
                assert a[0].ids.tolist() == [first]
