"""Large-request flood: memd's RSS stays under its bound, small retrievals keep their deadline.

A flood process sends ``--large`` large requests at once, over ``--sessions`` Zenoh sessions (4): half of them
32 MB retrievals (1024 queries of d=8192), half 60 MB inserts (1800 entries of d=8192 into a
full bank, so each also prunes).  No message is above 8 MB (``limits.MAX_PAYLOAD_BYTES``): the
client sends each as consecutive requests that fit (a 60 MB insert as 8), so ``busy`` may refuse
a call part-way (its first pieces committed; the flood does not retry).  A probe process meanwhile runs small retrievals (one query,
d=256, 1000 entries) in a closed loop with a 50 ms deadline, before, during and after the flood.
memd's RSS (``/proc/<pid>/status`` VmRSS) is sampled every 10 ms.  memd's large lane holds at
most ``--large-lane-mb`` of payloads; what it cannot hold is refused ``busy`` (the client raises
``MemoryBusy``), and the flood process counts those.  Bars:

* peak RSS <= baseline + cap + 512 MB (the bound RELIABILITY.md documents: the payloads the
  lane holds, queued or in service, count against the cap; beyond it, the copies the one request
  in service makes (decoded payload, the bank's normalised rows, SQLite's row bytes, its reply:
  up to 4 x its payload of at most ``limits.MAX_PAYLOAD_BYTES``, 8 MB), the messages Zenoh holds
  before memd's callback can refuse them, and what the allocator keeps of freed blocks; the
  512 MB were 8 x the 64 MB message limit of before, and are kept as the documented figure);
* 0 small retrievals past their deadline (on a quiet machine; ``--burners N`` adds N CPU-bound
  processes to find the load at which that stops holding: the report says which load it ran at).

``--oversized``: the same flood sent as a hostile client would, each request ONE message over the
8 MB limit (32 MB retrievals, 60 MB inserts, raw ``session.get``, bypassing MemoryClient's split).
memd must answer every one ``too_large`` and keep the small retrievals within their deadline.

    .venv/bin/python bench/chaos/flood.py                      # writes RELIABILITY.md
    .venv/bin/python bench/chaos/flood.py --burners 2 --no-report
    .venv/bin/python bench/chaos/flood.py --oversized --no-report
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from _report import add_report_args, finish  # a sibling module: bench/chaos is on sys.path when a drill runs

ROOT = Path(__file__).resolve().parents[2]
REPORT_BEGIN = "<!-- flood:begin -->"
REPORT_END = "<!-- flood:end -->"
WIDE_D, WIDE_N, WIDE_L = 8192, 4, 4  # the large requests' banks
SMALL_D, SMALL_N, SMALL_L, SMALL_M = 256, 5, 16, 1000
RETRIEVE_Q = 1024  # 1024 x 8192 float32 = 32 MB
INSERT_ROWS = 1800  # 1800 x (8192 + 16) float32 = 59 MB
WIDE_CAPACITY = 2048
DEADLINE_S = 0.05
SLACK_MB = 512  # beyond the cap (see the docstring and RELIABILITY.md)


def bound_mb(baseline: float, cap_mb: int) -> float:
    """The documented RSS bound of memd under a flood of large requests."""
    return baseline + cap_mb + SLACK_MB


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


def probe_main(args) -> int:
    """Small retrievals with a 50 ms deadline until ``--stop-file`` exists: JSON on stdout."""
    from skillmemo.client.client import MemoryClient
    from skillmemo.protocol.errors import MemoryRejected, MemoryUnavailable

    rng = np.random.default_rng(1)
    mem = MemoryClient(args.endpoint, mode="peer", timeout=DEADLINE_S)
    calls = []  # (wall time at start, latency ms, outcome)
    stop = Path(args.stop_file)
    ready = stop.with_suffix(".ready")
    while not stop.exists():
        if calls and not ready.exists():
            ready.touch()  # the first call is done: the run may start its "before" phase
        q = rng.normal(size=SMALL_D)
        t_wall, t0 = time.time(), time.perf_counter()
        try:
            mem.retrieve("skills", q, 8, "fs", timeout=DEADLINE_S)
            outcome = "ok"
        except MemoryUnavailable:
            outcome = "unavailable"
        except MemoryRejected as exc:
            outcome = exc.code.value
        calls.append((t_wall, (time.perf_counter() - t0) * 1e3, outcome))
        time.sleep(0.005)
    mem.close()
    print(json.dumps(calls))
    return 0


def all_at_once(one, n: int) -> None:
    """``one(i)`` for i in range(n), each on its own thread, all started before any is joined."""
    threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def flood_main(args) -> int:
    """``--large`` large requests at once over ``--sessions`` sessions: counts of outcomes as JSON on stdout."""
    from skillmemo.client.client import MemoryClient
    from skillmemo.protocol.errors import MemoryBusy, MemoryRejected, MemoryUnavailable
    from skillmemo.protocol.schema import Provenance

    if args.oversized:
        return _oversized_flood(args)
    rng = np.random.default_rng(2)
    q = rng.normal(size=(RETRIEVE_Q, WIDE_D)).astype(np.float32)  # (1024, 8192): 32 MB
    k = rng.normal(size=(INSERT_ROWS, WIDE_D)).astype(np.float32)  # (1800, 8192): 59 MB
    v = rng.dirichlet(np.ones(WIDE_N), size=(INSERT_ROWS, WIDE_L)).astype(np.float32)  # (1800, L, N)
    clients = [MemoryClient(args.endpoint, mode="peer", timeout=120.0) for _ in range(args.sessions)]
    counts = {"ok": 0, "busy": 0, "unavailable": 0, "rejected": 0, "samples": []}
    lock = threading.Lock()

    def one(i):
        c = clients[i % len(clients)]
        try:
            if i % 2 == 0:
                c.retrieve("wide-r", q, 1, "fs", timeout=120.0)
            else:
                c.insert("wide", k, v, Provenance(f"flood-{i}"), "fs", timeout=120.0)
            out = "ok"
        except MemoryBusy:
            out = "busy"
        except MemoryUnavailable as exc:
            out = "unavailable"
            counts["samples"].append(str(exc)[:200])
        except MemoryRejected as exc:
            out = "rejected"
            counts["samples"].append(str(exc)[:200])
        with lock:
            counts[out] += 1

    all_at_once(one, args.large)
    for c in clients:
        c.close()
    print(json.dumps(counts))
    return 0


def _oversized_flood(args) -> int:
    """``--large`` requests of one message each over the limit, at once over ``--sessions`` raw sessions."""
    from skillmemo.client.session import ZenohArgs
    from skillmemo.protocol import keys, wire

    sizes = (RETRIEVE_Q * WIDE_D * 4, INSERT_ROWS * (WIDE_D + WIDE_N * WIDE_L) * 4)  # 32 MB, 59 MB: as the flood's
    blobs = [b"\x00" * n for n in sizes]
    sessions = [ZenohArgs(mode="peer", connect=[args.endpoint]).open() for _ in range(args.sessions)]
    counts = {"ok": 0, "busy": 0, "unavailable": 0, "rejected": 0, "too_large": 0, "samples": []}
    lock = threading.Lock()

    def one(i):
        key = keys.bank_key("wide-r", "retrieve") if i % 2 == 0 else keys.bank_key("wide", "insert")
        replies = list(sessions[i % len(sessions)].get(key, payload=blobs[i % 2], timeout=120.0))
        if not replies:
            out = "unavailable"
        elif replies[0].err is None:
            out = "ok"
        else:
            code = wire.decode_error(replies[0].err.payload.to_bytes()).code.value
            out = code if code in ("busy", "too_large") else "rejected"
            if out == "rejected":
                counts["samples"].append(code)
        with lock:
            counts[out] += 1

    all_at_once(one, args.large)
    for z in sessions:
        z.close()
    print(json.dumps(counts))
    return 0


@dataclass
class FloodResult:
    large: int
    cap_mb: int
    burners: int
    sessions: int = 4
    oversized: bool = False  # every request one message over the limit (a hostile client)
    load_before: float = 0.0
    load_after: float = 0.0
    baseline_mb: float = 0.0
    peak_mb: float = 0.0
    bound_mb: float = 0.0
    flood_s: float = 0.0
    flood: dict = field(default_factory=dict)  # outcomes of the large requests
    small: dict = field(default_factory=dict)  # phase -> {calls, past_deadline, worst_ms, p99_ms}
    server: dict = field(default_factory=dict)
    to_bytes_ms: tuple = (0.0, 0.0)  # ZBytes.to_bytes of the largest message (MAX_PAYLOAD_BYTES): wall, longest GIL gap
    to_bytes_60mb_ms: tuple = (0.0, 0.0)  # the same of 60 MB, an insert of the flood's as one message (before the limit)

    def ok(self) -> bool:
        if self.oversized:  # every one refused too_large, none served, queued or lost
            return self.flood.get("too_large", 0) == self.large and self.peak_mb <= self.bound_mb
        return (self.peak_mb <= self.bound_mb and self.flood.get("unavailable", 1) == 0 and self.flood.get("rejected", 1) == 0
                and self.flood.get("ok", 0) > 0)


def gil_hold_ms(nbytes: int = 60 << 20) -> tuple[float, float]:
    """(wall ms of ZBytes.to_bytes on ``nbytes``, the longest gap a ticker thread saw meanwhile):
    how long memd's reading of one large payload keeps every other Python thread out."""
    import zenoh

    z = zenoh.ZBytes(bytes(nbytes))
    gaps, stop = [], threading.Event()

    def tick():
        last = time.perf_counter()
        while not stop.is_set():
            now = time.perf_counter()
            gaps.append(now - last)
            last = now
            time.sleep(0.0002)

    t = threading.Thread(target=tick)
    t.start()
    time.sleep(0.05)
    n0 = len(gaps)
    t0 = time.perf_counter()
    z.to_bytes()
    wall = time.perf_counter() - t0
    time.sleep(0.02)
    stop.set()
    t.join()
    return round(wall * 1e3, 1), round(max(gaps[n0:]) * 1e3, 1)


def _phase(calls, a: float, b: float) -> dict:
    sel = [c for c in calls if a <= c[0] < b]
    lat = np.array([c[1] for c in sel]) if sel else np.zeros(1)
    late = sum(1 for c in sel if c[2] != "ok" or c[1] > DEADLINE_S * 1e3)
    return {"calls": len(sel), "past_deadline": late, "p99_ms": round(float(np.percentile(lat, 99)), 1),
            "worst_ms": round(float(lat.max()), 1), "outcomes": sorted({c[2] for c in sel})}


def _load() -> float:
    return os.getloadavg()[0]


def run_flood(workdir: Path, large: int = 40, cap_mb: int = 128, burners: int = 0, settle_s: float = 4.0,
              sessions: int = 4, oversized: bool = False) -> FloodResult:
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol import limits
    from skillmemo.protocol.schema import BankSchema, Provenance

    workdir.mkdir(parents=True, exist_ok=True)
    res = FloodResult(large, cap_mb, burners, sessions, oversized)
    rng = np.random.default_rng(0)
    burn = []
    with MemdProcess(workdir / "data", extra_args=("--large-lane-mb", str(cap_mb))).start() as memd:
        c = memd.client(timeout=120.0)
        c.create_bank(BankSchema("skills", SMALL_D, SMALL_N, SMALL_L, "fs", capacity=SMALL_M))
        c.insert("skills", rng.normal(size=(SMALL_M, SMALL_D)), rng.dirichlet(np.ones(SMALL_N), size=(SMALL_M, SMALL_L)),
                 Provenance("seed"), "fs")
        c.create_bank(BankSchema("wide-r", WIDE_D, WIDE_N, WIDE_L, "fs", capacity=64))
        c.insert("wide-r", rng.normal(size=(16, WIDE_D)), rng.dirichlet(np.ones(WIDE_N), size=(16, WIDE_L)), Provenance("seed"), "fs")
        c.create_bank(BankSchema("wide", WIDE_D, WIDE_N, WIDE_L, "fs", capacity=WIDE_CAPACITY))
        for _ in range(2):  # full from the start: every flood insert prunes as much as it adds
            c.insert("wide", rng.normal(size=(WIDE_CAPACITY // 2, WIDE_D)).astype(np.float32),
                     rng.dirichlet(np.ones(WIDE_N), size=(WIDE_CAPACITY // 2, WIDE_L)), Provenance("seed"), "fs")
        res.to_bytes_ms = gil_hold_ms(limits.MAX_PAYLOAD_BYTES)
        res.to_bytes_60mb_ms = gil_hold_ms(60 << 20)
        time.sleep(1.0)
        res.baseline_mb = round(_rss_mb(memd.proc.pid), 1)
        res.bound_mb = round(bound_mb(res.baseline_mb, cap_mb), 1)
        stop = workdir / "probe.stop"
        stop.unlink(missing_ok=True)
        stop.with_suffix(".ready").unlink(missing_ok=True)
        me = [sys.executable, str(Path(__file__).resolve())]
        probe = subprocess.Popen(me + ["probe", "--endpoint", memd.endpoint, "--stop-file", str(stop)], stdout=subprocess.PIPE)
        try:
            for _ in range(burners):
                burn.append(subprocess.Popen([sys.executable, "-c", "while True: pass"]))
            t_ready = time.monotonic() + 120
            while not stop.with_suffix(".ready").exists():  # the probe has started and made a call
                if probe.poll() is not None or time.monotonic() > t_ready:
                    raise RuntimeError("the probe process did not start")
                time.sleep(0.05)
            time.sleep(settle_s)
            res.load_before = round(_load(), 2)
            t_flood = time.time()
            flood = subprocess.Popen(me + ["flood", "--endpoint", memd.endpoint, "--large", str(large), "--sessions", str(sessions),
                                           *(["--oversized"] if oversized else [])], stdout=subprocess.PIPE)
            peak = 0.0
            while flood.poll() is None:
                peak = max(peak, _rss_mb(memd.proc.pid))
                time.sleep(0.01)
            t_end = time.time()
            res.flood_s = round(t_end - t_flood, 1)
            res.flood = json.loads(flood.communicate()[0].decode().strip().splitlines()[-1])
            while time.time() < t_end + settle_s:
                peak = max(peak, _rss_mb(memd.proc.pid))
                time.sleep(0.01)
            res.peak_mb = round(peak, 1)
            res.load_after = round(_load(), 2)
        finally:
            stop.touch()
            out = probe.communicate(timeout=60)[0]
            for b in burn:
                b.kill()
                b.wait()
        calls = json.loads(out.decode().strip().splitlines()[-1])
        res.small = {"before": _phase(calls, 0, t_flood), "during": _phase(calls, t_flood, t_end),
                     "after": _phase(calls, t_end, float("inf"))}
        st = c.server_stats()["server"]
        res.server = {"large": st["large"], "rejected": st["rejected"], "expired": st["expired"]}
    return res


def report_section(r: FloodResult, command: str) -> str:
    from skillmemo.protocol import limits

    s = r.small
    lines = [
        REPORT_BEGIN,
        f"Measured {time.strftime('%Y-%m-%d')} on this machine with `{command}` (load {r.load_before} before the flood, "
        f"{r.load_after} after; {r.burners} extra CPU-bound processes):",
        "",
        "| large-request flood | value |",
        "|---|---|",
        f"| large requests (32 MB retrievals, 60 MB inserts{', each ONE message over the limit' if r.oversized else ''}) over "
        f"{r.sessions} sessions / flood wall time | {r.large} / {r.flood_s} s |",
        (f"| refused `too_large` / served / `busy` / unavailable or other error | **{r.flood.get('too_large')}** / {r.flood.get('ok')} / "
         f"{r.flood.get('busy')} / {r.flood.get('unavailable', 0) + r.flood.get('rejected', 0)} |" if r.oversized else
         f"| served / refused `busy` / unavailable or other error | {r.flood.get('ok')} / {r.flood.get('busy')} / "
         f"{r.flood.get('unavailable', 0) + r.flood.get('rejected', 0)} |"),
        f"| memd RSS baseline / peak / bound (baseline + {r.cap_mb} MB cap + {SLACK_MB} MB) | "
        f"{r.baseline_mb:.0f} / **{r.peak_mb:.0f}** / {r.bound_mb:.0f} MB |",
        *(f"| small retrievals (50 ms deadline) {ph}: calls / past deadline / p99 / worst | {s[ph]['calls']} / "
          f"**{s[ph]['past_deadline']}** / {s[ph]['p99_ms']} ms / {s[ph]['worst_ms']} ms |" for ph in ("before", "during", "after")),
        f"| memd: large-lane requests served / rejected by code | {r.server.get('large')} / {r.server.get('rejected')} |",
        f"| zenoh-python `ZBytes.to_bytes` (it holds the GIL) of one message at the {limits.MAX_PAYLOAD_BYTES / 2**20:.0f} MB limit, and of 60 MB "
        f"(a flood insert as one message, before the limit): wall / longest gap another thread saw | "
        f"{r.to_bytes_ms[0]} / {r.to_bytes_ms[1]} ms; {r.to_bytes_60mb_ms[0]} / {r.to_bytes_60mb_ms[1]} ms |",
        REPORT_END,
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd")
    pr = sub.add_parser("probe", help="(internal) the small-retrieval probe")
    pr.add_argument("--endpoint", required=True)
    pr.add_argument("--stop-file", required=True)
    fl = sub.add_parser("flood", help="(internal) the flood")
    fl.add_argument("--endpoint", required=True)
    fl.add_argument("--large", type=int, required=True)
    fl.add_argument("--sessions", type=int, required=True)
    fl.add_argument("--oversized", action="store_true")
    p.add_argument("--large", type=int, default=40, help="large requests in the flood")
    p.add_argument("--cap-mb", type=int, default=128, help="memd --large-lane-mb")
    p.add_argument("--burners", type=int, default=0, help="extra CPU-bound processes during the run")
    p.add_argument("--sessions", type=int, default=4, help="Zenoh sessions the flood is sent over")
    p.add_argument("--oversized", action="store_true", help="each request one message over the 8 MB limit (a hostile client)")
    add_report_args(p, ROOT / "RELIABILITY.md")
    args = p.parse_args(argv)
    if args.cmd == "probe":
        return probe_main(args)
    if args.cmd == "flood":
        return flood_main(args)
    with tempfile.TemporaryDirectory(prefix="skillmemo-flood-") as tmp:
        res = run_flood(Path(args.workdir or tmp), args.large, args.cap_mb, args.burners, sessions=args.sessions,
                        oversized=args.oversized)
    ok = res.ok() and (args.burners > 0 or res.small["during"]["past_deadline"] == 0)
    return finish(res, report_section, "flood.py", argv, args.report, args.no_report, REPORT_BEGIN, REPORT_END, ok)


if __name__ == "__main__":
    sys.exit(main())
