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
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from skillmemo.protocol import defaults, limits
from skillmemo.protocol.errors import ErrorCode, reject
from skillmemo.protocol.interface import Memory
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
    def create_bank(self, schema: BankSchema, exist_ok: bool = False) -> BankSchema:
        self._guard()
        if not isinstance(schema, BankSchema):
            raise reject(ErrorCode.BAD_REQUEST, "create_bank needs a BankSchema")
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

    def list_banks(self) -> list[BankSchema]:
        self._guard()
        return [self._banks[n].schema for n in sorted(self._banks)]

    def insert(self, bank, keys, values, provenance, feature_space) -> list[int]:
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

    def retrieve(self, bank, queries, top_n, feature_space, delta=None) -> list[RetrievalResult]:
        t0 = time.perf_counter()
        b = self.bank(bank)
        q, top_n, delta = b.validate_queries(queries, top_n, feature_space, delta)
        with b.lock:
            results = b.retrieve(q, top_n, delta, time.time())
        b.record_latency(time.perf_counter() - t0)
        return results

    def feedback(self, bank, ids, success) -> int:
        b = self.bank(bank)
        ids = _check_ids(ids)
        if not isinstance(success, bool):
            raise reject(ErrorCode.BAD_REQUEST, f"success={success!r} must be a bool")
        with b.lock:
            return b.feedback(ids, success)

    def prune(self, bank, criteria, dry_run=False) -> PruneReport:
        b = self.bank(bank)
        if not isinstance(criteria, PruneCriteria):
            raise reject(ErrorCode.BAD_REQUEST, "prune needs PruneCriteria")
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

    def delete(self, bank, ids) -> int:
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

    def stats(self, bank=None) -> dict:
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

    def entries(self, bank, offset=0, limit=100, with_arrays=False) -> list[EntryInfo]:
        b = self.bank(bank)
        for n, v, hi in (("offset", offset, None), ("limit", limit, limits.MAX_LIST_LIMIT)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0 or (hi is not None and v > hi):
                raise reject(ErrorCode.BAD_REQUEST if hi is None or v <= hi else ErrorCode.TOO_LARGE,
                             f"{n}={v!r} must be an integer >= 0" + (f" and <= {hi}" if hi else ""))
        with b.lock:
            return [b.info(i, with_arrays) for i in b.list_ids(int(offset), int(limit))]

    def entry(self, bank, entry_id) -> EntryInfo:
        b = self.bank(bank)
        if isinstance(entry_id, bool) or not isinstance(entry_id, (int, np.integer)):
            raise reject(ErrorCode.BAD_REQUEST, f"entry id {entry_id!r} must be an integer")
        with b.lock:
            return b.info(int(entry_id), True)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.store is not None:
            self.store.close()


def _check_ids(ids) -> list[int]:
    if isinstance(ids, np.ndarray):
        ids = ids.tolist()
    if not isinstance(ids, (list, tuple)):
        raise reject(ErrorCode.BAD_REQUEST, f"ids must be a list of integers, got {type(ids).__name__}")
    if len(ids) > limits.MAX_INSERT_BATCH:
        raise reject(ErrorCode.TOO_LARGE, f"{len(ids)} ids exceed the limit {limits.MAX_INSERT_BATCH}")
    if not all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) for i in ids):
        raise reject(ErrorCode.BAD_REQUEST, "ids must be integers")
    return [int(i) for i in ids]


__all__ = ["LocalMemory", "Provenance", "BankSchema"]
