"""Short variants of the crash drills in bench/chaos/crasher.py (the long one writes RELIABILITY.md)."""

import pytest

from _load import load

crasher = load("crasher")


@pytest.mark.slow
def test_kill_9_under_inserts_loses_no_acknowledged_entry_and_stores_none_twice(tmp_path, record_property):
    res = crasher.run_crasher(tmp_path, cycles=6, clients=2, up_s=(0.3, 1.0), seed=1)
    print(res)
    assert res.refused_restarts == 0 and len(res.restart_s) == 6
    assert res.acked_entries > 0 and res.rejected_requests > 0  # both kinds of request were exercised
    assert res.lost == 0 and res.mismatched == 0  # every acknowledged entry, byte for byte
    assert res.rejected_stored == 0 and res.invalid_acked == 0  # nothing rejected was stored
    assert res.integrity == "ok"
    # Exactly once: a reply lost in a crash makes the client send the insert again (MemoryClient
    # re-sends when a query ends without reply, and the harness retries after
    # MemoryUnavailable), always with the insert's request id, so nothing is stored twice.
    record_property("duplicates", res.duplicates)
    assert res.duplicates == 0
    # an id once shown names the same entry after every crash (shown only after its commit)
    assert res.shown_ids > 0 and res.shown_checks == 7
    assert res.shown_vanished == 0 and res.shown_renamed == 0


@pytest.mark.slow
def test_kill_9_of_shards_under_inserts_and_retrievals(tmp_path):
    res = crasher.run_crasher(tmp_path, cycles=4, clients=2, up_s=(0.3, 1.0), seed=3, shards=("a", "b", "c"))
    print(res)
    assert res.refused_restarts == 0 and len(res.killed) == 4 and set(res.killed) <= {"a", "b", "c"}
    assert res.acked_entries > 0 and res.lost == 0 and res.mismatched == 0 and res.duplicates == 0
    assert res.rejected_stored == 0 and res.invalid_acked == 0 and res.integrity == "ok"
    assert res.shown_ids > 0 and res.shown_vanished == 0 and res.shown_renamed == 0


@pytest.mark.slow
def test_a_crash_loses_at_most_the_flush_interval_of_usage(tmp_path):
    flush = 0.5
    for u in crasher.measure_usage_loss(tmp_path, trials=2, flush_interval=flush, rate_hz=100, seed=2):
        print(u)
        assert u.observed > 0 and u.rate_hz > 5  # a steady stream of retrievals (100/s asked; less under load)
        # persisted may exceed what the client saw by the one retrieval in flight at the kill
        assert u.lost >= -3
        # what the crash took is at most one flush interval of accounting (+ the commit in progress)
        assert u.lost_s <= flush + 0.5, u  # a memd that never flushed loses >= 3 flush intervals
