"""Crash drills for skillmemo-memd: kill -9 under insert load, and under retrieval load.

Insert drill (:func:`run_crasher`): client processes insert (single entries and batches, plus
requests that must be rejected) and log every acknowledged id with a hash of what they sent;
memd is killed with SIGKILL at random moments and restarted on the same data directory, cycle
after cycle.  Then the database is read directly and checked:

* every acknowledged entry is present and byte-identical (key, value, provenance);
* no rejected request was stored;
* ``PRAGMA integrity_check`` is ``ok``, and every restart came up;
* no entry is stored twice: each logical insert has one ``request_id``, used by the client's own
  re-sends (a query that ended without a reply) and by the harness's retries after
  ``MemoryUnavailable``, so a retry of an insert whose reply was lost in a crash gets the
  original ids (exactly-once inserts).

Usage drill (:func:`measure_usage_loss`): one client retrieves at a steady rate and tallies
the uses and failures memd's answers imply; memd is killed at a random moment and restarted;
the persisted counters are compared with the tally.  memd promises to lose at most
``--flush-interval`` seconds of usage accounting.

Run the long variant (>= 20 cycles) and write the results into RELIABILITY.md::

    .venv/bin/python bench/chaos/crasher.py                     # 25 cycles, 3 clients, usage drill
    .venv/bin/python bench/chaos/crasher.py --cycles 5 --no-report

``tests/chaos/test_crasher.py`` runs a short variant of both (marked ``slow``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import random
import sqlite3
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from _report import command, write_report  # a sibling module: bench/chaos is on sys.path when a drill runs

ROOT = Path(__file__).resolve().parents[2]
BANK = "chaos"
D, N, L = 32, 4, 8
REPORT_BEGIN = "<!-- crasher:begin -->"
REPORT_END = "<!-- crasher:end -->"


def entry_hash(key: np.ndarray, value: np.ndarray, robot_id: str, task: str, episode: str, created: float) -> str:
    """What a client sent, as the store keeps it: <f4 key (d,) and value (L, N), provenance."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(key, "<f4").tobytes())
    h.update(np.ascontiguousarray(value, "<f4").tobytes())
    h.update(json.dumps([robot_id, task, episode, float(created)]).encode())
    return h.hexdigest()


# ---------------------------------------------------------------------------- client process
def client_main(args) -> int:
    """One inserting client: runs until ``--stop-file`` exists, logs one JSON line per outcome."""
    from skillmemo.protocol.client import MemoryClient
    from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable
    from skillmemo.protocol.schema import Provenance

    rng = np.random.default_rng(args.seed)
    stop = Path(args.stop_file)
    log = open(args.log, "a", buffering=1)
    mem = MemoryClient(args.endpoint, mode="peer", timeout=args.timeout)
    robot = f"client-{args.client_id}"
    seq = 0
    try:
        while not stop.exists():
            kind = rng.choice(["single", "batch", "invalid"], p=[0.65, 0.25, 0.10])
            b = 1 if kind == "single" else int(rng.integers(2, 17))
            keys = rng.normal(size=(b, D)).astype(np.float32)  # (B, d)
            values = rng.dirichlet(np.ones(N), size=(b, L)).astype(np.float32)  # (B, L, N)
            if kind == "invalid":
                keys[0, 0] = np.nan  # must be rejected (not_finite) and never stored
            now = time.time()
            provs = [Provenance(robot, kind, f"{robot}-{seq + i}", now) for i in range(b)]
            rid = f"{robot}-{seq}"  # one id per logical insert, kept across its retries
            seq += b
            attempts = 0
            while True:
                attempts += 1
                try:
                    ids = mem.insert(BANK, keys, values, provs, "fs", request_id=rid)
                except MemoryUnavailable:
                    if stop.exists():
                        log.write(json.dumps({"op": "unknown", "eps": [p.episode for p in provs]}) + "\n")
                        break
                    time.sleep(0.05)
                    continue  # a robot retries the same insert, with the same request id
                except MemoryRejected as exc:
                    if kind == "invalid" and exc.code == ErrorCode.NOT_FINITE:
                        log.write(json.dumps({"op": "rejected", "eps": [p.episode for p in provs]}) + "\n")
                        break
                    if exc.code in (ErrorCode.CLOSED, ErrorCode.INTERNAL, ErrorCode.STORAGE_FULL, ErrorCode.EXPIRED):
                        log.write(json.dumps({"op": "refused", "code": exc.code.value, "msg": exc.message}) + "\n")
                        time.sleep(0.05)
                        continue
                    raise
                if kind == "invalid":
                    log.write(json.dumps({"op": "invalid-acked", "ids": ids, "eps": [p.episode for p in provs]}) + "\n")
                    break
                items = [{"ep": p.episode, "h": entry_hash(keys[i], values[i], p.robot_id, p.task, p.episode, p.created)}
                         for i, p in enumerate(provs)]
                log.write(json.dumps({"op": "ack", "ids": ids, "items": items, "attempts": attempts}) + "\n")
                break
    finally:
        mem.close()
        log.close()
    return 0


# ---------------------------------------------------------------------------- insert drill
@dataclass
class CrashResult:
    cycles: int
    clients: int
    seconds: float
    acked_requests: int = 0
    acked_entries: int = 0
    retried_requests: int = 0  # acknowledged after at least one MemoryUnavailable
    lost: int = 0  # acknowledged, not in the database
    mismatched: int = 0  # acknowledged, in the database, not byte-identical
    duplicates: int = 0  # extra copies of one sent entry (must be 0: inserts are exactly once)
    rejected_requests: int = 0
    rejected_stored: int = 0  # rows of requests memd rejected
    invalid_acked: int = 0  # invalid requests memd acknowledged (must be 0)
    refused_restarts: int = 0  # restarts that did not come up on the same directory
    integrity: str = ""
    rows: int = 0
    restart_s: list[float] = field(default_factory=list)
    kill_after_s: list[float] = field(default_factory=list)

    def ok(self) -> bool:
        return (self.lost == 0 and self.mismatched == 0 and self.rejected_stored == 0 and self.invalid_acked == 0
                and self.duplicates == 0 and self.refused_restarts == 0 and self.integrity == "ok" and self.acked_entries > 0)


def run_crasher(workdir: str | Path, cycles: int = 25, clients: int = 3, up_s: tuple[float, float] = (0.3, 1.5),
                seed: int = 0, flush_interval: float = 1.0) -> CrashResult:
    """Insert under kill -9 for ``cycles`` cycles; returns what the database holds against the logs."""
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol.schema import BankSchema

    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    rnd = random.Random(seed)
    res = CrashResult(cycles=cycles, clients=clients, seconds=0.0)
    t0 = time.monotonic()
    memd = MemdProcess(work / "data", log_path=work / "memd.log", extra_args=("--flush-interval", str(flush_interval)))
    memd.start(wait=60)
    stop = work / "STOP"
    stop.unlink(missing_ok=True)
    procs = []
    try:
        setup = memd.client(timeout=10)
        setup.create_bank(BankSchema(BANK, D, N, L, "fs", capacity=1_000_000), exist_ok=True)
        setup.close()
        for i in range(clients):
            log = work / f"client-{i}.jsonl"
            log.unlink(missing_ok=True)
            procs.append(subprocess.Popen(
                [sys.executable, __file__, "client", "--endpoint", memd.endpoint, "--client-id", str(i),
                 "--log", str(log), "--seed", str(seed * 1000 + i), "--stop-file", str(stop)],
                stdout=open(work / f"client-{i}.out", "wb"), stderr=subprocess.STDOUT))
        for _ in range(cycles):
            up = rnd.uniform(*up_s)
            res.kill_after_s.append(round(up, 3))
            time.sleep(up)
            memd.kill()
            t1 = time.monotonic()
            try:
                memd.start(wait=60)
            except RuntimeError:
                res.refused_restarts += 1
                break
            res.restart_s.append(round(time.monotonic() - t1, 3))
        time.sleep(1.0)  # let the clients get their last answers
    finally:
        stop.touch()
        for p in procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        memd.close()
    res.seconds = round(time.monotonic() - t0, 1)
    verify(work, res)
    return res


def verify(work: Path, res: CrashResult) -> None:
    """Fill ``res`` from the clients' logs and a direct read of the (stopped) memd's database."""
    db = sqlite3.connect(f"file:{work / 'data' / 'skillmemo.sqlite'}?mode=ro", uri=True)
    try:
        res.integrity = "; ".join(r[0] for r in db.execute("PRAGMA integrity_check").fetchall())
        rows = db.execute("SELECT id, key, value, robot_id, task, episode, created FROM entries WHERE bank=?", (BANK,)).fetchall()
    finally:
        db.close()
    res.rows = len(rows)
    by_id = {}
    per_episode = Counter()
    for eid, kb, vb, robot, task, ep, created in rows:
        key = np.frombuffer(kb, "<f4")  # (d,)
        value = np.frombuffer(vb, "<f4").reshape(L, N)  # (L, N)
        by_id[eid] = entry_hash(key, value, robot, task, ep, created)
        per_episode[ep] += 1
    res.duplicates = sum(c - 1 for c in per_episode.values() if c > 1)
    rejected = set()
    for log in sorted(work.glob("client-*.jsonl")):
        for line in log.read_text().splitlines():
            rec = json.loads(line)
            if rec["op"] == "ack":
                res.acked_requests += 1
                res.retried_requests += int(rec["attempts"] > 1)
                for eid, item in zip(rec["ids"], rec["items"]):
                    res.acked_entries += 1
                    h = by_id.get(eid)
                    if h is None:
                        res.lost += 1
                    elif h != item["h"]:
                        res.mismatched += 1
            elif rec["op"] == "rejected":
                res.rejected_requests += 1
                rejected.update(rec["eps"])
            elif rec["op"] == "invalid-acked":
                res.invalid_acked += 1
    res.rejected_stored = sum(per_episode[ep] for ep in rejected)


# ---------------------------------------------------------------------------- usage drill
@dataclass
class UsageResult:
    flush_interval_s: float
    rate_hz: float  # achieved retrieval rate
    observed: int  # uses + failures implied by the answers the client received
    persisted: int  # uses + failures in the database after the crash and restart
    lost: int
    lost_s: float  # lost / (top_n * rate): how many seconds of accounting the crash took
    retrievals_persisted: int


def measure_usage_loss(workdir: str | Path, trials: int = 5, flush_interval: float = 1.0, rate_hz: float = 100.0,
                       seed: int = 0) -> list[UsageResult]:
    """Retrieve at a steady rate, kill -9 memd at a random moment, compare persisted counters."""
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol.errors import MemoryUnavailable
    from skillmemo.protocol.schema import BankSchema, Provenance

    rnd = random.Random(seed)
    rng = np.random.default_rng(seed)
    out = []
    for t in range(trials):
        work = Path(workdir) / f"usage-{t}"
        work.mkdir(parents=True, exist_ok=True)
        memd = MemdProcess(work / "data", log_path=work / "memd.log", extra_args=("--flush-interval", str(flush_interval)))
        memd.start(wait=60)
        try:
            c = memd.client(timeout=2)
            c.create_bank(BankSchema("u", D, N, L, "fs", capacity=1000, delta=0.2))
            keys = rng.normal(size=(50, D)).astype(np.float32)  # (50, d)
            c.insert("u", keys, rng.dirichlet(np.ones(N), size=(50, L)), Provenance("r"), "fs")
            kill_at = time.monotonic() + rnd.uniform(3 * flush_interval, 6 * flush_interval)
            observed = 0
            n = 0
            start = time.monotonic()
            period = 1.0 / rate_hz
            while True:
                tick = start + n * period
                time.sleep(max(0.0, tick - time.monotonic()))
                if time.monotonic() >= kill_at:
                    memd.kill()
                    break
                q = keys[n % 50] + rng.normal(scale=1.0, size=D).astype(np.float32)  # some reliable, some not
                try:
                    [r] = c.retrieve("u", q, 3, "fs")
                except MemoryUnavailable:
                    continue
                observed += len(r.ids)  # each returned entry counts one use (reliable) or one failure
                n += 1
            rate = n / (time.monotonic() - start)
            memd.start(wait=60)
            c = memd.client(timeout=5)
            ents = c.entries("u", limit=1000)
            persisted = sum(e.uses + e.failures for e in ents)
            retr = c.stats("u")["retrievals"]
        finally:
            memd.close()
        lost = observed - persisted
        out.append(UsageResult(flush_interval, round(rate, 1), observed, persisted, lost,
                               round(lost / 3 / rate, 3) if rate else 0.0, int(retr)))
    return out


# ---------------------------------------------------------------------------- report
def report_section(crash: CrashResult, usage: list[UsageResult], command: str) -> str:
    c = crash
    restart = f"{np.median(c.restart_s):.2f} s median, {max(c.restart_s):.2f} s max" if c.restart_s else "-"
    lines = [
        REPORT_BEGIN,
        f"Measured {time.strftime('%Y-%m-%d')} on this machine with `{command}`:",
        "",
        "| insert drill | value |",
        "|---|---|",
        f"| kill -9 cycles / client processes / wall time | {c.cycles} / {c.clients} / {c.seconds} s |",
        f"| restarts that did not come up | {c.refused_restarts} (restart to ready: {restart}) |",
        f"| acknowledged inserts (entries) | {c.acked_requests} ({c.acked_entries}); {c.retried_requests} acknowledged after a client retry |",
        f"| acknowledged entries lost / not byte-identical | **{c.lost} / {c.mismatched}** |",
        f"| rejected requests / rows of them stored | {c.rejected_requests} / **{c.rejected_stored}** |",
        f"| entries stored twice (a re-send or retry after a reply lost in a crash) | **{c.duplicates}** |",
        f"| `PRAGMA integrity_check` | {c.integrity} |",
        f"| rows in the bank | {c.rows} |",
        "",
        "| usage drill: flush interval | rate | counted by client | persisted | lost | lost, seconds of accounting |",
        "|---|---|---|---|---|---|",
    ]
    for u in usage:
        lines.append(f"| {u.flush_interval_s} s | {u.rate_hz} /s | {u.observed} | {u.persisted} | {u.lost} | {u.lost_s} s |")
    if usage:
        worst = max(u.lost_s for u in usage)
        lines += ["", f"Worst usage loss: {worst} s of accounting against the promised {usage[0].flush_interval_s} s "
                      f"({'kept' if worst <= usage[0].flush_interval_s else 'BROKEN'})."]
    lines.append(REPORT_END)
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd")
    cl = sub.add_parser("client", help="(internal) one inserting client process")
    cl.add_argument("--endpoint", required=True)
    cl.add_argument("--client-id", type=int, required=True)
    cl.add_argument("--log", required=True)
    cl.add_argument("--seed", type=int, default=0)
    cl.add_argument("--stop-file", required=True)
    cl.add_argument("--timeout", type=float, default=2.0, help="seconds per insert before it counts as unanswered")
    p.add_argument("--cycles", type=int, default=25, help="kill -9 / restart cycles of the insert drill (default 25)")
    p.add_argument("--clients", type=int, default=3, help="inserting client processes (default 3)")
    p.add_argument("--usage-trials", type=int, default=5, help="kill -9 trials of the usage drill (default 5)")
    p.add_argument("--flush-interval", type=float, default=1.0, help="memd --flush-interval (default 1 s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workdir", default=None, help="keep data and logs here (default: a temp dir)")
    p.add_argument("--report", default=str(ROOT / "RELIABILITY.md"), help="file whose measured section is rewritten")
    p.add_argument("--no-report", action="store_true", help="print the results only")
    args = p.parse_args(argv)
    if args.cmd == "client":
        return client_main(args)
    with tempfile.TemporaryDirectory(prefix="skillmemo-chaos-") as tmp:
        work = Path(args.workdir or tmp)
        crash = run_crasher(work / "inserts", args.cycles, args.clients, seed=args.seed, flush_interval=args.flush_interval)
        print(json.dumps(asdict(crash), indent=2))
        usage = measure_usage_loss(work, args.usage_trials, args.flush_interval, seed=args.seed)
        for u in usage:
            print(json.dumps(asdict(u)))
    section = report_section(crash, usage, command("crasher.py", argv))
    print(section)
    if not args.no_report:
        write_report(Path(args.report), section, REPORT_BEGIN, REPORT_END)
    return 0 if crash.ok() else 1


if __name__ == "__main__":
    sys.exit(main())
