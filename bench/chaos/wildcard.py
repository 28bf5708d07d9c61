"""Wildcard-shard write drill: a write sent to every shard at once must be stored nowhere.

Three memd shards (``a`` the Zenoh router, ``b`` and ``c`` connected to it) hold one bank.  A
raw Zenoh client (no SkillMemo client: what a robot allowed ``skillmemo/v1/_shard/*/...`` by
the fleet's ACL can send) sends every write op -- insert, feedback, usage, delete, prune,
entries, entry and create -- with a well-formed payload, on each wildcard form of the shard
name (``*``, ``**`` and the sub-chunk forms ``a$*``, ``$*b``, ``$*c$*``), ``--rounds`` times.
Bars:

* every reply to a wildcard write is an error (``bad_request`` naming the wildcard), none ok;
* nothing changed on any shard: entries, their uses and outcomes, ``inserts`` and the bank list;
* the fan-out reads still fan out: ``retrieve`` and ``stats`` (bank and admin) on ``_shard/*``
  get one ok reply per shard, and a write on a shard's own key is still served.

    .venv/bin/python bench/chaos/wildcard.py              # rewrites its section of RELIABILITY.md
    .venv/bin/python bench/chaos/wildcard.py --rounds 5 --no-report

``tests/chaos/test_wildcard.py`` runs a short variant.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from _report import finish, load_average  # a sibling module: bench/chaos is on sys.path when a drill runs

ROOT = Path(__file__).resolve().parents[2]
BANK = "wild"
D, N, L = 8, 3, 4
SHARDS = ("a", "b", "c")
WILDCARDS = ("*", "**", "a$*", "$*b", "$*c$*")
WRITE_OPS = ("insert", "feedback", "usage", "delete", "prune", "entries", "entry", "create")
REPORT_BEGIN = "<!-- wildcard:begin -->"
REPORT_END = "<!-- wildcard:end -->"


@dataclass
class WildcardResult:
    rounds: int
    queries: int = 0  # wildcard write queries sent
    replies_ok: int = 0  # must be 0
    replies_err: int = 0
    codes: dict = field(default_factory=dict)
    unnamed: int = 0  # error replies that do not name the wildcard or the shard
    changed: list[str] = field(default_factory=list)  # what changed on a shard (must be empty)
    fanout_ok: dict = field(default_factory=dict)  # fan-out read -> ok replies per query (3 expected)
    own_key_insert_ok: bool = False
    load: str = ""
    seconds: float = 0.0

    def ok(self) -> bool:
        return (self.queries > 0 and self.replies_ok == 0 and self.unnamed == 0 and not self.changed
                and all(v == len(SHARDS) for v in self.fanout_ok.values()) and self.own_key_insert_ok)


def _payloads(ids: list[int]) -> dict[str, bytes]:
    from skillmemo.protocol import wire

    V = wire.SCHEMA_VERSION
    rng = np.random.default_rng(1)
    k = rng.normal(size=(1, D)).astype(np.float32)  # (1, d)
    v = rng.dirichlet(np.ones(N), size=(1, L)).astype(np.float32)  # (1, L, N)
    return {
        "insert": wire.encode(wire.InsertRequest(v=V, keys=wire.array(k), values=wire.array(v), prov=wire.ProvenanceWire("r0"),
                                                 feature_space="fs", request_id="wild-1")),
        "feedback": wire.encode(wire.FeedbackRequest(v=V, ids=ids, success=False)),
        "usage": wire.encode(wire.UsageRequest(v=V, used=ids, failed=ids)),
        "delete": wire.encode(wire.DeleteRequest(v=V, ids=ids)),
        "prune": wire.encode(wire.PruneRequest(v=V, criteria={"older_than_s": 0.0})),
        "entries": wire.encode(wire.EntriesRequest(v=V, limit=10)),
        "entry": wire.encode(wire.EntryRequest(v=V, id=ids[0])),
        "create": wire.encode(wire.CreateRequest(v=V, schema=wire.SchemaWire(name="wild2", key_dim=D, n_experts=N,
                                                                               segment_len=L, feature_space="fs"))),
    }


def _snapshot(mem) -> dict:
    """What a write could change: per shard, its banks, entries, inserts and usage."""
    st = mem.stats(BANK)
    out = {"banks": sorted(b.name for b in mem.list_banks())}
    for s, b in sorted(st["shards"].items()):
        out[s] = (b["entries"], b["inserts"])
    out["usage"] = sorted((e.id, e.uses, e.failures, e.successes, e.outcome_failures) for e in mem.entries(BANK, 0, 1000))
    return out


def run(workdir: Path, rounds: int = 20) -> WildcardResult:
    import zenoh

    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol import codec, keys
    from skillmemo.protocol.schema import BankSchema, Provenance
    from skillmemo.client.session import ZenohArgs
    from skillmemo.client.sharded import ShardedMemory

    res = WildcardResult(rounds=rounds)
    t0 = time.monotonic()
    procs = []
    for s in SHARDS:
        connect = ("--connect", procs[0].endpoint) if procs else ()
        procs.append(MemdProcess(workdir / f"shard-{s}", shard=s, extra_args=connect))
    try:
        for p in procs:
            p.start(wait=60)
        mem = ShardedMemory(SHARDS, connect=procs[0].endpoint, timeout=5.0, report_interval_s=3600)
        zs = ZenohArgs(mode="client", connect=[procs[0].endpoint]).open()
        try:
            mem.create_bank(BankSchema(BANK, D, N, L, "fs", capacity=1000))
            rng = np.random.default_rng(0)
            ids = []
            for r in range(9):  # entries on every shard (routed by robot id)
                ids += mem.insert(BANK, rng.normal(size=(2, D)), rng.dirichlet(np.ones(N), size=(2, L)), Provenance(f"robot-{r}"), "fs")
            mem.flush_usage()
            before = _snapshot(mem)
            payloads = _payloads(ids)
            codes = Counter()
            for _ in range(rounds):
                for w in WILDCARDS:
                    for op in WRITE_OPS:
                        bank = keys.ADMIN if op == "create" else BANK
                        key = f"{keys.PREFIX}/{keys.SHARD}/{w}/{bank}/{op}"
                        replies = list(zs.get(key, payload=payloads[op], timeout=5.0, target=zenoh.QueryTarget.ALL,
                                              consolidation=zenoh.ConsolidationMode.NONE))
                        res.queries += 1
                        for rep in replies:
                            if rep.ok is not None:
                                res.replies_ok += 1
                                continue
                            res.replies_err += 1
                            err = codec.decode(rep.err.payload.to_bytes())
                            codes[err.get("code")] += 1
                            if "wildcard shard name" not in err.get("message", "") or err.get("shard") not in SHARDS:
                                res.unnamed += 1
            res.codes = dict(codes)
            after = _snapshot(mem)
            res.changed = [k for k in before if before[k] != after[k]]
            # the fan-out reads still fan out, one ok reply per shard
            q = wire_retrieve(rng)
            for name, key, payload in (("retrieve", keys.shard_fanout_key(BANK, "retrieve"), q),
                                       ("stats", keys.shard_fanout_key(BANK, "stats"), None),
                                       ("admin stats", keys.shard_fanout_key(keys.ADMIN, "stats"), None),
                                       ("banks", keys.shard_fanout_key(keys.ADMIN, "banks"), None)):
                replies = list(zs.get(key, payload=payload, timeout=5.0, target=zenoh.QueryTarget.ALL,
                                      consolidation=zenoh.ConsolidationMode.NONE))
                res.fanout_ok[name] = sum(rep.ok is not None for rep in replies)
            own = list(zs.get(keys.shard_bank_key("a", BANK, "insert"), payload=payloads["insert"], timeout=5.0))
            res.own_key_insert_ok = len(own) == 1 and own[0].ok is not None and mem.stats(BANK)["shards"]["a"]["entries"] == before["a"][0] + 1
        finally:
            zs.close()
            mem.close()
    finally:
        for p in reversed(procs):
            p.close()
    res.load = load_average()
    res.seconds = round(time.monotonic() - t0, 1)
    return res


def wire_retrieve(rng) -> bytes:
    from skillmemo.protocol import wire

    q = rng.normal(size=D).astype(np.float32)  # (d,)
    return wire.encode(wire.RetrieveRequest(v=wire.SCHEMA_VERSION, q=wire.array(q), top_n=3, feature_space="fs", ungated=True))


def report_section(r: WildcardResult, command: str) -> str:
    codes = ", ".join(f"{c} {n}" for c, n in sorted(r.codes.items())) or "-"
    fan = ", ".join(f"{k} {v}/{len(SHARDS)}" for k, v in r.fanout_ok.items())
    lines = [
        REPORT_BEGIN,
        f"Measured {time.strftime('%Y-%m-%d')} on this machine with `{command}` ({r.load}):",
        "",
        "| wildcard-shard writes, 3 shards | value |",
        "|---|---|",
        f"| write queries on a wildcard shard name ({len(WRITE_OPS)} ops x {len(WILDCARDS)} wildcards x {r.rounds} rounds) | {r.queries} |",
        f"| ok replies / error replies (codes) | **{r.replies_ok}** / {r.replies_err} ({codes}) |",
        f"| error replies not naming the wildcard and the shard | {r.unnamed} |",
        f"| what changed on any shard (entries, inserts, usage, outcomes, banks) | **{', '.join(r.changed) or 'nothing'}** |",
        f"| fan-out reads on `_shard/*`: ok replies | {fan} |",
        f"| an insert on a shard's own key still served | {'yes' if r.own_key_insert_ok else 'NO'} |",
        REPORT_END,
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=20, help="rounds of every write op on every wildcard (default 20)")
    p.add_argument("--report", default=str(ROOT / "RELIABILITY.md"), help="file whose measured section is rewritten")
    p.add_argument("--no-report", action="store_true", help="print the results only")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="skillmemo-wildcard-") as tmp:
        res = run(Path(tmp), args.rounds)
    return finish(res, report_section, "wildcard.py", argv, args.report, args.no_report, REPORT_BEGIN, REPORT_END, res.ok())


if __name__ == "__main__":
    sys.exit(main())
