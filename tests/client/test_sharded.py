"""Shard addressing without a network: keys, id spaces, entry routing, the wire fields."""

from collections import Counter

import numpy as np
import pytest

from skillmemo.protocol import keys, wire
from skillmemo.protocol.errors import ErrorCode, MemoryRejected
from skillmemo.protocol.schema import Provenance
from skillmemo.client.sharded import ID_SHIFT, check_shards, id_space, owners_of_entries, shard_tag, tag_of_id


def test_shard_keys_parse_back():
    assert keys.shard_bank_key("a", "skills", "insert") == "skillmemo/v1/_shard/a/skills/insert"
    assert keys.shard_admin_key("a", "stats") == "skillmemo/v1/_shard/a/_admin/stats"
    assert keys.shard_fanout_key("skills") == "skillmemo/v1/_shard/*/skills/retrieve"
    assert keys.shard_fanout_key(keys.ADMIN, "banks") == "skillmemo/v1/_shard/*/_admin/banks"
    assert keys.shard_queryable("a") == "skillmemo/v1/_shard/a/**"
    assert keys.parse_shard_key("skillmemo/v1/_shard/*/skills/retrieve") == ("*", "skills", "retrieve")
    assert keys.shard_liveliness("a", "f00") == "skillmemo/v1/_alive/shard/a/f00"
    assert keys.parse_shard_liveliness("skillmemo/v1/_alive/shard/a/f00") == ("a", "f00")
    for bad in ("skillmemo/v1/skills/retrieve", "skillmemo/v1/_shard/a/retrieve", "skillmemo/v2/_shard/a/b/retrieve"):
        with pytest.raises(MemoryRejected) as ei:
            keys.parse_shard_key(bad)
        assert ei.value.code is ErrorCode.BAD_REQUEST and bad in ei.value.message
    with pytest.raises(MemoryRejected, match="shard name"):
        keys.shard_bank_key("a*", "skills", "insert")
    with pytest.raises(ValueError, match="unknown"):
        keys.shard_bank_key("a", "skills", "drop_all")


def test_id_spaces_are_disjoint_stable_and_int64():
    names = [f"shard-{i}" for i in range(40)]
    spaces = sorted(id_space(n) for n in check_shards(names))
    for (b0, e0), (b1, _) in zip(spaces, spaces[1:]):
        assert e0 <= b1
    for n in names:
        base, end = id_space(n)
        assert base == shard_tag(n) << ID_SHIFT and 1 <= shard_tag(n) < 2 ** 15 and end <= 2 ** 63
        assert tag_of_id(base) == tag_of_id(end - 1) == shard_tag(n)
    assert shard_tag("a") == 1 + int.from_bytes(__import__("hashlib").blake2b(b"a", digest_size=8).digest(), "big") % 32767


def test_entry_routing_is_rendezvous_and_even_with_few_robots():
    rng = np.random.default_rng(0)
    k = rng.normal(size=(30_000, 16)).astype(np.float32)  # (B, d)
    prov = [Provenance(f"robot-{i % 30}") for i in range(30_000)]  # 30 robots, no episodes: the uneven case
    three = owners_of_entries(k, prov, ["a", "b", "c"])
    assert three == owners_of_entries(k, prov, ["c", "a", "b"])  # order does not matter
    assert three == owners_of_entries(k.astype(np.float64), [Provenance(p.robot_id) for p in prov], ["a", "b", "c"])  # same entry, same shard
    counts = Counter(three)
    # a fair 3-sided die over 30,000 entries: each count 10,000 +- 82 (one sd); 6 sd is 490
    assert set(counts) == {"a", "b", "c"} and all(abs(n - 10_000) < 490 for n in counts.values()), counts
    four = owners_of_entries(k, prov, ["a", "b", "c", "d"])
    moved = [i for i in range(len(k)) if four[i] != three[i]]
    assert moved and all(four[i] == "d" for i in moved)  # a new shard takes entries, nobody else moves


@pytest.mark.parametrize("shards,why", [([], "non-empty"), (["a", "a"], "twice"), (["a", "b/c"], "must match"),
                                        ("", "must match"), (None, "non-empty")])
def test_bad_shard_sets(shards, why):
    with pytest.raises(ValueError, match=why):
        check_shards(shards)


def test_ungated_and_usage_on_the_wire():
    q = wire.array(np.ones(4, np.float32))
    old = wire.encode(wire.RetrieveRequest(v=wire.SCHEMA_VERSION, q=q, top_n=2, feature_space="fs"))
    assert wire.decode_request("retrieve", old).ungated is None  # the one-memd request is unchanged
    new = wire.decode_request("retrieve", wire.encode(wire.RetrieveRequest(v=wire.SCHEMA_VERSION, q=q, top_n=2,
                                                                           feature_space="fs", ungated=True)))
    assert new.ungated is True
    u = wire.decode_request("usage", wire.encode(wire.UsageRequest(v=wire.SCHEMA_VERSION, used=[1, 1], failed=[2],
                                                                   retrievals=2, reliable=1, similarity_sum=1.5)))
    assert (u.used, u.failed, u.retrievals, u.reliable, u.similarity_sum) == ([1, 1], [2], 2, 1, 1.5)
    from skillmemo.protocol import codec
    with pytest.raises(MemoryRejected) as ei:
        wire.decode_request("usage", codec.encode({"used": [1.5]}))
    assert ei.value.code is ErrorCode.BAD_REQUEST and "used" in ei.value.message
    with pytest.raises(MemoryRejected) as ei:
        wire.decode_request("retrieve", codec.encode({"q": np.ones(4, np.float32), "top_n": 2, "feature_space": "fs",
                                                      "ungated": "yes"}))
    assert ei.value.code is ErrorCode.BAD_REQUEST and "ungated" in ei.value.message
