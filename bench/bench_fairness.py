"""Fairness: small retrievals while large ones run, and memd's memory while they do.

    python bench/bench_fairness.py            # 150 small retrievals alone, then beside 4 large clients
    python bench/bench_fairness.py --large 2 --small 300

A 20,000-entry bank (d = 8, N = 5, L = 8).  ``--large`` client processes send 1024-query,
top-256 retrievals without pause (32 KB requests, 40 MB replies); the small client measures one
top-4 retrieval at a time, alone first (the baseline of the same run), then beside them.  Prints
the small retrieval's p50 / p95 alone and beside the large ones, their ratio, the large round
trip, and memd's RSS growth against one large reply, with the load average; writes
bench/results/fairness.json.

Targets (what tests/memory_server/test_fairness.py asserted before timing bounds left the tests):
the small p50 beside the large ones at most max(5x alone, 10 ms), its p95 at most 100 ms (before
the large lane, the small median waited 334-567 ms behind one large request).  The test keeps the
parts that are not speed: every small retrieval is answered while large ones are in flight, much
faster than a large one (so none waited behind one), and memd's memory stays within 8x a reply.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from skillmemo.protocol.schema import BankSchema, Provenance

D, N, L, M = 8, 5, 8, 20_000

_LARGE_CLIENT = textwrap.dedent("""
    import json, sys, time, numpy as np
    from pathlib import Path
    from skillmemo.client.client import MemoryClient
    c = MemoryClient(sys.argv[1], mode="peer", timeout=600)  # a large round trip took 53 s at load 30
    q = np.random.default_rng(int(sys.argv[3])).normal(size=(1024, 8)).astype(np.float32)  # (1024, d): 32 KB
    Path(sys.argv[4]).touch()  # connected: about to send
    rtt = []
    while not Path(sys.argv[2]).exists():
        t = time.perf_counter()
        c.retrieve("b", q, 256, "fs", delta=-1.0, timeout=600)  # every result reliable: values included
        rtt.append(time.perf_counter() - t)
    print(json.dumps(rtt))
""")


@dataclass
class FairnessResult:
    alone_s: list  # small retrieval round trips with no large client
    during_s: list  # the same beside the large clients
    large_s: list  # every large round trip
    base_rss_mb: float
    peak_rss_mb: float
    reply_mb: float  # the values of one large answer, (1024, 256, L, N) float32
    server_large: int  # memd's count of requests it served in the large lane

    @property
    def large_done(self) -> int:
        return len(self.large_s)

    def line(self) -> str:
        a, d, g = (np.asarray(x) * 1e3 for x in (self.alone_s, self.during_s, self.large_s))
        return (f"small retrieval alone p50 {np.median(a):.2f} ms p95 {np.percentile(a, 95):.2f} ms; beside "
                f"{'large' if not len(g) else f'{len(g)} large (p50 {np.median(g):.0f} ms)'}: p50 {np.median(d):.2f} ms "
                f"p95 {np.percentile(d, 95):.2f} ms max {d.max():.1f} ms; memd RSS {self.base_rss_mb:.0f} MB -> peak "
                f"{self.peak_rss_mb:.0f} MB (+{self.peak_rss_mb - self.base_rss_mb:.0f} MB, one large reply {self.reply_mb:.0f} MB)")


def vm_mb(pid: int, field: str) -> float:
    """VmRSS / VmHWM of a process, MB."""
    for line in open(f"/proc/{pid}/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise KeyError(field)


def small_round_trips(c, rng, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        [r] = c.retrieve("b", rng.normal(size=D), 4, "fs", timeout=30)
        out.append(time.perf_counter() - t0)
        assert len(r.ids) == 4
        time.sleep(0.002)
    return out


def run_fairness(memd, tmp: Path, *, large: int = 4, small: int = 150, ready_timeout: float = 300.0) -> FairnessResult:
    """Fill bank ``b`` of ``memd`` (a started MemdProcess), measure ``small`` small retrievals
    alone, start ``large`` large clients, wait until every one has sent, measure again, stop them."""
    c = memd.client(timeout=120)
    c.create_bank(BankSchema("b", D, N, L, "fs", capacity=M))
    rng = np.random.default_rng(0)
    for _ in range(0, M, 5000):
        c.insert("b", rng.normal(size=(5000, D)), rng.dirichlet(np.ones(N), size=(5000, L)), Provenance("r"), "fs")
    alone = small_round_trips(c, rng, small)
    base_rss = vm_mb(memd.proc.pid, "VmRSS")
    stop = tmp / "stop"
    stop.unlink(missing_ok=True)
    script = tmp / "large_client.py"
    script.write_text(_LARGE_CLIENT)
    ready = [tmp / f"ready-{i}" for i in range(large)]
    procs = [subprocess.Popen([sys.executable, str(script), memd.endpoint, str(stop), str(i), str(ready[i])],
                              stdout=subprocess.PIPE, text=True) for i in range(large)]
    try:
        end = time.monotonic() + ready_timeout  # a deadline for start-up on a loaded machine, not a speed bound
        while not all(p.exists() for p in ready):
            if time.monotonic() > end or any(p.poll() is not None for p in procs):
                raise RuntimeError("the large clients did not start")
            time.sleep(0.05)
        time.sleep(0.5)  # their first requests are in flight
        during = small_round_trips(c, rng, small)
    finally:
        stop.touch()
        outs = [p.communicate(timeout=900)[0] for p in procs]
    large_s = [x for o in outs for x in json.loads(o or "[]")]
    return FairnessResult(alone_s=alone, during_s=during, large_s=large_s, base_rss_mb=base_rss,
                          peak_rss_mb=vm_mb(memd.proc.pid, "VmHWM"), reply_mb=1024 * 256 * L * N * 4 / 2**20,
                          server_large=int(c.server_stats()["server"]["large"]))


def main(argv=None) -> int:
    from _common import save, verdict

    from skillmemo.memory_server.process import MemdProcess

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--large", type=int, default=4, help="large client processes (default 4)")
    ap.add_argument("--small", type=int, default=150, help="small retrievals measured alone and beside them (default 150)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="skillmemo-bench-fairness-") as tmp:
        with MemdProcess(Path(tmp) / "memd").start() as memd:
            res = run_fairness(memd, Path(tmp), large=args.large, small=args.small)
    load = os.getloadavg()
    p50_alone, p50_during = float(np.median(res.alone_s)), float(np.median(res.during_s))
    p95_during = float(np.percentile(res.during_s, 95))
    bar = max(5 * p50_alone, 0.010)
    print(res.line())
    print(f"load {load[0]:.1f}; small p50 beside / alone {p50_during / p50_alone:.1f}x; "
          f"p50 {p50_during * 1e3:.2f} ms vs max(5x alone, 10 ms) = {bar * 1e3:.1f} ms: {verdict(p50_during, bar)}; "
          f"p95 {p95_during * 1e3:.1f} ms vs 100 ms: {verdict(p95_during, 0.100)}; RSS +{res.peak_rss_mb - res.base_rss_mb:.0f} MB "
          f"vs 8x reply {8 * res.reply_mb:.0f} MB: {verdict(res.peak_rss_mb - res.base_rss_mb, 8 * res.reply_mb)}")
    path = save("fairness", {"load": load, **asdict(res)})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
