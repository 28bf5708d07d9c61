"""How evenly inserts spread over shards with few robots.

Computed for 3, 10 and 30 robots (30,000 entries, robot ids without episodes: the uneven case
the issue saw): the old routing (rendezvous on the robot id alone, reproduced here as the
baseline) against the shipped one (:func:`skillmemo.client.sharded.owners_of_entries`:
rendezvous per entry on its provenance and key).  Then the real thing: three shard processes,
30 robots' entries inserted through ``ShardedMemory``, each shard's entry count read back.

    .venv/bin/python bench/chaos/routing.py                 # writes RELIABILITY.md
    .venv/bin/python bench/chaos/routing.py --no-report
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from _report import add_report_args, finish  # a sibling module: bench/chaos is on sys.path when a drill runs

ROOT = Path(__file__).resolve().parents[2]
REPORT_BEGIN = "<!-- routing:begin -->"
REPORT_END = "<!-- routing:end -->"
SHARDS = ("a", "b", "c")
D, N, L = 16, 3, 4


def by_robot(robot_id: str, shards) -> str:
    """The old routing, as the baseline: rendezvous on (shard, robot id)."""
    return max(shards, key=lambda s: hashlib.blake2b(f"{s}\0{robot_id}".encode(), digest_size=8).digest())


def _spread(owners) -> list[int]:
    c = Counter(owners)
    return [c.get(s, 0) for s in SHARDS]


@dataclass
class RoutingResult:
    entries: int
    computed: dict = field(default_factory=dict)  # robots -> {"by_robot": [a, b, c], "per_entry": [a, b, c]}
    real: list = field(default_factory=list)  # entries per shard, read back from three real shards
    load: float = 0.0

    def ok(self) -> bool:
        ideal = self.entries / len(SHARDS)
        sd = (self.entries * (1 / 3) * (2 / 3)) ** 0.5  # a fair 3-sided die
        return bool(self.real) and sum(self.real) == self.entries and all(abs(x - ideal) < 6 * sd for x in self.real)


def run_routing(workdir: Path, entries: int = 30_000) -> RoutingResult:
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol.schema import BankSchema, Provenance
    from skillmemo.client.sharded import ShardedMemory, owners_of_entries

    res = RoutingResult(entries)
    rng = np.random.default_rng(0)
    k = rng.normal(size=(entries, D)).astype(np.float32)  # (B, d)
    v = rng.dirichlet(np.ones(N), size=(entries, L)).astype(np.float32)  # (B, L, N)
    for robots in (3, 10, 30):
        prov = [Provenance(f"robot-{i % robots}") for i in range(entries)]
        res.computed[robots] = {"by_robot": _spread(by_robot(p.robot_id, SHARDS) for p in prov),
                                "per_entry": _spread(owners_of_entries(k, prov, SHARDS))}
    workdir.mkdir(parents=True, exist_ok=True)
    procs = []
    try:
        for s in SHARDS:
            extra = ("--connect", procs[0].endpoint) if procs else ()
            procs.append(MemdProcess(workdir / f"shard-{s}", shard=s, extra_args=extra).start())
        with ShardedMemory(SHARDS, connect=procs[0].endpoint, timeout=60.0) as mem:
            mem.create_bank(BankSchema("r", D, N, L, "fs", capacity=entries))
            for a in range(0, entries, 3000):  # as bench_shards inserts: 30 robots, no episodes
                mem.insert("r", k[a : a + 3000], v[a : a + 3000], [Provenance(f"robot-{(a + i) % 30}") for i in range(3000)], "fs")
            per = mem.stats("r")["shards"]
            res.real = [per[s]["entries"] for s in SHARDS]
        res.load = round(os.getloadavg()[0], 2)
    finally:
        for p in procs:
            p.close()
    return res


def report_section(r: RoutingResult, command: str) -> str:
    fmt = lambda xs: " / ".join(f"{x:,}" for x in xs)  # noqa: E731
    lines = [
        REPORT_BEGIN,
        f"Measured {time.strftime('%Y-%m-%d')} on this machine with `{command}` (load {r.load}):",
        "",
        f"| {r.entries:,} entries over shards a / b / c | by robot id (before) | per entry (now) |",
        "|---|---|---|",
        *(f"| {robots} robots, computed | {fmt(c['by_robot'])} | {fmt(c['per_entry'])} |" for robots, c in r.computed.items()),
        f"| 30 robots, three real shards (`skillmemo-mem stats`) | - | **{fmt(r.real)}** |",
        REPORT_END,
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--entries", type=int, default=30_000)
    add_report_args(p, ROOT / "RELIABILITY.md")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="skillmemo-routing-") as tmp:
        res = run_routing(Path(args.workdir or tmp), args.entries)
    return finish(res, report_section, "routing.py", argv, args.report, args.no_report, REPORT_BEGIN, REPORT_END, res.ok())


if __name__ == "__main__":
    sys.exit(main())
