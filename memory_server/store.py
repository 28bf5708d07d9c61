"""The durable store: SQLite (stdlib) in a data directory that one process owns.

* ``<data>/LOCK`` is held with ``flock`` for the life of the process; a second process on the
  same directory fails at once with :class:`DataDirLocked`, naming the holder's pid.
* ``<data>/skillmemo.sqlite`` in WAL mode with ``synchronous=FULL``: a transaction that has
  committed survives a crash of the process and of the machine.
* One writer thread owns the connection.  Mutations (:class:`~.bank.WriteOp`) are queued with a
  future; the writer drains everything queued, writes it in ONE transaction and commits, then
  resolves the futures.  That is group commit: an insert is acknowledged only after its
  commit, and concurrent inserts share one fsync.
* Usage counters (uses, failures, last_used, outcomes) and bank counters change on every
  retrieval; they are kept in RAM and written by the same writer at most every
  ``flush_interval_s`` (and on close).  A crash loses at most the last ``flush_interval_s`` of
  usage accounting; it never loses an acknowledged entry.

Tables::

    banks(name PK, schema JSON, next_id, created)
    entries(bank, id, key BLOB<f4 (d,)>, value BLOB<f4 (L,N)>, robot_id, task, episode, created,
            uses, failures, last_used, successes, outcome_failures, PK(bank, id))
    counters(bank, name, value, PK(bank, name))
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import queue
import sqlite3
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from skillmemo.protocol.errors import ErrorCode, reject
from skillmemo.protocol.schema import BankSchema

from .bank import Bank, WriteOp

log = logging.getLogger("skillmemo.store")

DB_NAME = "skillmemo.sqlite"
LOCK_NAME = "LOCK"
MAX_OPS_PER_COMMIT = 4096

_SCHEMA_SQL = """
CREATE TABLE IF NOT EXISTS banks (
    name TEXT PRIMARY KEY, schema TEXT NOT NULL, next_id INTEGER NOT NULL, created REAL NOT NULL);
CREATE TABLE IF NOT EXISTS entries (
    bank TEXT NOT NULL, id INTEGER NOT NULL, key BLOB NOT NULL, value BLOB NOT NULL,
    robot_id TEXT NOT NULL, task TEXT NOT NULL, episode TEXT NOT NULL, created REAL NOT NULL,
    uses INTEGER NOT NULL DEFAULT 0, failures INTEGER NOT NULL DEFAULT 0,
    last_used REAL NOT NULL DEFAULT 0, successes INTEGER NOT NULL DEFAULT 0,
    outcome_failures INTEGER NOT NULL DEFAULT 0,
    PRIMARY KEY (bank, id));
CREATE TABLE IF NOT EXISTS counters (
    bank TEXT NOT NULL, name TEXT NOT NULL, value REAL NOT NULL, PRIMARY KEY (bank, name));
"""


class DataDirLocked(RuntimeError):
    """Another process owns the data directory."""


@dataclass
class _CreateBank:
    schema: BankSchema


class Store:
    def __init__(self, data_dir: str | os.PathLike, flush_interval_s: float = 1.0):
        self.path = Path(data_dir)
        self.path.mkdir(parents=True, exist_ok=True)
        self.flush_interval_s = float(flush_interval_s)
        self._lock_fd = _acquire_lock(self.path / LOCK_NAME)
        self._conn = sqlite3.connect(self.path / DB_NAME, check_same_thread=False, isolation_level=None)
        self._conn.execute("PRAGMA journal_mode=WAL")
        self._conn.execute("PRAGMA synchronous=FULL")
        self._conn.executescript(_SCHEMA_SQL)
        self._queue: queue.Queue = queue.Queue()
        self._banks_fn: Callable[[], list[Bank]] = lambda: []
        self._closed = False
        self._failed: BaseException | None = None
        self._stop = threading.Event()
        self._writer = threading.Thread(target=self._run, name="skillmemo-store-writer", daemon=True)
        self.commits = 0  # transactions committed (for tests and benchmarks)

    # ------------------------------------------------------------------ start-up
    def load(self, half_life_s: float) -> dict[str, Bank]:
        """Read every bank into RAM (call before :meth:`start`)."""
        banks: dict[str, Bank] = {}
        cur = self._conn.cursor()
        for name, schema_json, next_id in cur.execute("SELECT name, schema, next_id FROM banks ORDER BY name").fetchall():
            schema = BankSchema.from_wire(json.loads(schema_json))
            bank = Bank(schema, half_life_s=half_life_s, next_id=next_id)
            rows = cur.execute(
                "SELECT id, key, value, created, last_used, uses, failures, successes, outcome_failures,"
                " robot_id, task, episode FROM entries WHERE bank=? ORDER BY id",
                (name,),
            ).fetchall()
            if rows:
                cols = list(zip(*rows))
                d, L, N = schema.key_dim, schema.segment_len, schema.n_experts
                keys = np.frombuffer(b"".join(cols[1]), np.float32).reshape(-1, d)
                values = np.frombuffer(b"".join(cols[2]), np.float32).reshape(-1, L, N)
                obj = lambda c: np.array(c, dtype=object)  # noqa: E731
                bank.load_arrays(
                    np.array(cols[0], np.int64), keys, values,
                    np.array(cols[3], np.float64), np.array(cols[4], np.float64),
                    np.array(cols[5], np.int64), np.array(cols[6], np.int64),
                    np.array(cols[7], np.int64), np.array(cols[8], np.int64),
                    obj(cols[9]), obj(cols[10]), obj(cols[11]),
                )
            for cname, value in cur.execute("SELECT name, value FROM counters WHERE bank=?", (name,)):
                if cname in bank.counters:
                    bank.counters[cname] = value
            banks[name] = bank
        return banks

    def start(self, banks_fn: Callable[[], list[Bank]]) -> None:
        """Start the writer; ``banks_fn`` lists the live banks whose usage it flushes."""
        self._banks_fn = banks_fn
        self._writer.start()

    # ------------------------------------------------------------------ API
    def check_writable(self) -> None:
        """Raise the error a write would get now, before anything in RAM is changed."""
        if self._closed:
            raise reject(ErrorCode.CLOSED, "store is closed")
        if self._failed is not None:
            raise reject(ErrorCode.INTERNAL, f"store is read-only after a write failure: {self._failed}")

    def submit(self, op: WriteOp | _CreateBank) -> Future:
        """Queue a mutation; the future resolves once it is committed."""
        self.check_writable()
        fut: Future = Future()
        self._queue.put((op, fut))
        return fut

    def create_bank(self, schema: BankSchema) -> Future:
        return self.submit(_CreateBank(schema))

    def close(self) -> None:
        """Flush everything, stop the writer, close the database and release the lock."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._queue.put(None)
        if self._writer.is_alive():
            self._writer.join()
        else:
            self._flush(ops=[], usage=True)
        self._conn.close()
        _release_lock(self._lock_fd)

    # ------------------------------------------------------------------ writer
    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            try:
                first = self._queue.get(timeout=self.flush_interval_s)
            except queue.Empty:
                first = None
            stopping = self._stop.is_set()
            due = stopping or time.monotonic() - last_flush >= self.flush_interval_s
            # Take the usage snapshot BEFORE draining: every entry dirtied in it was made
            # visible after its insert was queued, so that insert is in this batch or earlier.
            usage = self._take_usage() if due else ([], {})
            ops = [] if first is None else [first]
            while len(ops) < MAX_OPS_PER_COMMIT:
                try:
                    ops.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            stop_seen = any(o is None for o in ops)
            ops = [o for o in ops if o is not None]
            if ops or usage[0] or usage[1]:
                self._write(ops, usage)
            if due:
                last_flush = time.monotonic()
            if (stopping or stop_seen) and self._queue.empty():
                self._write([], self._take_usage())
                return

    def _take_usage(self):
        rows, counters = [], {}
        for bank in self._banks_fn():
            with bank.lock:
                r, c = bank.take_dirty()
            rows.extend(r)
            if c is not None:
                counters[bank.schema.name] = c
        return rows, counters

    def _flush(self, ops, usage: bool) -> None:
        self._write(ops, self._take_usage() if usage else ([], {}))

    def _write(self, ops: list, usage) -> None:
        rows, counters = usage
        try:
            cur = self._conn.cursor()
            cur.execute("BEGIN IMMEDIATE")
            for op, _ in ops:
                if isinstance(op, _CreateBank):
                    cur.execute(
                        "INSERT INTO banks(name, schema, next_id, created) VALUES (?, ?, 1, ?)",
                        (op.schema.name, json.dumps(op.schema.to_wire()), time.time()),
                    )
                    continue
                if op.deletes:
                    cur.executemany("DELETE FROM entries WHERE bank=? AND id=?", [(op.bank, i) for i in op.deletes])
                if op.insert is not None:
                    ins = op.insert
                    kb, vb = ins.keys.astype("<f4").tobytes(), ins.values.astype("<f4").tobytes()
                    ks, vs = len(kb) // len(ins.ids), len(vb) // len(ins.ids)
                    cur.executemany(
                        "INSERT INTO entries(bank, id, key, value, robot_id, task, episode, created)"
                        " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                        [
                            (op.bank, eid, kb[i * ks : (i + 1) * ks], vb[i * vs : (i + 1) * vs],
                             p.robot_id, p.task, p.episode, p.created)
                            for i, (eid, p) in enumerate(zip(ins.ids.tolist(), ins.provenance))
                        ],
                    )
                    cur.execute("UPDATE banks SET next_id=MAX(next_id, ?) WHERE name=?", (op.next_id, op.bank))
            if rows:
                cur.executemany(
                    "UPDATE entries SET uses=?, failures=?, last_used=?, successes=?, outcome_failures=?"
                    " WHERE bank=? AND id=?",
                    rows,
                )
            for bank, c in counters.items():
                cur.executemany(
                    "INSERT INTO counters(bank, name, value) VALUES (?, ?, ?)"
                    " ON CONFLICT(bank, name) DO UPDATE SET value=excluded.value",
                    [(bank, k, float(v)) for k, v in c.items()],
                )
            cur.execute("COMMIT")
            self.commits += 1
        except sqlite3.Error as exc:
            log.error("store write of %d ops failed: %s", len(ops), exc)
            if self._conn.in_transaction:
                self._conn.execute("ROLLBACK")
            self._failed = exc
            for _, fut in ops:
                fut.set_exception(reject(ErrorCode.INTERNAL, f"store write failed: {exc}"))
            return
        for _, fut in ops:
            fut.set_result(True)


def _acquire_lock(path: Path) -> int:
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
        finally:
            os.close(fd)
        raise DataDirLocked(
            f"data directory {path.parent} is in use by another skillmemo-memd (pid {holder}); "
            "stop it or pass a different --data"
        ) from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    os.fsync(fd)
    return fd


def _release_lock(fd: int) -> None:
    try:
        os.ftruncate(fd, 0)
        fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
