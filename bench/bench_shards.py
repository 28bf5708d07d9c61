"""Sharded retrieval (issue 11): three memd shards against one memd holding the same entries.

    python bench/bench_shards.py            # M = 30,000, about 2 minutes on 2 cores
    python bench/bench_shards.py --quick    # fewer samples, M = 30,000
    python bench/bench_shards.py --entries 3000 --index auto

Both sides hold the same M entries (d = 256, N = 5, L = 16; top-8): one plain memd, and three
``skillmemo-memd --shard`` processes (shard ``a`` the Zenoh router, ``b`` and ``c`` connected to
it) fed through ``ShardedMemory`` (each robot's entries on its shard).  The calls are
interleaved, one to each side in turn, so both see the same machine load.  Prints the p50 / p99
of a single-query retrieval round trip of each, and the ratio three shards / one memd (target
<= 1.5x), with the machine's load average; writes bench/results/shards.json.

What the ratio holds: a sharded retrieval is one query answered by three processes, merged in
the client; each shard searches a third of the entries, so with a search-bound bank (exact
index, large M) the shards' parallel search offsets the extra replies, while with a small or IVF
bank the extra replies and the merge are what is left.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import save, summary_us, verdict

from skillmemo.memory_server.process import MemdProcess
from skillmemo.protocol.schema import BankSchema, Provenance
from skillmemo.client.sharded import ShardedMemory

D, N, L, TOP = 256, 5, 16, 8
SHARDS = ("a", "b", "c")
TARGET = 1.5


def fill(mem, m: int, seed: int = 0, batch: int = 2000) -> None:
    rng = np.random.default_rng(seed)
    for a in range(0, m, batch):
        n = min(batch, m - a)
        keys = rng.normal(size=(n, D)).astype(np.float32)  # (n, d)
        vals = np.full((n, L, N), 1.0 / N, np.float32)  # (n, L, N)
        mem.insert("bench", keys, vals, [Provenance(f"robot-{(a + i) % 30}") for i in range(n)], "fs", timeout=120.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer samples")
    ap.add_argument("--entries", type=int, default=30_000, help="total entries M (default 30000)")
    ap.add_argument("--index", default="exact", choices=("exact", "ivf", "auto"), help="the bank's index (default exact)")
    args = ap.parse_args()
    n_calls = 400 if args.quick else 2000
    schema = BankSchema("bench", key_dim=D, n_experts=N, segment_len=L, feature_space="fs", capacity=args.entries,
                        delta=0.0, index=args.index)
    with tempfile.TemporaryDirectory(prefix="skillmemo-bench-shards-") as tmp:
        tmp = Path(tmp)
        procs: list[MemdProcess] = []
        try:
            one = MemdProcess(tmp / "one")
            procs.append(one.start())
            for name in SHARDS:
                extra = ("--connect", procs[1].endpoint) if len(procs) > 1 else ()
                procs.append(MemdProcess(tmp / f"shard-{name}", shard=name, extra_args=extra).start())
            single = one.client(timeout=5.0)
            sharded = ShardedMemory(SHARDS, connect=procs[1].endpoint, timeout=5.0)
            try:
                single.create_bank(schema)
                sharded.create_bank(schema)
                t0 = time.perf_counter()
                fill(single, args.entries)
                fill(sharded, args.entries)
                print(f"filled both with {args.entries} entries in {time.perf_counter() - t0:.1f} s; "
                      f"per shard: {[sharded.stats('bench')['shards'][s]['entries'] for s in SHARDS]}")
                rng = np.random.default_rng(1)
                queries = rng.normal(size=(64, D)).astype(np.float32)  # (64, d)
                for i in range(30):  # warm both
                    single.retrieve("bench", queries[i % 64], TOP, "fs")
                    sharded.retrieve("bench", queries[i % 64], TOP, "fs")
                t_one, t_three, partial = [], [], 0
                load0 = os.getloadavg()
                for i in range(n_calls):
                    q = queries[i % 64]
                    a = time.perf_counter()
                    single.retrieve("bench", q, TOP, "fs")
                    b = time.perf_counter()
                    [r] = sharded.retrieve("bench", q, TOP, "fs")
                    c = time.perf_counter()
                    t_one.append(b - a)
                    t_three.append(c - b)
                    partial += r.partial
                load1 = os.getloadavg()
            finally:
                sharded.close()
        finally:
            for p in reversed(procs):
                p.close()
    one_s, three_s = summary_us(t_one), summary_us(t_three)
    ratio = three_s["p50_us"] / one_s["p50_us"]
    ratio99 = three_s["p99_us"] / one_s["p99_us"]
    print(f"load average (1, 5, 15 min) before {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, after {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    print(f"one memd    M={args.entries} index={args.index}: p50 {one_s['p50_us']:.0f} us  p99 {one_s['p99_us']:.0f} us")
    print(f"three shards M={args.entries // 3} each:      p50 {three_s['p50_us']:.0f} us  p99 {three_s['p99_us']:.0f} us  "
          f"partial replies {partial}/{n_calls}")
    print(f"ratio three shards / one memd: p50 {ratio:.2f}x (target <= {TARGET}x: {verdict(ratio, TARGET)}), p99 {ratio99:.2f}x")
    save("shards", {"entries": args.entries, "index": args.index, "top_n": TOP, "calls": n_calls, "quick": args.quick,
                    "one_memd": one_s, "three_shards": three_s, "ratio_p50": ratio, "ratio_p99": ratio99,
                    "partial": partial, "loadavg_before": load0, "loadavg_after": load1, "target_ratio": TARGET})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
