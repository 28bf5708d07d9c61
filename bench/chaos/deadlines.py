"""Two deadline drills against a real memd.

* **Expiry inside memd's queue.**  memd runs with one worker (``--workers 1 --serve workers``) and
  a blocker keeps it busy with 0.8 MB inserts (the small lane: under the 1 MB large threshold);
  a probe sends retrievals with a 10 ms deadline that arrive in time but wait in memd's queue.
  Each is either served or dropped as ``expired`` (counted in ``server.expired``), never both:
  ``served + expired == sent``, where ``served`` is the bank's ``retrievals`` counter.
* **Short calls on a congested link.**  One client session carries 31 MB retrieval replies and
  30 MB inserts (a pump thread) while short retrievals (50 ms deadline, sent with Zenoh's
  ``CongestionControl.DROP``) share it.  A short call whose query or reply is dropped or late
  ends with ``MemoryUnavailable`` at its deadline (the policy then gates without memory for that
  chunk); the drill counts them and splits them by what memd saw (served, expired, never seen).

    .venv/bin/python bench/chaos/deadlines.py                 # writes RELIABILITY.md
    .venv/bin/python bench/chaos/deadlines.py --no-report
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from _report import add_report_args, finish  # a sibling module: bench/chaos is on sys.path when a drill runs

ROOT = Path(__file__).resolve().parents[2]
REPORT_BEGIN = "<!-- deadlines:begin -->"
REPORT_END = "<!-- deadlines:end -->"
D, N, L = 256, 5, 16


@dataclass
class DeadlineResult:
    queue: dict = field(default_factory=dict)
    congested: dict = field(default_factory=dict)
    load_before: float = 0.0
    load_after: float = 0.0

    def ok(self) -> bool:
        q = self.queue
        return (q.get("sent", 0) > 0 and q["served"] + q["expired"] == q["sent"] and q["expired"] > 0
                and self.congested.get("short_calls", 0) > 0 and self.congested.get("other_errors", 1) == 0)


def _bank(c, name, m, rng, capacity=None):
    from skillmemo.protocol.schema import BankSchema, Provenance

    c.create_bank(BankSchema(name, D, N, L, "fs", capacity=capacity or max(m, 1000)))
    if m:
        c.insert(name, rng.normal(size=(m, D)), rng.dirichlet(np.ones(N), size=(m, L)), Provenance("seed"), "fs")


def drill_queue(workdir: Path, probes: int = 300) -> dict:
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol.errors import MemoryUnavailable
    from skillmemo.protocol.schema import Provenance

    rng = np.random.default_rng(0)
    with MemdProcess(workdir / "queue", extra_args=("--workers", "1", "--serve", "workers")).start() as memd:
        c = memd.client(timeout=60)
        _bank(c, "small", 1000, rng)
        _bank(c, "sink", 0, rng, capacity=100_000)
        stop = threading.Event()
        k = rng.normal(size=(600, D)).astype(np.float32)  # (600, 256): 614 KB
        v = rng.dirichlet(np.ones(N), size=(600, L)).astype(np.float32)  # (600, L, N): 192 KB

        def blocker(cl):
            while not stop.is_set():
                cl.insert("sink", k, v, Provenance("blocker"), "fs", timeout=60)

        blockers = [threading.Thread(target=blocker, args=(memd.client(timeout=60),)) for _ in range(3)]
        for t in blockers:
            t.start()
        probe = memd.client(timeout=0.01)
        before = c.server_stats()
        ok = unavailable = 0
        try:
            time.sleep(0.5)
            for _ in range(probes):
                try:
                    probe.retrieve("small", rng.normal(size=D), 8, "fs", timeout=0.01)
                    ok += 1
                except MemoryUnavailable:
                    unavailable += 1
                time.sleep(0.005)
        finally:
            stop.set()
            for t in blockers:
                t.join()
        time.sleep(1.0)  # every probe is served or dropped by now
        after = c.server_stats()
        served = after["banks"]["small"]["retrievals"] - before["banks"]["small"]["retrievals"]
        expired = after["server"]["expired"] - before["server"]["expired"]
        return {"sent": probes, "answered_in_time": ok, "unavailable": unavailable, "served": served, "expired": expired,
                "inserts_meanwhile": after["banks"]["sink"]["inserts"] - before["banks"]["sink"]["inserts"]}


def drill_congested(workdir: Path, seconds: float = 20.0) -> dict:
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol.errors import MemoryRejected, MemoryUnavailable
    from skillmemo.protocol.schema import Provenance

    rng = np.random.default_rng(1)
    with MemdProcess(workdir / "congested").start() as memd:
        admin = memd.client(timeout=60)
        _bank(admin, "small", 1000, rng)
        _bank(admin, "big", 1000, rng)
        _bank(admin, "sink", 0, rng, capacity=200_000)
        shared = memd.client(timeout=60)  # one session, one link: pump and short calls share it
        big_q = rng.normal(size=(1024, D)).astype(np.float32)  # (1024, 256) queries whose replies are 31 MB ...
        k = rng.normal(size=(25_000, D)).astype(np.float32)  # ... and 30 MB inserts, (25,000, 256)
        v = rng.dirichlet(np.ones(N), size=(25_000, L)).astype(np.float32)
        stop = threading.Event()
        pumped = {"retrievals": 0, "inserts": 0, "errors": 0}

        def pump(kind):
            while not stop.is_set():
                try:
                    if kind == "r":
                        shared.retrieve("big", big_q, 96, "fs", delta=-1.0, timeout=60)  # (1024, 96, L, N) values: a 31 MB reply
                        pumped["retrievals"] += 1
                    else:
                        shared.insert("sink", k, v, Provenance("pump"), "fs", timeout=60)
                        pumped["inserts"] += 1
                except (MemoryRejected, MemoryUnavailable) as exc:
                    pumped["errors"] += 1
                    pumped["sample"] = str(exc)[:200]

        pumps = [threading.Thread(target=pump, args=(x,)) for x in ("r", "r", "i")]
        before = admin.server_stats()
        for t in pumps:
            t.start()
        out = {"short_calls": 0, "ok": 0, "unavailable": 0, "other_errors": 0, "worst_ok_ms": 0.0}
        t_end = time.monotonic() + seconds
        try:
            time.sleep(1.0)
            while time.monotonic() < t_end:
                t0 = time.perf_counter()
                try:
                    shared.retrieve("small", rng.normal(size=D), 8, "fs", timeout=0.05)
                    out["ok"] += 1
                    out["worst_ok_ms"] = max(out["worst_ok_ms"], round((time.perf_counter() - t0) * 1e3, 1))
                except MemoryUnavailable as exc:
                    out["unavailable"] += 1
                    out.setdefault("sample", str(exc)[:300])
                except MemoryRejected as exc:
                    out["other_errors"] += 1
                    out.setdefault("sample_rejected", str(exc)[:300])
                out["short_calls"] += 1
                time.sleep(0.01)
        finally:
            stop.set()
            for t in pumps:
                t.join()
        time.sleep(1.0)
        after = admin.server_stats()
        served = after["banks"]["small"]["retrievals"] - before["banks"]["small"]["retrievals"]
        expired = after["server"]["expired"] - before["server"]["expired"]
        out.update({"served_by_memd": served, "expired_in_memd": expired,
                    "never_reached_memd": out["short_calls"] - served - expired,
                    "served_but_reply_lost_or_late": max(0, served - out["ok"]),
                    "loss_rate": round(out["unavailable"] / max(out["short_calls"], 1), 4), "pumped": pumped})
        return out


def run(workdir: Path, probes: int = 300, seconds: float = 20.0) -> DeadlineResult:
    workdir.mkdir(parents=True, exist_ok=True)
    res = DeadlineResult(load_before=round(os.getloadavg()[0], 2))
    res.queue = drill_queue(workdir, probes)
    res.congested = drill_congested(workdir, seconds)
    res.load_after = round(os.getloadavg()[0], 2)
    return res


def report_section(r: DeadlineResult, command: str) -> str:
    q, c = r.queue, r.congested
    lines = [
        REPORT_BEGIN,
        f"Measured {time.strftime('%Y-%m-%d')} on this machine with `{command}` (load {r.load_before} before, {r.load_after} after):",
        "",
        "| deadline drill | value |",
        "|---|---|",
        f"| queue expiry: retrievals sent (10 ms deadline) behind 0.8 MB inserts, 1 worker | {q.get('sent')} |",
        f"| ... answered in time / unavailable at the client | {q.get('answered_in_time')} / {q.get('unavailable')} |",
        f"| ... served by memd + dropped `expired` in its queue = sent | {q.get('served')} + **{q.get('expired')}** = "
        f"{q.get('served', 0) + q.get('expired', 0)} |",
        f"| congested link: short calls (50 ms deadline, DROP) sharing a session with 31 MB replies and 30 MB inserts | {c.get('short_calls')} |",
        f"| ... ok / `MemoryUnavailable` at the deadline (loss rate) / other errors | {c.get('ok')} / {c.get('unavailable')} "
        f"(**{c.get('loss_rate', 0) * 100:.1f}%**) / {c.get('other_errors')} |",
        f"| ... of the lost: served by memd (reply lost or late) / expired in memd / never reached memd | "
        f"{c.get('served_but_reply_lost_or_late')} / {c.get('expired_in_memd')} / {c.get('never_reached_memd')} |",
        f"| ... slowest answered short call; big calls pumped meanwhile | {c.get('worst_ok_ms')} ms; {c.get('pumped')} |",
        f"| ... what a lost call raised | `{c.get('sample', '-')}` |",
        REPORT_END,
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--probes", type=int, default=300)
    p.add_argument("--seconds", type=float, default=20.0)
    add_report_args(p, ROOT / "RELIABILITY.md")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="skillmemo-deadlines-") as tmp:
        res = run(Path(args.workdir or tmp), args.probes, args.seconds)
    return finish(res, report_section, "deadlines.py", argv, args.report, args.no_report, REPORT_BEGIN, REPORT_END, res.ok())


if __name__ == "__main__":
    sys.exit(main())
