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
:meth:`LocalMemory.retrieve_many` answers a batch of retrievals with one matrix product per
(bank, top_n, delta) group; ``skillmemo-memd`` answers its backlog of queries through it.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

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
)

from .bank import Bank
from .store import Store


class LocalMemory(Memory):
    def __init__(self, data_dir: str | Path | None = None, half_life_s: float = defaults.HALF_LIFE_S, flush_interval_s: float = defaults.FLUSH_INTERVAL_S):
        self.half_life_s = half_life_s
        self._lock = threading.Lock()  # guards the bank dict
        self._closed = False
        self.store: Store | None = None
        self._banks: dict[str, Bank] = {}
        if data_dir is not None:
            self.store = Store(data_dir, flush_interval_s=flush_interval_s)
            self._banks = self.store.load(half_life_s)
            self.store.start(lambda: list(self._banks.values()))

    # ------------------------------------------------------------------ helpers
    def _guard(self) -> None:
        if self._closed:
            raise reject(ErrorCode.CLOSED, "memory instance is closed")

    def bank(self, name: str) -> Bank:
        self._guard()
        check_name(name, "bank")
        b = self._banks.get(name)
        if b is None:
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
            self._banks[schema.name] = Bank(schema, half_life_s=self.half_life_s)
        return schema

    def list_banks(self, *, timeout: float | None = None) -> list[BankSchema]:
        check_timeout(timeout)
        self._guard()
        return [self._banks[n].schema for n in sorted(self._banks)]

    def insert(self, bank, keys, values, provenance, feature_space, *, timeout: float | None = None) -> list[int]:
        check_timeout(timeout)
        b = self.bank(bank)
        k, v, provs = b.validate_insert(keys, values, provenance, feature_space)
        if self.store is not None:
            self.store.check_writable()
        with b.lock:
            ids, op = b.plan_insert(k, v, provs, time.time())
            fut = self.store.submit(op) if self.store is not None else None
        if fut is not None:
            self._wait(fut)
        return ids

    def retrieve(self, bank, queries, top_n, feature_space, delta=None, *, timeout: float | None = None) -> list[RetrievalResult]:
        [res] = self.retrieve_many([RetrievalRequest(bank, queries, top_n, feature_space, delta)], timeout=timeout)
        if isinstance(res, MemoryRejected):
            raise res
        return res

    def retrieve_many(self, requests, *, timeout: float | None = None) -> list[list[RetrievalResult] | MemoryRejected]:
        """Validate every request, then one search per (bank, top_n, delta) group.

        A request that fails validation gets its :class:`MemoryRejected` in its slot and changes
        nothing; the others are answered.  Each answered request's latency (from its
        ``received`` stamp, or from this call) is recorded in its bank's stats.
        """
        t_call = time.perf_counter()
        check_timeout(timeout)
        self._guard()
        if not isinstance(requests, (list, tuple)) or not all(isinstance(r, RetrievalRequest) for r in requests):
            raise reject(ErrorCode.BAD_REQUEST, "retrieve_many needs a list of RetrievalRequest")
        out: list = [None] * len(requests)
        groups: dict[tuple[str, int, float], list[tuple[int, np.ndarray, float]]] = {}
        for i, r in enumerate(requests):
            try:
                b = self.bank(r.bank)
                q, top_n, delta = b.validate_queries(r.queries, r.top_n, r.feature_space, r.delta)  # q (Q_i, d) unit rows
            except MemoryRejected as exc:
                out[i] = exc
                continue
            groups.setdefault((r.bank, top_n, delta), []).append((i, q, t_call if r.received is None else r.received))
        for (name, top_n, delta), members in groups.items():
            b = self._banks[name]  # banks are never removed, and bank() found it above
            qs = np.concatenate([q for _, q, _ in members]) if len(members) > 1 else members[0][1]  # (sum Q_i, d)
            with b.lock:
                results = b.retrieve(qs, top_n, delta, time.time())
            t_done = time.perf_counter()
            at = 0
            for i, q, t0 in members:
                out[i] = results[at : at + q.shape[0]]
                at += q.shape[0]
                b.record_latency(t_done - t0)
        return out

    def feedback(self, bank, ids, success, *, timeout: float | None = None) -> int:
        check_timeout(timeout)
        b = self.bank(bank)
        ids = _check_ids(ids)
        if not isinstance(success, bool):
            raise reject(ErrorCode.BAD_REQUEST, f"success={success!r} must be a bool")
        with b.lock:
            return b.feedback(ids, success)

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
        ids = _check_ids(ids)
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
            b = self.bank(bank)
            with b.lock:
                return b.stats()
        self._guard()
        out = {}
        for name in sorted(self._banks):
            b = self._banks[name]
            with b.lock:
                out[name] = b.stats()
        return {"banks": out}

    def entries(self, bank, offset=0, limit=100, with_arrays=False, *, timeout: float | None = None) -> list[EntryInfo]:
        check_timeout(timeout)
        b = self.bank(bank)
        offset = _integer(offset, "offset", 0)
        limit = _integer(limit, "limit", 0, limits.MAX_LIST_LIMIT)
        with b.lock:
            return [b.info(i, with_arrays) for i in b.list_ids(offset, limit)]

    def entry(self, bank, entry_id, *, timeout: float | None = None) -> EntryInfo:
        check_timeout(timeout)
        b = self.bank(bank)
        entry_id = _integer(entry_id, "entry id")
        with b.lock:
            return b.info(entry_id, True)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.store is not None:
            self.store.close()


def _integer(v, what: str, lo: int | None = None, hi: int | None = None) -> int:
    """An integer argument (not a bool) within [lo, hi]: beyond ``hi`` is ``too_large``."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or (lo is not None and v < lo):
        bound = f" >= {lo}" if lo is not None else ""
        raise reject(ErrorCode.BAD_REQUEST, f"{what}={v!r} must be an integer{bound}" + (f" and <= {hi}" if hi is not None else ""))
    if hi is not None and v > hi:
        raise reject(ErrorCode.TOO_LARGE, f"{what}={v!r} must be an integer >= {lo} and <= {hi}")
    return int(v)


def _check_ids(ids) -> list[int]:
    if isinstance(ids, np.ndarray):
        ids = ids.tolist()
    if not isinstance(ids, (list, tuple)):
        raise reject(ErrorCode.BAD_REQUEST, f"ids must be a list of integers, got {type(ids).__name__}")
    if len(ids) > limits.MAX_INSERT_BATCH:
        raise reject(ErrorCode.TOO_LARGE, f"{len(ids)} ids exceed the limit {limits.MAX_INSERT_BATCH}")
    for i in ids:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise reject(ErrorCode.BAD_REQUEST, f"ids must be integers, got {i!r}")
    return [int(i) for i in ids]


__all__ = ["LocalMemory", "Provenance", "BankSchema"]
