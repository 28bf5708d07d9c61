"""Exactly-once inserts: a request id stored with the entries, in the same transaction.

In-process (LocalMemory with and without a store) and through a real memd: the same id again is
answered with the original ids and stores nothing, across a restart too; the same id with other
content is refused; the remembered ids are bounded per bank; and the client's own re-send (what
made every duplicate of the crash drills) carries the id of the first send.
"""

import dataclasses
import sqlite3
import threading

import numpy as np
import pytest

from skillmemo.memory_server.local import LocalMemory
from skillmemo.memory_server.process import MemdProcess
from skillmemo.protocol import codec, keys, limits
from skillmemo.protocol.errors import ErrorCode, MemoryRejected
from skillmemo.protocol.schema import BankSchema, Provenance

D, N, L = 16, 4, 5


def _batch(seed, b=3):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(b, D)).astype(np.float32),  # (B, d)
            rng.dirichlet(np.ones(N), size=(b, L)).astype(np.float32))  # (B, L, N)


def _mem(tmp_path, durable, **kw):
    mem = LocalMemory(tmp_path / "data", **kw) if durable else LocalMemory(**kw)
    mem.create_bank(BankSchema("b", D, N, L, "fs", capacity=10_000), exist_ok=True)
    return mem


@pytest.mark.parametrize("durable", [False, True])
def test_same_request_id_is_answered_with_the_original_ids(tmp_path, durable):
    mem = _mem(tmp_path, durable)
    k, v = _batch(0)
    ids = mem.insert("b", k, v, Provenance("r", "t", "e"), "fs", request_id="req-1")
    assert mem.insert("b", k, v, Provenance("r", "t", "e"), "fs", request_id="req-1") == ids
    assert mem.insert("b", k.copy(), v.copy(), Provenance("r", "t", "e"), "fs", request_id="req-1") == ids  # same content
    st = mem.stats("b")
    assert st["entries"] == 3 and st["inserts"] == 3
    assert st["request_ids"] == {"kept": 1, "replayed": 2}
    # without an id every call is its own insert
    assert mem.insert("b", k, v, Provenance("r", "t", "e"), "fs") != mem.insert("b", k, v, Provenance("r", "t", "e"), "fs")
    assert mem.stats("b")["entries"] == 9
    mem.close()


@pytest.mark.parametrize("durable", [False, True])
def test_request_id_reused_with_other_content_is_refused_and_changes_nothing(tmp_path, durable):
    mem = _mem(tmp_path, durable)
    k, v = _batch(0)
    ids = mem.insert("b", k, v, Provenance("r", "t", "e", 1e9), "fs", request_id="req-1")
    before = mem.stats("b")
    for kk, vv, prov in ((k + 1, v, Provenance("r", "t", "e", 1e9)),  # other keys
                         (k, v[:, ::-1].copy(), Provenance("r", "t", "e", 1e9)),  # other values
                         (k, v, Provenance("r", "t", "other-episode", 1e9)),  # other provenance
                         (k[:2], v[:2], Provenance("r", "t", "e", 1e9))):  # fewer entries
        with pytest.raises(MemoryRejected) as ei:
            mem.insert("b", kk, vv, prov, "fs", request_id="req-1")
        assert ei.value.code is ErrorCode.REQUEST_ID_REUSED
        assert "request_id='req-1'" in ei.value.message and f"ids {ids[0]}..{ids[-1]}" in ei.value.message
    after = mem.stats("b")
    assert after["entries"] == before["entries"] and after["inserts"] == before["inserts"]
    assert after["request_ids"]["replayed"] == 0
    mem.close()


@pytest.mark.parametrize("bad", ["", "x" * (limits.MAX_REQUEST_ID_LEN + 1), "has space", "slash/no", 7, b"bytes", True, ["a"]])
def test_bad_request_id_is_refused_by_name_and_changes_nothing(bad):
    mem = LocalMemory()
    mem.create_bank(BankSchema("b", D, N, L, "fs"))
    k, v = _batch(0)
    with pytest.raises(MemoryRejected) as ei:
        mem.insert("b", k, v, Provenance(), "fs", request_id=bad)
    assert ei.value.code is ErrorCode.BAD_REQUEST and f"request_id={bad!r}" in ei.value.message
    assert mem.stats("b")["entries"] == 0


def test_request_ids_survive_a_restart_and_are_written_with_the_entries(tmp_path):
    mem = _mem(tmp_path, True)
    k, v = _batch(0)
    ids = mem.insert("b", k, v, Provenance("r"), "fs", request_id="before-restart")
    mem.close()
    db = sqlite3.connect(tmp_path / "data" / "skillmemo.sqlite")
    assert db.execute("SELECT request_id, first_id, count FROM requests").fetchall() == [("before-restart", ids[0], 3)]
    db.close()
    mem = _mem(tmp_path, True)
    assert mem.insert("b", k, v, Provenance("r"), "fs", request_id="before-restart") == ids
    assert mem.stats("b")["entries"] == 3
    with pytest.raises(MemoryRejected) as ei:
        mem.insert("b", k * 2, v, Provenance("r"), "fs", request_id="before-restart")
    assert ei.value.code is ErrorCode.REQUEST_ID_REUSED
    mem.close()


def test_the_window_of_remembered_ids_is_bounded_in_ram_and_on_disk(tmp_path):
    mem = _mem(tmp_path, True, request_id_window=5)
    k, v = _batch(0, b=1)
    first = {f"r{i}": mem.insert("b", k, v, Provenance(), "fs", request_id=f"r{i}") for i in range(8)}
    assert mem.stats("b")["request_ids"]["kept"] == 5
    mem.close()
    db = sqlite3.connect(tmp_path / "data" / "skillmemo.sqlite")
    assert sorted(r for (r,) in db.execute("SELECT request_id FROM requests")) == [f"r{i}" for i in range(3, 8)]
    db.close()
    mem = _mem(tmp_path, True, request_id_window=5)
    assert mem.insert("b", k, v, Provenance(), "fs", request_id="r7") == first["r7"]  # still remembered
    assert mem.insert("b", k, v, Provenance(), "fs", request_id="r0") != first["r0"]  # forgotten: a new insert
    assert mem.stats("b")["entries"] == 9
    mem.close()


def test_concurrent_duplicates_store_once(tmp_path):
    mem = _mem(tmp_path, True)
    k, v = _batch(1, b=20)
    got, errors = [], []

    def go():
        try:
            got.append(mem.insert("b", k, v, Provenance("r"), "fs", request_id="same"))
        except Exception as exc:  # collected and failed on below
            errors.append(exc)

    threads = [threading.Thread(target=go) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(got) == 8 and all(g == got[0] for g in got)
    assert mem.stats("b")["entries"] == 20
    mem.close()


def test_a_refused_insert_does_not_burn_its_request_id(tmp_path):
    """storage_full: nothing written, so the same id may be retried once there is room."""
    with MemdProcess(tmp_path / "full", env={"SKILLMEMO_MAX_DB_PAGES": "40"}).start() as memd:
        c = memd.client()
        c.create_bank(BankSchema("b", 256, N, L, "fs", capacity=100_000))
        rng = np.random.default_rng(0)
        refused = None
        for i in range(200):
            k = rng.normal(size=(20, 256)).astype(np.float32)
            v = rng.dirichlet(np.ones(N), size=(20, L)).astype(np.float32)
            try:
                c.insert("b", k, v, Provenance(), "fs", request_id=f"fill-{i}")
            except MemoryRejected as exc:
                assert exc.code is ErrorCode.STORAGE_FULL
                refused = (f"fill-{i}", k, v)
                break
        assert refused is not None, "the capped database never filled"
        rid, k, v = refused
        with pytest.raises(MemoryRejected) as ei:  # the same id again: refused again, not "replayed"
            c.insert("b", k, v, Provenance(), "fs", request_id=rid)
        assert ei.value.code is ErrorCode.STORAGE_FULL
        c.delete("b", list(range(1, 101)))  # room again
        ids = c.insert("b", k, v, Provenance(), "fs", request_id=rid)
        assert len(ids) == 20 and c.insert("b", k, v, Provenance(), "fs", request_id=rid) == ids


def test_memd_answers_a_resent_insert_with_the_original_ids(memd):
    """The exact bytes sent twice (what MemoryClient does when a query ends without a reply)."""
    c = memd.client()
    c.create_bank(BankSchema("b", D, N, L, "fs"))
    k, v = _batch(3)
    payload = codec.encode({"keys": k, "values": v, "prov": dataclasses.asdict(Provenance("r")), "feature_space": "fs",
                            "request_id": "wire-1", "deadline_ms": 5000.0})
    answers = []
    for _ in range(3):
        [reply] = list(c.session.get(keys.bank_key("b", "insert"), payload=payload, timeout=5))
        answers.append(codec.decode(reply.ok.payload.to_bytes())["ids"].tolist())
    assert answers[0] == answers[1] == answers[2] and len(answers[0]) == 3
    st = c.stats("b")
    assert st["entries"] == 3 and st["request_ids"] == {"kept": 1, "replayed": 2}


def test_client_retry_with_its_request_id_after_a_crash_stores_once(memd):
    c = memd.client(timeout=5)
    c.create_bank(BankSchema("b", D, N, L, "fs"))
    k, v = _batch(4)
    ids = c.insert("b", k, v, Provenance("r"), "fs", request_id="robot1-ep7-seg3")
    memd.kill()  # acknowledged, then a crash: the robot did not see the reply and retries
    memd.start()
    c = memd.client(timeout=5)
    assert c.insert("b", k, v, Provenance("r"), "fs", request_id="robot1-ep7-seg3") == ids
    assert c.stats("b")["entries"] == 3
    with pytest.raises(MemoryRejected) as ei:
        c.insert("b", k, v, Provenance("r"), "fs", request_id="bad id")
    assert ei.value.code is ErrorCode.BAD_REQUEST and "request_id='bad id'" in ei.value.message
