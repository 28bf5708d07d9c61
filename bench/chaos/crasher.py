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
  original ids (exactly-once inserts);
* **an id once shown names the same entry for ever**: each client process also runs a
  retriever thread that queries, without pause, with the keys of the insert in flight (so an
  entry shown before its commit would come back at similarity 1), asks for every profile
  (``delta=-1``) and logs each id it was shown with a hash of that entry's value (L, N).  After
  every kill (the database as the restart will load it) and at the end, every id ever shown
  must still be stored with the value it was shown with: ``shown_vanished`` (shown, then gone
  after a crash) and ``shown_renamed`` (shown, then holding another entry) must be 0.

Sharded variant (``--shards a,b,c``): the same clients through a :class:`ShardedMemory` over
three memd shards (``a`` the router, ``b`` and ``c`` connected to it, every client a Zenoh
client of one of them at a time, the next when its router is killed); each cycle kills one
shard at random, checks every shard's database, and restarts it.

Usage drill (:func:`measure_usage_loss`): one client retrieves at a steady rate and tallies
the uses and failures memd's answers imply; memd is killed at a random moment and restarted;
the persisted counters are compared with the tally.  memd promises to lose at most
``--flush-interval`` seconds of usage accounting.

Run the long variant (>= 20 cycles) and write the results into RELIABILITY.md::

    .venv/bin/python bench/chaos/crasher.py                     # 25 cycles, 3 clients, usage drill
    .venv/bin/python bench/chaos/crasher.py --cycles 5 --no-report
    .venv/bin/python bench/chaos/crasher.py --shards a,b,c --usage-trials 0   # the sharded crasher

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
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from _report import command, load_average, write_report  # a sibling module: bench/chaos is on sys.path when a drill runs

ROOT = Path(__file__).resolve().parents[2]
BANK = "chaos"
D, N, L = 32, 4, 8
REPORT_BEGIN = "<!-- crasher:begin -->"
REPORT_END = "<!-- crasher:end -->"
SHARDED_BEGIN = "<!-- crasher-shards:begin -->"
SHARDED_END = "<!-- crasher-shards:end -->"
ROBOTS_PER_CLIENT = 6  # robot ids per client process (a sharded bank routes entries by robot id)


def entry_hash(key: np.ndarray, value: np.ndarray, robot_id: str, task: str, episode: str, created: float) -> str:
    """What a client sent, as the store keeps it: <f4 key (d,) and value (L, N), provenance."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(key, "<f4").tobytes())
    h.update(np.ascontiguousarray(value, "<f4").tobytes())
    h.update(json.dumps([robot_id, task, episode, float(created)]).encode())
    return h.hexdigest()


def value_hash(value: np.ndarray) -> str:
    """An entry's value (L, N) as stored (<f4): what identifies the entry a retrieval showed."""
    return hashlib.sha256(np.ascontiguousarray(value, "<f4").tobytes()).hexdigest()[:32]


# ---------------------------------------------------------------------------- client process
def _open(args):
    from skillmemo.client.client import MemoryClient
    from skillmemo.client.sharded import ShardedMemory

    endpoints = args.endpoint.split(",")
    if args.shards:  # client mode: one router at a time, the next on failure (a peer linked to several
        # routers gets each query delivered once per route: a shard would do a feedback twice)
        return ShardedMemory(args.shards, connect=endpoints, mode="client", timeout=args.timeout)
    return MemoryClient(endpoints[0], mode="peer", timeout=args.timeout)


def retriever_main(args, inflight: dict, stop: Path) -> None:
    """Retrieve with the keys of the insert in flight, without pause, and log every id shown
    with the hash of the value it came with (``delta=-1``: every result is reliable, so every
    result carries its values)."""
    from skillmemo.protocol.errors import MemoryRejected, MemoryUnavailable

    rng = np.random.default_rng(args.seed + 7)
    mem = _open(args)
    log = open(args.shown_log, "a", buffering=1)
    try:
        while not stop.exists():
            k = inflight.get("keys")
            if k is None:
                time.sleep(0.002)
                continue
            q = k[int(rng.integers(len(k)))]  # (d,)
            try:
                [r] = mem.retrieve(BANK, q, 2, "fs", delta=-1.0)
            except (MemoryUnavailable, MemoryRejected):
                time.sleep(0.02)
                continue
            if len(r.ids):
                log.write(json.dumps({"ids": r.ids.tolist(), "v": [value_hash(v) for v in r.values]}) + "\n")
    finally:
        mem.close()
        log.close()


def client_main(args) -> int:
    """One inserting client (and its retriever thread): runs until ``--stop-file`` exists, logs
    one JSON line per outcome."""
    from skillmemo.protocol.errors import ErrorCode, MemoryRejected, MemoryUnavailable
    from skillmemo.protocol.schema import Provenance

    rng = np.random.default_rng(args.seed)
    stop = Path(args.stop_file)
    log = open(args.log, "a", buffering=1)
    mem = _open(args)
    inflight: dict = {}
    retriever = None
    if args.shown_log:
        retriever = threading.Thread(target=retriever_main, args=(args, inflight, stop), daemon=True)
        retriever.start()
    seq = 0
    try:
        while not stop.exists():
            robot = f"client-{args.client_id}-r{int(rng.integers(ROBOTS_PER_CLIENT))}"
            kind = rng.choice(["single", "batch", "invalid"], p=[0.65, 0.25, 0.10])
            b = 1 if kind == "single" else int(rng.integers(2, 17))
            keys = rng.normal(size=(b, D)).astype(np.float32)  # (B, d)
            values = rng.dirichlet(np.ones(N), size=(b, L)).astype(np.float32)  # (B, L, N)
            if kind == "invalid":
                keys[0, 0] = np.nan  # must be rejected (not_finite) and never stored
            now = time.time()
            provs = [Provenance(robot, kind, f"{robot}-{seq + i}", now) for i in range(b)]
            rid = f"client-{args.client_id}-{seq}"  # one id per logical insert, kept across its retries
            seq += b
            inflight["keys"] = keys  # (B, d): what the retriever asks for while this insert is in flight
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
        if retriever is not None:
            retriever.join(30)
        mem.close()
        log.close()
    return 0


# ---------------------------------------------------------------------------- insert drill
@dataclass
class CrashResult:
    cycles: int
    clients: int
    seconds: float
    shards: list[str] = field(default_factory=list)  # empty: one memd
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
    shown_retrievals: int = 0  # retrievals that showed at least one id
    shown_ids: int = 0  # distinct ids any retrieval showed
    shown_checks: int = 0  # checks of every id shown so far against the database (one per kill, one at the end)
    shown_vanished: int = 0  # ids shown, then absent after a crash (shown before their commit)
    shown_renamed: int = 0  # ids shown, then naming another entry (an id reused after a crash)
    restart_s: list[float] = field(default_factory=list)
    kill_after_s: list[float] = field(default_factory=list)
    killed: list[str] = field(default_factory=list)  # which shard each cycle killed (sharded variant)

    def ok(self) -> bool:
        return (self.lost == 0 and self.mismatched == 0 and self.rejected_stored == 0 and self.invalid_acked == 0
                and self.duplicates == 0 and self.refused_restarts == 0 and self.integrity == "ok" and self.acked_entries > 0
                and self.shown_vanished == 0 and self.shown_renamed == 0 and self.shown_ids > 0)


class ShownLog:
    """Every id the clients' retrievals showed, with the value hash it was shown with, read
    incrementally from their logs; :meth:`check` holds them against a database."""

    def __init__(self, work: Path):
        self.work = work
        self.offsets: dict[Path, int] = {}
        self.shown: dict[int, str] = {}  # id -> value hash it was first shown with
        self.retrievals = 0
        self.vanished: set[int] = set()
        self.renamed: set[int] = set()
        self.checks = 0

    def read(self) -> None:
        for path in sorted(self.work.glob("shown-*.jsonl")):
            with open(path, "rb") as f:
                f.seek(self.offsets.get(path, 0))
                data = f.read()
            end = data.rfind(b"\n") + 1  # a line being written is read next time
            self.offsets[path] = self.offsets.get(path, 0) + end
            for line in data[:end].splitlines():
                rec = json.loads(line)
                self.retrievals += 1
                for eid, h in zip(rec["ids"], rec["v"]):
                    first = self.shown.setdefault(eid, h)
                    if first != h:  # shown twice, as two different entries
                        self.renamed.add(eid)

    def check(self, dbs: list[Path]) -> None:
        """Every id shown so far must be stored, with the value it was shown with, in one of ``dbs``
        (stopped memds' databases, or live ones read in WAL mode)."""
        self.read()
        self.checks += 1
        stored: dict[int, str] = {}
        ids = list(self.shown)
        for path in dbs:
            db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
            try:
                for i in range(0, len(ids), 900):
                    part = ids[i : i + 900]
                    q = f"SELECT id, value FROM entries WHERE bank=? AND id IN ({','.join('?' * len(part))})"
                    stored.update((eid, value_hash(np.frombuffer(vb, "<f4"))) for eid, vb in db.execute(q, (BANK, *part)))
            finally:
                db.close()
        for eid, h in self.shown.items():
            now = stored.get(eid)
            if now is None:
                self.vanished.add(eid)
            elif now != h:
                self.renamed.add(eid)


def _spawn_clients(work: Path, endpoint: str, clients: int, seed: int, stop: Path, shards: tuple[str, ...]) -> list:
    procs = []
    for i in range(clients):
        log, shown = work / f"client-{i}.jsonl", work / f"shown-{i}.jsonl"
        log.unlink(missing_ok=True)
        shown.unlink(missing_ok=True)
        procs.append(subprocess.Popen(
            [sys.executable, __file__, "client", "--endpoint", endpoint, "--client-id", str(i), "--log", str(log),
             "--shown-log", str(shown), "--seed", str(seed * 1000 + i), "--stop-file", str(stop),
             *(("--shards", ",".join(shards)) if shards else ())],
            stdout=open(work / f"client-{i}.out", "wb"), stderr=subprocess.STDOUT))
    return procs


def run_crasher(workdir: str | Path, cycles: int = 25, clients: int = 3, up_s: tuple[float, float] = (0.3, 1.5),
                seed: int = 0, flush_interval: float = 1.0, shards: tuple[str, ...] = ()) -> CrashResult:
    """Insert (and retrieve) under kill -9 for ``cycles`` cycles; returns what the database
    holds against the logs.  ``shards``: run a sharded bank over that many memd shards and kill
    one of them per cycle."""
    from skillmemo.memory_server.process import MemdProcess
    from skillmemo.protocol.schema import BankSchema
    from skillmemo.client.sharded import ShardedMemory

    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    rnd = random.Random(seed)
    shards = tuple(shards)
    res = CrashResult(cycles=cycles, clients=clients, seconds=0.0, shards=list(shards))
    t0 = time.monotonic()
    flush = ("--flush-interval", str(flush_interval))
    if shards:
        first = MemdProcess(work / f"data-{shards[0]}", log_path=work / f"memd-{shards[0]}.log", shard=shards[0], extra_args=flush)
        memds = {shards[0]: first}
        for s in shards[1:]:
            memds[s] = MemdProcess(work / f"data-{s}", log_path=work / f"memd-{s}.log", shard=s,
                                   extra_args=flush + ("--connect", first.endpoint))
    else:
        memds = {"": MemdProcess(work / "data", log_path=work / "memd.log", extra_args=flush)}
    stop = work / "STOP"
    stop.unlink(missing_ok=True)
    shown = ShownLog(work)
    procs = []
    try:
        for m in memds.values():
            m.start(wait=60)
        endpoints = ",".join(m.endpoint for m in memds.values())
        schema = BankSchema(BANK, D, N, L, "fs", capacity=1_000_000)
        if shards:
            with ShardedMemory(shards, connect=endpoints.split(","), mode="client", timeout=10) as setup:
                setup.create_bank(schema, exist_ok=True)
        else:
            setup = memds[""].client(timeout=10)
            setup.create_bank(schema, exist_ok=True)
            setup.close()
        procs = _spawn_clients(work, endpoints, clients, seed, stop, shards)
        for _ in range(cycles):
            up = rnd.uniform(*up_s)
            res.kill_after_s.append(round(up, 3))
            time.sleep(up)
            victim = rnd.choice(shards) if shards else ""
            if shards:
                res.killed.append(victim)
            memds[victim].kill()
            shown.check([m.data_dir / "skillmemo.sqlite" for m in memds.values()])  # what the restart will load
            t1 = time.monotonic()
            try:
                memds[victim].start(wait=60)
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
        for m in memds.values():
            m.close()
    res.seconds = round(time.monotonic() - t0, 1)
    shown.check([m.data_dir / "skillmemo.sqlite" for m in memds.values()])
    res.shown_retrievals, res.shown_ids, res.shown_checks = shown.retrievals, len(shown.shown), shown.checks
    res.shown_vanished, res.shown_renamed = len(shown.vanished), len(shown.renamed)
    verify(work, res, [m.data_dir / "skillmemo.sqlite" for m in memds.values()])
    return res


def verify(work: Path, res: CrashResult, dbs: list[Path] | None = None) -> None:
    """Fill ``res`` from the clients' logs and a direct read of the (stopped) memds' databases."""
    rows, checks = [], []
    for path in dbs or [work / "data" / "skillmemo.sqlite"]:
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            checks += [r[0] for r in db.execute("PRAGMA integrity_check").fetchall()]
            rows += db.execute("SELECT id, key, value, robot_id, task, episode, created FROM entries WHERE bank=?", (BANK,)).fetchall()
        finally:
            db.close()
    res.integrity = "; ".join(dict.fromkeys(checks))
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
def report_section(crash: CrashResult, usage: list[UsageResult], command: str, load: str = "") -> str:
    c = crash
    restart = f"{np.median(c.restart_s):.2f} s median, {max(c.restart_s):.2f} s max" if c.restart_s else "-"
    killed = f" (shards killed: {', '.join(f'{s} {n}' for s, n in sorted(Counter(c.killed).items()))})" if c.shards else ""
    lines = [
        SHARDED_BEGIN if c.shards else REPORT_BEGIN,
        f"Measured {time.strftime('%Y-%m-%d')} on this machine with `{command}`{f' ({load})' if load else ''}:",
        "",
        f"| insert drill{f', {len(c.shards)} shards' if c.shards else ''} | value |",
        "|---|---|",
        f"| kill -9 cycles / client processes / wall time | {c.cycles}{killed} / {c.clients} / {c.seconds} s |",
        f"| restarts that did not come up | {c.refused_restarts} (restart to ready: {restart}) |",
        f"| acknowledged inserts (entries) | {c.acked_requests} ({c.acked_entries}); {c.retried_requests} acknowledged after a client retry |",
        f"| acknowledged entries lost / not byte-identical | **{c.lost} / {c.mismatched}** |",
        f"| rejected requests / rows of them stored | {c.rejected_requests} / **{c.rejected_stored}** |",
        f"| entries stored twice (a re-send or retry after a reply lost in a crash) | **{c.duplicates}** |",
        f"| `PRAGMA integrity_check` | {c.integrity} |",
        f"| rows in the bank | {c.rows} |",
        f"| retrievals that showed ids / distinct ids shown / checks against the database | {c.shown_retrievals} / {c.shown_ids} / {c.shown_checks} |",
        f"| ids shown, then gone after a crash / then naming another entry | **{c.shown_vanished} / {c.shown_renamed}** |",
    ]
    if usage:
        lines += ["", "| usage drill: flush interval | rate | counted by client | persisted | lost | lost, seconds of accounting |",
                  "|---|---|---|---|---|---|"]
    for u in usage:
        lines.append(f"| {u.flush_interval_s} s | {u.rate_hz} /s | {u.observed} | {u.persisted} | {u.lost} | {u.lost_s} s |")
    if usage:
        worst = max(u.lost_s for u in usage)
        lines += ["", f"Worst usage loss: {worst} s of accounting against the promised {usage[0].flush_interval_s} s "
                      f"({'kept' if worst <= usage[0].flush_interval_s else 'BROKEN'})."]
    lines.append(SHARDED_END if c.shards else REPORT_END)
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
    cl.add_argument("--shown-log", default="", help="run a retriever thread logging every id shown here")
    cl.add_argument("--shards", default="", help="use a ShardedMemory over these shards (comma-separated)")
    cl.add_argument("--timeout", type=float, default=2.0, help="seconds per insert before it counts as unanswered")
    p.add_argument("--cycles", type=int, default=25, help="kill -9 / restart cycles of the insert drill (default 25)")
    p.add_argument("--clients", type=int, default=3, help="inserting client processes (default 3)")
    p.add_argument("--usage-trials", type=int, default=5, help="kill -9 trials of the usage drill (default 5)")
    p.add_argument("--flush-interval", type=float, default=1.0, help="memd --flush-interval (default 1 s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shards", default="", help="a sharded bank over these memd shards, one killed per cycle (e.g. a,b,c)")
    p.add_argument("--workdir", default=None, help="keep data and logs here (default: a temp dir)")
    p.add_argument("--report", default=str(ROOT / "RELIABILITY.md"), help="file whose measured section is rewritten")
    p.add_argument("--no-report", action="store_true", help="print the results only")
    args = p.parse_args(argv)
    if args.cmd == "client":
        return client_main(args)
    with tempfile.TemporaryDirectory(prefix="skillmemo-chaos-") as tmp:
        work = Path(args.workdir or tmp)
        shards = tuple(s for s in args.shards.split(",") if s)
        crash = run_crasher(work / "inserts", args.cycles, args.clients, seed=args.seed, flush_interval=args.flush_interval,
                            shards=shards)
        load = load_average()
        print(json.dumps(asdict(crash), indent=2))
        usage = measure_usage_loss(work, args.usage_trials, args.flush_interval, seed=args.seed) if args.usage_trials else []
        for u in usage:
            print(json.dumps(asdict(u)))
    section = report_section(crash, usage, command("crasher.py", argv), load)
    print(section)
    if not args.no_report:
        write_report(Path(args.report), section, *((SHARDED_BEGIN, SHARDED_END) if shards else (REPORT_BEGIN, REPORT_END)))
    return 0 if crash.ok() else 1


if __name__ == "__main__":
    sys.exit(main())
