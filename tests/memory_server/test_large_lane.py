"""The large-request lane's byte cap: admitted up to the cap, refused ``busy`` beyond it (the client
raises MemoryBusy, a MemoryRejected), nothing changed by a refused request, the lane's bytes back to
0 once the flood is over.  The RSS bound itself is measured by bench/chaos/flood.py."""

import threading
import time

import numpy as np
import pytest

from skillmemo.memory_server.process import MemdProcess
from skillmemo.memory_server.service import ByteBudget
from skillmemo.protocol import wire
from skillmemo.protocol.errors import ErrorCode, MemoryBusy, MemoryRejected
from skillmemo.protocol.schema import BankSchema, Provenance


def test_budget_admits_up_to_its_cap_and_one_request_into_an_empty_lane():
    b = ByteBudget(100)
    assert b.admit(60) and b.admit(40) and not b.admit(1)
    b.release(60)
    assert b.admit(60) and b.held == 100
    b.release(100)
    assert b.held == 0 and b.admit(500) and not b.admit(1)  # one oversized request alone is served
    b.release(500)
    assert b.held == 0
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="large_lane_bytes"):
            ByteBudget(bad)


def test_busy_travels_as_a_typed_error():
    err = wire.decode_error(wire.encode_error(MemoryRejected(ErrorCode.BUSY, "large-request lane full")))
    assert isinstance(err, MemoryBusy) and isinstance(err, MemoryRejected) and err.code is ErrorCode.BUSY
    other = wire.decode_error(wire.encode_error(MemoryRejected(ErrorCode.EXPIRED, "")))
    assert type(other) is MemoryRejected and other.code is ErrorCode.EXPIRED


@pytest.mark.slow
def test_a_flood_of_large_inserts_is_served_or_refused_busy_and_busy_ones_store_nothing(tmp_path):
    d, n_rows = 1024, 600  # (600, 1024) float32 keys: a 2.4 MB payload each, over the 1 MB large threshold
    with MemdProcess(tmp_path / "m", extra_args=("--large-lane-mb", "4")).start() as memd:
        c = memd.client(timeout=120)
        c.create_bank(BankSchema("w", d, 2, 2, "fs", capacity=100_000))
        rng = np.random.default_rng(0)
        outcomes, ids = [], []
        lock = threading.Lock()

        def one(i, cl):
            k = rng.normal(size=(n_rows, d)).astype(np.float32)
            v = np.full((n_rows, 2, 2), 0.5, np.float32)
            try:
                got = cl.insert("w", k, v, Provenance(f"r{i}"), "fs", request_id=f"flood-{i}", timeout=120)
                out = "ok"
            except MemoryBusy:
                got, out = [], "busy"
            with lock:
                outcomes.append(out)
                ids.extend(got)

        clients = [memd.client(timeout=120) for _ in range(4)]
        threads = [threading.Thread(target=one, args=(i, clients[i % 4])) for i in range(24)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(300)
        assert len(outcomes) == 24 and set(outcomes) <= {"ok", "busy"}  # never unavailable, never another error
        assert outcomes.count("ok") >= 1
        st = c.server_stats()
        assert st["banks"]["w"]["entries"] == len(ids) == n_rows * outcomes.count("ok")  # a busy one stored nothing
        # the lane gives a request's bytes back after its reply is sent and its payload dropped, so
        # the last reply can reach us first (seen under load): wait for the lane to drain; a leak
        # never drains (the deadline guards against hanging, it measures nothing).  The counters
        # are another matter: memd counts a request before its reply, so they are exact here.
        deadline = time.monotonic() + 120
        while st["server"]["large_lane_bytes"] != 0 and time.monotonic() < deadline:
            time.sleep(0.05)
            st = c.server_stats()
        srv = st["server"]
        assert srv["large_lane_bytes"] == 0 and srv["large_lane_cap"] == 4 << 20
        assert srv["rejected"].get("busy", 0) == outcomes.count("busy")
        [r] = c.retrieve("w", rng.normal(size=d), 1, "fs")  # still serving
        assert len(r.ids) == 1


@pytest.mark.slow
def test_a_small_retrieval_behind_a_large_one_is_answered_first(tmp_path):
    """Ordering, not time: a 1024-query retrieval served in 32 search steps by the large lane, and a
    small one sent while it is in service; the small one must come back before the large one does
    (the large lane lets small work go first between its steps)."""
    d, m = 32, 16_384  # 1024 x 16,384 x 32 multiply-adds: 32 steps of SEARCH_CHUNK_WORK
    with MemdProcess(tmp_path / "m").start() as memd:
        c = memd.client(timeout=120)
        c.create_bank(BankSchema("b", d, 2, 2, "fs", capacity=m))
        rng = np.random.default_rng(0)
        c.insert("b", rng.normal(size=(m, d)), np.full((m, 2, 2), 0.5), Provenance("seed"), "fs")
        big_c, small_c = memd.client(timeout=120), memd.client(timeout=120)
        big_q = rng.normal(size=(1024, d)).astype(np.float32)
        for trial in range(5):
            while small_c.server_stats()["server"]["large_lane_bytes"] != 0:
                time.sleep(0.01)  # the last trial's bytes are given back after its reply: a clean start
            order = []
            big = threading.Thread(target=lambda: (big_c.retrieve("b", big_q, 4, "fs", timeout=120), order.append("big")))
            big.start()
            while "big" not in order and small_c.server_stats()["server"]["large_lane_bytes"] == 0:
                pass  # until the large one is in the large lane
            [r] = small_c.retrieve("b", rng.normal(size=d), 4, "fs", timeout=120)
            order.append("small")
            big.join(120)
            assert len(r.ids) == 4
            assert order == ["small", "big"], (trial, order)


@pytest.mark.slow
def test_a_retrieval_is_large_by_what_its_index_scans_not_by_the_banks_size(tmp_path):
    """Two banks of 20,000 entries and a retrieval of 14 queries: 280,000 query x entry pairs, more
    than LARGE_CELLS.  The exact bank scans them all, so the retrieval goes to the large lane; the
    IVF bank scans the centroids and a few lists per query and it stays in the small lane (memd's
    ``server.large`` counts what the large lane served).  Both answer the same nearest entries."""
    from skillmemo.protocol import limits

    d, m, nq = 8, 20_000, 14
    assert nq * m > limits.LARGE_CELLS
    rng = np.random.default_rng(0)
    keys = rng.normal(size=(m, d)).astype(np.float32)
    with MemdProcess(tmp_path / "m").start() as memd:
        c = memd.client(timeout=300)
        ids = {}
        for kind in ("exact", "ivf"):
            c.create_bank(BankSchema(kind, d, 2, 2, "fs", capacity=m, index=kind))
            ids[kind] = c.insert(kind, keys, np.full((m, 2, 2), 0.5), Provenance("seed"), "fs")
        while True:  # the IVF is built in the background: wait for it (no time bound; the test's timeout)
            ix = c.stats("ivf")["index"]
            if ix["kind"] == "ivf" and not ix["rebuilding"]:
                break
        rows = rng.choice(m, nq, replace=False)
        q = keys[rows] + 0.001
        served = c.server_stats()["server"]["large"]
        got_ivf = c.retrieve("ivf", q, 4, "fs")
        assert c.server_stats()["server"]["large"] == served  # the small lane
        got_exact = c.retrieve("exact", q, 4, "fs")
        assert c.server_stats()["server"]["large"] == served + 1  # the large lane
        for r_ivf, r_ex, row in zip(got_ivf, got_exact, rows):
            assert r_ex.ids[0] == ids["exact"][row] and r_ivf.ids[0] == ids["ivf"][row]  # each finds its own key
