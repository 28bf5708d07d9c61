"""The Zenoh face of a :class:`~.local.LocalMemory`: one queryable, worker threads, errors as data.

One queryable on ``skillmemo/v1/**`` receives every request.  Its callback only stamps the
query and puts it on a queue; ``workers`` threads decode, call the memory, encode and reply, and
every query is finished (``with query:``) whatever happens, so no client waits for its timeout.
A bad request is answered with ``reply_err`` carrying ``{"code", "message"}``; the memory
validates before it changes anything, so a rejected request changes nothing.

Request maps are read with :mod:`skillmemo.protocol.schema`'s field readers where the wire
fixes a type (arrays, maps, flags); values the memory validates itself (``top_n``, ``delta``,
``feature_space``, ids, offsets) are handed over as they came, so a bad one gets exactly the
error :class:`~.local.LocalMemory` gives in-process.

Stats are answered as JSON (encoding ``application/json``), so any Zenoh tool can read them::

    z_get -s 'skillmemo/v1/_admin/stats'     # every bank
    z_get -s 'skillmemo/v1/*/stats'          # one reply per bank, on its own key
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
import time
import uuid

import numpy as np
import zenoh

from skillmemo.protocol import codec, defaults, keys
from skillmemo.protocol.errors import ErrorCode, MemoryRejected, reject
from skillmemo.protocol.interface import RetrievalRequest
from skillmemo.protocol.schema import BankSchema, PruneCriteria, Provenance
from skillmemo.protocol.schema import read_field as _req
from skillmemo.protocol.schema import read_optional_field as _opt

from .local import LocalMemory

log = logging.getLogger("skillmemo.memd")

_JSON = zenoh.Encoding.APPLICATION_JSON
MAX_BATCH = 64  # queued requests one worker takes at once
_MSGPACK = zenoh.Encoding("application/msgpack")


def _provenance(p) -> Provenance | list[Provenance]:
    if isinstance(p, dict):
        return Provenance.from_wire(p)
    if isinstance(p, list):
        return [Provenance.from_wire(x) for x in p]
    raise reject(ErrorCode.BAD_REQUEST, "field 'prov' must be a map or a list of maps")


class MemoryService:
    def __init__(self, memory: LocalMemory, session: zenoh.Session, workers: int = defaults.MEMD_WORKERS, server_id: str | None = None):
        if workers < 1:
            raise ValueError(f"workers={workers} must be >= 1")
        self.memory = memory
        self.session = session
        self.server_id = server_id or uuid.uuid4().hex[:12]
        self._queue: queue.SimpleQueue = queue.SimpleQueue()  # C-level: the cheapest hand-over
        self._threads = [threading.Thread(target=self._work, name=f"memd-worker-{i}", daemon=True) for i in range(workers)]
        self._queryable = None
        self._token = None
        self.handled = 0
        self.batched = 0  # retrievals answered as part of a batch of several

    def start(self) -> None:
        for t in self._threads:
            t.start()
        self._queryable = self.session.declare_queryable(f"{keys.PREFIX}/**", self._on_query)
        self._token = self.session.liveliness().declare_token(keys.memd_liveliness(self.server_id))

    def _on_query(self, query: zenoh.Query) -> None:
        # Runs on a Zenoh thread: stamp and hand over, nothing else.
        self._queue.put((time.perf_counter(), query))

    def stop(self) -> None:
        """Stop taking queries, finish the queued ones, and join the workers."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None
        for _ in self._threads:
            self._queue.put(None)
        for t in self._threads:
            t.join()

    # ------------------------------------------------------------------ workers
    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            batch = [item]
            stop = False
            # Take whatever else is already waiting: concurrent retrievals from many robots are
            # answered with one matrix product per (bank, top_n, delta) group.
            while len(batch) < MAX_BATCH:
                try:
                    nxt = self._queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    stop = True
                    break
                batch.append(nxt)
            retrieves = [(t0, q) for t0, q in batch if str(q.key_expr).endswith("/retrieve")]
            others = [(t0, q) for t0, q in batch if not str(q.key_expr).endswith("/retrieve")]
            for t0, query in others:
                with query:
                    self._handle(t0, query)
            if retrieves:
                self._retrieve_batch(retrieves)
                if len(retrieves) > 1:
                    self.batched += len(retrieves)
            self.handled += len(batch)
            if stop:
                self._queue.put(None)  # not ours to swallow: one sentinel per worker
                return

    def _retrieve_batch(self, items) -> None:
        """Answer retrieve queries (one or several) through :meth:`LocalMemory.retrieve_many`,
        which searches once per (bank, top_n, delta) group and records each query's latency
        from the moment it was queued."""
        with contextlib.ExitStack() as stack:
            requests: list[RetrievalRequest] = []
            pending: list[tuple[zenoh.Query, str]] = []
            for t0, query in items:
                stack.enter_context(query)
                key = str(query.key_expr)
                try:
                    bank, _ = keys.parse_bank_key(key)
                    m = self._msg(query)
                    requests.append(RetrievalRequest(
                        bank, _req(m, "q", np.ndarray, "retrieve"), m.get("top_n"), m.get("feature_space"), m.get("delta"),
                        received=t0,
                    ))
                except Exception as exc:  # MemoryRejected, or a bug: both answered as data
                    _reply_error(query, key, exc)
                    continue
                pending.append((query, key))
            if not requests:
                return
            try:
                answers = self.memory.retrieve_many(requests)
            except Exception as exc:  # e.g. the server is closing, or a bug
                for query, key in pending:
                    _reply_error(query, key, exc)
                return
            for (query, key), ans in zip(pending, answers):
                if isinstance(ans, MemoryRejected):
                    _reply_error(query, key, ans)
                    continue
                try:
                    body = codec.encode({"results": [r.to_wire() for r in ans]})
                except Exception as exc:  # a bug: answered as data
                    _reply_error(query, key, exc)
                    continue
                query.reply(key, body, encoding=_MSGPACK)

    def _handle(self, t0: float, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            parts = key.split("/")
            if len(parts) == 4 and "*" in parts[2] and parts[3] == "stats":
                self._stats_wildcard(query, parts[2])
                return
            bank, op = keys.parse_bank_key(key)
            if bank == keys.ADMIN:
                if op not in keys.ADMIN_OPS:
                    raise reject(ErrorCode.BAD_REQUEST, f"unknown admin op {op!r}")
                body = getattr(self, f"_admin_{op}")(query)
            else:
                if op not in keys.BANK_OPS:
                    raise reject(ErrorCode.BAD_REQUEST, f"unknown op {op!r}")
                keys.check_name(bank, "bank")
                body = getattr(self, f"_op_{op}")(query, bank)
            query.reply(key, body, encoding=_JSON if isinstance(body, str) else _MSGPACK)
        except Exception as exc:  # MemoryRejected, or a bug: both answered as data, and we keep serving
            _reply_error(query, key, exc)

    @staticmethod
    def _msg(query: zenoh.Query) -> dict:
        p = query.payload
        return codec.decode(p.to_bytes() if p is not None else None)

    # ------------------------------------------------------------------ admin
    def _admin_create(self, query):
        m = self._msg(query)
        schema = BankSchema.from_wire(_req(m, "schema", dict, "create"))
        out = self.memory.create_bank(schema, exist_ok=_opt(m, "exist_ok", bool, "create", False))
        log.info("bank %s created: %s", out.name, out.to_wire())
        return codec.encode({"schema": out.to_wire()})

    def _admin_banks(self, query):
        return codec.encode({"banks": [s.to_wire() for s in self.memory.list_banks()]})

    def _admin_stats(self, query):
        st = self.memory.stats()
        st["server"] = {"id": self.server_id, "handled": self.handled, "batched_retrievals": self.batched,
                       "queued": self._queue.qsize()}
        return json.dumps(st)

    def _stats_wildcard(self, query, pattern: str):
        ke = zenoh.KeyExpr(f"{keys.PREFIX}/{pattern}/stats")
        for b in self.memory.list_banks():
            k = zenoh.KeyExpr(keys.bank_key(b.name, "stats"))
            if ke.intersects(k):
                query.reply(k, json.dumps(self.memory.stats(b.name)), encoding=_JSON)

    # ------------------------------------------------------------------ bank ops
    def _op_insert(self, query, bank):
        m = self._msg(query)
        ids = self.memory.insert(
            bank,
            _req(m, "keys", np.ndarray, "insert"),
            _req(m, "values", np.ndarray, "insert"),
            _provenance(_req(m, "prov", (dict, list), "insert")),
            m.get("feature_space"),
        )
        return codec.encode({"ids": np.asarray(ids, np.int64)})

    def _op_feedback(self, query, bank):
        m = self._msg(query)
        return codec.encode({"found": self.memory.feedback(bank, m.get("ids"), m.get("success"))})

    def _op_prune(self, query, bank):
        m = self._msg(query)
        crit = PruneCriteria.from_wire(_req(m, "criteria", dict, "prune"))
        rep = self.memory.prune(bank, crit, dry_run=_opt(m, "dry_run", bool, "prune", False))
        if rep.ids and not rep.dry_run:
            log.info("bank %s pruned %d entries (%s)", bank, len(rep.ids), _count(rep.reasons))
        return codec.encode(rep.to_wire())

    def _op_delete(self, query, bank):
        m = self._msg(query)
        return codec.encode({"deleted": self.memory.delete(bank, m.get("ids"))})

    def _op_stats(self, query, bank):
        return json.dumps(self.memory.stats(bank))

    def _op_entries(self, query, bank):
        m = self._msg(query)
        es = self.memory.entries(
            bank, m.get("offset", 0), m.get("limit", 100), _opt(m, "with_arrays", bool, "entries", False)
        )
        return codec.encode({"entries": [e.to_wire() for e in es]})

    def _op_entry(self, query, bank):
        m = self._msg(query)
        return codec.encode({"entry": self.memory.entry(bank, m.get("id")).to_wire()})


def _reply_error(query: zenoh.Query, key: str, exc: Exception) -> None:
    """Answer with reply_err: a MemoryRejected as it is, anything else as an INTERNAL error."""
    if isinstance(exc, MemoryRejected):
        log.info("rejected %s: %s", key, exc)
        err = exc
    else:
        log.exception("internal error on %s", key)
        err = MemoryRejected(ErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}")
    query.reply_err(codec.encode_error(err), encoding=_MSGPACK)


def _count(reasons) -> str:
    c: dict[str, int] = {}
    for r in reasons:
        c[r] = c.get(r, 0) + 1
    return ", ".join(f"{k}={v}" for k, v in sorted(c.items()))


def bank_summary(stats: dict) -> str:
    """One line per bank, as memd logs it on start."""
    s = stats["schema"]
    return (
        f"bank {stats['name']}: {stats['entries']}/{stats['capacity']} entries, d={s['key_dim']} N={s['n_experts']} "
        f"L={s['segment_len']} delta={s['delta']} feature_space={s['feature_space']} robots={len(stats['robots'])}"
    )
