"""One skill-memory bank in RAM: cosine search (exact or IVF), the reliability gate, usage, pruning.

A bank holds up to ``capacity`` entries.  Entry ``m`` is

* key   ``k_m``  (d,)    the centroid of the latent features h_t over a skill segment;
* value ``v_m``  (L, N)  the gate g(h_t) of each of the segment's L steps;
* provenance (robot id, task, episode, created) and usage (uses, failures, last_used,
  reported successes and outcome failures).

The keys live once, in the bank's search index (:mod:`.index`): raw as inserted, with
``1 / ||key||``.  ``BankSchema.index`` picks it: ``exact`` scans every key (one matrix product
per block and a partial sort), ``ivf`` probes an inverted file, ``auto`` is exact below
``IVF_MIN_ENTRIES`` entries and IVF from there on (the crossover measured in BENCHMARKS.md).
An IVF index is rebuilt (retrained) in a background thread when the bank has grown or shrunk
``REBUILD_FACTOR``-fold since its build, when its lists are unbalanced or when tombstones pile
up; the old index answers, and takes every insert and removal (splitting lists that outgrow
it), until the new one is swapped in with those changes replayed.  Rows are dense: a removal moves the last rows into the holes,
and tells the index the same moves.

Thread safety: the bank has one lock, ``bank.lock``, and almost every method expects its caller
to hold it, so that a caller can make several steps one atomic change (plan an insert and hand
its :class:`WriteOp` to the store, for example):

* take the lock themselves (call them without it): :meth:`Bank.load_arrays`,
  :meth:`Bank.record_latency`;
* need no lock (they read only the immutable schema): :meth:`Bank.validate_insert`,
  :meth:`Bank.validate_queries`;
* caller holds ``bank.lock``: :meth:`Bank.plan_insert`, :meth:`Bank.publish_insert`,
  :meth:`Bank.discard_insert`, :meth:`Bank.plan_prune`,
  :meth:`Bank.apply_prune`, :meth:`Bank.apply_delete`, :meth:`Bank.retrieve`,
  :meth:`Bank.feedback`, :meth:`Bank.info`, :meth:`Bank.list_ids`, :meth:`Bank.stats`,
  :meth:`Bank.take_dirty`.

Persistence is not done here; the bank returns what changed (:class:`WriteOp`) and the caller
makes it durable.

Visibility: an insert into a durable bank is planned first (:meth:`Bank.plan_insert` with
``publish=False``: ids given, capacity pruned, nothing searchable yet) and published after
its commit (:meth:`Bank.publish_insert`), or dropped if the commit failed
(:meth:`Bank.discard_insert`).  So no retrieval, ``entries``, ``entry``, ``stats`` or feedback
ever sees an entry before its commit, and an id a client was ever shown names a committed
entry: after a crash the restart loads it again under the same id (the ids of inserts that did
not commit are given out again, but nobody ever saw them).  Until then the planned rows count
against the capacity (``in_flight`` in the stats); when more rows are in flight than visible
rows can be pruned for (a tiny bank under many concurrent inserts), the bank holds more than
its capacity until the next insert prunes it back.

Utility (what capacity pruning removes first, lowest first)::

    last_active = max(created, last_used)
    recency     = 0.5 ** ((now - last_active) / half_life_s)        in (0, 1]
    reliability = (uses + 1) / (uses + failures + 2)                Laplace; 0.5 if never looked up
    outcome     = (successes + 1) / (successes + outcome_fails + 2) 0.5 without feedback
    utility     = recency * (1 + log1p(uses)) * reliability * outcome

So, at equal age, an entry that keeps failing the reliability check goes before one never
retrieved, which goes before one that is used; and every entry fades with time unless it is
used.  The reason recorded for a capacity prune is ``failure`` if the entry failed more often
than it was used, else ``unused`` if it was never used, else ``age``.

Capacity pruning is batched: an insert into a full bank removes the lowest-utility
``max(overflow, ceil(PRUNE_BATCH * capacity))`` entries with one partial sort (lowest utility,
then oldest id), so at capacity only one insert in about ``PRUNE_BATCH * capacity`` pays for a
pass over the bank; a bank below 100 entries of capacity still removes exactly the overflow.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from itertools import repeat
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from skillmemo.protocol import defaults, limits
from skillmemo.protocol.config import is_number
from skillmemo.protocol.errors import ErrorCode, reject
from skillmemo.protocol.schema import (
    BankSchema,
    EntryInfo,
    PruneCriteria,
    Provenance,
    RetrievalResult,
    gate,
    gate_many,
)

from .index import ExactIndex, IVFIndex, RestoringIndex, compaction_moves, topk_rows
from .index_file import STALE_KEEP, IndexFileError

log = logging.getLogger("skillmemo.bank")

LATENCY_WINDOW = 4096  # recent retrieval latencies kept for p50 / p99
PRUNE_REASONS = ("age", "unused", "failure", "keep")
PRUNE_BATCH = 0.01  # a full bank taking an insert removes this fraction of its capacity at once
IVF_MIN_ENTRIES = 5_000  # "auto" banks switch to IVF at this many entries (crossover in BENCHMARKS.md)
SYNC_SWITCH_MAX = 20_000  # an "auto" bank switching from exact to IVF at no more than this many entries builds it in
#                          the write that crosses (tens of ms): a background build starved by back-to-back inserts
#                          left a fast-growing bank on the exact scan up to 60,000 entries (BENCHMARKS.md)
REBUILD_FACTOR = 2.0  # an IVF is retrained once the bank grew (or shrank) this much since its build
REBUILD_DEAD = 0.3  # ... or once tombstones exceed this fraction of the live entries
REBUILD_IMBALANCE = 3.0  # ... or once its list imbalance exceeds max(this, 2x the built one)
ID_END = 1 << 63  # entry ids are int64 (SQLite INTEGER)


def utility(
    now: float,
    created: np.ndarray,
    last_used: np.ndarray,
    uses: np.ndarray,
    failures: np.ndarray,
    successes: np.ndarray,
    outcome_failures: np.ndarray,
    half_life_s: float,
) -> np.ndarray:
    """Vectorised utility of entries (see the module docstring); higher is kept longer."""
    last_active = np.maximum(created, last_used)
    recency = np.power(0.5, np.maximum(now - last_active, 0.0) / half_life_s)
    reliability = (uses + 1.0) / (uses + failures + 2.0)
    outcome = (successes + 1.0) / (successes + outcome_failures + 2.0)
    return recency * (1.0 + np.log1p(uses)) * reliability * outcome


@dataclass
class InsertBatch:
    """Entries added by one insert, as the store persists them (usage starts at zero)."""

    ids: np.ndarray  # (B,) int64
    keys: np.ndarray  # (B, d) float32, as inserted (not normalised)
    values: np.ndarray  # (B, L, N) float32
    provenance: list[Provenance]  # B records, created stamped
    visible: bool = False  # published into the bank's arrays (searchable)
    pending: bool = False  # planned, waiting for its commit (counted in Bank.in_flight)


@dataclass
class WriteOp:
    """What one mutation changed, for the durable store: entries added, ids removed."""

    bank: str
    insert: InsertBatch | None = None
    deletes: list[int] = field(default_factory=list)
    next_id: int = 0


class Bank:
    def __init__(self, schema: BankSchema, half_life_s: float = defaults.HALF_LIFE_S, next_id: int = 1):
        if not (is_number(half_life_s) and half_life_s > 0):
            raise ValueError(f"half_life_s={half_life_s!r} must be a positive number")
        self.schema = schema
        self.half_life_s = float(half_life_s)
        self.lock = threading.Lock()
        d, L, N = schema.key_dim, schema.segment_len, schema.n_experts
        cap0 = min(schema.capacity, 1024)
        self.n = 0
        self.in_flight = 0  # entries planned and not yet published (their commit is in flight)
        self._values = np.zeros((cap0, L, N), np.float32)
        self._ids = np.zeros(cap0, np.int64)
        self._created = np.zeros(cap0, np.float64)
        self._last_used = np.zeros(cap0, np.float64)
        self._uses = np.zeros(cap0, np.int64)
        self._failures = np.zeros(cap0, np.int64)
        self._succ = np.zeros(cap0, np.int64)
        self._ofail = np.zeros(cap0, np.int64)
        self._robot = np.empty(cap0, object)
        self._task = np.empty(cap0, object)
        self._episode = np.empty(cap0, object)
        # usage dirtied since the last flush, one flag per row: set with fancy indexing on the
        # hot path, moved with the rows on removal, taken and cleared by take_dirty
        self._dirty = np.zeros(cap0, bool)  # (cap,)
        self._slot: dict[int, int] = {}
        self.next_id = int(next_id)
        self.id_end = ID_END  # ids are allocated below this (a shard's id space: claim_id_space)
        # counters, and whether they changed since the last flush
        self.counters: dict[str, float] = {
            "inserts": 0,
            "retrievals": 0,
            "reliable": 0,
            "similarity_sum": 0.0,
            "feedback": 0,
            "shard_searches": 0,  # ungated searches for a sharded client (usage comes with "usage" reports)
            **{f"prunes.{r}": 0 for r in PRUNE_REASONS},
        }
        self._counters_dirty = False
        self._latency = deque(maxlen=LATENCY_WINDOW)  # seconds
        # the search index (holds the keys), and the background rebuild in flight, if any
        self.index: ExactIndex | IVFIndex = (
            IVFIndex.build(np.zeros((0, d), np.float32), np.zeros(0, np.float32)) if schema.index == "ivf"
            else ExactIndex(d, cap0))
        self._job: _Rebuild | None = None
        self._rebuilds = 0  # rebuilds swapped in
        self._rebuild_errors = 0
        self.index_epoch = 0  # bumped by every change to the index (a saved copy is current while equal)
        self.on_index_rebuilt = None  # called (bank,) without the lock after a background rebuild is swapped in

    # ------------------------------------------------------------------ storage
    _ARRAYS = (
        "_values", "_ids", "_created", "_last_used", "_uses",
        "_failures", "_succ", "_ofail", "_robot", "_task", "_episode", "_dirty",
    )

    def reserve(self, rows: int) -> None:
        """Room for ``rows`` entries (the arrays grow; the store's loader calls it too). Lock held."""
        cap = self._ids.shape[0]
        if rows <= cap:
            return
        new = min(max(rows, 2 * cap), max(self.schema.capacity, rows))
        self.index.reserve(new)
        for name in self._ARRAYS:
            old = getattr(self, name)
            arr = np.zeros((new,) + old.shape[1:], old.dtype) if old.dtype != object else np.empty(new, object)
            arr[: self.n] = old[: self.n]
            setattr(self, name, arr)

    def append_arrays(self, ids, keys, values, created, last_used, uses, failures, succ, ofail, robot, task, episode) -> None:
        """Append aligned arrays of entries (room must be reserved). Lock held."""
        m = len(ids)
        a, b = self.n, self.n + m
        keys = np.asarray(keys, np.float32)
        self._ids[a:b] = ids  # first: a restoring index reads them (RestoringIndex)
        self._index_add(keys, (1.0 / np.linalg.norm(keys, axis=1)).astype(np.float32))
        self._values[a:b] = values
        self._created[a:b] = created
        self._last_used[a:b] = last_used
        self._uses[a:b] = uses
        self._failures[a:b] = failures
        self._succ[a:b] = succ
        self._ofail[a:b] = ofail
        self._robot[a:b] = robot
        self._task[a:b] = task
        self._episode[a:b] = episode
        self._dirty[a:b] = False  # stored as given: nothing to flush yet
        self._slot.update(zip(np.asarray(ids).tolist(), range(a, b)))
        self.n = b

    def _remove_ids(self, entry_ids: list[int]) -> None:
        """Remove entries (distinct, present) at once: the last rows fill the holes. Lock held."""
        if not entry_ids:
            return
        slots = np.fromiter((self._slot.pop(e) for e in entry_ids), np.int64, len(entry_ids))  # (R,)
        n, new_n = self.n, self.n - len(entry_ids)
        src, dst = compaction_moves(n, slots)  # (S,), (S,)
        for name in self._ARRAYS:
            arr = getattr(self, name)
            arr[dst] = arr[src]
        self._slot.update(zip(self._ids[dst].tolist(), dst.tolist()))
        self._robot[new_n:n] = self._task[new_n:n] = self._episode[new_n:n] = None
        self._dirty[new_n:n] = False  # the removed entries' flags went with them; moved ones moved
        self._index_remove(slots, src, dst)
        self.n = new_n

    def load_arrays(self, ids, keys, values, created, last_used, uses, failures, succ, ofail, robot, task, episode,
                    build_index: bool = True):
        """Vectorised bulk load used by the store on start-up: all arguments are aligned arrays. Takes the lock.

        With ``build_index`` (the last chunk of a load), an IVF the bank needs is built now, in
        this thread, so the bank answers from the right index as soon as it is loaded."""
        with self.lock:
            self.reserve(self.n + len(ids))
            self.append_arrays(ids, keys, values, created, last_used, uses, failures, succ, ofail, robot, task, episode)
            if len(ids):
                self.next_id = max(self.next_id, int(np.max(ids)) + 1)
            if build_index:
                self._maintain(background=False)

    def claim_id_space(self, base: int, end: int) -> None:
        """Allocate ids in ``[base, end)`` only: the id space of one shard of a sharded bank, so
        ids stay unique across shards (see client/sharded.py).  Lock held (or not yet shared).
        A bank already holding an id outside it (written by another shard, or by an unsharded
        memd) is refused with ValueError naming the bank and the id: its ids would route elsewhere."""
        if not 1 <= base < end <= ID_END:
            raise ValueError(f"id space [{base}, {end}) must lie within [1, {ID_END})")
        if self.n:
            lo, hi = int(self._ids[: self.n].min()), int(self._ids[: self.n].max())
            if lo < base or hi >= end:
                bad = lo if lo < base else hi
                raise ValueError(f"bank {self.schema.name!r} holds entry id {bad}, outside this shard's id space "
                                 f"[{base}, {end}): its store was written by another shard or by an unsharded memd")
        self.next_id = max(self.next_id, base)
        self.id_end = end

    def begin_load(self, count: int, saved=None) -> None:
        """Before a load in chunks of ``count`` entries into this new bank: room for all of them,
        and the index that collects their keys. Takes the lock.

        ``saved``: a callable giving a saved IVF ``(arrays, meta)`` (:func:`.index_file.read_index_file`;
        it may raise :class:`.index_file.IndexFileError`), called only if the bank will need an IVF.
        Then each loaded key goes straight to its saved list (:class:`.index.RestoringIndex`)
        instead of an exact index that :meth:`finish_load` would lay out anew; a file that
        cannot be used is logged and the index built at :meth:`finish_load`."""
        with self.lock:
            if self.n == 0:
                self.index = ExactIndex(self.schema.key_dim, max(count, 1))
                kind = self.schema.index
                if saved is not None and (kind == "ivf" or (kind == "auto" and count >= IVF_MIN_ENTRIES)):
                    try:
                        arrays, meta = saved()
                    except IndexFileError as exc:
                        log.warning("bank %s: saved index not used, building a new one: %s", self.schema.name, exc)
                    else:
                        self.index = RestoringIndex(arrays, meta, lambda a, b: self._ids[a:b])
            self.reserve(count)

    def finish_load(self) -> str:
        """After a load in chunks (``build_index=False``): make the index the bank needs, now. Takes the lock.

        A restored index that covers fewer than ``STALE_KEEP`` of the entries is logged and
        rebuilt.  Returns what the bank has now: ``"exact"``, ``"loaded"`` (a saved IVF,
        reconciled with the entries) or ``"built"``."""
        with self.lock:
            if isinstance(self.index, RestoringIndex):
                self.index = self.index.finish()
                rep = self.index.loaded
                if self.n and rep["kept"] < STALE_KEEP * self.n:
                    log.warning("bank %s: saved index not used, building a new one: it covers only %d of the %d "
                                "stored entries (%s): stale", self.schema.name, rep["kept"], self.n, rep)
                    self.rebuild_index(background=False)
                else:
                    log.info("bank %s: index loaded: %s", self.schema.name, rep)
            self._maintain(background=False)
            self.index_epoch += 1
            return self.index.origin if self.index.kind == "ivf" else "exact"

    def capture_index(self):
        """For saving the IVF (lock held; cheap): ``(gather, epoch)``, where ``gather()`` (no lock
        needed) gives ``(arrays, meta)`` for :func:`.index_file.write_index_file`; None for an exact index."""
        if self.index.kind != "ivf":
            return None
        grab = self.index.capture(self._ids[: self.n])
        extra = {"bank": self.schema.name, "schema": self.schema.to_wire()}

        def gather():
            arrays, meta = grab()
            return arrays, {**meta, **extra}

        return gather, self.index_epoch

    # ------------------------------------------------------------------ index
    def _index_add(self, keys: np.ndarray, inv: np.ndarray) -> None:
        self.index.add(keys, inv)
        self.index_epoch += 1
        if self._job is not None:  # the rebuild replays it on the new index
            self._job.journal.append(("add", keys.copy(), inv.copy()))

    def _index_remove(self, slots: np.ndarray, src: np.ndarray, dst: np.ndarray) -> None:
        self.index.remove(slots, src, dst)
        self.index_epoch += 1
        if self._job is not None:
            self._job.journal.append(("remove", slots, src, dst))

    def _wanted_index(self) -> str:
        kind = self.schema.index
        if kind != "auto":
            return kind
        if self.index.kind == "exact":
            return "ivf" if self.n >= IVF_MIN_ENTRIES else "exact"
        return "exact" if self.n < IVF_MIN_ENTRIES // 2 else "ivf"  # hysteresis

    def _maintain(self, background: bool = True) -> None:
        """Switch or rebuild the index when it no longer fits the bank. Lock held.

        Going to exact is synchronous (the bank is small then); building an IVF runs in a
        background thread unless ``background`` is false (start-up).  A background build that has
        finished is swapped in here, by the writer that holds the lock, so a stream of writes
        cannot starve the build's own thread of the lock (a bank grown by back-to-back inserts
        kept a finished build waiting while it grew 50-fold); then the sizes are checked again."""
        job = self._job
        if job is not None:
            if not job.done.is_set():
                return
            self._finish_rebuild(job)
        want, idx, n = self._wanted_index(), self.index, self.n
        if want == "exact":
            if idx.kind != "exact":
                keys, inv = idx.snapshot()()
                ex = ExactIndex(self.schema.key_dim, max(n, 1024))
                ex.add(keys, inv)
                self.index = ex
                self.index_epoch += 1
            return
        if idx.kind == "exact" and n <= SYNC_SWITCH_MAX:
            background = False
        if idx.kind == "ivf":
            grown = n > REBUILD_FACTOR * max(idx.trained_on, 16)
            shrunk = n >= 64 and n * REBUILD_FACTOR < idx.trained_on
            dead = idx.dead > REBUILD_DEAD * max(n, 16)
            skew = n >= 1000 and idx.imbalance() > max(REBUILD_IMBALANCE, 2.0 * idx.built_imbalance)
            if not (grown or shrunk or dead or skew):
                return
        self.rebuild_index(background)

    def maintain_index(self, background: bool = True) -> None:
        """What every write does after its change (lock held): swap in a finished background
        rebuild, then switch or retrain the index if the bank's size or lists ask for it."""
        self._maintain(background)

    def rebuild_index(self, background: bool = True) -> "_Rebuild":
        """Build a fresh IVF from the current keys (lock held). In the background the current
        index keeps answering; the new one replaces it, with the changes made meanwhile."""
        job = _Rebuild(self.index.snapshot(copy=background), seed=self._rebuilds)
        self._job = job
        if background:
            job.thread = threading.Thread(target=self._rebuild_in_background, args=(job,),
                                          name=f"skillmemo-ivf-{self.schema.name}", daemon=True)
            job.thread.start()
        else:
            job.run()
            self._finish_rebuild(job)
        return job

    def _rebuild_in_background(self, job: "_Rebuild") -> None:
        job.run()
        with self.lock:  # unless a writer's _maintain swapped it in first
            mine = self._finish_rebuild(job)
            if mine:  # the bank may have outgrown this build while it ran: the next one starts now
                self._maintain(background=True)
            hook = self.on_index_rebuilt
        if job.swapped and hook is not None:
            hook(self)

    def _finish_rebuild(self, job: "_Rebuild") -> bool:
        """Swap a finished rebuild in (lock held), replaying what changed since its snapshot.
        True if it was swapped in."""
        if self._job is not job:
            return False
        self._job = None
        if job.error is not None:
            self._rebuild_errors += 1
            log.error("bank %s: index rebuild failed, the old index keeps serving: %s", self.schema.name, job.error)
            return False
        new = job.result
        job.replay(len(job.journal))  # what the build's thread has not caught up with (a few writes)
        assert new.n == self.n, (new.n, self.n)
        self.index = new
        job.swapped = True
        self._rebuilds += 1
        self.index_epoch += 1
        return True

    def wait_index(self, timeout: float | None = None) -> bool:
        """Wait (WITHOUT the lock) for the background rebuilds in flight, including one that a
        finished build starts because the bank outgrew it meanwhile; True when none is left."""
        end = None if timeout is None else time.monotonic() + timeout
        while (job := self._job) is not None and job.thread is not None:
            job.thread.join(None if end is None else max(0.0, end - time.monotonic()))
            if job.thread.is_alive() or self._job is job:  # timed out, or done and waiting for a writer
                break
        return self._job is None

    # ------------------------------------------------------------------ validation
    def validate_insert(self, keys, values, provenance, feature_space: str):
        """Check an insert against the schema (:meth:`BankSchema.check_insert`); returns (keys
        (B,d), values (B,L,N), [Provenance]). No lock needed."""
        return self.schema.check_insert(keys, values, provenance, feature_space)

    def validate_queries(self, queries, top_n, feature_space: str, delta):
        """Check a retrieval (:meth:`BankSchema.check_queries`); returns (unit queries (Q, d),
        top_n, delta). No lock needed."""
        return self.schema.check_queries(queries, top_n, feature_space, delta)

    # ------------------------------------------------------------------ mutations
    def plan_insert(self, k: np.ndarray, v: np.ndarray, provs: list[Provenance], now: float,
                    publish: bool = True) -> tuple[list[int], WriteOp]:
        """Plan a validated insert (ids, pruning to capacity first); return ids and the WriteOp.

        ``publish``: make the entries visible now (a bank in RAM only); else they stay invisible
        until :meth:`publish_insert` (after the store committed ``op``) or :meth:`discard_insert`.
        Call with ``self.lock`` held.
        """
        B = k.shape[0]
        if self.next_id + B > self.id_end:  # checked before anything changes
            raise reject(ErrorCode.TOO_LARGE, f"bank {self.schema.name!r}: insert of {B} entries would pass the end of "
                         f"its id space ({self.id_end}); next id {self.next_id}")
        op = WriteOp(self.schema.name)
        cap = self.schema.capacity
        overflow = self.n + self.in_flight + B - cap
        if overflow > 0:  # batched: one pass over the bank frees room for the next inserts too
            count = min(self.n, max(overflow, math.ceil(PRUNE_BATCH * cap)))
            victims, reasons = self._lowest_utility(count, now)
            self._remove_ids(victims)
            for why in reasons:
                self.counters[f"prunes.{why}"] += 1
            op.deletes.extend(victims)
            self._counters_dirty = True
        ids = np.arange(self.next_id, self.next_id + B, dtype=np.int64)
        self.next_id += B
        provs = [p.stamped(now) for p in provs]
        op.insert = InsertBatch(ids, k.copy(), v.copy(), provs)  # copies: the caller may reuse its arrays
        op.next_id = self.next_id
        self.in_flight += B
        op.insert.pending = True
        if publish:
            self.publish_insert(op.insert)
        elif op.deletes:
            self._maintain()
        return ids.tolist(), op

    def publish_insert(self, batch: InsertBatch) -> None:
        """Make a planned insert's entries visible (searchable), once its commit is done. Lock held."""
        if batch.visible or not batch.pending:
            return
        B = len(batch.ids)
        batch.pending, batch.visible = False, True
        self.in_flight -= B
        self.reserve(self.n + B)
        zeros_i, zeros_f = np.zeros(B, np.int64), np.zeros(B, np.float64)
        provs = batch.provenance
        self.append_arrays(
            batch.ids, batch.keys, batch.values, np.array([p.created for p in provs]), zeros_f, zeros_i, zeros_i, zeros_i,
            zeros_i, np.array([p.robot_id for p in provs], dtype=object), np.array([p.task for p in provs], dtype=object),
            np.array([p.episode for p in provs], dtype=object),
        )
        self.counters["inserts"] += B
        self._counters_dirty = True
        self._maintain()

    def discard_insert(self, batch: InsertBatch) -> None:
        """Drop a planned insert whose commit failed: its entries were never visible. Lock held."""
        if batch.pending:
            batch.pending = False
            self.in_flight -= len(batch.ids)

    def _lowest_utility(self, count: int, now: float) -> tuple[list[int], list[str]]:
        """The ``count`` entries of lowest utility (then oldest id), in that order: one partition."""
        n = self.n
        u = utility(
            now, self._created[:n], self._last_used[:n], self._uses[:n], self._failures[:n],
            self._succ[:n], self._ofail[:n], self.half_life_s,
        )  # (n,)
        order = topk_rows(-u[None], self._ids[:n], count)[0]  # (count,) lowest utility first, then oldest id
        fail, uses = self._failures[order], self._uses[order]
        reasons = np.where(fail > uses, "failure", np.where(uses == 0, "unused", "age"))
        return self._ids[order].tolist(), reasons.tolist()

    def plan_prune(self, crit: PruneCriteria, now: float) -> tuple[list[int], list[str]]:
        """Which entries an explicit prune removes, in removal order, with reasons. Lock held."""
        n = self.n
        ids = self._ids[:n]
        reason = np.full(n, "", dtype=object)
        if crit.older_than_s is not None:
            reason[(now - self._created[:n]) > crit.older_than_s] = "age"
        if crit.unused_for_s is not None:
            ref = np.where(self._last_used[:n] > 0, self._last_used[:n], self._created[:n])
            reason[(now - ref) > crit.unused_for_s] = "unused"
        if crit.min_failure_ratio is not None:
            look = self._uses[:n] + self._failures[:n]
            ratio = np.where(look > 0, self._failures[:n] / np.maximum(look, 1), 0.0)
            hit = (look >= max(crit.min_lookups, 1)) & (ratio >= crit.min_failure_ratio)
            reason[hit] = "failure"
        matched = np.nonzero(reason != "")[0]
        matched = matched[np.argsort(ids[matched], kind="stable")]
        out_ids = ids[matched].tolist()
        out_reasons = reason[matched].tolist()
        if crit.keep is not None:
            alive = np.nonzero(reason == "")[0]
            extra = len(alive) - crit.keep
            if extra > 0:
                u = utility(
                    now, self._created[alive], self._last_used[alive], self._uses[alive], self._failures[alive],
                    self._succ[alive], self._ofail[alive], self.half_life_s,
                )
                order = alive[topk_rows(-u[None], ids[alive], extra)[0]]  # lowest utility, then oldest id
                out_ids += ids[order].tolist()
                out_reasons += ["keep"] * extra
        return out_ids, out_reasons

    def apply_prune(self, victims: list[int], reasons: list[str]) -> WriteOp:
        """Remove pruned entries from RAM. Lock held."""
        self._remove_ids([int(e) for e in victims])
        for why in reasons:
            self.counters[f"prunes.{why}"] += 1
        self._counters_dirty = True
        self._maintain()
        return WriteOp(self.schema.name, deletes=list(victims), next_id=self.next_id)

    def apply_delete(self, ids: Sequence[int]) -> tuple[int, WriteOp]:
        """Remove entries by id (unknown ids are ignored and not counted). Lock held."""
        found = [int(i) for i in dict.fromkeys(ids) if int(i) in self._slot]
        self._remove_ids(found)
        if found:
            self._maintain()
        return len(found), WriteOp(self.schema.name, deletes=found, next_id=self.next_id)

    # ------------------------------------------------------------------ queries
    def retrieve(self, q_unit: np.ndarray, top_n: int, delta: float, now: float,
                 ungated: bool = False) -> list[RetrievalResult]:
        """Top-N by cosine for each (already validated, normalised) query; updates usage. Lock held.

        Ties in similarity are broken by the lower entry id, so results are deterministic.
        ``ungated`` (one shard of a sharded bank): every result carries its values, and no use,
        failure or gate counter is recorded (the client gates the merged top-N and reports back
        through :meth:`record_usage`); only ``shard_searches`` counts the queries.
        """
        if ungated:
            return self._retrieve_ungated(q_unit, top_n, delta)
        n = self.n
        out: list[RetrievalResult] = []
        if n == 0:
            empty_i, empty_f = np.zeros(0, np.int64), np.zeros(0, np.float32)
            for _ in range(q_unit.shape[0]):
                out.append(RetrievalResult(empty_i, empty_f, 0.0, False, delta, None))
            self.counters["retrievals"] += q_unit.shape[0]
            self._counters_dirty = True
            return out
        k = min(top_n, n)
        Q = q_unit.shape[0]
        slots, sims = self.index.search(q_unit, k, self._ids[:n])  # (Q, k), (Q, k)
        ids = self._ids[slots]  # (Q, k)
        self.counters["retrievals"] += Q
        self._counters_dirty = True
        if Q == 1:  # one query (the common case): scalars, and its k slots are distinct
            s0 = slots[0]
            mean, ok = gate(sims[0], delta)
            if ok:
                self._uses[s0] += 1
                self._last_used[s0] = now
                self.counters["reliable"] += 1
            else:
                self._failures[s0] += 1
            self._dirty[s0] = True
            self.counters["similarity_sum"] += mean
            return [RetrievalResult(ids[0], sims[0], mean, ok, delta, self._values[s0] if ok else None)]
        mean, reliable = gate_many(sims, delta)  # (Q,), (Q,)
        used, failed = slots[reliable].ravel(), slots[~reliable].ravel()
        np.add.at(self._uses, used, 1)  # a slot may come back for several queries: add.at counts each
        self._last_used[used] = now
        np.add.at(self._failures, failed, 1)
        vals = self._values[slots[reliable]]  # (R, k, L, N), R reliable queries
        self._dirty[slots] = True
        self.counters["reliable"] += int(reliable.sum())
        self.counters["similarity_sum"] += float(mean.sum(dtype=np.float64))
        r = 0
        for qi, ok in enumerate(reliable.tolist()):
            out.append(RetrievalResult(ids[qi], sims[qi], float(mean[qi]), ok, delta, vals[r] if ok else None))
            r += ok
        return out

    def _retrieve_ungated(self, q_unit: np.ndarray, top_n: int, delta: float) -> list[RetrievalResult]:
        """The shard's side of a sharded retrieval (see :meth:`retrieve`). Lock held."""
        n, Q = self.n, q_unit.shape[0]
        self.counters["shard_searches"] += Q
        self._counters_dirty = True
        if n == 0:
            empty_i, empty_f = np.zeros(0, np.int64), np.zeros(0, np.float32)
            sc = self.schema
            empty_v = np.zeros((0, sc.segment_len, sc.n_experts), np.float32)
            return [RetrievalResult(empty_i, empty_f, 0.0, False, delta, empty_v) for _ in range(Q)]
        k = min(top_n, n)
        slots, sims = self.index.search(q_unit, k, self._ids[:n])  # (Q, k), (Q, k)
        ids = self._ids[slots]  # (Q, k)
        vals = self._values[slots]  # (Q, k, L, N) a copy (fancy indexing)
        mean = sims.mean(axis=1)  # (Q,) this shard's own mean: informative only, the client gates
        return [RetrievalResult(ids[qi], sims[qi], float(mean[qi]), bool(mean[qi] >= delta), delta, vals[qi])
                for qi in range(Q)]

    def record_usage(self, used: Sequence[int], failed: Sequence[int], now: float, retrievals: int = 0,
                     reliable: int = 0, similarity_sum: float = 0.0) -> int:
        """Count what a sharded client used after merging: a use (and ``last_used = now``) per id
        in ``used``, a reliability failure per id in ``failed``, an id listed n times n times
        (as n retrievals of one memd would).  ``retrievals``, ``reliable`` and ``similarity_sum``
        are the merged retrievals' gate counters (the client reports each retrieval to one shard
        only, so the shards' counters sum to the fleet's).  Unknown ids (pruned meanwhile) are
        skipped; returns how many ids were found. Lock held."""
        if retrievals or reliable or similarity_sum:
            self.counters["retrievals"] += retrievals
            self.counters["reliable"] += reliable
            self.counters["similarity_sum"] += similarity_sum
            self._counters_dirty = True
        found = 0
        for eid in used:
            s = self._slot.get(int(eid))
            if s is not None:
                self._uses[s] += 1
                self._last_used[s] = now
                self._dirty[s] = True
                found += 1
        for eid in failed:
            s = self._slot.get(int(eid))
            if s is not None:
                self._failures[s] += 1
                self._dirty[s] = True
                found += 1
        return found

    def feedback(self, ids: Sequence[int], success: bool) -> int:
        """Count an episode outcome against entries (unknown ids are skipped); returns how many. Lock held."""
        found = 0
        for eid in dict.fromkeys(int(i) for i in ids):
            s = self._slot.get(eid)
            if s is None:
                continue
            if success:
                self._succ[s] += 1
            else:
                self._ofail[s] += 1
            self._dirty[s] = True
            found += 1
        self.counters["feedback"] += 1
        self._counters_dirty = True
        return found

    def record_latency(self, seconds: float) -> None:
        """Remember one retrieval latency for p50 / p99. Takes the lock (``stats`` reads the window)."""
        with self.lock:
            self._latency.append(seconds)

    def info(self, eid: int, with_arrays: bool) -> EntryInfo:
        """One entry's metadata and usage, optionally with copies of its arrays. Lock held."""
        s = self._slot.get(int(eid))
        if s is None:
            raise reject(ErrorCode.NOT_FOUND, f"bank {self.schema.name!r} has no entry {eid}")
        return EntryInfo(
            id=int(eid),
            provenance=Provenance.stored(self._robot[s], self._task[s], self._episode[s], float(self._created[s])),
            uses=int(self._uses[s]),
            failures=int(self._failures[s]),
            last_used=float(self._last_used[s]),
            successes=int(self._succ[s]),
            outcome_failures=int(self._ofail[s]),
            key=self.index.keys(np.array([s]))[0] if with_arrays else None,
            value=self._values[s].copy() if with_arrays else None,
        )

    def list_ids(self, offset: int, limit: int) -> list[int]:
        """A page of entry ids in ascending order. Lock held."""
        ids = np.sort(self._ids[: self.n])
        return ids[offset : offset + limit].tolist()

    def search_cells(self, n_queries: int) -> int:
        """About how many similarities a retrieval of ``n_queries`` queries computes on this bank's
        index now (memd's large-lane rule): every row for the exact scan; for an IVF, the centroids
        plus the ``nprobe`` lists a query probes, whose expected size is the lists' size-weighted
        mean (``imbalance`` x n / nlist).  Read without the lock: a hint, not a promise."""
        ix, n = self.index, max(self.n, 1)
        if getattr(ix, "kind", "exact") == "ivf":
            nlist = max(int(ix.nlist), 1)
            per_query = nlist + min(int(ix.nprobe), nlist) * ix.imbalance() * n / nlist
            return int(n_queries * min(per_query, n + nlist))
        return int(n_queries * n)

    def stats(self) -> dict:
        """Counters, entries, prunes, robots and latency percentiles of this bank. Lock held."""
        c = self.counters
        n = self.n
        robots, counts = np.unique(self._robot[:n].astype(str), return_counts=True) if n else ([], [])
        lat = np.asarray(self._latency, dtype=np.float64)
        retr = int(c["retrievals"])
        return {
            "name": self.schema.name,
            "schema": self.schema.to_wire(),
            "entries": n,
            "in_flight": self.in_flight,
            "capacity": self.schema.capacity,
            "inserts": int(c["inserts"]),
            "retrievals": retr,
            "reliable": int(c["reliable"]),
            "reliable_fraction": (c["reliable"] / retr) if retr else None,
            "mean_similarity": (c["similarity_sum"] / retr) if retr else None,
            "feedback": int(c["feedback"]),
            "shard_searches": int(c["shard_searches"]),
            "prunes": {r: int(c[f"prunes.{r}"]) for r in PRUNE_REASONS},
            "robots": {str(r): int(k) for r, k in zip(robots, counts)},
            "index": {**self.index.info(), "rebuilding": self._job is not None, "rebuilds": self._rebuilds,
                      "rebuild_errors": self._rebuild_errors},
            "latency_us": {
                "p50": float(np.percentile(lat, 50) * 1e6) if lat.size else None,
                "p99": float(np.percentile(lat, 99) * 1e6) if lat.size else None,
                "window": int(lat.size),
            },
        }

    # ------------------------------------------------------------------ persistence hooks
    def take_dirty(self) -> tuple[list[tuple], dict | None]:
        """Usage rows and counters changed since the last call, as absolute values. Lock held.

        A row is ``(uses, failures, last_used, successes, outcome_failures, bank, id)``, in slot
        order; the flags of the rows taken are cleared."""
        s = np.flatnonzero(self._dirty[: self.n])  # (R,) slots
        rows: list[tuple] = []
        if s.size:
            self._dirty[s] = False
            rows = list(zip(self._uses[s].tolist(), self._failures[s].tolist(), self._last_used[s].tolist(),
                            self._succ[s].tolist(), self._ofail[s].tolist(), repeat(self.schema.name), self._ids[s].tolist()))
        counters = dict(self.counters) if self._counters_dirty else None
        self._counters_dirty = False
        return rows, counters


class _Rebuild:
    """One IVF build from a snapshot of the keys, run without the bank's lock.

    ``journal`` collects the index changes made after the snapshot (the bank appends to it
    under its lock); the bank replays them on ``result`` before swapping it in."""

    CATCH_UP_ROUNDS = 16  # at most this many replays of the journal outside the lock before the build says it is
    #                       done; it stops earlier once at most CATCH_UP_LEFT writes are left for the swap to replay
    CATCH_UP_LEFT = 2

    def __init__(self, source, seed: int):
        self.source = source  # () -> (keys (n, d), inv (n,)) in slot order
        self.seed = seed
        self.journal: list[tuple] = []
        self.replayed = 0  # journal entries already applied to ``result``
        self.result: IVFIndex | None = None
        self.error: BaseException | None = None
        self.thread: threading.Thread | None = None
        self.done = threading.Event()  # run() has returned: the bank may swap it in
        self.swapped = False

    def run(self) -> None:
        try:
            keys, inv = self.source()
            self.result = IVFIndex.build(keys, inv, seed=self.seed)
            del keys, inv
            for _ in range(self.CATCH_UP_ROUNDS):  # the writes made during the build, without the lock
                self.replay(len(self.journal))
                if len(self.journal) - self.replayed <= self.CATCH_UP_LEFT:
                    break
        except (MemoryError, ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
            self.error = exc  # the bank logs it and keeps the old index
        finally:
            self.done.set()

    def replay(self, upto: int) -> int:
        """Apply journal entries ``replayed .. upto`` to the new index, in order; returns how many.
        The build's thread calls it without the bank's lock (the new index is its own until the
        swap, and the bank only appends to the journal), the swap with it for the rest."""
        new, done = self.result, 0
        for op in self.journal[self.replayed : upto]:
            if op[0] == "add":
                new.add(op[1], op[2])
            else:
                new.remove(op[1], op[2], op[3])
            done += 1
        self.replayed += done
        return done
