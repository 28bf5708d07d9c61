"""The in-process implementation of :class:`skillmemo.protocol.interface.Memory`.

``LocalMemory()`` keeps banks in RAM only; ``LocalMemory(data_dir)`` makes them durable in a
:class:`~.store.Store` (and owns that directory's lock).  ``skillmemo-memd`` serves one of
these over Zenoh, so the in-process and remote memories run the same code.

Example::

    from skillmemo.memory_server.local import LocalMemory
    from skillmemo.protocol.schema import BankSchema, Provenance
    import numpy as np

    mem = LocalMemory()
    mem.create_bank(BankSchema("demo", key_dim=4, n_experts=2, segment_len=3, feature_space="fs0"))
    ids = mem.insert("demo", np.ones(4), np.full((3, 2), 0.5), Provenance("robot1"), "fs0")
    [res] = mem.retrieve("demo", np.ones(4), top_n=1, feature_space="fs0")
    assert res.reliable and res.ids.tolist() == ids

``timeout=`` is accepted by every method, as the interface demands, validated, and otherwise
ignored: an in-process call has no deadline (``remote`` is False, so the policy calls it inline).
:meth:`LocalMemory.retrieve_many` answers a batch of retrievals with one search per
(bank, top_n, delta) group, in chunks of at most ``limits.SEARCH_CHUNK_WORK`` multiply-adds and
``limits.SEARCH_CHUNK_RESULTS`` results, with the bank's lock released in between; ``skillmemo-memd``
answers its backlog of queries through it.

With a store, an insert's entries become visible (searchable, listed, counted) only once
their commit is done, just before the insert is answered (:meth:`.bank.Bank.publish_insert`):
no retrieval shows an entry a crash could take back, or an id a restart could give to another.

Inserts are exactly once per ``request_id`` (see :meth:`Memory.insert`): the last
``limits.REQUEST_ID_WINDOW`` request ids of each bank are remembered with a digest of their
content and their ids, in RAM and (with a store) in the insert's own transaction.
"""

from __future__ import annotations

import hashlib
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from skillmemo.protocol import defaults, limits
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, reject
from skillmemo.protocol.interface import Memory, RetrievalRequest, check_timeout
from skillmemo.protocol.keys import check_name
from skillmemo.protocol.schema import (
    BankSchema,
    EntryInfo,
    PruneCriteria,
    PruneReport,
    Provenance,
    RetrievalResult,
    check_ids,
    check_int_arg,
    check_request_id,
)

from .bank import Bank
from .store import InsertRequest, Store


@dataclass
class ServedRetrieval(RetrievalRequest):
    """A retrieval as memd's service hands it over: the public request plus two server-side fields."""

    # time.perf_counter() when the request arrived, for the latency the bank records (the
    # service stamps its queue entries); None = when retrieve_many is called
    received: float | None = None
    # one shard's answer to a sharded client (client/sharded.py): its top-N with values, no
    # gate applied and no usage counted (the client merges, gates and reports back)
    ungated: bool = False


class _Request:
    """One remembered insert request: its content digest and ids.  ``pending`` is an Event
    while its commit is undecided (None after: a committed record stays small); ``error`` holds
    the refusal if the commit failed."""

    __slots__ = ("digest", "first_id", "count", "pending", "error")

    def __init__(self, digest: bytes, first_id: int, count: int, committed: bool):
        self.digest, self.first_id, self.count = digest, first_id, count
        self.pending: threading.Event | None = None if committed else threading.Event()
        self.error: MemoryRejected | None = None

    def decided(self, error: MemoryRejected | None = None) -> None:
        self.error = error
        ev, self.pending = self.pending, None
        if ev is not None:
            ev.set()

    def ids(self) -> list[int]:
        return list(range(self.first_id, self.first_id + self.count))


def _digest(k: np.ndarray, v: np.ndarray, provs: list[Provenance], feature_space: str) -> bytes:
    """What an insert asks for, validated (keys (B, d), values (B, L, N), provenance as sent)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((feature_space, k.shape, v.shape)).encode())
    h.update(np.ascontiguousarray(k, "<f4").tobytes())  # (B, d)
    h.update(np.ascontiguousarray(v, "<f4").tobytes())  # (B, L, N)
    h.update(repr([(p.robot_id, p.task, p.episode, p.created) for p in provs]).encode())
    return h.digest()


class LocalMemory(Memory):
    def __init__(self, data_dir: str | Path | None = None, half_life_s: float = defaults.HALF_LIFE_S, flush_interval_s: float = defaults.FLUSH_INTERVAL_S,
                 request_id_window: int = limits.REQUEST_ID_WINDOW, id_space: tuple[int, int] | None = None):
        """``request_id_window``: how many insert request ids per bank are remembered.
        ``id_space``: ``(base, end)``, the ids of one shard (``client.sharded.id_space``): every
        bank allocates its ids there, and a stored bank holding others is refused (ValueError)."""
        if isinstance(request_id_window, bool) or not isinstance(request_id_window, int) or request_id_window < 1:
            raise ValueError(f"request_id_window={request_id_window!r} must be an integer >= 1")
        self.id_space = None if id_space is None else (int(id_space[0]), int(id_space[1]))
        self.request_id_window = request_id_window
        self.half_life_s = half_life_s
        self._lock = threading.Lock()  # guards the bank dict
        self._closed = False
        self.store: Store | None = None
        self._banks: dict[str, Bank] = {}
        # per bank: request id -> _Request, oldest first, at most REQUEST_ID_WINDOW (bank.lock)
        self._requests: dict[str, OrderedDict[str, _Request]] = {}
        self._replayed: dict[str, int] = {}  # per bank: inserts answered from a remembered request id
        # per bank: feedback request id -> (digest of ids and outcome, found), oldest first (bank.lock);
        # in RAM only, like the outcome counters it guards until their next flush
        self._feedback_ids: dict[str, OrderedDict[str, tuple[bytes, int]]] = {}
        if data_dir is not None:
            self.store = Store(data_dir, flush_interval_s=flush_interval_s)
            self._banks = self.store.load(half_life_s)
            if self.id_space is not None:
                try:
                    for b in self._banks.values():
                        b.claim_id_space(*self.id_space)
                except ValueError:
                    self.store.close()
                    raise
            stored = self.store.load_requests(request_id_window)
            for name in self._banks:
                self._requests[name] = OrderedDict(
                    (r.request_id, _Request(r.digest, r.first_id, r.count, committed=True)) for r in stored.get(name, []))
            self.store.start(lambda: list(self._banks.values()))

    # ------------------------------------------------------------------ helpers
    def _guard(self) -> None:
        if self._closed:
            raise reject(ErrorCode.CLOSED, "memory instance is closed")

    def bank(self, name: str) -> Bank:
        self._guard()
        b = self._banks.get(name) if type(name) is str else None  # a bank's name is valid: no regex on a hit
        if b is None:
            check_name(name, "bank")
            raise reject(ErrorCode.UNKNOWN_BANK, f"no bank named {name!r}")
        return b

    @staticmethod
    def _wait(fut) -> None:
        fut.result()  # raises MemoryRejected(INTERNAL) if the commit failed

    # ------------------------------------------------------------------ Memory
    def create_bank(self, schema: BankSchema, exist_ok: bool = False, *, timeout: float | None = None) -> BankSchema:
        check_timeout(timeout)
        self._guard()
        if not isinstance(schema, BankSchema):
            raise reject(ErrorCode.BAD_REQUEST, f"create_bank needs a BankSchema, got {type(schema).__name__}")
        with self._lock:
            old = self._banks.get(schema.name)
            if old is not None:
                if old.schema == schema and exist_ok:
                    return old.schema
                why = "with a different schema" if old.schema != schema else "(pass exist_ok to reuse it)"
                raise reject(ErrorCode.BANK_EXISTS, f"bank {schema.name!r} already exists {why}: {old.schema.to_wire()}")
            if self.store is not None:
                self._wait(self.store.create_bank(schema))
            self._requests[schema.name] = OrderedDict()
            bank = Bank(schema, half_life_s=self.half_life_s)
            if self.id_space is not None:
                bank.claim_id_space(*self.id_space)
            self._banks[schema.name] = bank
            if self.store is not None:
                self.store.attach(bank)  # its IVF is saved after each rebuild
        return schema

    def list_banks(self, *, timeout: float | None = None) -> list[BankSchema]:
        check_timeout(timeout)
        self._guard()
        return [self._banks[n].schema for n in sorted(self._banks)]

    def insert(self, bank, keys, values, provenance, feature_space, *, request_id: str | None = None,
               timeout: float | None = None) -> list[int]:
        check_timeout(timeout)
        rid = uuid.uuid4().hex if request_id is None else check_request_id(request_id)
        b = self.bank(bank)
        k, v, provs = b.validate_insert(keys, values, provenance, feature_space)
        digest = _digest(k, v, provs, feature_space)
        if self.store is not None:
            self.store.check_writable()
        seen = self._requests[bank]
        fut = None
        with b.lock:
            prev = seen.get(rid)
            if prev is None:
                # with a store the entries stay invisible until their commit (publish_insert below)
                ids, op = b.plan_insert(k, v, provs, time.time(), publish=self.store is None)
                forget = []
                while len(seen) >= self.request_id_window:
                    forget.append(seen.popitem(last=False)[0])
                rec = seen[rid] = _Request(digest, ids[0], len(ids), committed=self.store is None)
                if self.store is not None:
                    fut = self.store.submit(InsertRequest(op, rid, digest, ids[0], len(ids), forget))
        if prev is not None:
            return self._replay(bank, rid, prev, digest)
        if fut is not None:
            try:
                self._wait(fut)
            except MemoryRejected as exc:  # not written (and undone in RAM): forget the id too
                with b.lock:
                    b.discard_insert(op.insert)
                    if seen.get(rid) is rec:
                        del seen[rid]
                rec.decided(exc)
                raise
            with b.lock:  # committed: searchable from now on, and only now
                b.publish_insert(op.insert)
            rec.decided()
        return ids

    def _replay(self, bank: str, rid: str, prev: _Request, digest: bytes) -> list[int]:
        """A request id seen before: the original ids (once its commit is decided), or a refusal."""
        if prev.digest != digest:
            raise reject(ErrorCode.REQUEST_ID_REUSED, f"request_id={rid!r} was already used in bank {bank!r} for an insert "
                         f"with different content (ids {prev.first_id}..{prev.first_id + prev.count - 1}); use a new id")
        ev = prev.pending
        if ev is not None:
            ev.wait()
        if prev.error is not None:
            raise prev.error
        with self._banks[bank].lock:
            self._replayed[bank] = self._replayed.get(bank, 0) + 1
        return prev.ids()

    def retrieve_many(self, requests, *, timeout: float | None = None) -> list[list[RetrievalResult] | MemoryRejected]:
        """Validate every request, then one search per (bank, top_n, delta) group.

        A request that fails validation gets its :class:`MemoryRejected` in its slot and changes
        nothing; the others are answered.  Each answered request's latency (from its
        ``received`` stamp, for a :class:`ServedRetrieval`, or from this call) is recorded in its bank's stats.
        """
        t_call = time.perf_counter()
        check_timeout(timeout)
        self._guard()
        if not isinstance(requests, (list, tuple)) or not all(isinstance(r, RetrievalRequest) for r in requests):
            raise reject(ErrorCode.BAD_REQUEST, "retrieve_many needs a list of RetrievalRequest")
        out: list = [None] * len(requests)
        groups: dict[tuple[str, int, float, bool], list[tuple[int, np.ndarray, float]]] = {}
        for i, r in enumerate(requests):
            try:
                b = self.bank(r.bank)
                q, top_n, delta = b.validate_queries(r.queries, r.top_n, r.feature_space, r.delta)  # q (Q_i, d) unit rows
            except MemoryRejected as exc:
                out[i] = exc
                continue
            served = r if isinstance(r, ServedRetrieval) else None
            groups.setdefault((r.bank, top_n, delta, served is not None and served.ungated), []).append(
                (i, q, t_call if served is None or served.received is None else served.received))
        for (name, top_n, delta, ungated), members in groups.items():
            b = self._banks[name]  # banks are never removed, and bank() found it above
            qs = np.concatenate([q for _, q, _ in members]) if len(members) > 1 else members[0][1]  # (sum Q_i, d)
            results = []
            step = _chunk_rows(b.n, b.schema.key_dim, top_n)
            for a in range(0, qs.shape[0], step):
                with b.lock:  # released between chunks: other requests on this bank run in between
                    results += b.retrieve(qs[a : a + step], top_n, delta, time.time(), ungated=ungated)  # chunk (<= step, d)
            t_done = time.perf_counter()
            at = 0
            for i, q, t0 in members:
                out[i] = results[at : at + q.shape[0]]
                at += q.shape[0]
                b.record_latency(t_done - t0)
        return out

    def record_usage(self, bank: str, used: Sequence[int], failed: Sequence[int], retrievals: int = 0, reliable: int = 0,
                     similarity_sum: float = 0.0) -> int:
        """A sharded client's report of what made its merged top-N (:meth:`.bank.Bank.record_usage`):
        checked, then counted; returns how many of the ids were found."""
        b = self.bank(bank)
        cap = limits.MAX_INSERT_BATCH
        if len(used) > cap or len(failed) > cap:
            raise reject(ErrorCode.TOO_LARGE, f"usage report of {len(used)} used and {len(failed)} failed ids exceeds {cap} each")
        if not 0 <= reliable <= retrievals:
            raise reject(ErrorCode.BAD_REQUEST, f"usage report: reliable={reliable} must be in [0, retrievals={retrievals}]")
        if not (np.isfinite(similarity_sum) and abs(similarity_sum) <= retrievals):
            raise reject(ErrorCode.BAD_REQUEST, f"usage report: similarity_sum={similarity_sum!r} must be finite "
                         f"and within [-retrievals, retrievals] (retrievals={retrievals})")
        with b.lock:
            return b.record_usage(used, failed, time.time(), retrievals, reliable, float(similarity_sum))

    def feedback(self, bank, ids, success, *, request_id: str | None = None, timeout: float | None = None) -> int:
        check_timeout(timeout)
        rid = uuid.uuid4().hex if request_id is None else check_request_id(request_id)
        b = self.bank(bank)
        ids = check_ids(ids)
        if not isinstance(success, bool):
            raise reject(ErrorCode.BAD_REQUEST, f"success={success!r} must be a bool")
        digest = hashlib.blake2b(repr((sorted(ids), success)).encode(), digest_size=16).digest()
        seen = self._feedback_ids.setdefault(bank, OrderedDict())
        with b.lock:
            prev = seen.get(rid)
            if prev is not None:  # a retry: counted already
                if prev[0] != digest:
                    raise reject(ErrorCode.REQUEST_ID_REUSED, f"request_id={rid!r} was already used in bank {bank!r} for "
                                 "feedback on other ids or with another outcome; use a new id")
                return prev[1]
            found = b.feedback(ids, success)
            while len(seen) >= self.request_id_window:
                seen.popitem(last=False)
            seen[rid] = (digest, found)
            return found

    def prune(self, bank, criteria, dry_run=False, *, timeout: float | None = None) -> PruneReport:
        check_timeout(timeout)
        b = self.bank(bank)
        if not isinstance(criteria, PruneCriteria):
            raise reject(ErrorCode.BAD_REQUEST, f"prune needs PruneCriteria, got {type(criteria).__name__}")
        if criteria.is_empty():
            raise reject(ErrorCode.BAD_REQUEST, "prune needs at least one criterion (older_than_s, unused_for_s, min_failure_ratio, keep)")
        fut = None
        with b.lock:
            ids, reasons = b.plan_prune(criteria, time.time())
            if not dry_run and ids:
                op = b.apply_prune(ids, reasons)
                fut = self.store.submit(op) if self.store is not None else None
        if fut is not None:
            self._wait(fut)
        return PruneReport(dry_run=bool(dry_run), ids=ids, reasons=reasons)

    def delete(self, bank, ids, *, timeout: float | None = None) -> int:
        check_timeout(timeout)
        b = self.bank(bank)
        ids = check_ids(ids)
        fut = None
        with b.lock:
            found, op = b.apply_delete(ids)
            if found and self.store is not None:
                fut = self.store.submit(op)
        if fut is not None:
            self._wait(fut)
        return found

    def stats(self, bank=None, *, timeout: float | None = None) -> dict:
        check_timeout(timeout)
        if bank is not None:
            return self._bank_stats(self.bank(bank))
        self._guard()
        return {"banks": {name: self._bank_stats(self._banks[name]) for name in sorted(self._banks)}}

    def _bank_stats(self, b: Bank) -> dict:
        with b.lock:
            st = b.stats()
            # exactly-once inserts: request ids remembered, and inserts answered from one
            st["request_ids"] = {"kept": len(self._requests[b.schema.name]), "replayed": self._replayed.get(b.schema.name, 0)}
        return st

    def entries(self, bank, offset=0, limit=100, with_arrays=False, *, timeout: float | None = None) -> list[EntryInfo]:
        check_timeout(timeout)
        b = self.bank(bank)
        offset = check_int_arg(offset, "offset", 0)
        limit = check_int_arg(limit, "limit", 0, limits.MAX_LIST_LIMIT)
        with b.lock:
            return [b.info(i, with_arrays) for i in b.list_ids(offset, limit)]

    def entry(self, bank, entry_id, *, timeout: float | None = None) -> EntryInfo:
        check_timeout(timeout)
        b = self.bank(bank)
        entry_id = check_int_arg(entry_id, "entry id")
        with b.lock:
            return b.info(entry_id, True)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.store is not None:
            self.store.close()


def _chunk_rows(entries: int, key_dim: int, top_n: int) -> int:
    """Queries per search step: at most SEARCH_CHUNK_WORK multiply-adds and SEARCH_CHUNK_RESULTS results."""
    return max(1, min(limits.SEARCH_CHUNK_WORK // max(entries * key_dim, 1), limits.SEARCH_CHUNK_RESULTS // max(top_n, 1)))


__all__ = ["LocalMemory", "Provenance", "BankSchema"]
