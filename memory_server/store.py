"""The durable store: SQLite (stdlib) in a data directory that one process owns.

* ``<data>/LOCK`` is held with ``flock`` for the life of the process; a second process on the
  same directory fails at once with :class:`DataDirLocked`, naming the holder's pid.
* ``<data>/skillmemo.sqlite`` in WAL mode with ``synchronous=FULL``: a transaction that has
  committed survives a crash of the process and of the machine.
* One writer thread owns the connection.  Mutations (:class:`~.bank.WriteOp`) are queued with a
  future; the writer drains everything queued, writes it in ONE transaction and commits, then
  resolves the futures.  That is group commit: an insert is acknowledged only after its
  commit, and concurrent inserts share one fsync.  An insert's entries are published into the
  bank's search arrays only after that (:class:`~.local.LocalMemory`), so nothing a crash can
  take back is ever shown.
* :meth:`Store.hold_commits` (fault injection, for tests and drills: a disk that stalls on
  demand): while held the writer commits nothing; everything queued waits, and is committed in
  order when :meth:`Store.release_commits` is called.  ``SKILLMEMO_HOLD_COMMITS=<path>`` does
  the same from outside a process (memd): commits wait while the file ``<path>`` exists.
* Usage counters (uses, failures, last_used, outcomes) and bank counters change on every
  retrieval; they are kept in RAM and written by the same writer at most every
  ``flush_interval_s`` (and on close).  A crash loses at most the last ``flush_interval_s`` of
  usage accounting; it never loses an acknowledged entry.
* Saved IVF indexes: ``<data>/index/<bank>.npz`` (:func:`.index_file.write_index_file`: atomic,
  checksummed) holds a bank's coarse quantizer, the entry ids of each inverted list in row order
  and a fingerprint of each key, never the keys (SQLite has them).  It is written by a saver
  thread after each background retrain, after a start-up that had to build or reconcile the
  index, and at :meth:`Store.close`.  :meth:`Store.load` restores it while the rows load
  (:meth:`.bank.Bank.begin_load`); entries stored after the save are assigned to their lists,
  entries removed since become tombstones, and a file that does not fit (corrupt, truncated,
  another schema, stale) is logged and the index built anew.  It is never needed for
  correctness: without it memd trains the index as before.
* Exactly-once inserts: an insert with a request id (:class:`InsertRequest`) writes the id,
  a digest of its content and its ids to ``requests`` in the same transaction as its entries,
  and drops the ids that fell out of the bank's window (``limits.REQUEST_ID_WINDOW``) in it
  too; so after a crash the ids of every acknowledged insert are there, and nothing else.

Faults:

* A new database is created under a temporary name and renamed into place once its tables are
  committed, so ``skillmemo.sqlite`` always holds a database that was once complete.  One that
  is not a SQLite file, fails ``PRAGMA quick_check`` or does not load is refused with
  :class:`StoreCorrupt` naming the file (memd exits 2); it never starts on an empty bank.
* A full disk (``SQLITE_FULL``): the group is rolled back and each mutation retried alone, so
  deletes and usage that fit still commit; a mutation that does not fit is answered with
  ``storage_full`` and undone in RAM (its entries removed, the entries it pruned reloaded
  from the database), usage that did not fit is retried on the next flush, and the store keeps
  serving: writes succeed again as soon as there is room.  Retrievals never write.
* ``SKILLMEMO_MAX_DB_PAGES=<pages>`` caps the database with SQLite's ``PRAGMA max_page_count``
  (pages of 4 KB): a full disk on demand, for tests and drills.

Tables::

    banks(name PK, schema JSON, next_id, created)
    entries(bank, id, key BLOB<f4 (d,)>, value BLOB<f4 (L,N)>, robot_id, task, episode, created,
            uses, failures, last_used, successes, outcome_failures, PK(bank, id))
    counters(bank, name, value, PK(bank, name))
    requests(bank, request_id, digest BLOB, first_id, count, created, PK(bank, request_id))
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

from skillmemo.protocol import limits
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, reject
from skillmemo.protocol.schema import BankSchema

from .bank import Bank, WriteOp
from .index_file import read_index_file, replace_durably, write_index_file

log = logging.getLogger("skillmemo.store")

DB_NAME = "skillmemo.sqlite"
LOCK_NAME = "LOCK"
INDEX_DIR = "index"  # <data>/index/<bank>.npz: each IVF bank's saved index
MAX_OPS_PER_COMMIT = 4096
LOAD_CHUNK = 20_000  # entries read per step on start-up
MAX_PAGES_ENV = "SKILLMEMO_MAX_DB_PAGES"
HOLD_ENV = "SKILLMEMO_HOLD_COMMITS"  # fault injection: commits wait while this file exists
_SQLITE_MAGIC = b"SQLite format 3\x00"
_ENTRY_COLS = ("id, key, value, created, last_used, uses, failures, successes, outcome_failures,"
               " robot_id, task, episode")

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
CREATE TABLE IF NOT EXISTS requests (
    bank TEXT NOT NULL, request_id TEXT NOT NULL, digest BLOB NOT NULL, first_id INTEGER NOT NULL,
    count INTEGER NOT NULL, created REAL NOT NULL, PRIMARY KEY (bank, request_id));
"""


class DataDirLocked(RuntimeError):
    """Another process owns the data directory."""


class StoreCorrupt(RuntimeError):
    """The database file is not a complete SkillMemo database; the message names the file."""


@dataclass
class _CreateBank:
    schema: BankSchema


@dataclass
class InsertRequest:
    """An insert (``op``) with its request id: entries and id row commit in one transaction.

    ``first_id``/``count`` are the ids it was given (an insert's ids are consecutive);
    ``forget`` are request ids of the same bank that fell out of its window."""

    op: WriteOp
    request_id: str
    digest: bytes
    first_id: int
    count: int
    forget: list[str]


@dataclass
class RequestRecord:
    """A remembered insert request, as :meth:`Store.load_requests` reads it back."""

    request_id: str
    digest: bytes
    first_id: int
    count: int


class Store:
    def __init__(self, data_dir: str | os.PathLike, flush_interval_s: float = 1.0):
        self.path = Path(data_dir)
        self.path.mkdir(parents=True, exist_ok=True)
        self.flush_interval_s = float(flush_interval_s)
        self.db_path = self.path / DB_NAME
        max_pages = _max_pages_from_env()
        self._lock_fd = _acquire_lock(self.path / LOCK_NAME)
        try:
            if not self.db_path.exists():
                _create_db(self.db_path)
            _check_header(self.db_path)
            # PRAGMA quick_check reads the whole file (13-23 s of a 56-116 s open at 1e6 entries,
            # load 18-31): it runs on its own read-only connection while load() reads the banks
            # (sqlite releases the GIL), and load() waits for it, so a store that fails it is still
            # refused before anything is served; with a free core the open costs about the longer
            # of the two, not their sum (on a saturated machine it saves nothing: RELIABILITY.md)
            self._check = _QuickCheck(self.db_path)
            self._conn = sqlite3.connect(self.db_path, check_same_thread=False, isolation_level=None)
            try:
                self._conn.execute("PRAGMA journal_mode=WAL")
                self._conn.execute("PRAGMA synchronous=FULL")
                if not self._check.problems_so_far_ok():
                    self._check.raise_if_corrupt()
                self._conn.executescript(_SCHEMA_SQL)
                if max_pages is not None:
                    self._conn.execute(f"PRAGMA max_page_count={max_pages}")
            except BaseException:
                self._conn.close()
                raise
        except sqlite3.DatabaseError as exc:
            _release_lock(self._lock_fd)
            raise StoreCorrupt(f"database {self.db_path} does not open: {exc}; restore it from a backup "
                               "or move it away to start empty") from None
        except BaseException:
            _release_lock(self._lock_fd)
            raise
        self._queue: queue.Queue = queue.Queue()
        self._banks_fn: Callable[[], list[Bank]] = lambda: []
        self._closed = False
        self._failed: BaseException | None = None
        self._stop = threading.Event()
        self._go = threading.Event()  # cleared by hold_commits (fault injection)
        self._go.set()
        self._hold_file = Path(os.environ[HOLD_ENV]) if os.environ.get(HOLD_ENV) else None
        self._writer = threading.Thread(target=self._run, name="skillmemo-store-writer", daemon=True)
        self.commits = 0  # transactions committed (for tests and benchmarks)
        self.storage_full = 0  # mutations refused with storage_full
        self._usage_retry: dict[tuple[str, int], tuple] = {}  # usage rows a full disk refused
        self._counters_retry: dict[str, dict] = {}
        # saved IVF indexes: the bank's index_epoch each file was saved at; a thread saves after rebuilds
        self._index_saved: dict[str, int] = {}
        self._save_lock = threading.Lock()
        self._saves: queue.Queue = queue.Queue()
        self._saver = threading.Thread(target=self._run_saver, name="skillmemo-index-saver", daemon=True)
        self.index_saves = 0  # index files written (for tests and benchmarks)

    # ------------------------------------------------------------------ start-up
    def load(self, half_life_s: float) -> dict[str, Bank]:
        """Read every bank into RAM (call before :meth:`start`).

        Raises :class:`StoreCorrupt` (and releases the directory) if the database does not read
        back as SkillMemo banks."""
        try:
            banks = self._load(half_life_s)
            self._check.raise_if_corrupt()  # waits for the quick_check running since __init__
            return banks
        except StoreCorrupt:
            self._conn.close()
            _release_lock(self._lock_fd)
            self._closed = True
            raise
        except (sqlite3.DatabaseError, ValueError, KeyError, TypeError, MemoryRejected) as exc:
            self._conn.close()
            _release_lock(self._lock_fd)
            self._closed = True
            self._check.raise_if_corrupt()  # its message, when it found the damage too
            raise StoreCorrupt(f"database {self.db_path} does not load: {type(exc).__name__}: {exc}; "
                               "restore it from a backup or move it away to start empty") from None

    def _load(self, half_life_s: float) -> dict[str, Bank]:
        banks: dict[str, Bank] = {}
        cur = self._conn.cursor()
        for name, schema_json, next_id in cur.execute("SELECT name, schema, next_id FROM banks ORDER BY name").fetchall():
            schema = BankSchema.from_wire(json.loads(schema_json))
            bank = Bank(schema, half_life_s=half_life_s, next_id=next_id)
            # in chunks into arrays reserved at once: peak memory stays near the bank's own size
            [count] = cur.execute("SELECT COUNT(*) FROM entries WHERE bank=?", (name,)).fetchone()
            bank.begin_load(count, lambda: read_index_file(self.index_path(name), {"bank": name, "schema": schema.to_wire()}))
            rows_cur = self._conn.execute(f"SELECT {_ENTRY_COLS} FROM entries WHERE bank=? ORDER BY id", (name,))
            while rows := rows_cur.fetchmany(LOAD_CHUNK):
                _load_rows(bank, rows, build_index=False)
            how = bank.finish_load()
            loaded = getattr(bank.index, "loaded", None)
            if how == "loaded" and loaded["kept"] == bank.n and not loaded["dropped"]:
                self._index_saved[name] = bank.index_epoch  # the file is current
            elif how != "exact":
                self._saves.put(name)  # built, or reconciled: saved again once the writer runs
            self.attach(bank)
            for cname, value in cur.execute("SELECT name, value FROM counters WHERE bank=?", (name,)):
                if cname in bank.counters:
                    bank.counters[cname] = value
            banks[name] = bank
        return banks

    def load_requests(self, window: int = limits.REQUEST_ID_WINDOW) -> dict[str, list[RequestRecord]]:
        """The newest ``window`` remembered insert requests of every bank, oldest first (call
        before :meth:`start`); older rows (none, unless the window shrank) are deleted."""
        out: dict[str, list[RequestRecord]] = {}
        try:
            cur = self._conn.cursor()
            for (bank,) in cur.execute("SELECT DISTINCT bank FROM requests").fetchall():
                rows = cur.execute("SELECT rowid, request_id, digest, first_id, count FROM requests WHERE bank=?"
                                   " ORDER BY rowid DESC LIMIT ?", (bank, window)).fetchall()
                rows.reverse()
                if rows:
                    cur.execute("DELETE FROM requests WHERE bank=? AND rowid < ?", (bank, rows[0][0]))
                out[bank] = [RequestRecord(str(r), bytes(d), int(f), int(c)) for _, r, d, f, c in rows]
        except (sqlite3.DatabaseError, TypeError, ValueError) as exc:
            self._conn.close()
            _release_lock(self._lock_fd)
            self._closed = True
            raise StoreCorrupt(f"database {self.db_path} does not load: requests table: {type(exc).__name__}: {exc}; "
                               "restore it from a backup or move it away to start empty") from None
        return out

    def start(self, banks_fn: Callable[[], list[Bank]]) -> None:
        """Start the writer; ``banks_fn`` lists the live banks whose usage it flushes (and whose
        IVF indexes are saved)."""
        self._banks_fn = banks_fn
        self._writer.start()
        self._saver.start()

    # ------------------------------------------------------------------ saved indexes
    def index_path(self, bank: str) -> Path:
        return self.path / INDEX_DIR / f"{bank}.npz"

    def attach(self, bank: Bank) -> None:
        """Save ``bank``'s IVF after each background rebuild (LocalMemory calls it for new banks)."""
        bank.on_index_rebuilt = lambda b: self._saves.put(b.schema.name)

    def save_index(self, bank: Bank) -> bool:
        """Write ``bank``'s IVF to ``<data>/index/<bank>.npz`` unless the file is current (the same
        index epoch). The lock is held only to list the entry ids of each inverted list; the keys
        are read and the file is written without it.  A bank with an exact index has its stale
        file removed.  A write that fails (a full disk) is logged and changes nothing: the next
        start-up uses the older file, reconciled with the stored entries, or builds a new index.
        True if a file was written."""
        name = bank.schema.name
        path = self.index_path(name)
        with self._save_lock:
            with bank.lock:
                cap = bank.capture_index()
            if cap is None:
                if self._index_saved.pop(name, None) is not None or path.exists():
                    path.unlink(missing_ok=True)
                return False
            gather, epoch = cap
            if self._index_saved.get(name) == epoch:
                return False
            t = time.perf_counter()
            try:
                arrays, meta = gather()
                path.parent.mkdir(exist_ok=True)
                size = write_index_file(path, arrays, meta)
            except OSError as exc:
                log.error("bank %s: index not saved to %s: %s", name, path, exc)
                return False
            self._index_saved[name] = epoch
            self.index_saves += 1
            log.info("bank %s: index saved to %s (%d entries, %d lists, %.1f MB) in %.2f s", name, path,
                     meta["entries"], meta["nlist"], size / 1e6, time.perf_counter() - t)
            return True

    def _run_saver(self) -> None:
        while (name := self._saves.get()) is not None:
            bank = next((b for b in self._banks_fn() if b.schema.name == name), None)
            if bank is not None:
                self.save_index(bank)

    # ------------------------------------------------------------------ API
    def check_writable(self) -> None:
        """Raise the error a write would get now, before anything in RAM is changed."""
        if self._closed:
            raise reject(ErrorCode.CLOSED, "store is closed")
        if self._failed is not None:
            raise reject(ErrorCode.INTERNAL, f"store is read-only after a write failure: {self._failed}")

    def submit(self, op: WriteOp | InsertRequest | _CreateBank) -> Future:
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
        self._go.set()  # commits held (fault injection) are released: close commits everything
        self._queue.put(None)
        if self._writer.is_alive():
            self._writer.join()
        else:
            self._flush(ops=[], usage=True)
        self._saves.put(None)
        if self._saver.is_alive():
            self._saver.join()
        for bank in self._banks_fn():  # clean shutdown: every IVF as it is now (a rebuild in flight is not awaited)
            self.save_index(bank)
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
            # Every entry dirtied in the usage snapshot is committed already: entries become
            # visible (and so can be used) only after their insert's commit.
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
        # rows a full disk refused come first, so that newer values of the same entries win
        rows, counters = list(self._usage_retry.values()), dict(self._counters_retry)
        self._usage_retry, self._counters_retry = {}, {}
        for bank in self._banks_fn():
            with bank.lock:
                r, c = bank.take_dirty()
            rows.extend(r)
            if c is not None:
                counters[bank.schema.name] = c
        return rows, counters

    def _flush(self, ops, usage: bool) -> None:
        self._write(ops, self._take_usage() if usage else ([], {}))

    def hold_commits(self) -> None:
        """Fault injection (tests, drills): the writer commits nothing until :meth:`release_commits`."""
        self._go.clear()

    def release_commits(self) -> None:
        self._go.set()

    def _write(self, ops: list, usage) -> None:
        """Commit ``ops`` and ``usage`` in one transaction and resolve the futures."""
        self._go.wait()
        while self._hold_file is not None and not self._stop.is_set() and self._hold_file.exists():
            time.sleep(0.005)  # SKILLMEMO_HOLD_COMMITS (fault injection)
        try:
            self._commit(ops, usage)
        except sqlite3.Error as exc:
            self._rollback()
            if not _is_full(exc):
                self._fail(exc, ops)
                return
            self._write_each(ops, usage, exc)
            return
        for _, fut in ops:
            fut.set_result(True)

    def _write_each(self, ops: list, usage, first: sqlite3.Error) -> None:
        """The disk is full: retry each mutation alone, refuse those that do not fit, keep serving."""
        log.warning("storage full (%s): retrying %d mutations one by one", first, len(ops))
        for i, (op, fut) in enumerate(ops):
            try:
                self._commit([(op, fut)], ([], {}))
            except sqlite3.Error as exc:
                self._rollback()
                if not _is_full(exc):
                    self._fail(exc, ops[i:])
                    return
                self.storage_full += 1
                self._revert(op)
                fut.set_exception(reject(ErrorCode.STORAGE_FULL, f"storage full, nothing written: {exc}; free disk space "
                                         f"(or delete or prune entries) and retry"))
            else:
                fut.set_result(True)
        rows, counters = usage
        if rows or counters:
            try:
                self._commit([], usage)
            except sqlite3.Error as exc:
                self._rollback()
                if not _is_full(exc):
                    self._fail(exc, [])
                    return
                log.warning("storage full: %d usage rows kept for the next flush", len(rows))
                for r in rows:
                    self._usage_retry[(r[5], r[6])] = r
                self._counters_retry.update(counters)

    def _commit(self, ops: list, usage) -> None:
        rows, counters = usage
        cur = self._conn.cursor()
        cur.execute("BEGIN IMMEDIATE")
        for op, _ in ops:
            if isinstance(op, _CreateBank):
                cur.execute(
                    "INSERT INTO banks(name, schema, next_id, created) VALUES (?, ?, 1, ?)",
                    (op.schema.name, json.dumps(op.schema.to_wire()), time.time()),
                )
                continue
            if isinstance(op, InsertRequest):
                req, op = op, op.op
                if req.forget:
                    cur.executemany("DELETE FROM requests WHERE bank=? AND request_id=?", [(op.bank, r) for r in req.forget])
                cur.execute(
                    "INSERT OR REPLACE INTO requests(bank, request_id, digest, first_id, count, created) VALUES (?, ?, ?, ?, ?, ?)",
                    (op.bank, req.request_id, req.digest, req.first_id, req.count, time.time()),
                )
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

    def _rollback(self) -> None:
        if self._conn.in_transaction:
            self._conn.execute("ROLLBACK")

    def _fail(self, exc: sqlite3.Error, ops: list) -> None:
        """A write failed for another reason than a full disk: the store turns read-only."""
        log.error("store write of %d ops failed: %s", len(ops), exc)
        self._failed = exc
        for op, fut in ops:
            self._revert(op)
            fut.set_exception(reject(ErrorCode.INTERNAL, f"store write failed: {exc}"))

    def _revert(self, op) -> None:
        """Undo in RAM what a mutation that was not written did: RAM goes back to the database."""
        if isinstance(op, _CreateBank):
            return  # a bank is added to RAM only after its commit
        if isinstance(op, InsertRequest):
            op = op.op  # (LocalMemory forgets the request id when the future fails)
        bank = next((b for b in self._banks_fn() if b.schema.name == op.bank), None)
        if bank is None:
            return
        with bank.lock:
            if op.insert is not None and op.insert.visible:  # (LocalMemory publishes only after the commit)
                found, _ = bank.apply_delete(op.insert.ids.tolist())
                bank.counters["inserts"] -= found
            if op.deletes:
                try:
                    rows = []
                    for i in range(0, len(op.deletes), 500):
                        part = op.deletes[i : i + 500]
                        rows += self._conn.execute(
                            f"SELECT {_ENTRY_COLS} FROM entries WHERE bank=? AND id IN ({','.join('?' * len(part))})"
                            " ORDER BY id", (op.bank, *part)).fetchall()
                except sqlite3.Error as exc:
                    log.error("cannot reload %d entries of bank %s after a failed write: %s", len(op.deletes), op.bank, exc)
                    return
                _load_rows(bank, rows, locked=True)


def _load_rows(bank: Bank, rows: list, locked: bool = False, build_index: bool = True) -> None:
    """Append entries read from the ``entries`` table (columns ``_ENTRY_COLS``) to ``bank``."""
    if not rows:
        return
    cols = list(zip(*rows))
    sc = bank.schema
    d, L, N = sc.key_dim, sc.segment_len, sc.n_experts
    if any(len(k) != 4 * d for k in cols[1]) or any(len(v) != 4 * L * N for v in cols[2]):
        raise ValueError(f"bank {sc.name!r}: a stored key or value does not have the schema's size (d={d}, L={L}, N={N})")
    keys = np.frombuffer(b"".join(cols[1]), np.float32).reshape(-1, d)  # (M, d)
    values = np.frombuffer(b"".join(cols[2]), np.float32).reshape(-1, L, N)  # (M, L, N)
    obj = lambda c: np.array(c, dtype=object)  # noqa: E731
    args = (
        np.array(cols[0], np.int64), keys, values,
        np.array(cols[3], np.float64), np.array(cols[4], np.float64),
        np.array(cols[5], np.int64), np.array(cols[6], np.int64),
        np.array(cols[7], np.int64), np.array(cols[8], np.int64),
        obj(cols[9]), obj(cols[10]), obj(cols[11]),
    )
    if locked:  # the caller holds bank.lock (load_arrays would take it again)
        bank.reserve(bank.n + len(rows))
        bank.append_arrays(*args)
    else:
        bank.load_arrays(*args, build_index=build_index)


def _is_full(exc: sqlite3.Error) -> bool:
    code = getattr(exc, "sqlite_errorcode", None)
    if code is not None:
        return code & 0xFF == sqlite3.SQLITE_FULL
    return "full" in str(exc).lower()  # Python < 3.11: no error code on the exception


def _max_pages_from_env() -> int | None:
    raw = os.environ.get(MAX_PAGES_ENV)
    if raw is None or raw == "":
        return None
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"{MAX_PAGES_ENV}={raw!r} must be a positive number of database pages")
    return n


def _create_db(path: Path) -> None:
    """Create an empty database under a temporary name and rename it into place when complete."""
    for suffix in ("-wal", "-journal"):
        side = path.with_name(path.name + suffix)
        if side.exists() and side.stat().st_size > 0:
            raise StoreCorrupt(f"database {path} is missing but {side.name} is there: the database was removed "
                               "or lost; restore it from a backup, or move the data directory away to start empty")
    tmp = path.with_name(path.name + ".new")
    for f in (tmp, tmp.with_name(tmp.name + "-wal"), tmp.with_name(tmp.name + "-shm")):
        f.unlink(missing_ok=True)
    conn = sqlite3.connect(tmp, isolation_level=None)
    try:
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        conn.executescript(_SCHEMA_SQL)
        conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    finally:
        conn.close()
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    replace_durably(tmp, path)


class _QuickCheck:
    """``PRAGMA quick_check(5)`` of a database file on its own read-only connection and thread."""

    def __init__(self, path: Path):
        self.path = path
        self.problems: list[str] | None = None  # ["ok"] when clean
        self._error: sqlite3.Error | None = None
        self._thread = threading.Thread(target=self._run, name="skillmemo-store-quick-check", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            conn = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True)
            try:
                self.problems = [str(r[0]) for r in conn.execute("PRAGMA quick_check(5)").fetchall()]
            finally:
                conn.close()
        except sqlite3.Error as exc:  # not a database at all, or unreadable: reported by raise_if_corrupt
            self._error = exc

    def problems_so_far_ok(self) -> bool:
        """False once the check has finished and found damage (it may still be running)."""
        return self._thread.is_alive() or (self._error is None and self.problems == ["ok"])

    def raise_if_corrupt(self) -> None:
        """Wait for the check; raise StoreCorrupt naming the file if it failed."""
        self._thread.join()
        if self._error is not None:
            raise StoreCorrupt(f"database {self.path} does not open: {self._error}; restore it from a backup "
                               "or move it away to start empty")
        if self.problems != ["ok"]:
            raise StoreCorrupt(f"database {self.path} is corrupt: {'; '.join(p.replace(chr(10), ' ') for p in self.problems)}; "
                               "restore it from a backup or move it away to start empty")


def _check_header(path: Path) -> None:
    with open(path, "rb") as f:
        head = f.read(100)
    if len(head) < 100 or not head.startswith(_SQLITE_MAGIC):
        raise StoreCorrupt(f"database {path} is not a SQLite database ({len(head)} byte header"
                           f"{', wrong magic' if len(head) >= 16 else ''}): truncated or overwritten; restore it "
                           "from a backup or move it away to start empty")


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
