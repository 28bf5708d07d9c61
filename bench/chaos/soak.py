"""Soak: 8 robot processes on one memd, mixed retrieve / insert / feedback on a full bank.

Each robot process runs a loop for ``--seconds`` (70 % retrievals, 20 % inserts with a request id,
10 % feedback against ids it retrieved) and counts what memd acknowledged; the bank starts at
its capacity, so every insert also prunes.  At the end the server's counters are checked against
the sum of what the clients saw, and memd's RSS, sampled every half second, must stay flat:

* 0 errors (no MemoryRejected, no MemoryUnavailable) in any robot;
* ``inserts``, ``retrievals``, ``feedback`` exactly the clients' sums; entries are conserved
  (entries before + inserted - prunes == entries after, exactly) and the bank stays full within one
  prune batch (a full bank removes ``max(overflow, ceil(PRUNE_BATCH * capacity))`` at once);
* RSS of the last quarter of the run within 10 % (+5 MB) of the second quarter's (memd runs with
  ``--request-id-window 2000`` so that its exactly-once window, which grows until it is full by
  design, fills within seconds).

    .venv/bin/python bench/chaos/soak.py                  # 8 robots, 120 s, writes RELIABILITY.md
    .venv/bin/python bench/chaos/soak.py --seconds 20 --no-report

``tests/chaos/test_soak.py`` runs a short variant (marked ``slow``).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skillmemo.memory_server.bank import PRUNE_BATCH

from _report import finish  # a sibling module: bench/chaos is on sys.path when a drill runs

ROOT = Path(__file__).resolve().parents[2]
BANK = "soak"
D, N, L, CAPACITY = 64, 5, 8, 5000
REQUEST_ID_WINDOW = 2000
REPORT_BEGIN = "<!-- soak:begin -->"
REPORT_END = "<!-- soak:end -->"


def robot_main(args) -> int:
    """One robot: its counts as JSON on stdout."""
    from skillmemo.client.client import MemoryClient
    from skillmemo.protocol.errors import MemoryRejected, MemoryUnavailable
    from skillmemo.protocol.schema import Provenance

    rng = np.random.default_rng(args.seed)
    mem = MemoryClient(args.endpoint, mode="peer", timeout=args.timeout)
    counts = {"retrieve_calls": 0, "retrievals": 0, "insert_calls": 0, "inserted": 0, "feedback": 0, "errors": 0,
              "error_samples": [], "latency_ms": []}
    seen: list[int] = []
    t_end = time.monotonic() + args.seconds
    seq = 0
    try:
        while time.monotonic() < t_end:
            r = rng.random()
            try:
                if r < 0.7:
                    q = rng.normal(size=(int(rng.integers(1, 4)), D)).astype(np.float32)  # (Q, d)
                    t0 = time.perf_counter()
                    res = mem.retrieve(BANK, q, 4, "fs", delta=-1.0)
                    counts["latency_ms"].append((time.perf_counter() - t0) * 1e3)
                    counts["retrieve_calls"] += 1
                    counts["retrievals"] += len(res)
                    seen = [int(i) for i in res[0].ids][:4]
                elif r < 0.9:
                    b = int(rng.integers(1, 5))
                    k = rng.normal(size=(b, D)).astype(np.float32)  # (B, d)
                    v = rng.dirichlet(np.ones(N), size=(b, L)).astype(np.float32)  # (B, L, N)
                    ids = mem.insert(BANK, k, v, Provenance(f"robot-{args.robot}", "soak", f"e{seq}"), "fs",
                                     request_id=f"robot-{args.robot}-{seq}")
                    seq += 1
                    counts["insert_calls"] += 1
                    counts["inserted"] += len(ids)
                else:
                    mem.feedback(BANK, seen, bool(rng.random() < 0.5))
                    counts["feedback"] += 1
            except (MemoryRejected, MemoryUnavailable) as exc:
                counts["errors"] += 1
                if len(counts["error_samples"]) < 5:
                    counts["error_samples"].append(str(exc))
    finally:
        mem.close()
    lat = counts.pop("latency_ms")
    counts["retrieve_p50_ms"] = float(np.median(lat)) if lat else None
    counts["retrieve_p99_ms"] = float(np.percentile(lat, 99)) if lat else None
    print(json.dumps(counts))
    return 0


@dataclass
class SoakResult:
    robots: int
    seconds: float
    calls: int = 0
    errors: int = 0
    error_samples: list = field(default_factory=list)
    client: dict = field(default_factory=dict)  # the clients' sums
    server: dict = field(default_factory=dict)  # memd's counters
    mismatches: list = field(default_factory=list)
    rss_mb: list = field(default_factory=list)  # sampled every 0.5 s
    rss_growth_mb: float = 0.0
    retrieve_p50_ms: float = 0.0
    retrieve_p99_ms: float = 0.0
    qps: float = 0.0

    def ok(self) -> bool:
        return self.errors == 0 and not self.mismatches and self.calls > 0 and self.rss_flat()

    def rss_flat(self) -> bool:
        q = max(len(self.rss_mb) // 4, 1)
        early, late = np.mean(self.rss_mb[q : 2 * q] or self.rss_mb[:1]), np.mean(self.rss_mb[-q:])
        self.rss_growth_mb = round(float(late - early), 1)
        return late <= early * 1.10 + 5


def _rss(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def run_soak(workdir: str | Path, robots: int = 8, seconds: float = 120.0, seed: int = 0, call_timeout: float = 2.0) -> SoakResult:
    """``call_timeout``: each robot's MemoryClient timeout; a call past it counts as an error (the
    drill's 2 s is a speed bar too; the short test gives a loaded machine 30 s)."""
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol.schema import BankSchema, Provenance

    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    res = SoakResult(robots, seconds)
    # a small exactly-once window, so that it fills within seconds and a flat RSS means no leak
    with MemdProcess(work / "data", log_path=work / "memd.log", extra_args=("--request-id-window", str(REQUEST_ID_WINDOW))
                     ).start(wait=60) as memd:
        c = memd.client(timeout=30)
        c.create_bank(BankSchema(BANK, D, N, L, "fs", capacity=CAPACITY, delta=0.0))
        rng = np.random.default_rng(seed)
        c.insert(BANK, rng.normal(size=(CAPACITY, D)), rng.dirichlet(np.ones(N), size=(CAPACITY, L)), Provenance("seed"), "fs")
        before = c.stats(BANK)
        procs = [subprocess.Popen([sys.executable, __file__, "robot", "--endpoint", memd.endpoint, "--robot", str(i),
                                   "--seed", str(seed * 100 + i), "--seconds", str(seconds),
                                   "--timeout", str(call_timeout)],
                                  stdout=subprocess.PIPE, stderr=open(work / f"robot-{i}.err", "wb")) for i in range(robots)]
        t0 = time.monotonic()
        while any(p.poll() is None for p in procs):
            res.rss_mb.append(round(_rss(memd.proc.pid), 1))
            time.sleep(0.5)
        wall = time.monotonic() - t0
        outs = [json.loads(p.communicate()[0].decode().strip().splitlines()[-1]) for p in procs]
        after = c.stats(BANK)
    keys = ("retrieve_calls", "retrievals", "insert_calls", "inserted", "feedback", "errors")
    res.client = {k: sum(o[k] for o in outs) for k in keys}
    res.errors = res.client["errors"]
    res.error_samples = [s for o in outs for s in o["error_samples"]][:5]
    res.calls = res.client["retrieve_calls"] + res.client["insert_calls"] + res.client["feedback"]
    res.qps = round(res.calls / wall, 1)
    res.retrieve_p50_ms = round(float(np.median([o["retrieve_p50_ms"] for o in outs if o["retrieve_p50_ms"]])), 2)
    res.retrieve_p99_ms = round(float(np.max([o["retrieve_p99_ms"] for o in outs if o["retrieve_p99_ms"]])), 2)
    prunes = sum(after["prunes"].values()) - sum(before["prunes"].values())
    res.server = {"inserts": after["inserts"] - before["inserts"], "retrievals": after["retrievals"] - before["retrievals"],
                  "feedback": after["feedback"] - before["feedback"], "entries": after["entries"], "prunes": prunes}
    for name, want in (("inserts", res.client["inserted"]), ("retrievals", res.client["retrievals"]),
                       ("feedback", res.client["feedback"]), ("entries", before["entries"] + res.client["inserted"] - prunes)):
        if res.server[name] != want:
            res.mismatches.append(f"{name}: memd {res.server[name]} != clients {want}")
    batch = max(1, math.ceil(PRUNE_BATCH * CAPACITY))
    if not CAPACITY - batch <= res.server["entries"] <= CAPACITY:
        res.mismatches.append(f"entries: memd {res.server['entries']} not within one prune batch ({batch}) of capacity {CAPACITY}")
    res.rss_flat()
    return res


def report_section(r: SoakResult, command: str) -> str:
    lines = [
        REPORT_BEGIN,
        f"Measured {time.strftime('%Y-%m-%d')} on this machine with `{command}`:",
        "",
        "| soak | value |",
        "|---|---|",
        f"| robot processes / seconds / calls (per second) | {r.robots} / {r.seconds:.0f} / {r.calls} ({r.qps}/s) |",
        f"| client errors (rejected or unavailable) | **{r.errors}** |",
        f"| retrievals: clients / memd | {r.client.get('retrievals')} / {r.server.get('retrievals')} |",
        f"| inserted entries: clients / memd (capacity prunes) | {r.client.get('inserted')} / {r.server.get('inserts')} ({r.server.get('prunes')}) |",
        f"| feedback: clients / memd | {r.client.get('feedback')} / {r.server.get('feedback')} |",
        f"| counters not exact | **{len(r.mismatches)}** |",
        f"| retrieval latency p50 / worst robot's p99 | {r.retrieve_p50_ms} ms / {r.retrieve_p99_ms} ms |",
        f"| memd RSS first / last sample, growth (2nd to last quarter) | {r.rss_mb[0] if r.rss_mb else 0:.0f} MB / "
        f"{r.rss_mb[-1] if r.rss_mb else 0:.0f} MB, {r.rss_growth_mb:+.1f} MB |",
        REPORT_END,
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd")
    rb = sub.add_parser("robot", help="(internal) one robot process")
    rb.add_argument("--endpoint", required=True)
    rb.add_argument("--robot", type=int, required=True)
    rb.add_argument("--seed", type=int, default=0)
    rb.add_argument("--seconds", type=float, required=True)
    rb.add_argument("--timeout", type=float, default=2.0)
    p.add_argument("--robots", type=int, default=8)
    p.add_argument("--seconds", type=float, default=120.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workdir", default=None)
    p.add_argument("--report", default=str(ROOT / "RELIABILITY.md"))
    p.add_argument("--no-report", action="store_true")
    args = p.parse_args(argv)
    if args.cmd == "robot":
        return robot_main(args)
    with tempfile.TemporaryDirectory(prefix="skillmemo-soak-") as tmp:
        res = run_soak(Path(args.workdir or tmp), args.robots, args.seconds, args.seed)
    return finish(res, report_section, "soak.py", argv, args.report, args.no_report, REPORT_BEGIN, REPORT_END, res.ok())


if __name__ == "__main__":
    sys.exit(main())
