"""One bank served by three memd shards (real processes on loopback) against one memd.

Shard ``a`` is the Zenoh router (memd's default mode) on its own port; ``b`` and ``c`` are memd
routers connected to it; the sharded client connects to ``a``.  Scouting is off everywhere and
every process is stopped at the end.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import zenoh

from skillmemo.memory_server.process import MemdProcess
from skillmemo.protocol import codec, keys, wire
from skillmemo.client.client import MemoryClient
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable
from skillmemo.client.factory import open_memory
from skillmemo.protocol.schema import BankSchema, PruneCriteria, Provenance
from skillmemo.client.session import ZenohArgs
from skillmemo.client.sharded import ShardedMemory, ShardedResult, id_space, owners_of_entries, tag_of_id

D, N, L = 16, 4, 5
SCHEMA = BankSchema("skills", key_dim=D, n_experts=N, segment_len=L, feature_space="fs-1", capacity=1000, delta=0.55)
SHARDS = ("a", "b", "c")
ROBOTS = [f"robot-{i}" for i in range(9)]

# A call that does not end at its deadline waits for the shards' 3 s timeout or forever; one that
# does ends a few ms after it, or a few hundred ms on a loaded machine.  SLACK tells the two apart
# without being a speed bound (the deadline promise itself is measured in bench/bench_shards.py).
SLACK = 2.0


def _entries(n: int = 72, seed: int = 0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(6, D))  # (6, d) skills; entries scatter around them
    k = (centres[rng.integers(0, 6, n)] + 0.6 * rng.normal(size=(n, D))).astype(np.float32)  # (n, d)
    logits = rng.normal(size=(n, L, N))
    v = (np.exp(logits) / np.exp(logits).sum(axis=2, keepdims=True)).astype(np.float32)  # (n, L, N)
    prov = [Provenance(ROBOTS[i % len(ROBOTS)], task=f"t{i % 3}", episode=f"ep{i}") for i in range(n)]
    queries = np.concatenate([centres + 0.3 * rng.normal(size=(6, D)), rng.normal(size=(10, D))]).astype(np.float32)  # (16, d)
    return k, v, prov, queries


def _insert_both(sharded, single, k, v, prov):
    """The same entries through both memories: a per-robot batch, a mixed batch, single rows.
    Returns the id map single -> sharded."""
    ids_s, ids_1 = [], []
    a, b = 0, 24
    # one robot's batch (one shard), then a batch of every robot (split over the shards), then one by one
    one = [i for i in range(a, b) if prov[i].robot_id == ROBOTS[0]]
    ids_s += sharded.insert("skills", k[one], v[one], [prov[i] for i in one], "fs-1")
    ids_1 += single.insert("skills", k[one], v[one], [prov[i] for i in one], "fs-1")
    rest = [i for i in range(a, b) if i not in one]
    ids_s += sharded.insert("skills", k[rest], v[rest], [prov[i] for i in rest], "fs-1", request_id="mixed-1")
    ids_1 += single.insert("skills", k[rest], v[rest], [prov[i] for i in rest], "fs-1", request_id="mixed-1")
    for i in range(b, len(k)):
        ids_s += sharded.insert("skills", k[i], v[i], prov[i], "fs-1")
        ids_1 += single.insert("skills", k[i], v[i], prov[i], "fs-1")
    return dict(zip(ids_1, ids_s))


def _start_shards(tmp_path, names=SHARDS, first=None):
    procs = []
    try:
        for name in names:
            connect = () if not procs and first is None else ("--connect", (first or procs[0]).endpoint)
            procs.append(MemdProcess(tmp_path / f"shard-{name}", shard=name, extra_args=connect).start())
    except BaseException:
        for p in procs:
            p.close()
        raise
    return procs


@pytest.fixture
def fleet(tmp_path):
    """Three shards, one plain memd, a sharded client and a plain client, all closed afterwards."""
    procs = _start_shards(tmp_path)
    single = MemdProcess(tmp_path / "single")
    mems = []
    try:
        single.start()
        sharded = ShardedMemory(SHARDS, connect=procs[0].endpoint, timeout=3.0, report_interval_s=0.02)
        mems.append(sharded)
        plain = single.client(timeout=3.0)
        for m in (sharded, plain):
            m.create_bank(SCHEMA)
        yield procs, sharded, plain
    finally:
        for m in mems:
            m.close()
        single.close()
        for p in reversed(procs):
            p.close()


def _mapped(ids, idmap):
    return [idmap[i] for i in ids]


def _assert_same(rs, r1, idmap):
    assert len(rs) == len(r1)
    for s, o in zip(rs, r1):
        assert isinstance(s, ShardedResult) and not s.partial and s.shards == SHARDS and s.missing == ()
        assert s.ids.tolist() == _mapped(o.ids.tolist(), idmap)
        np.testing.assert_allclose(s.similarities, o.similarities, rtol=0, atol=2e-6)
        assert s.mean_similarity == pytest.approx(o.mean_similarity, abs=2e-6)
        assert s.reliable == o.reliable and s.delta == o.delta
        if o.reliable:
            np.testing.assert_array_equal(s.values, o.values)
        else:
            assert s.values is None


def test_three_shards_answer_as_one_memd(fleet):
    procs, sharded, plain = fleet
    k, v, prov, queries = _entries()
    idmap = _insert_both(sharded, plain, k, v, prov)
    # every shard holds entries, each in its own id space, and each robot's entries on its shard
    per = {s: sharded.stats("skills")["shards"][s]["entries"] for s in SHARDS}
    assert all(n > 0 for n in per.values()) and sum(per.values()) == len(k)
    for i1, i_s in idmap.items():
        owner = sharded.owner_of_id(i_s)
        base, end = id_space(owner)
        assert base <= i_s < end
        i = int(plain.entry("skills", i1).provenance.episode[2:])  # entry i of _entries (episode f"ep{i}")
        assert owner == owners_of_entries(k[i : i + 1], [prov[i]], SHARDS)[0]  # routed per entry
    assert len(set(idmap.values())) == len(idmap)

    reliable = 0
    for q in queries:  # one query at a time, top_n 1 .. 12 (beyond one shard's share)
        for top_n in (1, 5, 12):
            rs, r1 = sharded.retrieve("skills", q, top_n, "fs-1"), plain.retrieve("skills", q, top_n, "fs-1")
            _assert_same(rs, r1, idmap)
            reliable += r1[0].reliable
    assert 0 < reliable < 3 * len(queries)  # both gate decisions are exercised
    # a batch of queries, another delta, and retrieve_many
    _assert_same(sharded.retrieve("skills", queries, 8, "fs-1", delta=0.3), plain.retrieve("skills", queries, 8, "fs-1", delta=0.3), idmap)
    from skillmemo.protocol.interface import RetrievalRequest
    reqs = [RetrievalRequest("skills", queries[:4], 6, "fs-1"), RetrievalRequest("skills", queries[5], 3, "fs-1", 0.9),
            RetrievalRequest("skills", queries[0], 3, "fs-2")]
    many_s, many_1 = sharded.retrieve_many(reqs), plain.retrieve_many(reqs)
    _assert_same(many_s[0], many_1[0], idmap)
    _assert_same(many_s[1], many_1[1], idmap)
    assert isinstance(many_s[2], MemoryRejected) and many_s[2].code is ErrorCode.FEATURE_SPACE_MISMATCH
    assert "shard" in many_s[2].message

    # usage: the shards count exactly what the one memd counts (reported after merging)
    sharded.flush_usage()
    deadline = time.monotonic() + 10
    while True:
        pairs = [(plain.entry("skills", i1), sharded.entry("skills", i_s)) for i1, i_s in idmap.items()]
        same = all((o.uses, o.failures) == (s.uses, s.failures) for o, s in pairs)
        if same or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert same, [(o.id, o.uses, o.failures, s.uses, s.failures) for o, s in pairs if (o.uses, o.failures) != (s.uses, s.failures)]
    assert sum(o.uses + o.failures for o, _ in pairs) > 0
    st_s, st_1 = sharded.stats("skills"), plain.stats("skills")
    for f in ("entries", "inserts", "retrievals", "reliable"):
        assert st_s[f] == st_1[f], f
    assert st_s["mean_similarity"] == pytest.approx(st_1["mean_similarity"], abs=1e-5)
    assert st_s["robots"] == st_1["robots"]

    # feedback, entries, delete route to the owners
    used = _mapped(list(idmap)[:10], idmap)
    assert sharded.feedback("skills", used + [5], True) == plain.feedback("skills", list(idmap)[:10] + [5], True) == 10
    page_s = [e.id for e in sharded.entries("skills", 0, 1000)]
    assert page_s == sorted(idmap.values())
    assert [e.id for e in sharded.entries("skills", 30, 20)] == page_s[30:50]
    assert sharded.delete("skills", used[:3]) == 3
    assert sharded.stats("skills")["entries"] == len(k) - 3
    rep = sharded.prune("skills", PruneCriteria(older_than_s=0.0), dry_run=True)
    assert sorted(rep.ids) == sorted(page_s[i] for i in range(len(page_s)) if page_s[i] not in used[:3])
    # an insert retried with its request id is not stored twice, split over shards or not
    again = sharded.insert("skills", k[:24][[i for i in range(24) if prov[i].robot_id != ROBOTS[0]]],
                           v[:24][[i for i in range(24) if prov[i].robot_id != ROBOTS[0]]],
                           [p for p in prov[:24] if p.robot_id != ROBOTS[0]], "fs-1", request_id="mixed-1")
    assert sharded.stats("skills")["entries"] == len(k) - 3
    assert again == [idmap[i] for i in list(idmap)[3:24]]


def test_a_shard_down_gives_partial_replies_within_the_deadline_and_recovers(fleet):
    procs, sharded, plain = fleet
    k, v, prov, queries = _entries(seed=1)
    idmap = _insert_both(sharded, plain, k, v, prov)
    before = [sharded.retrieve("skills", q, 10, "fs-1")[0] for q in queries]
    c = procs[2]
    c_ids = {i for i in idmap.values() if sharded.owner_of_id(i) == "c"}
    assert c_ids

    c.kill()  # SIGKILL: no clean shutdown
    for q, full in zip(queries, before):
        t0 = time.monotonic()
        [r] = sharded.retrieve("skills", q, 10, "fs-1", timeout=0.5)
        wall = time.monotonic() - t0
        assert wall < 0.5 + SLACK, wall  # ended at its deadline, not waiting for the dead shard
        assert r.partial and r.missing == ("c",) and r.shards == ("a", "b")
        assert not (set(r.ids.tolist()) & c_ids)
        kept = [i for i in full.ids.tolist() if i not in c_ids]  # the full top-10 without c's, then a's and b's next best
        assert r.ids.tolist()[: len(kept)] == kept and len(r.ids) == 10
    on_c = next(i for i, o in enumerate(owners_of_entries(k, prov, SHARDS)) if o == "c")
    with pytest.raises(MemoryUnavailable, match="shard 'c'"):
        sharded.insert("skills", k[on_c], v[on_c], prov[on_c], "fs-1", timeout=0.3)
    assert sharded.stats("skills")["missing"] == ["c"]
    assert sharded.shards_alive(timeout=0.5)["c"] == []

    c.start()  # the same store directory: every acked entry is back
    deadline = time.monotonic() + 15
    while True:
        [r] = sharded.retrieve("skills", queries[0], 10, "fs-1", timeout=0.5)
        if not r.partial or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert not r.partial
    for q, full in zip(queries, before):
        [r] = sharded.retrieve("skills", q, 10, "fs-1")
        assert r.ids.tolist() == full.ids.tolist() and r.reliable == full.reliable
    assert {e.id for e in sharded.entries("skills", 0, 1000)} == set(idmap.values())
    assert sharded.shards_alive()["c"]


def test_a_frozen_shard_answers_partial_at_the_deadline(fleet):
    procs, sharded, plain = fleet
    k, v, prov, queries = _entries(seed=2)
    _insert_both(sharded, plain, k, v, prov)
    b = procs[1]
    b.freeze()
    try:
        t0 = time.monotonic()
        [r] = sharded.retrieve("skills", queries[0], 8, "fs-1", timeout=0.4)
        wall = time.monotonic() - t0
    finally:
        b.thaw()
    assert 0.3 < wall < 0.4 + SLACK, wall  # at its deadline: not before, and not waiting for the frozen shard
    assert r.partial and r.missing == ("b",)


def test_unknown_and_foreign_shards_and_garbage(fleet, tmp_path):
    procs, sharded, plain = fleet
    k, v, prov, queries = _entries(seed=3)
    _insert_both(sharded, plain, k, v, prov)
    full = sharded.retrieve("skills", queries[0], 8, "fs-1")[0]

    # a configured shard that does not exist: partial, missing named; no shard at all: unavailable
    with ShardedMemory(SHARDS + ("d",), connect=procs[0].endpoint, timeout=0.5) as mem:
        [r] = mem.retrieve("skills", queries[0], 8, "fs-1")
        assert r.partial and r.missing == ("d",) and r.ids.tolist() == full.ids.tolist()
    with ShardedMemory(["nobody"], connect=procs[0].endpoint, timeout=0.3) as mem:
        t0 = time.monotonic()
        with pytest.raises(MemoryUnavailable):
            mem.retrieve("skills", queries[0], 8, "fs-1")
        assert time.monotonic() - t0 < 0.3 + SLACK
        with pytest.raises(MemoryRejected) as ei:
            mem.entry("skills", id_space("a")[0])  # an id of shard a, which this client does not know
        assert ei.value.code is ErrorCode.NOT_FOUND and "belongs to no shard" in ei.value.message

    # a shard answering garbage, and one outside the configured set answering well
    zs = ZenohArgs(mode="peer", connect=[procs[0].endpoint]).open()
    try:
        def garbage(query):
            with query:
                query.reply(keys.shard_bank_key("g", "skills", "retrieve"), b"\x93not msgpack")

        def foreign(query):  # a well-formed answer from shard "x", which nobody configured
            with query:
                res = wire.RetrieveReply(results=[wire.ResultWire(wire.array(np.array([7], np.int64)),
                                         wire.array(np.array([1.0], np.float32)), 1.0, True, 0.5,
                                         wire.array(np.full((1, L, N), 1 / N, np.float32)))])
                query.reply(keys.shard_bank_key("x", "skills", "retrieve"), wire.encode(res))

        q1 = zs.declare_queryable(keys.shard_queryable("g"), garbage)
        q2 = zs.declare_queryable(keys.shard_queryable("x"), foreign)
        time.sleep(0.3)
        with ShardedMemory(SHARDS + ("g",), connect=procs[0].endpoint, timeout=1.0) as mem:
            [r] = mem.retrieve("skills", queries[0], 8, "fs-1")
            assert r.partial and r.missing == ("g",) and r.ids.tolist() == full.ids.tolist()
            assert r.errors and r.errors[0][0] == "g" and "does not decode" in r.errors[0][1]
        with ShardedMemory(["g"], connect=procs[0].endpoint, timeout=1.0) as mem:
            with pytest.raises(MemoryRejected) as ei:
                mem.retrieve("skills", queries[0], 8, "fs-1")
            assert ei.value.code is ErrorCode.INTERNAL and "g: answer does not decode" in ei.value.message
        [r] = sharded.retrieve("skills", queries[0], 8, "fs-1")  # x is ignored: 7 is not merged
        assert r.ids.tolist() == full.ids.tolist() and not r.partial
        q1.undeclare()
        q2.undeclare()
    finally:
        zs.close()

    # a refusal of the request itself names the shard; nothing is partial about it
    with pytest.raises(MemoryRejected) as ei:
        sharded.retrieve("skills", np.ones(D + 1), 8, "fs-1")
    assert ei.value.code is ErrorCode.DIM_MISMATCH and "shard '" in ei.value.message
    with pytest.raises(MemoryRejected) as ei:
        sharded.retrieve("nobank", queries[0], 8, "fs-1")
    assert ei.value.code is ErrorCode.UNKNOWN_BANK
    with pytest.raises(MemoryRejected) as ei:
        sharded.prune("skills", PruneCriteria(keep=10))
    assert ei.value.code is ErrorCode.BAD_REQUEST and "keep" in ei.value.message


def test_usage_reports_are_checked(fleet):
    procs, sharded, plain = fleet
    k, v, prov, _ = _entries(seed=4)
    inserted = sharded.insert("skills", k[:9], v[:9], prov[0], "fs-1")  # routed per entry: spread over the shards
    s = max(SHARDS, key=lambda x: sum(sharded.owner_of_id(i) == x for i in inserted))
    ids = [i for i in inserted if sharded.owner_of_id(i) == s]  # entries of one shard (9 over 3 shards: at least 3)
    key = keys.shard_bank_key(s, "skills", "usage")
    transport = sharded.transport
    for bad, what in ((dict(retrievals=1, reliable=2), "reliable=2"), (dict(retrievals=1, similarity_sum=3.0), "similarity_sum"),
                      (dict(retrievals=-1), "reliable=0")):
        with pytest.raises(MemoryRejected) as ei:
            transport.call(key, wire.UsageRequest(v=wire.SCHEMA_VERSION, used=[ids[0]], **bad), wire.FoundReply, 2.0)
        assert ei.value.code is ErrorCode.BAD_REQUEST and what in ei.value.message
    with pytest.raises(MemoryRejected) as ei:
        transport.call(key, wire.UsageRequest(v=wire.SCHEMA_VERSION, used=["x"]), wire.FoundReply, 2.0)
    assert ei.value.code is ErrorCode.BAD_REQUEST and "used" in ei.value.message
    assert sharded.entry("skills", ids[0]).uses == 0  # nothing changed
    r = transport.call(key, wire.UsageRequest(v=wire.SCHEMA_VERSION, used=[ids[0], ids[0]], failed=[ids[1], 12345]),
                       wire.FoundReply, 2.0)
    assert r.found == 3
    e0, e1 = sharded.entry("skills", ids[0]), sharded.entry("skills", ids[1])
    assert (e0.uses, e0.failures, e1.uses, e1.failures) == (2, 0, 0, 1) and e0.last_used > 0
    # a plain client's keys are not served by a shard: nothing answers them
    with MemoryClient(procs[0].endpoint, timeout=0.3) as to_shard, pytest.raises(MemoryUnavailable):
        to_shard.list_banks()


def test_a_store_belongs_to_its_shard(tmp_path):
    [a] = _start_shards(tmp_path, names=("a",))
    try:
        with ShardedMemory(["a"], connect=a.endpoint, timeout=3.0) as mem:
            mem.create_bank(SCHEMA)
            k, v, prov, _ = _entries(n=4, seed=5)
            ids = mem.insert("skills", k, v, prov, "fs-1")
            assert all(tag_of_id(i) == tag_of_id(id_space("a")[0]) for i in ids)
    finally:
        a.close()
    wrong = MemdProcess(tmp_path / "shard-a", shard="b")
    with pytest.raises(RuntimeError, match="exited with 2"):
        wrong.start(wait=120)  # it exits (status 2) long before: a guard, not a bound
    assert "outside this shard's id space" in wrong.read_log()
    wrong.close()
    unsharded_into_shard = MemdProcess(tmp_path / "shard-a")  # an unsharded memd may read it (ids stay unique)
    with unsharded_into_shard.start() as memd:
        assert memd.client().stats("skills")["entries"] == 4


def test_open_memory_zenoh_shards_spec(fleet):
    procs, sharded, plain = fleet
    with open_memory(f"zenoh-shards:{procs[0].endpoint}#a,b,c", timeout=2.0) as mem:
        assert isinstance(mem, ShardedMemory) and mem.remote and mem.shards == SHARDS
        assert [b.name for b in mem.list_banks()] == ["skills"]
    for spec, why in ((f"zenoh-shards:{procs[0].endpoint}", "names no shards"), ("zenoh-shards:#a", "no endpoint"),
                      (f"zenoh-shards:{procs[0].endpoint}#a,a", "twice"), (f"zenoh-shards:{procs[0].endpoint}#a,b*", "must match"),
                      ("zenoh-shards:/no/such.json5#a", "does not exist"), ("zenoh-shards:nonsense#a", "neither a Zenoh endpoint")):
        with pytest.raises(ValueError, match=why):
            open_memory(spec)


def test_error_replies_of_a_shard_name_it(fleet):
    procs, sharded, plain = fleet
    s = ZenohArgs(mode="client", connect=[procs[0].endpoint]).open()
    try:
        replies = list(s.get(keys.shard_fanout_key("skills", "retrieve"), payload=b"garbage", timeout=2.0,
                             target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE))
    finally:
        s.close()
    errs = [codec.decode(r.err.payload.to_bytes()) for r in replies if r.err is not None]
    assert sorted(e["shard"] for e in errs) == list(SHARDS)
    assert {e["code"] for e in errs} == {"bad_payload"}


def _mem_cli(endpoint, *args):
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    exe = shutil.which("skillmemo-mem") or str(Path(sys.executable).with_name("skillmemo-mem"))
    return subprocess.run([exe, "--connect", endpoint, "--timeout", "3", *args], capture_output=True, text=True, timeout=60)


def test_cli_stats_shows_shards_and_totals(fleet):
    import json

    procs, sharded, plain = fleet
    k, v, prov, queries = _entries(seed=6)
    _insert_both(sharded, plain, k, v, prov)
    sharded.retrieve("skills", queries, 5, "fs-1")
    sharded.flush_usage()
    p = _mem_cli(procs[0].endpoint, "--shards", "a,b,c", "stats")
    assert p.returncode == 0, p.stderr
    row = next(line for line in p.stdout.splitlines() if line.startswith("skills"))
    assert f"{len(k)}/3000" in row  # the entries and capacity of all three shards
    per = sharded.stats("skills")["shards"]
    for s in SHARDS:
        assert f"shard {s}: up" in p.stdout and f"skills={per[s]['entries']}" in p.stdout
    procs[1].kill()
    p = _mem_cli(procs[0].endpoint, "--shards", "a,b,c", "stats", "--json")
    assert p.returncode == 0, p.stderr
    st = json.loads(p.stdout)
    assert st["missing"] == ["b"] and st["partial"] and st["alive"]["b"] == [] and st["alive"]["a"]
    assert st["banks"]["skills"]["entries"] == len(k) - per["b"]["entries"]
    p = _mem_cli(procs[0].endpoint, "--shards", "a,a", "stats")
    assert p.returncode == 2 and "names a shard twice" in p.stderr


@pytest.mark.parametrize("name", sorted(__import__("skillmemo.protocol.interface", fromlist=["Memory"]).Memory.__abstractmethods__))
def test_sharded_signatures_are_the_interface(name):
    import inspect

    from skillmemo.protocol.interface import Memory

    def params(fn):
        return [(p.name, p.kind, p.default) for p in inspect.signature(fn).parameters.values()]

    assert params(getattr(ShardedMemory, name)) == params(getattr(Memory, name)), f"ShardedMemory.{name}"
    assert ShardedMemory.remote is True


def test_a_write_on_a_wildcard_shard_name_is_refused_by_every_shard_and_stored_nowhere(fleet):
    """insert (and every other op but the fan-out reads) on ``_shard/*``: each shard refuses it
    (bad_request naming the wildcard); retrieve and stats on ``_shard/*`` still fan out."""
    procs, sharded, plain = fleet
    k, v, prov, queries = _entries(n=9, seed=7)
    ids = sharded.insert("skills", k, v, prov, "fs-1")
    V = wire.SCHEMA_VERSION
    payloads = {
        "insert": wire.encode(wire.InsertRequest(v=V, keys=wire.array(k[:1]), values=wire.array(v[:1]),
                                                 prov=wire.ProvenanceWire("robot-0"), feature_space="fs-1", request_id="wild")),
        "feedback": wire.encode(wire.FeedbackRequest(v=V, ids=ids, success=True)),
        "usage": wire.encode(wire.UsageRequest(v=V, used=ids)),
        "delete": wire.encode(wire.DeleteRequest(v=V, ids=ids)),
        "prune": wire.encode(wire.PruneRequest(v=V, criteria={"older_than_s": 0.0})),
        "entries": wire.encode(wire.EntriesRequest(v=V)),
        "entry": wire.encode(wire.EntryRequest(v=V, id=ids[0])),
        "create": wire.encode(wire.CreateRequest(v=V, schema=wire.SchemaWire(name="other", key_dim=D, n_experts=N,
                                                                               segment_len=L, feature_space="fs-1"))),
    }
    s = ZenohArgs(mode="client", connect=[procs[0].endpoint]).open()

    def get(key, payload=None):
        return list(s.get(key, payload=payload, timeout=3.0, target=zenoh.QueryTarget.ALL,
                          consolidation=zenoh.ConsolidationMode.NONE))

    try:
        for op, payload in payloads.items():
            bank = keys.ADMIN if op == "create" else "skills"
            for wild in ("*", "**"):
                replies = get(f"{keys.PREFIX}/{keys.SHARD}/{wild}/{bank}/{op}", payload)
                assert all(r.err is not None for r in replies), op
                errs = [codec.decode(r.err.payload.to_bytes()) for r in replies]
                assert sorted(e["shard"] for e in errs) == list(SHARDS), (op, errs)
                assert {e["code"] for e in errs} == {"bad_request"}
                assert all("wildcard shard name" in e["message"] and f"_shard/{e['shard']}/{bank}/{op}" in e["message"]
                           for e in errs)
        # stored nowhere, changed nowhere
        st = sharded.stats("skills")
        assert st["entries"] == 9 and all(st["shards"][x]["inserts"] == st["shards"][x]["entries"] for x in SHARDS)
        assert [b.name for b in sharded.list_banks()] == ["skills"]
        assert all((e.uses, e.failures, e.successes) == (0, 0, 0) for e in sharded.entries("skills", 0, 100))
        # the fan-out reads: one ok answer per shard
        q = wire.encode(wire.RetrieveRequest(v=V, q=wire.array(queries[0]), top_n=3, feature_space="fs-1", ungated=True))
        for key, payload in ((keys.shard_fanout_key("skills", "retrieve"), q), (keys.shard_fanout_key("skills", "stats"), None),
                             (keys.shard_fanout_key(keys.ADMIN, "stats"), None), (keys.shard_fanout_key(keys.ADMIN, "banks"), None)):
            replies = get(key, payload)
            assert len(replies) == 3 and all(r.ok is not None for r in replies), key
            assert sorted(str(r.ok.key_expr).split("/")[3] for r in replies) == list(SHARDS)
        # the same insert on a shard's own key is served
        [r] = get(keys.shard_bank_key("a", "skills", "insert"), payloads["insert"])
        assert r.ok is not None and sharded.stats("skills")["entries"] == 10
    finally:
        s.close()
    with pytest.raises(ValueError, match="not a fan-out op"):
        keys.shard_fanout_key("skills", "insert")
