"""Congruence: the same calls, by keyword, against the in-process bank and a real memd over Zenoh;
every scenario against every implementation (in-process, one memd, ShardedMemory over one shard
and over three); the same signatures on the interface and every implementation; ``open_memory``
for every spec."""

import inspect
import math
import time
from dataclasses import asdict

import numpy as np
import pytest

from skillmemo.memory_server.local import LocalMemory
from skillmemo.client.client import MemoryClient
from skillmemo.protocol.errors import ErrorCode, MemoryRejected
from skillmemo.client.factory import open_memory
from skillmemo.protocol.interface import Memory, RetrievalRequest
from skillmemo.protocol.schema import BankSchema, PruneCriteria, Provenance
from skillmemo.client.sharded import ShardedMemory

D, N, L = 32, 5, 8
T = 5.0  # every call passes timeout= (ignored in-process, the deadline remotely)


def _res(results):
    return [(r.ids.tolist(), np.round(r.similarities, 5).tolist(), round(r.mean_similarity, 5), r.reliable, r.delta,
             None if r.values is None else r.values.tolist()) for r in results]


def _scenario(mem):
    """A fixed sequence of calls, every argument by keyword; returns everything observable."""
    rng = np.random.default_rng(42)
    out = []
    sc = BankSchema("c", D, N, L, "fs", capacity=50, delta=0.3)
    out.append(mem.create_bank(schema=sc, timeout=T).to_wire())
    out.append(mem.create_bank(schema=sc, exist_ok=True, timeout=T).to_wire())
    out.append([s.to_wire() for s in mem.list_banks(timeout=T)])
    keys = rng.normal(size=(60, D)).astype(np.float32)
    vals = rng.dirichlet(np.ones(N), size=(60, L)).astype(np.float32)
    provs = [Provenance(f"robot{i % 3}", f"task{i % 2}", f"ep{i}", 1e9 + i) for i in range(40)]
    out.append(mem.insert(bank="c", keys=keys[:40], values=vals[:40], provenance=provs, feature_space="fs", timeout=T))
    out.append(mem.insert(bank="c", keys=keys[40], values=vals[40], provenance=Provenance("robot9", "t", "e", 2e9),
                          feature_space="fs", timeout=T))
    # exactly once per request_id: the same id again answers the original ids and stores nothing
    out.append(mem.insert(bank="c", keys=keys[41], values=vals[41], provenance=Provenance("robot9", "t", "r", 2e9),
                          feature_space="fs", request_id="req-41", timeout=T))
    out.append(mem.insert(bank="c", keys=keys[41], values=vals[41], provenance=Provenance("robot9", "t", "r", 2e9),
                          feature_space="fs", request_id="req-41", timeout=T))
    out.append(mem.stats(bank="c", timeout=T)["request_ids"]["replayed"])
    mem.delete(bank="c", ids=out[-2], timeout=T)
    qs = keys[:6] + 0.1 * rng.normal(size=(6, D)).astype(np.float32)
    for delta in (None, 0.95, -1.0):
        out.append(_res(mem.retrieve(bank="c", queries=qs, top_n=4, feature_space="fs", delta=delta, timeout=T)))
    out.append(mem.retrieve(bank="c", queries=qs[0], top_n=100, feature_space="fs", timeout=T)[0].ids.tolist())  # top_n > entries
    many = mem.retrieve_many(requests=[
        RetrievalRequest("c", qs[0], 3, "fs"),
        RetrievalRequest("c", qs[1:3], 3, "fs"),  # same group as the first: one matrix product
        RetrievalRequest("c", qs[3], 2, "fs", delta=0.99),
        RetrievalRequest("nope", qs[0], 3, "fs"),  # refused in its slot, the others answered
        RetrievalRequest("c", np.full(D, np.nan), 3, "fs"),
        RetrievalRequest("c", qs[4], 3, "other-fs"),
    ], timeout=T)
    out.append([(a.code, a.message) if isinstance(a, MemoryRejected) else _res(a) for a in many])
    out.append(mem.retrieve_many(requests=[], timeout=T))
    out.append(mem.feedback(bank="c", ids=[1, 2, 3, 999], success=True, timeout=T))
    out.append(mem.feedback(bank="c", ids=np.array([4]), success=False, timeout=T))
    out.append(mem.insert(bank="c", keys=keys[41:60], values=vals[41:60], provenance=Provenance("robot1", "t", "e", 3e9),
                          feature_space="fs", timeout=T))  # prunes to capacity
    rep = mem.prune(bank="c", criteria=PruneCriteria(keep=30), dry_run=True, timeout=T)
    out.append((rep.dry_run, rep.ids, rep.reasons))
    rep = mem.prune(bank="c", criteria=PruneCriteria(min_failure_ratio=0.5, min_lookups=1), timeout=T)
    out.append((rep.dry_run, rep.ids, rep.reasons))
    out.append(mem.delete(bank="c", ids=[5, 6, 7, 12345], timeout=T))
    for e in mem.entries(bank="c", offset=2, limit=7, with_arrays=False, timeout=T):
        w = e.to_wire()
        w["last_used"] = w["last_used"] > 0
        out.append(w)
    first = mem.entries(bank="c", limit=1, with_arrays=True, timeout=T)[0]
    e = mem.entry(bank="c", entry_id=first.id, timeout=T)
    out.append((e.key.tolist(), e.value.tolist(), asdict(e.provenance), first.key.tolist()))
    st = mem.stats(bank="c", timeout=T)
    out.append({k: v for k, v in st.items() if k != "latency_us"})
    out.append(sorted(mem.stats(timeout=T)["banks"]))
    errors = []
    for call in (
        lambda: mem.insert(bank="c", keys=keys[:2, :5], values=vals[:2], provenance=Provenance(), feature_space="fs"),
        lambda: mem.insert(bank="c", keys=keys[:2], values=vals[:2], provenance=Provenance(), feature_space="other-fs"),
        lambda: mem.insert(bank="c", keys=keys[:2], values=vals[:2], provenance=[Provenance()], feature_space="fs"),
        lambda: mem.insert(bank="c", keys=keys[:2], values=vals[:2], provenance=["robot", "robot"], feature_space="fs"),
        lambda: mem.insert(bank="c", keys=[[1.0], [1.0, 2.0]], values=vals[:2], provenance=Provenance(), feature_space="fs"),
        lambda: mem.insert(bank="c", keys=keys[42], values=vals[42], provenance=Provenance("robot9", "t", "r", 2e9),
                           feature_space="fs", request_id="req-41"),  # the id again, other content
        lambda: mem.insert(bank="c", keys=keys[:2], values=vals[:2], provenance=Provenance(), feature_space="fs", request_id="a b"),
        lambda: mem.insert(bank="c", keys=keys[:2], values=vals[:2], provenance=Provenance(), feature_space="fs", request_id=""),
        lambda: mem.insert(bank="c", keys=keys[:2], values=vals[:2], provenance=Provenance(), feature_space="fs", request_id=12),
        lambda: mem.insert(bank="c", keys=keys[:2], values=vals[:2], provenance=Provenance(), feature_space="fs",
                           request_id="x" * 65),
        lambda: mem.retrieve(bank="c", queries=np.full(D, np.nan), top_n=4, feature_space="fs"),
        lambda: mem.retrieve(bank="c", queries=np.array(["a"] * D), top_n=4, feature_space="fs"),
        lambda: mem.retrieve(bank="nope", queries=qs[0], top_n=4, feature_space="fs"),
        lambda: mem.retrieve(bank="bad name!", queries=qs[0], top_n=4, feature_space="fs"),
        lambda: mem.retrieve(bank="c", queries=qs[0], top_n=0, feature_space="fs"),
        lambda: mem.retrieve(bank="c", queries=qs[0], top_n="4", feature_space="fs"),
        lambda: mem.retrieve(bank="c", queries=qs[0], top_n=4, feature_space="fs", delta=2.0),
        lambda: mem.retrieve(bank="c", queries=qs[0], top_n=4, feature_space="fs", delta=True),
        # found by the wire fuzzer: a non-string feature space was an internal error (ValueError)
        lambda: mem.retrieve(bank="c", queries=qs[0], top_n=4, feature_space=np.array([1, 2], np.uint8)),
        lambda: mem.insert(bank="c", keys=keys[:2], values=vals[:2], provenance=Provenance(), feature_space=np.zeros(0)),
        lambda: mem.retrieve_many(requests=[("c", qs[0], 4, "fs")]),
        lambda: mem.feedback(bank="c", ids=[1], success=1),
        lambda: mem.feedback(bank="c", ids=[1.5], success=True),
        lambda: mem.delete(bank="c", ids=7),
        lambda: mem.entry(bank="c", entry_id=10**9),
        lambda: mem.entry(bank="c", entry_id="1"),
        lambda: mem.entries(bank="c", offset=-1),
        lambda: mem.entries(bank="c", limit=10**6),
        lambda: mem.create_bank(schema=BankSchema("c", D + 1, N, L, "fs")),
        lambda: mem.create_bank(schema=BankSchema("c", D, N, L, "fs", capacity=50, delta=0.3)),  # exists, no exist_ok
        lambda: mem.create_bank(schema={"name": "c"}),
        lambda: mem.prune(bank="c", criteria=PruneCriteria()),
        lambda: mem.prune(bank="c", criteria={"keep": 1}),
        lambda: mem.stats(bank="nope"),
    ):
        with pytest.raises(MemoryRejected) as ei:
            call()
        errors.append((ei.value.code, ei.value.message))
    out.append(errors)
    # a bad timeout is refused alike by every method, before anything happens
    bad = []
    for timeout in (-1.0, 0, math.nan, math.inf, "1", True):
        for call in (
            lambda: mem.create_bank(schema=BankSchema("t", D, N, L, "fs"), timeout=timeout),
            lambda: mem.list_banks(timeout=timeout),
            lambda: mem.insert(bank="c", keys=keys[0], values=vals[0], provenance=Provenance(), feature_space="fs", timeout=timeout),
            lambda: mem.retrieve(bank="c", queries=qs[0], top_n=4, feature_space="fs", timeout=timeout),
            lambda: mem.retrieve_many(requests=[RetrievalRequest("c", qs[0], 4, "fs")], timeout=timeout),
            lambda: mem.feedback(bank="c", ids=[1], success=True, timeout=timeout),
            lambda: mem.prune(bank="c", criteria=PruneCriteria(keep=0), timeout=timeout),
            lambda: mem.delete(bank="c", ids=[1], timeout=timeout),
            lambda: mem.stats(bank="c", timeout=timeout),
            lambda: mem.entries(bank="c", timeout=timeout),
            lambda: mem.entry(bank="c", entry_id=first.id, timeout=timeout),
        ):
            with pytest.raises(MemoryRejected) as ei:
                call()
            bad.append((ei.value.code, ei.value.message))
    assert all(code == ErrorCode.BAD_REQUEST and "timeout=" in msg for code, msg in bad)
    out.append(bad)
    out.append((mem.stats(bank="c")["entries"], [b.name for b in mem.list_banks()]))  # nothing changed
    return out


def test_local_and_remote_agree(memd):
    local = _scenario(LocalMemory())
    remote = _scenario(memd.client())
    assert len(local) == len(remote)
    for i, (a, b) in enumerate(zip(local, remote)):
        assert _wire_typed(a, b) == a, f"step {i} differs:\nlocal  {a}\nremote {b}"


def _wire_typed(local, remote):
    """The remote answers with the local message replaced where the typed wire format refused
    the request before the memory saw it (same code; the message names the field instead, e.g.
    "retrieve request: Expected `int`, got `str` - at `$.top_n`")."""
    if not (isinstance(local, list) and isinstance(remote, list) and len(local) == len(remote)):
        return remote
    out = []
    for x, y in zip(local, remote):
        typed = (isinstance(x, tuple) and isinstance(y, tuple) and len(x) == len(y) == 2 and x[0] == y[0]
                 and isinstance(y[1], str) and (" request: Expected `" in y[1] or y[1].startswith("request does not encode")))
        out.append(x if typed else y)
    return out


def _params(fn):
    return [(p.name, p.kind, p.default) for p in inspect.signature(fn).parameters.values()]


@pytest.mark.parametrize("name", sorted(Memory.__abstractmethods__))
def test_signatures_are_the_interface(name):
    want = _params(getattr(Memory, name))
    assert _params(getattr(LocalMemory, name)) == want, f"LocalMemory.{name}"
    assert _params(getattr(MemoryClient, name)) == want, f"MemoryClient.{name}"
    assert _params(getattr(ShardedMemory, name)) == want, f"ShardedMemory.{name}"
    timeout = inspect.signature(getattr(Memory, name)).parameters["timeout"]
    assert (timeout.kind, timeout.default) == (inspect.Parameter.KEYWORD_ONLY, None)


def test_remote_flag():
    assert Memory.remote is False and LocalMemory.remote is False and MemoryClient.remote is True and ShardedMemory.remote is True


# ---------------------------------------------------------------------------- open_memory
def test_open_memory_local_forms(tmp_path):
    with open_memory("local") as mem:
        assert type(mem) is LocalMemory and mem.store is None and not mem.remote
    with open_memory(f"local:{tmp_path / 'd'}", timeout=2.0) as mem:
        assert type(mem) is LocalMemory and mem.store is not None
        mem.create_bank(BankSchema("b", 4, 2, 3, "fs"))
    with open_memory(f"local:{tmp_path / 'd'}") as mem:  # durable: the bank is still there
        assert [b.name for b in mem.list_banks()] == ["b"]


@pytest.mark.parametrize("spec,why", [
    ("", "is not a non-empty string"),
    (None, "is not a non-empty string"),
    ("lokal", "unknown kind 'lokal'"),
    ("redis://x", "unknown kind 'redis'"),
    ("local:", "empty directory"),
    ("zenoh:", "names no endpoint"),
    ("zenoh:127.0.0.1:7447", "neither a Zenoh endpoint"),
    ("zenoh:tcp/127.0.0.1:7447,", "neither a Zenoh endpoint"),
    ("zenoh:/no/such/robot.json5", "does not exist"),
    ("/no/such/robot.json5", "does not exist"),
])
def test_open_memory_bad_specs(spec, why):
    with pytest.raises(ValueError) as ei:
        open_memory(spec)
    msg = str(ei.value)
    assert f"memory spec {spec!r}" in msg and why in msg and "zenoh:tcp/HOST:PORT" in msg and "local:/path/to/dir" in msg


def test_open_memory_bad_overrides():
    with pytest.raises(ValueError, match="mode='peer' applies only to zenoh"):
        open_memory("local", mode="peer")
    with pytest.raises(ValueError, match="timeout=-1"):
        open_memory("local", timeout=-1)
    with pytest.raises(ValueError, match="mode='server'"):
        open_memory("zenoh:tcp/127.0.0.1:7447", mode="server")


def test_open_memory_zenoh_endpoint_and_config(memd, tmp_path):
    with memd.client() as seed:
        seed.create_bank(BankSchema("z", 4, 2, 3, "fs"))
    with open_memory(f"zenoh:{memd.endpoint}", timeout=3.0) as mem:  # a Zenoh client of memd
        assert type(mem) is MemoryClient and mem.remote and mem.timeout == 3.0 and mem.zenoh_args.mode == "client"
        assert [b.name for b in _answering(mem)] == ["z"]
    conf = tmp_path / "robot.json5"
    conf.write_text('{mode: "peer", connect: {endpoints: ["%s"]}, scouting: {multicast: {enabled: false}}}' % memd.endpoint)
    for spec in (f"zenoh:{conf}", str(conf)):
        with open_memory(spec, timeout=3.0) as mem:
            assert type(mem) is MemoryClient
            assert [b.name for b in _answering(mem)] == ["z"]


def _answering(mem, wait=10.0):
    """A fresh client may not have its route yet: retry list_banks for a moment."""
    import time

    from skillmemo.protocol.errors import MemoryUnavailable

    t_end = time.monotonic() + wait
    while True:
        try:
            return mem.list_banks()
        except MemoryUnavailable:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.05)


# ---------------------------------------------------------------------------- every implementation
# qdrant-client's congruence style: every scenario below runs against every implementation
# (in-process, one memd, a sharded bank over one shard and over three real memd shards) and must
# observe what the in-process memory observes.  The scenarios are written so a sharded bank
# may observe the same: entry ids are compared by insertion order (a shard allocates ids in its
# own id space), pages sorted by it (a sharded page is ordered by shard), no capacity pruning and
# no ``keep`` (both are per shard), and refusals compared by code (a shard's message names it).
# Similarities are compared within 1e-5 (a shard's matrix product over its own rows may differ
# from one over all rows in the last float32 bits).
SD, SN, SL = 16, 4, 6
ROBOTS = [f"robot-{i}" for i in range(7)]
SOLO = ("solo",)
TRIO = ("a", "b", "c")


@pytest.fixture(scope="module")
def servers(tmp_path_factory):
    """One plain memd, one single-shard memd, three shard memds (``a`` the router ``b`` and ``c``
    connect to); stopped at the end of the module."""
    from skillmemo.memory_server.process import MemdProcess

    tmp = tmp_path_factory.mktemp("congruence")
    procs = {}
    try:
        procs["memd"] = MemdProcess(tmp / "memd").start()
        procs["solo"] = MemdProcess(tmp / "solo", shard="solo").start()
        procs["a"] = MemdProcess(tmp / "a", shard="a").start()
        for s in ("b", "c"):
            procs[s] = MemdProcess(tmp / s, shard=s, extra_args=("--connect", procs["a"].endpoint)).start()
        yield procs
    finally:
        for p in reversed(list(procs.values())):
            p.close()


def _open(kind, servers):
    if kind == "local":
        return LocalMemory()
    if kind == "memd":
        return servers["memd"].client(timeout=T)
    shards = SOLO if kind == "sharded-1" else TRIO
    mem = ShardedMemory(shards, connect=servers[shards[0]].endpoint, timeout=T, report_interval_s=0.02)
    deadline = time.monotonic() + 20
    while set(s for s, v in mem.shards_alive().items() if v) != set(shards):  # every shard's route is known
        assert time.monotonic() < deadline, f"shards {shards} not all visible"
        time.sleep(0.05)
    return mem


def _data(seed):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(5, SD))  # (5, d) skills; entries scatter around them
    k = (centres[rng.integers(0, 5, 40)] + 0.5 * rng.normal(size=(40, SD))).astype(np.float32)  # (40, d)
    v = rng.dirichlet(np.ones(SN), size=(40, SL)).astype(np.float32)  # (40, L, N)
    q = np.concatenate([centres + 0.2 * rng.normal(size=(5, SD)), rng.normal(size=(3, SD))]).astype(np.float32)  # (8, d)
    return k, v, q


class _Ids:
    """Entry ids by insertion order, so implementations with other id spaces compare."""

    def __init__(self):
        self.ids: list[int] = []

    def add(self, ids):
        self.ids += [i for i in ids if i not in self.ids]
        return [self.ids.index(i) for i in ids]

    def of(self, ids):
        return [self.ids.index(i) if i in self.ids else "?" for i in np.asarray(ids).tolist()]

    def unknown(self):
        return max(self.ids) + 1000  # in the last shard's id space, but no entry


def _results(ids, results):
    return [(ids.of(r.ids), r.similarities.tolist(), r.mean_similarity, r.reliable, r.delta,
             None if r.values is None else r.values.tolist()) for r in results]


def _settle(mem, bank, lookups):
    """Wait until the uses and failures of the retrievals so far are counted: a sharded client
    reports them in the background (usage reports), the others count them before answering."""
    flush = getattr(mem, "flush_usage", None)
    if flush is not None:
        flush()
    deadline = time.monotonic() + 20
    while True:
        es = mem.entries(bank=bank, limit=1000, timeout=T)
        if sum(e.uses + e.failures for e in es) >= lookups or time.monotonic() > deadline:
            return
        time.sleep(0.02)


def scenario_insert_and_retrieve(mem):
    k, v, q = _data(1)
    ids = _Ids()
    out = [mem.create_bank(schema=BankSchema("s-ret", SD, SN, SL, "fs", capacity=500, delta=0.5), timeout=T).to_wire()]
    provs = [Provenance(ROBOTS[i % len(ROBOTS)], f"t{i % 3}", f"ep{i}", 1e9 + i) for i in range(30)]
    out.append(ids.add(mem.insert(bank="s-ret", keys=k[:30], values=v[:30], provenance=provs, feature_space="fs",
                                  request_id="batch-1", timeout=T)))
    # the same request id again: the original ids, nothing stored
    out.append(ids.add(mem.insert(bank="s-ret", keys=k[:30], values=v[:30], provenance=provs, feature_space="fs",
                                  request_id="batch-1", timeout=T)))
    for i in range(30, 40):
        out.append(ids.add(mem.insert(bank="s-ret", keys=k[i], values=v[i], provenance=Provenance(ROBOTS[i % 3], "t", f"e{i}", 2e9),
                                      feature_space="fs", timeout=T)))
    for delta in (None, 0.95, -1.0):
        out.append(_results(ids, mem.retrieve(bank="s-ret", queries=q, top_n=4, feature_space="fs", delta=delta, timeout=T)))
    # a delta between two neighbouring means, so the gate decides differently for the queries on
    # either side (the same delta everywhere: the gap between them is far above float noise)
    means = sorted(r.mean_similarity for r in mem.retrieve(bank="s-ret", queries=q, top_n=4, feature_space="fs", delta=-1.0))
    gap = int(np.argmax(np.diff(means[2:7]))) + 2  # (the widest gap among the middle ones)
    assert means[gap + 1] - means[gap] > 1e-3
    mid = float(means[gap] + means[gap + 1]) / 2
    res = mem.retrieve(bank="s-ret", queries=q, top_n=4, feature_space="fs", delta=mid, timeout=T)
    assert 0 < sum(r.reliable for r in res) < len(res)
    out.append(_results(ids, res))
    out.append(ids.of(mem.retrieve(bank="s-ret", queries=q[0], top_n=100, feature_space="fs", timeout=T)[0].ids))
    many = mem.retrieve_many(requests=[
        RetrievalRequest("s-ret", q[0], 3, "fs"),
        RetrievalRequest("s-ret", q[1:4], 3, "fs"),
        RetrievalRequest("s-ret", q[4], 2, "fs", delta=0.99),
        RetrievalRequest("nope", q[0], 3, "fs"),
        RetrievalRequest("s-ret", np.full(SD, np.nan), 3, "fs"),
        RetrievalRequest("s-ret", q[5], 3, "other-fs"),
    ], timeout=T)
    out.append([a.code if isinstance(a, MemoryRejected) else _results(ids, a) for a in many])
    out.append(mem.stats(bank="s-ret", timeout=T)["entries"])
    return out


def scenario_usage_feedback_delete(mem):
    k, v, q = _data(2)
    ids = _Ids()
    mem.create_bank(schema=BankSchema("s-use", SD, SN, SL, "fs", capacity=500, delta=0.6), timeout=T)
    provs = [Provenance(ROBOTS[i % len(ROBOTS)], "t", f"ep{i}", 1e9 + i) for i in range(40)]
    ids.add(mem.insert(bank="s-use", keys=k, values=v, provenance=provs, feature_space="fs", timeout=T))
    lookups = 0
    for _ in range(3):
        rs = mem.retrieve(bank="s-use", queries=q, top_n=3, feature_space="fs", timeout=T)
        lookups += sum(len(r.ids) for r in rs)
    _settle(mem, "s-use", lookups)
    out = [sorted((ids.of([e.id])[0], e.uses, e.failures, e.last_used > 0) for e in mem.entries(bank="s-use", limit=100, timeout=T))]
    st = mem.stats(bank="s-use", timeout=T)
    out.append((st["entries"], st["retrievals"], st["reliable"], round(st["mean_similarity"], 4)))
    some = ids.ids[:5]
    out.append(mem.feedback(bank="s-use", ids=some + [ids.unknown()], success=True, timeout=T))
    out.append(mem.feedback(bank="s-use", ids=np.array(some[:2]), success=False, timeout=T))
    e = mem.entry(bank="s-use", entry_id=some[0], timeout=T)
    out.append((e.successes, e.outcome_failures, e.key.tolist(), e.value.tolist(), asdict(e.provenance)))
    rep = mem.prune(bank="s-use", criteria=PruneCriteria(min_failure_ratio=0.5, min_lookups=1), dry_run=True, timeout=T)
    out.append((rep.dry_run, sorted(zip(ids.of(rep.ids), rep.reasons))))
    rep = mem.prune(bank="s-use", criteria=PruneCriteria(min_failure_ratio=0.5, min_lookups=1), timeout=T)
    out.append((rep.dry_run, sorted(zip(ids.of(rep.ids), rep.reasons))))
    out.append(mem.delete(bank="s-use", ids=ids.ids[10:13] + [ids.unknown()], timeout=T))
    page = mem.entries(bank="s-use", limit=100, with_arrays=True, timeout=T)
    out.append(sorted((ids.of([e.id])[0], e.provenance.robot_id, e.key.tolist()) for e in page))
    out.append(mem.stats(bank="s-use", timeout=T)["entries"])
    return out


def scenario_refusals(mem):
    k, v, q = _data(3)
    mem.create_bank(schema=BankSchema("s-bad", SD, SN, SL, "fs", capacity=500), timeout=T)
    [first] = mem.insert(bank="s-bad", keys=k[0], values=v[0], provenance=Provenance("robot-1"), feature_space="fs", timeout=T)
    codes = []
    for call in (
        lambda: mem.insert(bank="s-bad", keys=k[:2, :5], values=v[:2], provenance=Provenance(), feature_space="fs"),
        lambda: mem.insert(bank="s-bad", keys=k[:2], values=v[:2], provenance=Provenance(), feature_space="other-fs"),
        lambda: mem.insert(bank="s-bad", keys=k[:2], values=v[:2], provenance=["robot", "robot"], feature_space="fs"),
        lambda: mem.insert(bank="s-bad", keys=k[:2], values=v[:2], provenance=Provenance(), feature_space="fs", request_id="a b"),
        lambda: mem.insert(bank="s-bad", keys=k[1], values=v[1], provenance=Provenance(created=-1.0), feature_space="fs"),
        lambda: mem.retrieve(bank="s-bad", queries=np.full(SD, np.nan), top_n=4, feature_space="fs"),
        lambda: mem.retrieve(bank="s-bad", queries=np.array(["a"] * SD), top_n=4, feature_space="fs"),
        lambda: mem.retrieve(bank="nope", queries=q[0], top_n=4, feature_space="fs"),
        lambda: mem.retrieve(bank="bad name!", queries=q[0], top_n=4, feature_space="fs"),
        lambda: mem.retrieve(bank="s-bad", queries=q[0], top_n=0, feature_space="fs"),
        lambda: mem.retrieve(bank="s-bad", queries=q[0], top_n=4, feature_space="fs", delta=2.0),
        lambda: mem.retrieve(bank="s-bad", queries=q[:, :3], top_n=4, feature_space="fs"),
        lambda: mem.retrieve_many(requests=[("s-bad", q[0], 4, "fs")]),
        lambda: mem.feedback(bank="s-bad", ids=[first], success=1),
        lambda: mem.feedback(bank="s-bad", ids=[1.5], success=True),
        lambda: mem.delete(bank="s-bad", ids=7),
        lambda: mem.entry(bank="s-bad", entry_id=first + 10**6),
        lambda: mem.entries(bank="s-bad", offset=-1),
        lambda: mem.create_bank(schema=BankSchema("s-bad", SD + 1, SN, SL, "fs")),
        lambda: mem.create_bank(schema={"name": "s-bad"}),
        lambda: mem.prune(bank="s-bad", criteria=PruneCriteria()),
        lambda: mem.stats(bank="nope"),
        lambda: mem.list_banks(timeout=-1.0),
    ):
        with pytest.raises(MemoryRejected) as ei:
            call()
        assert ei.value.message
        codes.append(ei.value.code)
    return [codes, mem.stats(bank="s-bad", timeout=T)["entries"]]  # nothing changed


SPLIT_LIMIT = 2048  # bytes per message for the remote clients of scenario_split: about 8 entries or 3 replies of top-4


def scenario_split(mem):
    """Batches larger than one message (the remote clients held to SPLIT_LIMIT bytes): a split
    insert lands every entry with its ids in row order, its retry with the same request id stores
    nothing, a split retrieval (and retrieve_many) answers what the whole one does in-process, and
    a batch with one bad row at its end is refused whole, before any piece is stored."""
    if mem.remote:
        mem.max_message_bytes = SPLIT_LIMIT
    k, v, q = _data(4)
    ids = _Ids()
    mem.create_bank(schema=BankSchema("s-split", SD, SN, SL, "fs", capacity=500, delta=0.5), timeout=T)
    provs = [Provenance(ROBOTS[i % len(ROBOTS)], "t", f"ep{i}", 1e9 + i) for i in range(40)]
    codes = []
    bad = v.copy()
    bad[-1, 0, 0] = np.nan  # the last row: in the last piece of a split
    for call in (
        lambda: mem.insert(bank="s-split", keys=k, values=bad, provenance=provs, feature_space="fs", request_id="split-0"),
        lambda: mem.insert(bank="s-split", keys=k, values=v, provenance=provs[:-1], feature_space="fs"),
        lambda: mem.retrieve(bank="s-split", queries=np.concatenate([q, np.full((1, SD), np.inf)]), top_n=4, feature_space="fs"),
    ):
        with pytest.raises(MemoryRejected) as ei:
            call()
        codes.append(ei.value.code)
    out = [codes, mem.stats(bank="s-split", timeout=T)["entries"]]
    first = mem.insert(bank="s-split", keys=k, values=v, provenance=provs, feature_space="fs", request_id="split-1", timeout=T)
    out.append(ids.add(first))
    again = mem.insert(bank="s-split", keys=k, values=v, provenance=provs, feature_space="fs", request_id="split-1", timeout=T)
    out.append((ids.add(again), again == first))
    # a single provenance for every row, and a split key batch of one shard's worth
    out.append(ids.add(mem.insert(bank="s-split", keys=k[:20] + 1.0, values=v[:20], provenance=Provenance("robot-9", "t", "e", 3e9),
                                  feature_space="fs", request_id="split-2", timeout=T)))
    st = mem.stats(bank="s-split", timeout=T)
    out.append((st["entries"], st["inserts"]))
    for delta in (None, -1.0):
        out.append(_results(ids, mem.retrieve(bank="s-split", queries=q, top_n=4, feature_space="fs", delta=delta, timeout=T)))
    many = mem.retrieve_many(requests=[
        RetrievalRequest("s-split", q, 4, "fs", delta=-1.0),
        RetrievalRequest("s-split", q[:2], 4, "fs"),
        RetrievalRequest("nope", q, 4, "fs"),
        RetrievalRequest("s-split", np.concatenate([q, np.full((1, SD), np.nan)]), 4, "fs"),
    ], timeout=T)
    out.append([a.code if isinstance(a, MemoryRejected) else _results(ids, a) for a in many])
    # each query counted once, the refused batches not at all (a sharded client reports them in the background)
    want, flush, deadline = 3 * len(q) + 2, getattr(mem, "flush_usage", None), time.monotonic() + 20
    while flush is not None and mem.stats(bank="s-split", timeout=T)["retrievals"] < want and time.monotonic() < deadline:
        flush()
        time.sleep(0.02)
    out.append(mem.stats(bank="s-split", timeout=T)["retrievals"])
    return out


SCENARIOS = [scenario_insert_and_retrieve, scenario_usage_feedback_delete, scenario_refusals, scenario_split]
IMPLEMENTATIONS = ["memd", "sharded-1", "sharded-3"]


def _close_to(a, b, path="$"):
    """Equal, floats within 1e-5; a message naming the first difference."""
    if isinstance(a, float) or isinstance(b, float):
        assert isinstance(a, (int, float)) and isinstance(b, (int, float)) and abs(a - b) <= 1e-5, f"{path}: {a!r} != {b!r}"
    elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        assert len(a) == len(b), f"{path}: length {len(a)} != {len(b)}: {a!r} vs {b!r}"
        for i, (x, y) in enumerate(zip(a, b)):
            _close_to(x, y, f"{path}[{i}]")
    elif isinstance(a, dict) and isinstance(b, dict):
        assert a.keys() == b.keys(), f"{path}: keys {sorted(a)} != {sorted(b)}"
        for key in a:
            _close_to(a[key], b[key], f"{path}.{key}")
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


@pytest.mark.parametrize("impl", IMPLEMENTATIONS)
@pytest.mark.parametrize("scenario", SCENARIOS, ids=lambda f: f.__name__.removeprefix("scenario_"))
def test_every_implementation_observes_what_local_does(scenario, impl, servers):
    with LocalMemory() as ref:
        want = scenario(ref)
    mem = _open(impl, servers)
    try:
        got = scenario(mem)
    finally:
        mem.close()
    _close_to(got, want)
