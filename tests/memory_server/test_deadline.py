"""Deadlines: a call ends at its deadline whatever memd does, and memd drops work nobody waits for.

* memd frozen (SIGSTOP) under 256 KB requests: every call returns MemoryUnavailable at its 20 ms
  deadline (it used to block 5-10 s in Zenoh's send queue, congestion control BLOCK);
* a backlog that outlived its deadlines while memd was stopped is answered ``expired``, counted
  in ``server.expired``, and not done (no insert of it is stored); requests with time left in the
  same backlog are done;
* rejections are counted by code and logged at most once per code per interval.
"""

import dataclasses
import time

import numpy as np
import pytest

from skillmemo.memory_server.process import MemdProcess
from skillmemo.protocol import codec, defaults, keys, wire
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable
from skillmemo.protocol.schema import BankSchema, Provenance

DEADLINE = 0.020
# No timing bars in a test: it runs on machines of any speed and load (at load 6 the OS alone woke
# threads 5-7 ms late, and under a CPU hog on one core far more).  The test guards against the
# bug (one call in ~80 blocked for 5 s in Zenoh's send queue): no call may take SLACK, a second,
# which a call that returns at its deadline never does and a blocked one always did.  The promise
# itself (every call <= deadline + 5 ms) is measured by the drill, bench/chaos/run_all.py, and
# reported in RELIABILITY.md.
SLACK = 1.0


def test_calls_end_at_their_deadline_while_memd_is_frozen(memd):
    d = 1024
    c = memd.client(timeout=5)
    c.create_bank(BankSchema("big", d, 4, 8, "fs", capacity=100_000))
    rng = np.random.default_rng(0)
    k = rng.normal(size=(64, d)).astype(np.float32)  # (64, d): 256 KB per request
    v = np.full((64, 8, 4), 0.25, np.float32)  # (64, L, N)
    c.insert("big", k, v, Provenance("r"), "fs")
    times = []
    memd.freeze()
    try:
        for i in range(200):  # ~50 MB: far more than the socket buffers hold
            t0 = time.perf_counter()
            with pytest.raises(MemoryUnavailable):
                if i % 2:
                    c.insert("big", k, v, Provenance("r"), "fs", timeout=DEADLINE)
                else:
                    c.retrieve("big", k, 8, "fs", timeout=DEADLINE)
            times.append(time.perf_counter() - t0)
        # memd drops a request older than its deadline plus the clock tolerance when it reads it;
        # one sent within that tolerance before the thaw would still be done (at load, 2 of the
        # inserts were): wait it out, so that the whole backlog is stale when memd reads it
        time.sleep(defaults.CLOCK_TOLERANCE_S + 0.5)
    finally:
        memd.thaw()
    times = np.asarray(times)
    print(f"frozen memd, 256 KB calls with a {DEADLINE * 1e3:.0f} ms deadline: max {times.max() * 1e3:.1f} ms, "
          f"p95 {np.percentile(times, 95) * 1e3:.1f} ms, p50 {np.median(times) * 1e3:.1f} ms")
    assert times.max() <= DEADLINE + SLACK, times.max()
    assert times.min() >= DEADLINE - 0.002  # and nobody gave up early (load only makes calls later)
    # memd thawed: the client works again at once, and the stale backlog was not stored
    assert c.stats("big", timeout=5)["entries"] == 64


def _raw(c, bank, op, msg, timeout):
    return c.session.get(keys.bank_key(bank, op), payload=codec.encode(msg), timeout=timeout)


def test_backlog_that_outlived_its_deadline_is_dropped_and_counted(tmp_path):
    with MemdProcess(tmp_path / "m", extra_args=("--clock-tolerance", "0.05")).start() as memd:
        c = memd.client(timeout=5)
        c.create_bank(BankSchema("b", 8, 2, 3, "fs"))
        rng = np.random.default_rng(0)
        v = np.full((1, 3, 2), 0.5, np.float32)  # (1, L, N)
        c.insert("b", rng.normal(size=(1, 8)), v, Provenance("seed"), "fs")
        memd.freeze()
        try:
            stale, live = [], []
            for i in range(40):
                msg = {"keys": rng.normal(size=(1, 8)).astype(np.float32), "values": v, "prov": dataclasses.asdict(Provenance("stale")),
                       "feature_space": "fs", "request_id": f"stale-{i}", "deadline_ms": 100.0, "sent_at": time.time()}
                stale.append(_raw(c, "b", "insert", msg, 0.1))
                q = {"q": rng.normal(size=8).astype(np.float32), "top_n": 1, "feature_space": "fs",
                     "deadline_ms": 100.0, "sent_at": time.time()}
                stale.append(_raw(c, "b", "retrieve", q, 0.1))
            for i in range(5):
                msg = {"keys": rng.normal(size=(1, 8)).astype(np.float32), "values": v, "prov": dataclasses.asdict(Provenance("live")),
                       "feature_space": "fs", "request_id": f"live-{i}", "deadline_ms": 20_000.0, "sent_at": time.time()}
                live.append(_raw(c, "b", "insert", msg, 20))
            time.sleep(0.5)  # every stale deadline passes while memd is stopped
        finally:
            memd.thaw()
        for h in live:
            [r] = list(h)
            assert r.ok is not None and len(codec.decode(r.ok.payload.to_bytes())["ids"]) == 1
        for h in stale:
            list(h)  # (the client gave up on these long ago)
        st = c.server_stats()
        # Every stale request that reached memd was dropped and counted.  On a loaded machine the
        # client's own 0.1 s timeout can end a query before its zenoh session flushed it (once seen
        # in a full-suite run), so "all 80 arrived" is not asserted; what must never happen is that
        # stale work was done (the entries and retrievals below) or went uncounted.
        expired = st["server"]["expired"]
        assert 0 < expired <= 80 and st["server"]["rejected"].get("expired") == expired, st["server"]
        bank = st["banks"]["b"]
        assert bank["entries"] == 6 and bank["robots"] == {"seed": 1, "live": 5}  # no stale insert was done
        assert bank["retrievals"] == 0  # nor any stale retrieval


@pytest.mark.parametrize("field,value", [("deadline_ms", -1.0), ("deadline_ms", 0), ("deadline_ms", float("nan")),
                                         ("deadline_ms", "10"), ("deadline_ms", True), ("deadline_ms", 1e12),
                                         ("sent_at", -5.0), ("sent_at", float("inf")), ("sent_at", "now")])
def test_a_bad_deadline_is_refused_by_name(memd, field, value):
    c = memd.client()
    c.create_bank(BankSchema("b", 8, 2, 3, "fs"))
    msg = {"keys": np.ones((1, 8), np.float32), "values": np.full((1, 3, 2), 0.5, np.float32),
           "prov": dataclasses.asdict(Provenance()), "feature_space": "fs", field: value}
    [r] = list(_raw(c, "b", "insert", msg, 5))
    err = wire.decode_error(r.err.payload.to_bytes())
    assert err.code is ErrorCode.BAD_REQUEST and f"$.{field}" in err.message, err  # the typed message names the field
    assert c.stats("b")["entries"] == 0


def test_rejections_are_counted_by_code_and_their_logs_rate_limited(memd):
    c = memd.client()
    c.create_bank(BankSchema("b", 8, 2, 3, "fs"))
    before = memd.read_log()
    for i in range(300):
        with pytest.raises(MemoryRejected):
            c.retrieve("b", np.full(8, np.nan), 1, "fs")
        with pytest.raises(MemoryRejected):
            c.retrieve("nope", np.ones(8), 1, "fs")
    for _ in range(5):
        [r] = list(c.session.get(keys.bank_key("b", "insert"), payload=b"\xc1garbage", timeout=5))
        assert r.err is not None
    rej = c.server_stats()["server"]["rejected"]
    assert rej == {"not_finite": 300, "unknown_bank": 300, "bad_payload": 5}, rej
    time.sleep(0.3)  # let the log reach the file
    new = memd.read_log()[len(before):]
    lines = [ln for ln in new.splitlines() if "rejected" in ln]
    # one line per code in this (shorter than the 10 s interval) burst, instead of one per request
    assert sum("not_finite" in ln for ln in lines) == 1 and sum("unknown_bank" in ln for ln in lines) == 1, lines
    assert sum("bad_payload" in ln for ln in lines) == 1, lines
    assert len(new.encode()) < 2000, len(new.encode())  # a 605-request burst: ~81 KB of log before
