"""Short variant of bench/chaos/wildcard.py (the long one writes RELIABILITY.md)."""

import pytest

from _load import load

wildcard = load("wildcard")


@pytest.mark.slow
def test_wildcard_shard_writes_are_refused_and_stored_nowhere(tmp_path):
    res = wildcard.run(tmp_path, rounds=1)
    print(res)
    assert res.queries == len(wildcard.WRITE_OPS) * len(wildcard.WILDCARDS)
    assert res.replies_ok == 0 and res.replies_err > 0 and res.unnamed == 0
    assert set(res.codes) == {"bad_request"}
    assert res.changed == []
    assert res.fanout_ok == {"retrieve": 3, "stats": 3, "admin stats": 3, "banks": 3}
    assert res.own_key_insert_ok and res.ok()
